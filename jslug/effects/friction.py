"""Wall friction, Eq. (3), as a body force (the hybrid model replaces it by Eqs. 10-11)."""
from __future__ import annotations

from ..errors import SceneError
from ..friction import friction_acceleration
from .base import Effect


def force(cfg, fr, prm, model):
    tang = cfg.conduit.tangent(fr.x)
    return model.friction(fr.ctx, fr, prm, tang, friction_acceleration(fr.v, tang, prm.f, prm.D))


def validate(scene, declared):
    if declared and scene.f > 0 and scene.D is None:
        raise SceneError("'friction' needs the conduit diameter D (Eq. 3): set D or remove 'friction'")


EFFECT = Effect("friction", "Darcy-Weisbach wall friction, Eq. (3)", validate=validate, body_force=force)
