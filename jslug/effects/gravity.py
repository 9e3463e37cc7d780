"""Gravity: a body force in Eq. (4), and rho g . (x_image - x_source) on the wall images' pressure."""
from __future__ import annotations

from .. import boundaries
from .base import Effect


def force(cfg, fr, prm, model):
    return prm.g


def ghost_offset(cfg, nl, x, pd, prm, v, src):
    n = cfg.neighbors.capacity
    return boundaries.ghost_pressure_offset(pd.x_all[n:], x[src], prm.rho, prm.g)


def image_velocity(cfg, fr, prm):
    # gravity is not mirrored: its normal part is carried by the pressure offset of the
    # Neumann condition
    return prm.g * fr.dt


EFFECT = Effect("gravity", "gravity g (-sin theta, -cos theta) in the pipe frame", body_force=force,
                ghost_offset=ghost_offset, image_velocity=image_velocity)
