"""SPH operators on a neighbour list: Eqs. (5), (6), (9) and the PPE Laplacian.

All operators act on the fluid particles i; their neighbours j may be fluid
particles or ghosts (mirror images), indexed into the combined array built by
:func:`pair_geometry`. Volumes are uniform (V = m / rho).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .kernels import wendland, wendland_grad


class Pairs(NamedTuple):
    """Kernel data of every (i, j) entry of a neighbour list.

    idx: (N, K) int32 neighbour indices into the combined array.
    mask: (N, K) bool, entry is a real neighbour within the support.
    dx: (N, K, 2) x_i - x_j, m.  r: (N, K) |dx|, m.
    w: (N, K) kernel values, 1/m^2.  gw: (N, K, 2) grad_i K_ij, 1/m^3.
    """

    idx: jax.Array
    mask: jax.Array
    dx: jax.Array
    r: jax.Array
    w: jax.Array
    gw: jax.Array


def dot2(a, b):
    """a . b over a last axis of length 2, written out as a_0 b_0 + a_1 b_1.

    On the CPU, XLA's reduction over a minor axis of length 2, fused with a gather or a
    broadcast, runs several times slower than the written-out sum (r^2 of 177 gathered
    candidates a particle at 10k particles: 23 ms against 3 ms).
    """
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def matvec2(M, u):
    """M u for 2 x 2 matrices M (..., 2, 2) and vectors u (..., 2), written out (see :func:`dot2`)."""
    return M[..., 0] * u[..., 0:1] + M[..., 1] * u[..., 1:2]


def rmatvec2(M, u):
    """M^T u for 2 x 2 matrices M (..., 2, 2) and vectors u (..., 2), written out."""
    return M[..., 0, :] * u[..., 0:1] + M[..., 1, :] * u[..., 1:2]


def safe_sqrt(s):
    """sqrt(max(s, 0)) with a zero derivative where s <= 0 (jnp.sqrt's is infinite at 0:
    times a zero tangent or cotangent it gives NaN)."""
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def safe_norm(d):
    """|d| along the last axis (of length 2) with a finite gradient at d = 0."""
    return safe_sqrt(dot2(d, d))


def pair_geometry(x, x_all, idx, n_all, H) -> Pairs:
    """Kernel values and gradients for the list ``idx``.

    Args:
        x: (N, 2) fluid positions, m.
        x_all: (n_all, 2) fluid then ghost positions, m (the pad row is added here).
        idx: (N, K) neighbour indices; ``n_all`` marks an empty entry.
        H: support radius, m.
    """
    pad = jnp.zeros((1, 2), x.dtype)
    xa = jnp.concatenate([x_all, pad])
    dx = x[:, None, :] - xa[idx]
    r = safe_norm(dx)
    mask = (idx < n_all) & (r < H)
    w = jnp.where(mask, wendland(r, H), 0.0)
    gw = jnp.where(mask[..., None], wendland_grad(dx, r, H), 0.0)
    return Pairs(idx, mask, dx, r, w, gw)


def gather(field_all, idx):
    """field_all[idx] with the pad row (zeros) appended; field_all is (n_all, ...)."""
    pad = jnp.zeros((1,) + field_all.shape[1:], field_all.dtype)
    return jnp.concatenate([field_all, pad])[idx]


def gamma_matrix(pairs: Pairs, V):
    """Normalisation matrix Gamma_i of Eq. (9), (N, 2, 2).

    Gamma_i = -sum_j grad_{x_j} K_ij x_ji^T V_j = sum_j V_j grad_i K_ij (x_j - x_i)^T.
    In the bulk Gamma is the identity; it is the matrix L_i whose smallest
    eigenvalue Marrone et al. (2010) use to find the free surface.
    """
    return V * jnp.einsum("nka,nkb->nab", pairs.gw, -pairs.dx)


def regularized_inverse(G, s0=0.25, delta_max=0.25):
    """Inverse of Gamma (9), regularised where it is singular or ill-conditioned.

    For sigma_min(G) >= s0 this is the exact inverse. Below it the inverse is
    the Tikhonov form (G^T G + delta^2 I)^-1 G^T with delta growing smoothly
    to ``delta_max`` as sigma_min -> 0, so the gain sigma / (sigma^2 + delta^2)
    stays bounded (at most about 4.3, near sigma_min = 0.21; 1 / (2 delta_max) = 2
    as sigma_min -> 0): an isolated particle (G = 0) gets a zero gradient, a thin
    layer a bounded one, never NaN.

    Args:
        G: (N, 2, 2).
    Returns:
        (inverse (N, 2, 2), smallest singular value (N,)).
    """
    GtG = jnp.einsum("nka,nkb->nab", G, G)
    tr = GtG[:, 0, 0] + GtG[:, 1, 1]
    # half the eigenvalue gap of G^T G, sqrt(tr^2 / 4 - det), as the norm of
    # ((a - d) / 2, b): no cancellation (tr^2 / 4 - det loses all digits where Gamma is
    # isotropic, the bulk of a lattice, and its square root amplifies round-off to 1e-8);
    # safe square roots, because jnp.sqrt's derivative at zero (isotropic or singular
    # Gamma) is infinite and turns zero tangents into NaN
    disc = safe_norm(jnp.stack([0.5 * (GtG[:, 0, 0] - GtG[:, 1, 1]), 0.5 * (GtG[:, 0, 1] + GtG[:, 1, 0])], -1))
    smin = safe_sqrt(tr / 2 - disc)
    t = jnp.clip((s0 - smin) / s0, 0.0, 1.0)
    delta2 = (delta_max**2) * t * t * (3 - 2 * t)
    A = GtG + delta2[:, None, None] * jnp.eye(2, dtype=G.dtype)
    detA = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    safe = detA > 0
    inv_det = jnp.where(safe, 1.0 / jnp.where(safe, detA, 1.0), 0.0)
    Ainv = jnp.stack([jnp.stack([A[:, 1, 1], -A[:, 0, 1]], -1),
                      jnp.stack([-A[:, 1, 0], A[:, 0, 0]], -1)], -2) * inv_det[:, None, None]
    Gt = jnp.swapaxes(G, 1, 2)
    return jnp.einsum("nab,nbc->nac", Ainv, Gt), smin


def corrected_gradient(pairs: Pairs, f_i, f_all, Ginv, V, offset=None):
    """Kernel-gradient-corrected gradient of a scalar field (Eq. 6 form).

    grad f_i = Gamma_i^-1 sum_j V_j (f_j - f_i) grad_i K_ij; exact for linear f.

    Args:
        f_i: (N,) field at the fluid particles. f_all: (n_all,) at fluid and ghosts.
        offset: optional (N, K) added to each neighbour's value (the wall images' Neumann
            pressure offset, Pa).
    Returns:
        (N, 2).
    """
    f_j = gather(f_all, pairs.idx)
    if offset is not None:
        f_j = f_j + offset
    df = jnp.where(pairs.mask, f_j - f_i[:, None], 0.0)
    s = V * jnp.einsum("nk,nka->na", df, pairs.gw)
    return jnp.einsum("nab,nb->na", Ginv, s)


def corrected_vector_gradient(pairs: Pairs, v_i, v_all, Ginv, V):
    """Corrected gradient of a vector field, (N, 2, 2) with [n, a, b] = d v_a / d x_b."""
    dv = jnp.where(pairs.mask[..., None], gather(v_all, pairs.idx) - v_i[:, None, :], 0.0)
    s = V * jnp.einsum("nka,nkb->nab", dv, pairs.gw)
    return jnp.einsum("nab,ncb->nac", s, Ginv)


def divergence(pairs: Pairs, v_i, v_all, Ginv, V):
    """Corrected divergence of a vector field, the source of Eq. (5), (N,) 1/s."""
    gv = corrected_vector_gradient(pairs, v_i, v_all, Ginv, V)
    return gv[:, 0, 0] + gv[:, 1, 1]


def laplacian_coefficients(pairs: Pairs, V, h):
    """Coefficients c_ij >= 0 of the Cummins-Rudman / Shao-Lo Laplacian.

    <lap p>_i = -sum_j c_ij (p_i - p_j),
    c_ij = -2 V_j x_ij . grad_i K_ij / (|x_ij|^2 + eta^2),  eta^2 = 0.01 h^2.
    Symmetric in i, j for uniform volumes, so the PPE operator is SPD once
    Dirichlet rows are eliminated.
    """
    eta2 = 0.01 * h * h
    xg = dot2(pairs.dx, pairs.gw)
    return jnp.where(pairs.mask, -2.0 * V * xg / (pairs.r**2 + eta2), 0.0)


def kernel_sum(pairs: Pairs, V, H):
    """Shepard sum sum_j V_j K_ij including the particle itself, (N,)."""
    return V * (jnp.sum(pairs.w, axis=1) + wendland(jnp.zeros((), pairs.r.dtype), H))


# ---------------------------------------------------------------- the compatible pair (D, G = -D^T)

def divergence_weights(pairs: Pairs, Ginv, V, mirror):
    """Weights of the corrected divergence as a linear map of the fluid velocities.

    The corrected divergence (the trace of :func:`corrected_vector_gradient`) reads
    div v_i = sum_k B_ik . (v_k - v_i) with B_ik = V Gamma_i^-1 grad_i K_ik; a wall image k
    has the velocity M_k v_src(k) of its source (M_k the free-slip mirror, the identity
    for a fluid neighbour). So div v_i = sum_k BM_ik . v_src(k) - Bsum_i . v_i with
    BM_ik = M_k^T B_ik and Bsum_i = sum_k B_ik.

    Args:
        mirror: (n_all + 1, 2, 2) map from each entry's source velocity to its own
            (:func:`jslug.step.pairs.mirror_table`).
    Returns:
        (B (N, K, 2), BM (N, K, 2), Bsum (N, 2)); B is also the weight of the corrected
        gradient, grad f_i = sum_k B_ik (f_k - f_i).
    """
    B = V * matvec2(Ginv[:, None], pairs.gw)
    return B, mirrored_weights(B, mirror, pairs.idx), jnp.sum(B, axis=1)


def mirrored_weights(B, mirror, idx):
    """BM_ik = M_k^T B_ik (N, K, 2): the divergence weights on the entries' sources, for the
    mirror table ``mirror`` (see :func:`divergence_weights`) and the list ``idx`` (N, K)."""
    return rmatvec2(mirror[idx], B)


def weighted_divergence(BM, Bsum, nb_src, v):
    """div v (N,) from :func:`divergence_weights`; ``v`` (N, 2) fluid velocities, ``nb_src`` (N, K)
    each entry's fluid source (N: pad)."""
    v_pad = jnp.concatenate([v, jnp.zeros((1, 2), v.dtype)])
    return jnp.einsum("nka,nka->n", BM, v_pad[nb_src]) - jnp.sum(Bsum * v, axis=-1)


def weighted_divergence_transpose(BM, Bsum, nb_src, q):
    """D^T q (N, 2), the transpose of :func:`weighted_divergence`, for q (N,).

    (D^T q)_j = sum over the entries (i, k) whose source is j of BM_ik q_i, minus Bsum_j q_j:
    -D^T is the gradient compatible with D (the negative adjoint in the particle-volume inner
    product, the volumes being uniform).
    """
    n = q.shape[0]
    contrib = BM * q[:, None, None]
    scat = jax.ops.segment_sum(contrib.reshape(-1, 2), nb_src.reshape(-1), num_segments=n + 1)[:n]
    return scat - Bsum * q[:, None]


def weighted_gradient(B, nb_src, f, offset=None):
    """Corrected gradient (N, 2) of the fluid field f (N,) from the weights B (:func:`divergence_weights`);
    ``offset`` (N, K) is added to each neighbour's value (the wall images' pressure offsets)."""
    f_pad = jnp.concatenate([f, jnp.zeros((1,), f.dtype)])
    df = f_pad[nb_src] - f[:, None]
    if offset is not None:
        df = df + offset
    return jnp.einsum("nk,nka->na", df, B)
