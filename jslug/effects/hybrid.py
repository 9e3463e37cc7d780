"""The hybrid model of Appendix A (its step hooks: :mod:`jslug.hybrid.part`): its checks on a scene."""
from __future__ import annotations

import math

from ..errors import SceneError
from ..kernels import SUPPORT_PER_H
from ..pressure import KRYLOV_METHODS
from .base import Effect


def validate(scene, declared):
    if not declared:
        return
    s = scene.solver
    for need in ("drive", "free_surface"):
        if need not in scene.effects:
            raise SceneError(f"effect 'hybrid' needs {need!r}: the separation points come from the "
                             "upstream and downstream free surfaces")
    if len(scene.get_conduit().walls) < 2:
        raise SceneError("effect 'hybrid' needs a conduit with walls (the inner part spans the pipe)")
    for name in ("hybrid_delta_omega", "hybrid_delta_b", "hybrid_margin"):
        val = getattr(s, name)
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val >= 0):
            raise SceneError(f"solver.{name} must be a non-negative number (units of h), got {val!r}")
    if s.hybrid_delta_b < SUPPORT_PER_H:
        raise SceneError(f"solver.hybrid_delta_b = {s.hybrid_delta_b} h is narrower than the kernel support "
                         f"({SUPPORT_PER_H:.3f} h): particles next to the boundary layer would miss "
                         "neighbours; use at least 2 (the paper's value)")
    if s.hybrid_delta_omega < 4 * s.hybrid_delta_b + SUPPORT_PER_H + 1:
        raise SceneError(f"solver.hybrid_delta_omega = {s.hybrid_delta_omega} h leaves no room for the (A5) "
                         f"probe 4 Db inside the part: use at least {4 * s.hybrid_delta_b + SUPPORT_PER_H + 1:.3g} "
                         "(the paper uses 20)")
    if s.hybrid_velocity_fit not in ("extremes", "least_squares"):
        raise SceneError(f"solver.hybrid_velocity_fit must be 'extremes' or 'least_squares', "
                         f"got {s.hybrid_velocity_fit!r}")
    if s.hybrid_cut_faces not in ("solved", "block"):
        raise SceneError(f"solver.hybrid_cut_faces must be 'solved' (the paper's) or 'block' (the boundary "
                         f"layers move with the parked block), got {s.hybrid_cut_faces!r}")
    if s.hybrid_krylov not in KRYLOV_METHODS:
        raise SceneError(f"solver.hybrid_krylov must be 'gmres' (restarted GMRES, the default) or 'bicgstab', "
                         f"got {s.hybrid_krylov!r}")
    if not (isinstance(s.hybrid_capacity, int) and s.hybrid_capacity >= 0):
        raise SceneError(f"solver.hybrid_capacity must be a non-negative integer (0: automatic), "
                         f"got {s.hybrid_capacity!r}")


EFFECT = Effect("hybrid", "the hybrid 1D-2D model of Appendix A", validate=validate)
