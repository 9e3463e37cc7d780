"""Free-surface detection after Marrone et al. (2010), see docs/theory.md, section 2.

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

Dirichlet rows (:func:`dirichlet_rows`). Where the scan test covers a particle with a
truncated support (a ragged tail, a film on a wall) it gets an interior Poisson row,
and there the discrete projection v -> v - (dt/rho) G p(D v), with the corrected D
and G of Eq. (6) and the compact Laplacian of Eq. (5), can have eigenvalues above
one: measured 1.17 to 1.32 on the ragged tail of a D/d = 8 slug
(benchmarks/projection_spectrum.py, jslug/stability.py). A velocity field living on
those particles grows by that factor every step, whatever dt is; the run-away
particles of earlier versions (p of -20 to -50 times the drive, a smaller dt failing
sooner) were this mode. The rows that carry it have a wrong-signed self-coupling,
(D G)_ii >= 0 where the Laplacian's diagonal is positive
(:func:`projection_self_coupling`); making exactly those (next to the surface, lambda
<= 0.75) Dirichlet rows brings the largest eigenvalue on the same states to 1.01 to
1.05 (1.000 to 1.012 along a run guarded from the start), and a D/d = 8 run at CFL
0.1 that ran away at t = 13 ms (one PPE pass) or 27 ms (three) then completes. A wider band (every lambda <= 0.75 next to the
surface) gives 1.000 to 1.004 but turns the tail into a mush of Dirichlet particles
that no longer keep their volume (the slug ran 7 % fast at D/d = 12); a threshold of
0.05 on the ratio does the same through the wall rows of a lattice that does not fit
its mirror images (ratio 0.043 at D/d = 12).
"""
from __future__ import annotations

import jax.numpy as jnp

from .kernels import wendland_grad
from .operators import Pairs, dot2, matvec2, rmatvec2, safe_norm, safe_sqrt
from .effects import scoped

LAMBDA_SURFACE = 0.2
LAMBDA_INTERIOR = 0.75


def smallest_eigenvalue(G):
    """Smallest eigenvalue of the symmetric part of (N, 2, 2) matrices.

    Differentiable everywhere: where the two eigenvalues coincide (Gamma = 0 in an empty slot
    or at an isolated particle, Gamma = c I on a symmetric support) the square root's
    derivative is infinite, and the derivative taken there is that of the mean eigenvalue.
    """
    a = G[:, 0, 0]
    d = G[:, 1, 1]
    b = 0.5 * (G[:, 0, 1] + G[:, 1, 0])
    return 0.5 * (a + d) - safe_norm(jnp.stack([0.5 * (a - d), b], axis=-1))


def surface_normal(pairs: Pairs, Ginv, V):
    """Outward unit normal n_i (N, 2); zero where it is undefined (|nu| = 0)."""
    s = V * jnp.sum(pairs.gw, axis=1)
    nu = -jnp.einsum("nab,nb->na", Ginv, s)
    norm = safe_sqrt(jnp.sum(nu * nu, axis=-1))  # zero where nu is (a finite derivative there)
    ok = norm > 0
    return jnp.where(ok[:, None], nu / jnp.where(ok, norm, 1.0)[:, None], 0.0)


def projection_self_coupling(pairs: Pairs, nb_src, Ginv, V, coef, R_all, x, H, rows=None):
    """Self-coupling ratio r_i = -(D G)_ii / A_ii of the projection, at ``rows`` (default all).

    (D G)_ii is how a unit pressure at i changes the corrected divergence at i through
    the corrected gradient (Eq. 6) at i and at its neighbours k, (D G)_ii = sum_k
    D_ik . G_ki; A_ii is the diagonal of the compact Laplacian of Eq. (5). In the bulk
    r is about 0.075 (D G is a wide stencil); on a truncated support it can turn
    negative, and interior rows with a wrong-signed self-coupling carry the velocity
    fields the projection amplifies. Images enter through their mirror maps; k's entry
    of an image of i is i's entry of the image of k reflected (grad K_ke = -R_m grad K_im,
    exact for straight walls). A neighbour and its own image in the same row (a pair next
    to a wall) add cross terms; the fluid entry's kernel gradient is computed again from
    the positions at each image entry, so no search of the row is needed. Two images of
    one neighbour in one row (a pipe narrower than two supports) are not crossed.

    Args:
        pairs: kernel data; nb_src: (N, K) source index of each entry (N for the pad);
        Ginv: (N, 2, 2); V: particle volume, m^2; coef: (N, K) Laplacian coefficients;
        R_all: (n_all + 1, 2, 2) linear map from a source's velocity to each fluid, image
        and pad particle's (the identity for fluid particles, the mirror for images);
        x: (N, 2) fluid positions, m; H: support radius, m.
        rows: optional (C,) particle indices (N: unused slot) to evaluate.
    Returns:
        (N,) or (C,) ratios; 1 where A_ii = 0.
    """
    n = nb_src.shape[0]
    if rows is None:
        rows = jnp.arange(n, dtype=nb_src.dtype)
    r_ = jnp.minimum(rows, n - 1)
    idx, mask, gw = pairs.idx[r_], pairs.mask[r_], pairs.gw[r_]
    src, cf, Gi = nb_src[r_], coef[r_], Ginv[r_]
    R = R_all[jnp.minimum(idx, R_all.shape[0] - 1)]
    self_e = mask & (src == r_[:, None])
    other = mask & ~self_e
    c = matvec2(Gi[:, None], gw)                              # corrected kernel gradient
    a = rmatvec2(R, c)                                        # R^T c: D_i's coefficient of v_src
    Gk = Ginv[jnp.minimum(src, n - 1)]
    b = matvec2(R, gw)
    term = dot2(a, matvec2(Gk, b))
    # cross terms of an image entry with its source's own entry in the row
    img = other & (idx >= n)
    dxf = x[r_][:, None, :] - x[jnp.minimum(src, n - 1)]
    rf = jnp.sqrt(jnp.maximum(dot2(dxf, dxf), 1e-300))
    gwf = jnp.where((img & (rf < H))[..., None], wendland_grad(dxf, rf, H), 0.0)
    af = matvec2(Gi[:, None], gwf)
    term = term + jnp.where(img, dot2(af, matvec2(Gk, b)) + dot2(a, matvec2(Gk, gwf)), 0.0)
    term_k = -V * V * jnp.sum(jnp.where(other, term, 0.0), axis=1)
    D_ii = V * (jnp.sum(jnp.where(self_e[..., None], a, 0.0), axis=1)
                - jnp.sum(jnp.where(mask[..., None], c, 0.0), axis=1))
    G_ii = -V * matvec2(Gi, jnp.sum(jnp.where(other[..., None], gw, 0.0), axis=1))
    diag_dg = term_k + jnp.sum(D_ii * G_ii, axis=-1)
    a_ii = jnp.sum(jnp.where(other, cf, 0.0), axis=1)
    return jnp.where(a_ii > 0, -diag_dg / jnp.where(a_ii > 0, a_ii, 1.0), 1.0)


def dirichlet_rows(surface, lam, near_surface, ratio):
    """Free-surface (Dirichlet) rows of the pressure solve (see the module docstring).

    Marrone's ``surface`` and every particle next to it (``near_surface``: a surface
    particle or its image within the kernel support) with a truncated support
    (``lam <= 0.75``) whose projection self-coupling (:func:`projection_self_coupling`)
    has the wrong sign (``ratio <= 0``).
    """
    return surface | (near_surface & (lam <= LAMBDA_INTERIOR) & (ratio <= 0.0))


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
    in_disc = dot2(dT, dT) < hs * hs
    in_diamond = (jnp.abs(dot2(dT, n[:, None, :])) + jnp.abs(dot2(dT, tau[:, None, :]))) < hs
    covered = jnp.any(pairs.mask & jnp.where(far, in_disc, in_diamond), axis=1)
    surface = (lam <= LAMBDA_SURFACE) | ((lam <= LAMBDA_INTERIOR) & ~covered)
    return surface, lam, n
