"""Wall friction, Eq. (3): du/dt = -f / (2 D) u^2 along the conduit.

In the full 2D model every particle is decelerated along the local axial
tangent t by its own axial velocity u = v.t, as -f/(2D) u |u| (the |u| keeps
the force opposed to the motion). The deceleration enters the auxiliary
velocity of Eq. (4) as a body force, so the projection sees it and the
velocity stays divergence-free. (In hybrid mode, Eqs. (10)-(11), u is
replaced by the mean speed of the parked inner particles: issue 4.)
"""
from __future__ import annotations

import jax.numpy as jnp
from .effects import scoped


@scoped("friction")
def friction_acceleration(v, tangent, f, D):
    """Friction acceleration (N, 2), m/s^2, for velocities v (N, 2) and unit tangents (N, 2)."""
    u = jnp.sum(v * tangent, axis=-1)
    return (-(f / (2.0 * D)) * u * jnp.abs(u))[:, None] * tangent
