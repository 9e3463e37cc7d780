"""Fickian particle shifting against particle chains and clumping (docs/theory.md, section 4).

Lind et al. (2012), with the Skillen et al. (2013) diffusion coefficient:

    dr_i = -D_i grad C_i,  grad C_i = sum_j V_j (1 + R (K_ij / K(d))^n) grad_i K_ij,
    D_i = A h |v_i| dt,    R = 0.2, n = 4.

Near the free surface (lambda_i <= 0.75, the band where Marrone's test runs)
only the tangential part is kept, so the surface neither swells nor shrinks.
The shift is limited to ``max_fraction * h`` per step by scaling it (this is part
of the law, as in Lind et al.; the count of limited particles is recorded).
Fields are corrected to the new position, phi' = phi + grad(phi) . dr.
"""
from __future__ import annotations

import jax.numpy as jnp

from .free_surface import LAMBDA_INTERIOR
from .kernels import SUPPORT_PER_H, wendland
from .operators import Pairs


def shift_displacement(pairs: Pairs, v, lam, normal, V, h, d, dt, A, R=0.2, n=4, max_fraction=0.1):
    """Shifting displacement (N, 2) in m and the number of particles whose shift was limited."""
    w_d = wendland(jnp.asarray(d, v.dtype), SUPPORT_PER_H * h)
    fac = 1.0 + R * (pairs.w / w_d) ** n
    gradC = V * jnp.einsum("nk,nka->na", jnp.where(pairs.mask, fac, 0.0), pairs.gw)
    speed = jnp.sqrt(jnp.sum(v * v, axis=-1))
    dr = -(A * h * speed * dt)[:, None] * gradC
    near_surface = lam <= LAMBDA_INTERIOR
    dr_n = jnp.sum(dr * normal, axis=-1, keepdims=True) * normal
    dr = jnp.where(near_surface[:, None], dr - dr_n, dr)
    mag = jnp.sqrt(jnp.sum(dr * dr, axis=-1))
    cap = max_fraction * h
    limited = mag > cap
    scale = jnp.where(limited, cap / jnp.where(limited, mag, 1.0), 1.0)
    return dr * scale[:, None], jnp.sum(limited).astype(jnp.int32)
