"""Fickian particle shifting against particle chains and clumping (docs/theory.md, section 4).

Lind et al. (2012), with the Skillen et al. (2013) diffusion coefficient:

    dr_i = -D_i grad C_i,  grad C_i = sum_j V_j (1 + R (K_ij / K(d))^n) grad_i K_ij,
    D_i = A h |v_i| dt,    R = 0.2, n = 4.

Near the free surface (lambda_i <= 0.75, the band where Marrone's test runs)
only the tangential part is kept, so the surface neither swells nor shrinks.
The shift is limited to ``max_fraction * h`` per step by scaling it (this is part
of the law, as in Lind et al.; the count of limited particles is recorded).
Fields are corrected to the new position to first order, phi' = phi + w grad(phi) . dr,
with a weight w that falls from 1 in the interior to 0 at the surface
(:func:`carry_weight`): where the support is one-sided or nearly empty the Taylor step
extrapolates.
"""
from __future__ import annotations

import jax.numpy as jnp

from .free_surface import LAMBDA_INTERIOR, LAMBDA_SURFACE
from .kernels import SUPPORT_PER_H, wendland
from .operators import Pairs, safe_norm, safe_sqrt


def shift_displacement(pairs: Pairs, v, lam, normal, V, h, d, dt, A, R=0.2, n=4, max_fraction=0.1):
    """Shifting displacement (N, 2) in m and the number of particles whose shift was limited."""
    w_d = wendland(jnp.asarray(d, v.dtype), SUPPORT_PER_H * h)
    fac = 1.0 + R * (pairs.w / w_d) ** n
    gradC = V * jnp.einsum("nk,nka->na", jnp.where(pairs.mask, fac, 0.0), pairs.gw)
    speed = safe_norm(v)  # a finite derivative at rest (empty slots, a run's first step)
    dr = -(A * h * speed * dt)[:, None] * gradC
    near_surface = lam <= LAMBDA_INTERIOR
    dr_n = jnp.sum(dr * normal, axis=-1, keepdims=True) * normal
    dr = jnp.where(near_surface[:, None], dr - dr_n, dr)
    mag = safe_sqrt(jnp.sum(dr * dr, axis=-1))  # zero where nothing shifts (a finite derivative there)
    cap = max_fraction * h
    limited = mag > cap
    scale = jnp.where(limited, cap / jnp.where(limited, mag, 1.0), 1.0)
    return dr * scale[:, None], jnp.sum(limited).astype(jnp.int32)


def carry_weight(lam):
    """Weight (N,) of the first-order carry of the velocity to the shifted position: 1 where
    lambda >= 0.75 (the interior), 0 where lambda <= 0.2 (the surface), and the smoothstep
    3 s^2 - 2 s^3 of s = (lambda - 0.2) / 0.55 between (continuous with its derivative).

    The carry phi + grad(phi) . dr is an extrapolation wherever the support is one-sided or
    nearly empty, and there it can feed itself: a particle skating along the floor through a
    thin holdup film, past groups of slower film particles with 0-5 of them in its support,
    has a corrected velocity gradient that points away from its neighbours' values, and its
    shift (|dr| grows with its own speed) pushes it faster each step. Measured: in an inviscid
    Sec. 4 slug such a particle went from 2.6 to 27 m/s in 12 ms while the slug moved at
    9.6 m/s. lambda, the smallest eigenvalue of the symmetric part of the kernel-gradient
    renormalisation matrix Gamma, is continuous in the particle positions (differentiable
    except where its two eigenvalues coincide), and this weight is continuous in lambda with its
    first derivative: the carry adds no switch or kink to the step (a clip on the carried
    value did, and broke the step's derivatives against central differences).
    """
    s = jnp.clip((lam - LAMBDA_SURFACE) / (LAMBDA_INTERIOR - LAMBDA_SURFACE), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def carried_velocity(v, grad_v, dr, lam):
    """The velocity (N, 2) at the shifted position: v + w(lambda) grad(v) . dr, with
    ``grad_v`` (N, 2, 2) (row a: the gradient of component a) and the weight of
    :func:`carry_weight`."""
    return v + jnp.einsum("nab,nb->na", grad_v, dr) * carry_weight(lam)[:, None]
