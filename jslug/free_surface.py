"""Free-surface detection after Marrone et al. (2010), see PHYSICS.md section 3.

1. lambda_i, the smallest eigenvalue of the (symmetrised) matrix L_i = Gamma_i
   of Eq. (9): lambda <= 0.2 is surface, lambda > 0.75 interior.
2. In between, the scan-region ("umbrella") test with the outward normal
   n_i = nu/|nu|, nu_i = -L_i^-1 sum_j V_j grad_i K_ij, the point
   T = x_i + h_s n_i and the tangent tau = (-n_y, n_x): i is surface if no
   neighbour j satisfies
   (|x_ji| >= sqrt(2) h_s and |x_j - T| < h_s) or
   (|x_ji| <  sqrt(2) h_s and |n.(x_j - T)| + |tau.(x_j - T)| < h_s).

Marrone's h belongs to a kernel with support 3h; the whole scan region lies
within 2 h_s of x_i. We take h_s = H / 2 (H the Wendland support radius,
h_s = 1.42 d, close to Marrone's h = 1.33 d) so that the region is covered by
the neighbour list exactly. Ghost (mirror) particles count as neighbours, so a
particle on a wall is not surface.
"""
from __future__ import annotations

import jax.numpy as jnp

from .operators import Pairs
from .effects import scoped

LAMBDA_SURFACE = 0.2
LAMBDA_INTERIOR = 0.75


def smallest_eigenvalue(G):
    """Smallest eigenvalue of the symmetric part of (N, 2, 2) matrices."""
    a = G[:, 0, 0]
    d = G[:, 1, 1]
    b = 0.5 * (G[:, 0, 1] + G[:, 1, 0])
    return 0.5 * (a + d) - jnp.sqrt(0.25 * (a - d) ** 2 + b * b)


def surface_normal(pairs: Pairs, Ginv, V):
    """Outward unit normal n_i (N, 2); zero where it is undefined (|nu| = 0)."""
    s = V * jnp.sum(pairs.gw, axis=1)
    nu = -jnp.einsum("nab,nb->na", Ginv, s)
    norm = jnp.sqrt(jnp.sum(nu * nu, axis=-1))
    ok = norm > 0
    return jnp.where(ok[:, None], nu / jnp.where(ok, norm, 1.0)[:, None], 0.0)


@scoped("free_surface")
def detect(pairs: Pairs, G, Ginv, V, hs):
    """Classify particles (Marrone et al. 2010).

    Args:
        pairs: neighbour kernel data (the scan test reads x_j - x_i from ``pairs.dx``).
        G, Ginv: (N, 2, 2) Gamma of Eq. (9) and its regularised inverse.
        V: particle volume, m^2. hs: scan-region length, m.
    Returns:
        (surface (N,) bool, lambda (N,), normal (N, 2)).
    """
    lam = smallest_eigenvalue(G)
    n = surface_normal(pairs, Ginv, V)
    # x_j - T = (x_i - dx_ij) - (x_i + hs n_i): from the pair data, without a gather
    dT = -pairs.dx - (hs * n)[:, None, :]
    tau = jnp.stack([-n[:, 1], n[:, 0]], axis=-1)
    far = pairs.r >= jnp.sqrt(2.0) * hs
    in_disc = jnp.sum(dT * dT, axis=-1) < hs * hs
    in_diamond = (jnp.abs(jnp.einsum("nka,na->nk", dT, n))
                  + jnp.abs(jnp.einsum("nka,na->nk", dT, tau))) < hs
    covered = jnp.any(pairs.mask & jnp.where(far, in_disc, in_diamond), axis=1)
    surface = (lam <= LAMBDA_SURFACE) | ((lam <= LAMBDA_INTERIOR) & ~covered)
    return surface, lam, n
