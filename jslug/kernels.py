"""Wendland C2 kernel in 2D, Eq. (12) of Korzilius et al. (2017).

The paper writes the kernel in terms of the support radius ``H = sqrt(18/5) h``
with smoothing length ``h = 1.5 d``:

    K(q, H) = 7 / (pi H^2) (1 - q)_+^4 (4 q + 1),   q = |x_i - x_j| / H.

The gradient is written without dividing by ``r`` so that it is finite (zero)
at ``r = 0``; this keeps ``jax.grad`` free of NaN for coincident particles.
"""
from __future__ import annotations

import math

import jax.numpy as jnp

#: ratio of support radius to smoothing length, Eq. (12)
SUPPORT_PER_H = math.sqrt(18.0 / 5.0)
#: smoothing length per particle spacing used by the paper (Sec. 4)
H_PER_D = 1.5


def smoothing_length(d: float) -> float:
    """Smoothing length ``h = 1.5 d`` (m) for particle spacing ``d`` (m)."""
    return H_PER_D * d


def support_radius(h: float) -> float:
    """Support radius ``sqrt(18/5) h`` (m) of the Wendland kernel (12)."""
    return SUPPORT_PER_H * h


def wendland(r, H):
    """Kernel value K(r, H), Eq. (12).

    Args:
        r: distances, any shape, m.
        H: support radius, m.
    Returns:
        K with the shape of ``r``, 1/m^2.
    """
    q = r / H
    one_minus = jnp.maximum(1.0 - q, 0.0)
    return 7.0 / (jnp.pi * H * H) * one_minus**4 * (4.0 * q + 1.0)


def wendland_grad(dx, r, H):
    """Gradient of K with respect to x_i, for dx = x_i - x_j.

    dK/dr * dx / r = -140 / (pi H^4) (1 - q)^3 dx, finite at r = 0.

    Args:
        dx: (..., 2) separation x_i - x_j, m.
        r: (...) |dx|, m.
        H: support radius, m.
    Returns:
        (..., 2) gradient, 1/m^3.
    """
    q = r / H
    one_minus = jnp.maximum(1.0 - q, 0.0)
    f = -140.0 / (jnp.pi * H**4) * one_minus**3
    return f[..., None] * dx
