"""Bends: curved walls. The images' area factor (1 + k d) / (1 - k d) and the centripetal term
2 d rho k u_t^2 of the Neumann condition dp/dn = rho (g . n - k u_t^2) on a curved wall."""
from __future__ import annotations

import jax.numpy as jnp

from .. import boundaries
from ..errors import SceneError
from ..geometry import PipeConduit
from .base import Effect


def ghost_offset(cfg, nl, x, pd, prm, v, src):
    if v is None:
        return None
    from ..step.pairs import ghost_wall_data
    d_w, k_w, n_w = ghost_wall_data(pd.ghosts)
    vs = v[src]
    vn = jnp.sum(vs * n_w, axis=-1)
    ut2 = jnp.sum(vs * vs, axis=-1) - vn * vn
    return jnp.where(nl.ghost_w2 >= 0, 0.0, boundaries.centripetal_offset(d_w, k_w, ut2, prm.rho))


def validate(scene, declared):
    conduit = scene.get_conduit()
    curved = bool(getattr(conduit, "curved", False))
    if curved and not declared:
        raise SceneError("the conduit has bends (arcs in its centreline) but 'bends' is not in effects: "
                         "add 'bends' (curved-wall mirror terms) or use straight pieces only")
    if declared and not curved:
        raise SceneError("effect 'bends' needs a conduit with arcs (jslug.geometry.PipeConduit); "
                         "remove 'bends' for a straight conduit")
    if isinstance(conduit, PipeConduit):
        if scene.D is None or abs(scene.D - conduit.D) > 1e-12 * conduit.D:
            raise SceneError(f"D = {scene.D} m differs from the pipe's diameter conduit.D = {conduit.D} m: "
                             "set D to the pipe's diameter")
        for k, r in enumerate(conduit.centreline.table()):
            if r[0] == 1 and r[6] - 0.5 * conduit.D <= scene.H:
                raise SceneError(
                    f"centreline piece {k}: the inner wall radius R - D/2 = {r[6] - 0.5 * conduit.D:.4g} m is "
                    f"not larger than the kernel support H = {scene.H:.4g} m, so wall images would pass the "
                    f"bend's centre: use a bend radius above {0.5 * conduit.D + scene.H:.4g} m or a smaller d")


def image_area(cfg, nl, x, ghosts):
    from ..step.pairs import ghost_area_factor
    return ghost_area_factor(nl, ghosts)


EFFECT = Effect("bends", "curved walls: image area factor and centripetal wall pressure", validate=validate,
                ghost_offset=ghost_offset, image_area=image_area)
