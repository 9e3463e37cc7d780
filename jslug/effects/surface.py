"""The free surface (Marrone et al. 2010) and the drive: P on the upstream surface, 0 downstream;
and particle shifting, the remedy for particle chains."""
from __future__ import annotations

from ..errors import SceneError
from .base import Effect


def validate_free_surface(scene, declared):
    if not declared:
        raise SceneError("effects must include 'free_surface': the pressure equation takes its "
                         "Dirichlet condition (p = P or 0) from the free surface")


def validate_drive(scene, declared):
    if scene.P != 0 and not declared:
        raise SceneError(f"P = {scene.P} Pa but 'drive' is not in effects: add 'drive' or set P = 0")


FREE_SURFACE = Effect("free_surface", "free-surface detection (Marrone et al. 2010), Dirichlet rows",
                      validate=validate_free_surface)
DRIVE = Effect("drive", "driving pressure P at the tail, zero gauge pressure at the front", validate=validate_drive)


def shift(cfg, scheme, fr, x, v, prm, frozen):
    from ..step.stages import shift as shift_stage
    x, v, limited = shift_stage(cfg, scheme, fr, x, v, prm, frozen)
    return x, v, {"shift_limited": limited}


SHIFTING = Effect("shifting", "particle shifting against particle chains", after_correction=shift)
