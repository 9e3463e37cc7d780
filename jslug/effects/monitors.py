"""Monitor points: the pressure of Eq. (14) every step, its average of Eq. (15), the inner slug's velocity."""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ..errors import SceneError
from .base import Effect


def validate(scene, declared):
    mons = list(scene.monitors or [])
    if mons and not declared:
        raise SceneError(f"{len(mons)} monitor point(s) given but 'monitors' is not in effects: add 'monitors'")
    if not declared:
        return
    if not mons:
        raise SceneError("effect 'monitors' needs monitor points: set monitors = [[x, y], ...] (m)")
    conduit = scene.get_conduit()
    for k, m in enumerate(mons):
        mm = np.asarray(m, float)
        if mm.shape != (2,) or not np.all(np.isfinite(mm)):
            raise SceneError(f"monitors[{k}] = {m!r} must be a finite point [x, y] in m")
        for w, wall in enumerate(conduit.walls):
            if float(wall.signed_distance(jnp.asarray(mm))) < 0:
                raise SceneError(f"monitors[{k}] = {list(mm)} lies outside wall {w}: put the monitor "
                                 "point inside the conduit")
    w = scene.solver.monitor_window
    if not (isinstance(w, (int, float)) and math.isfinite(w) and w > 0):
        raise SceneError(f"solver.monitor_window (Eq. 15 averaging window, s) must be positive, got {w!r}")


def record(cfg, fr, p, v_new, parked, hs, prm):
    from ..step.monitors import inner_velocity, monitor_pressure
    from ..step.pairs import ghost_offset_values
    off_g = ghost_offset_values(cfg, fr.nl, fr.x, fr.pd, prm, fr.v)
    return {"monitor_p": monitor_pressure(cfg, fr.nl, fr.pd, fr.x, p, fr.active, off_g, parked),
            "inner_u": inner_velocity(cfg, fr.x, v_new, fr.active, fr.surface, fr.upstream, hs)}


EFFECT = Effect("monitors", "pressure at monitor points, Eqs. (14)-(15)", validate=validate, record=record)
