"""Pressure Poisson equation (5) by matrix-free preconditioned conjugate gradient.

The system, for the unknown pressures of interior fluid particles i, is

    sum_j c_ij (p_i - p_j) = -(rho / dt) <div v*>_i                      (5)

with the Laplacian coefficients c_ij of :func:`jslug.operators.laplacian_coefficients`.
Neighbours j are interior particles (unknowns), free-surface particles
(Dirichlet values P or 0, moved to the right-hand side) or ghosts, whose
pressure is their source's plus the hydrostatic offset of the Neumann wall
condition, p_ghost = p_src + rho g.(x_ghost - x_src) (docs/theory.md, section 5).
A ghost of particle i itself contributes only its offset. Non-unknown rows are
identity rows, so every shape is fixed; the operator is symmetric positive
definite because c_ij is symmetric and the Dirichlet part is eliminated.

The CG is a ``lax.while_loop`` that returns the iteration count;
the solve is differentiable implicitly (:func:`krylov_solve`: the tangent and the
adjoint are further solves with the same operator, started from zero).

Preconditioner. A slug is a long thin domain (L/D of 100 and more) whose
pressure is nearly linear along it; with Jacobi alone CG needs of the order of
L/d iterations to carry the end values through. The default preconditioner is
therefore two-level (additive): Jacobi plus a coarse correction on M hat
functions of the axial coordinate,

    M^-1 r = D^-1 r + Z (Z^T A Z)^-1 Z^T r,

with Z_ia the hat function of node a at particle i (zero on Dirichlet rows).
Z^T A Z (M x M) is assembled from the pair coefficients in one pass, so the
cost is about two matvecs per step; the coarse matrix is factorised once per
step. M = 0 gives plain Jacobi.
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.tree_util import Partial

from . import neighbors
from .operators import weighted_divergence, weighted_divergence_transpose, weighted_gradient


class PoissonSystem(NamedTuple):
    """Everything the matvec needs (all (N, K) or (N,) arrays)."""

    nb_src: jax.Array      # (N, K) fluid source index of each neighbour (N for pad)
    coef: jax.Array        # (N, K) c_ij with self-images zeroed
    diag: jax.Array        # (N,) sum_j c_ij
    unknown: jax.Array     # (N,) bool


class RhsParts(NamedTuple):
    """The parts of the right-hand side that do not change between a step's PPE passes."""

    c_known: jax.Array     # (N, K) c_ij of neighbours with known pressure (Dirichlet), else 0
    offset: jax.Array      # (N,) sum_j c_ij offset_j (the wall Neumann term), Pa/m^2


def operator(coef, nb_src, nb_offset, unknown, unknown_cols=None):
    """The operator of Eq. (5) and the fixed parts of its right-hand side.

    Args:
        coef: (N, K) Laplacian coefficients c_ij.
        nb_src: (N, K) fluid index of each neighbour's source; N for the pad.
        nb_offset: (N, K) pressure offset of each neighbour (0 for fluid), Pa.
        unknown: (N,) bool rows solved for.
        unknown_cols: (N,) bool pressures that stay in the operator as columns (default:
            ``unknown``). The hybrid model's boundary particles are unknown columns whose
            rows are not Poisson rows (they get Eq. (A6) rows, see :func:`solve_coupled`).
    Returns:
        (PoissonSystem, RhsParts); :func:`rhs` completes the right-hand side.
    """
    n = unknown.shape[0]
    self_img = nb_src == jnp.arange(n, dtype=nb_src.dtype)[:, None]
    c_eff = jnp.where(self_img, 0.0, coef)
    diag = jnp.sum(c_eff, axis=1)
    unknown = unknown & (diag > 0)
    cols = unknown if unknown_cols is None else (unknown | unknown_cols)
    unk_pad = jnp.concatenate([cols, jnp.zeros((1,), bool)])
    known_nb = ~unk_pad[nb_src]
    parts = RhsParts(jnp.where(known_nb, c_eff, 0.0), jnp.sum(coef * nb_offset, axis=1))
    return PoissonSystem(nb_src, jnp.where(known_nb, 0.0, c_eff), diag, unknown), parts


def rhs(sys, parts: RhsParts, p_known, source):
    """Right-hand side (N,) for Dirichlet values ``p_known`` (Pa) and source (Pa/m^2).

    For a :class:`CompatibleSystem` the right-hand side of its increment (:func:`compatible_rhs`).
    """
    if isinstance(sys, CompatibleSystem):
        return compatible_rhs(sys, p_known, source)
    pk_pad = jnp.concatenate([p_known, jnp.zeros((1,), p_known.dtype)])
    rhs_unknown = source + jnp.sum(parts.c_known * pk_pad[sys.nb_src], axis=1) + parts.offset
    return jnp.where(sys.unknown, rhs_unknown, p_known)


def assemble(coef, nb_src, nb_offset, unknown, p_known, source, unknown_cols=None):
    """Build the operator and right-hand side (:func:`operator` then :func:`rhs`).

    Args:
        coef, nb_src, nb_offset, unknown, unknown_cols: as for :func:`operator`.
        p_known: (N,) Dirichlet values (free surface P or 0; 0 for empty slots), Pa.
        source: (N,) right-hand side -(rho/dt) div v*, Pa/m^2.
    Returns:
        (PoissonSystem, rhs (N,)).
    """
    sys, parts = operator(coef, nb_src, nb_offset, unknown, unknown_cols)
    return sys, rhs(sys, parts, p_known, source)


def matvec(sys, p):
    """A p for the assembled system (identity on non-unknown rows)."""
    if isinstance(sys, CompatibleSystem):
        return compatible_matvec(sys, p)
    p_pad = jnp.concatenate([p, jnp.zeros((1,), p.dtype)])
    lap = sys.diag * p - jnp.sum(sys.coef * p_pad[sys.nb_src], axis=1)
    return jnp.where(sys.unknown, lap, p)


class CompatibleSystem(NamedTuple):
    """The compatible projection's PPE (``solver.scheme = 'compatible'``), for a pressure increment.

    The divergence D is the corrected one (:func:`jslug.operators.weighted_divergence`, wall
    images mirroring their sources' velocities) and the gradient of the increment is its
    negative adjoint, G = -D^T. The pressure is p = lift + delta on the unknown columns C; the
    lift solves the compact Laplacian with the Dirichlet values and wall offsets and no source
    (:func:`solve_pressure`), and its gradient is the corrected one. With
    w = v* - (dt/rho) grad(lift), v = w + (dt/rho) D^T delta and D v = 0 on the rows give

        (D D^T + eps L_c) delta = -(rho/dt) D w,

    symmetric positive definite on the rows (L_c: the compact Laplacian of Eq. (5), the
    pressure stabilisation). As the lift does not depend on v*, v* -> v is affine with the
    linear part I - G (G^T G + eps L_c)^-1 G^T: an orthogonal projection for eps = 0, and
    for eps > 0 a symmetric map with eigenvalues in (0, 1]; no velocity field is amplified,
    whatever the particle configuration. The stabilisation keeps the wide stencil's
    checkerboard pressure modes out, at a divergence residual of (dt/rho) eps L_c delta (on
    the increment only). The compact system also gives the preconditioner.

    The hybrid model's cut faces (``cut``, its boundary layers: unknown columns whose rows are
    Eq. (A6), not Poisson rows) take the corrected gradient of the whole pressure, as in the
    paper's scheme: G = -D^T of an increment is a sum-form gradient, which on a cut face's
    one-sided support is not consistent and, with the face's increment far from zero, drove a
    growing velocity there (D/d = 14 Sec. 4 slug, t = 25 ms). The increment's gradient is then
    -D^T off the cut and the corrected one on it; the system is coupled (non-symmetric) there
    anyway, and unchanged without a cut.
    """

    compact: PoissonSystem   # the compact Laplacian's rows (stabilisation, preconditioner)
    B: jax.Array             # (N, K, 2) corrected-gradient weights
    BM: jax.Array            # (N, K, 2) divergence weights on the entries' sources
    Bsum: jax.Array          # (N, 2)
    cols: jax.Array          # (N,) bool unknown columns (the increment's support)
    lift: jax.Array          # (N,) the lift on the unknown columns, Pa
    nb_off: jax.Array        # (N, K) wall-image pressure offsets, Pa
    eps: jax.Array           # () stabilisation weight
    cut: object = None       # (N,) bool the hybrid model's cut faces, or None (no cut)

    @property
    def unknown(self):
        return self.compact.unknown

    @property
    def diag(self):
        return self.compact.diag

    @property
    def nb_src(self):
        return self.compact.nb_src


def compatible_operator(B, BM, Bsum, coef, nb_src, nb_offset, unknown, lift, eps, unknown_cols=None):
    """(:class:`CompatibleSystem`, compact :class:`RhsParts`) of one step (arguments as for
    :func:`operator`; B, BM, Bsum from :func:`jslug.operators.divergence_weights`; ``lift``
    (N,) the lift, Pa (:func:`solve_pressure` sets it); ``eps`` the stabilisation weight)."""
    compact, parts = operator(coef, nb_src, nb_offset, unknown, unknown_cols)
    cols = compact.unknown if unknown_cols is None else (compact.unknown | unknown_cols)
    cut = None if unknown_cols is None else (unknown_cols & ~compact.unknown)
    return CompatibleSystem(compact, B, BM, Bsum, cols, lift, nb_offset, jnp.asarray(eps, lift.dtype), cut), parts


def increment_gradient(sys: CompatibleSystem, q):
    """The gradient G q (N, 2) of an increment q on the unknown columns: -D^T q, and on the
    hybrid model's cut faces the corrected gradient (class docstring)."""
    qc = jnp.where(sys.cols, q, 0.0)
    g = -weighted_divergence_transpose(sys.BM, sys.Bsum, sys.nb_src, qc)
    if sys.cut is None:
        return g
    return jnp.where(sys.cut[:, None], weighted_gradient(sys.B, sys.nb_src, qc), g)


def _lift(sys: CompatibleSystem, p_known):
    return jnp.where(sys.cols, sys.lift, p_known)


def compatible_matvec(sys: CompatibleSystem, q):
    """(-D G + eps L_c) q on the rows (D D^T + eps L_c without a cut), the identity elsewhere."""
    qc = jnp.where(sys.cols, q, 0.0)
    y = -increment_gradient(sys, qc)
    out = weighted_divergence(sys.BM, sys.Bsum, sys.nb_src, y) + sys.eps * matvec(sys.compact, qc)
    return jnp.where(sys.unknown, out, q)


def compatible_rhs(sys: CompatibleSystem, p_known, source, with_norm=False):
    """Right-hand side of the increment: source + D grad(lift), 0 on the other rows.

    ``source`` is -(rho/dt) D v* (plus any relaxation term), Pa/m^2. With ``with_norm`` also
    :func:`reference_norm` from the same two parts: (rhs, norm).
    """
    g = weighted_gradient(sys.B, sys.nb_src, _lift(sys, p_known), sys.nb_off)
    dg = jnp.where(sys.unknown, weighted_divergence(sys.BM, sys.Bsum, sys.nb_src, g), 0.0)
    s = jnp.where(sys.unknown, source, 0.0)
    if with_norm:
        return s + dg, jnp.sqrt(jnp.sum(dg * dg) + jnp.sum(s * s))
    return s + dg


def reference_norm(sys, p_known, source):
    """The norm a solve's residual is measured against: ||rhs||, or for a compatible system the
    norms of the two parts of its right-hand side, -(rho/dt) D v* and D grad(lift), taken apart
    (in a steady state they cancel, and no residual is small against their difference, zero)."""
    if not isinstance(sys, CompatibleSystem):
        return None
    return compatible_rhs(sys, p_known, source, with_norm=True)[1]


def with_lift(sys, lift):
    """A compatible system whose increment is taken from ``lift`` (N,), Pa (another system: itself)."""
    if lift is None or not isinstance(sys, CompatibleSystem):
        return sys
    return sys._replace(lift=lift)


def unknowns_of(sys, p, p_known):
    """The solve's unknowns for a pressure p (N,): p itself, or a compatible system's increment."""
    if isinstance(sys, CompatibleSystem):
        return jnp.where(sys.cols, p - sys.lift, 0.0)
    return p


def pressure_of(sys, x, p_known):
    """The pressure (N,) from the solve's unknowns x (inverse of :func:`unknowns_of`)."""
    if isinstance(sys, CompatibleSystem):
        return jnp.where(sys.cols, sys.lift + x, p_known)
    return x


def coupling_in_unknowns(sys, cpl, p_known):
    """Coupling rows (:class:`CouplingRows`) acting on the solve's unknowns: for a compatible
    system the lift's part moves to the right-hand side."""
    if not isinstance(sys, CompatibleSystem):
        return cpl
    lf = _lift(sys, p_known)
    lf_pad = jnp.concatenate([lf, jnp.zeros((1,), lf.dtype)])
    n = lf.shape[0]
    shift = lf_pad[jnp.minimum(cpl.rows, n)] - jnp.sum(cpl.w * lf_pad[cpl.src], axis=1)
    return cpl._replace(rhs=cpl.rhs - shift)


# share of the unknown rows that may lie beyond the axial end nodes at each end (then on the
# end node's hat): a few interior particles of a holdup film trailing metres behind a slug
# would otherwise stretch the nodes over the film (the 6 mm Bozkus run in the elbow: 8.2 m of
# unknown rows, 2.8 m without the outer thousandth at each end)
HAT_TRIM = 1e-3
HAT_RANGE_BINS = 1024


def hat_range(c, unknown, trim):
    """(lo, hi): the range of the unknown rows' coordinate c (N,), less up to a share ``trim``
    of them at each end, to the resolution of a histogram of HAT_RANGE_BINS bins over the full
    range (which it returns unchanged where nothing is left out: fewer than 1 / trim rows)."""
    big = jnp.asarray(jnp.finfo(c.dtype).max / 4, c.dtype)
    lo = jnp.min(jnp.where(unknown, c, big))
    hi = jnp.max(jnp.where(unknown, c, -big))
    if trim <= 0:
        return lo, hi
    nb = HAT_RANGE_BINS
    span = jnp.maximum(hi - lo, jnp.finfo(c.dtype).eps)
    k = jnp.clip(jnp.floor((c - lo) / span * nb), 0, nb - 1).astype(jnp.int32)
    cum = jnp.cumsum(jax.ops.segment_sum(unknown.astype(c.dtype), k, num_segments=nb))
    cut = jnp.floor(trim * cum[-1])
    i_lo = jnp.argmax(cum > cut)             # the bin of the first row kept
    i_hi = jnp.argmax(cum >= cum[-1] - cut)  # the bin of the last row kept
    lo_t = jnp.where(i_lo == 0, lo, lo + i_lo * (span / nb))
    hi_t = jnp.where(i_hi == nb - 1, hi, lo + (i_hi + 1) * (span / nb))
    return lo_t, hi_t


def coarse_space(sys: PoissonSystem, s, n_nodes: int, min_width=0.0, invert=True):
    """Hat-function coarse space in the axial coordinate s (N,) and its Galerkin matrix.

    Returns (node index a_i (N,), weight w_i (N,), 1 - w_i on the unknown rows (N,), the
    inverse of Z^T A Z); with ``invert=False`` Z^T A Z itself (m, m), unsymmetrised.
    """
    n = s.shape[0]
    m = n_nodes
    lo, hi = hat_range(s, sys.unknown, HAT_TRIM)
    # nodes closer than min_width would hold too few particles (a near-singular coarse matrix);
    # nodes at least half the widest coupling apart keep every coupling within two nodes
    jn = jnp.minimum(sys.nb_src, n - 1)
    real = sys.nb_src < n
    reach = jnp.max(jnp.where(real & (sys.coef != 0) & sys.unknown[:, None], jnp.abs(s[jn] - s[:, None]), 0.0))
    width = jnp.maximum(jnp.maximum(hi - lo, jnp.finfo(s.dtype).eps) / (m - 1), jnp.maximum(min_width, 0.5 * reach))
    u = jnp.clip((s - lo) / width, 0.0, m - 1 - 1e-9)
    a = jnp.floor(u).astype(jnp.int32)
    a = jnp.minimum(a, m - 2)
    w = jnp.where(sys.unknown, u - a, 0.0)
    z0 = jnp.where(sys.unknown, 1.0 - w, 0.0)
    # E = Z^T A Z = sum_i Z_ia d_i Z_ib - sum_ik Z_ia c_ik Z_jb, j = src(k). Hat b at a
    # neighbour is max(0, 1 - |u_j - b|); the width keeps a_j - a_i in -2..2, so b - a_i is
    # in -2..3: reduce each row over its neighbours per node offset e = b - a_i first
    # (S_ie), then scatter 16 values per particle (not 4 per pair) into the coarse matrix
    u_pad = jnp.concatenate([jnp.where(sys.unknown, u, -10.0), jnp.full((1,), -10.0, u.dtype)])
    rel = u_pad[sys.nb_src] - a[:, None].astype(u.dtype)  # (N, K); non-unknown j: far below -2
    offsets = range(-2, 4)
    S = [jnp.sum(sys.coef * jnp.maximum(0.0, 1.0 - jnp.abs(rel - e)), axis=1) for e in offsets]
    rows_, cols_, vals_ = [], [], []
    for alpha, z_i in ((0, z0), (1, w)):
        for beta, z_b in ((0, z0), (1, w)):
            rows_.append(a + alpha)
            cols_.append(a + beta)
            vals_.append(z_i * sys.diag * z_b)
        for e, s_e in zip(offsets, S):
            rows_.append(a + alpha)
            cols_.append(a + e)
            vals_.append(-z_i * s_e)
    r_ = jnp.stack(rows_, axis=1)
    c_ = jnp.clip(jnp.stack(cols_, axis=1), 0, m - 1)  # clipped entries carry zero
    E = jax.ops.segment_sum(jnp.stack(vals_, axis=1).ravel(), (r_ * m + c_).ravel(), num_segments=m * m)
    E = E.reshape(m, m)
    if not invert:
        return a, w, z0, E
    return a, w, z0, _coarse_inverse(E, s.dtype)


def _coarse_inverse(E, dtype):
    """Inverse of a coarse matrix, symmetrised; empty nodes get a unit-scale diagonal.

    Inverted by :func:`_spd_inverse` (the sweep operator, by halves above SWEEP_MAX rows: plain
    jnp operations), not LAPACK: under vmap, jaxlib's
    CPU LAPACK kernels split their batch over XLA's intra-op thread pool and wait for it, and
    two such kernels running at once in one program (the two preconditioners of a compatible
    step) can hold every thread of a 2-core machine while waiting for each other: the run hangs."""
    m = E.shape[0]
    E = 0.5 * (E + E.T)
    dg = jnp.diagonal(E)
    scale = jnp.maximum(jnp.max(dg), jnp.finfo(dtype).tiny)
    E = E + jnp.diag(jnp.where(dg <= 1e-12 * scale, scale, 0.0)) + 1e-12 * scale * jnp.eye(m, dtype=E.dtype)
    return _spd_inverse(E, 1e-12 * scale)


SWEEP_MAX = 64  # _spd_inverse inverts blocks up to this size by the sweep operator


def _spd_inverse(E, floor):
    """E^-1 of an SPD matrix, exactly symmetric: by the sweep operator (:func:`_sweep_inverse`)
    up to SWEEP_MAX rows, above that by halves, E = [[A, B], [B^T, C]]:

        E^-1 = [[A^-1 + A^-1 B S^-1 B^T A^-1, -A^-1 B S^-1], [-S^-1 B^T A^-1, S^-1]],
        S = C - B^T A^-1 B (SPD),

    A^-1 and S^-1 again by this function. The products are matrix products, where the sweep's
    m rank-one updates of the whole matrix run one after the other: on the CPU 13.4 against
    1.7 ms at m = 256 and 173 against 5.4 ms at m = 512 (the m x m matrix no longer fits the
    cache), with the same accuracy (||E^-1 E - I|| within 2.6e-13 on a 1D Laplacian)."""
    m = E.shape[0]
    if m <= SWEEP_MAX:
        return _sweep_inverse(E, floor)
    k = m // 2
    A, B, C = E[:k, :k], E[:k, k:], E[k:, k:]
    mm = partial(jnp.matmul, precision=jax.lax.Precision.HIGHEST)  # no TF32 on a GPU in float32
    Ai = _spd_inverse(A, floor)
    AiB = mm(Ai, B)
    S = C - mm(B.T, AiB)
    Si = _spd_inverse(0.5 * (S + S.T), floor)
    X12 = -mm(AiB, Si)
    X = jnp.block([[Ai - mm(X12, AiB.T), X12], [X12.T, Si]])
    return 0.5 * (X + X.T)


def _sweep_inverse(E, floor):
    """E^-1 of a small SPD matrix by the sweep operator (Gauss-Jordan on the pivots in order,
    which for an SPD matrix needs no pivoting): m steps of one rank-one update each; the result
    is exactly symmetric. A pivot below ``floor`` is raised to it, so a matrix that round-off
    left a little short of definite still gives a finite, SPD inverse."""
    m = E.shape[0]
    idx = jnp.arange(m)

    def sweep(k, A):
        col = A[:, k]
        d = jnp.maximum(col[k], floor)
        on = idx == k
        edge = jnp.where(on[None, :], col[:, None], col[None, :]) / d
        A = jnp.where(on[:, None] | on[None, :], edge, A - jnp.outer(col, col) / d)
        return A.at[k, k].set(-1.0 / d)
    return -jax.lax.fori_loop(0, m, sweep, E)


def _hat_axis(c, unknown, coupled, jn, m: int, min_width, trim=0.0):
    """One axis of a tensor-product hat space: (u (N,) in node widths, base node a (N,), weight
    w of node a + 1 (N,), zero off the unknown rows). The nodes span the unknown rows' range
    (less a share ``trim`` at each end, :func:`hat_range`),
    at least ``min_width`` and a little more than the widest list entry (``coupled`` (N, K),
    neighbour index ``jn``) apart, so a neighbour's hats lie within a_i - 1 .. a_i + 2 and the
    base nodes of two neighbours differ by at most one, round-off included."""
    lo, hi = hat_range(c, unknown, trim)
    reach = jnp.max(jnp.where(coupled, jnp.abs(c[jn] - c[:, None]), 0.0)) * (1.0 + 1e-4)
    width = jnp.maximum(jnp.maximum(hi - lo, jnp.finfo(c.dtype).eps) / (m - 1), jnp.maximum(min_width, reach))
    u = jnp.clip((c - lo) / width, 0.0, m - 1 - 1e-9)
    a = jnp.minimum(jnp.floor(u).astype(jnp.int32), m - 2)
    return u, a, jnp.where(unknown, u - a, 0.0)


class PlaneHats(NamedTuple):
    """Bilinear hats on an (m_s, m_q) node grid in the (axial, across) coordinates: per particle
    its cell's base node per axis and the four hats' flat node indices and weights."""

    u: jax.Array       # (N, 2) coordinates in node widths
    base: jax.Array    # (N, 2) int base node per axis
    nodes: jax.Array   # (N, 4) int flat node index (a_s + alpha) m_q + (a_q + gamma)
    z: jax.Array       # (N, 4) hat weights (zero off the unknown rows)


def plane_hats(sys: PoissonSystem, st, m_s: int, m_q: int, min_width=0.0) -> PlaneHats:
    """:class:`PlaneHats` of the unknown rows at coordinates st (N, 2): axial nodes at least
    ``min_width`` apart, nodes on both axes at least the widest list entry of an unknown row
    apart (every entry, Dirichlet neighbours too: the compatible increment's D^T reaches them)."""
    n = st.shape[0]
    jn = jnp.minimum(sys.nb_src, n - 1)
    coupled = (sys.nb_src < n) & sys.unknown[:, None]
    us, a_s, ws = _hat_axis(st[:, 0], sys.unknown, coupled, jn, m_s, min_width, HAT_TRIM)
    uq, a_q, wq = _hat_axis(st[:, 1], sys.unknown, coupled, jn, m_q, 0.0)
    zs = (jnp.where(sys.unknown, 1.0 - ws, 0.0), ws)
    zq = (jnp.where(sys.unknown, 1.0 - wq, 0.0), wq)
    nodes = jnp.stack([(a_s + al) * m_q + (a_q + ga) for al in (0, 1) for ga in (0, 1)], axis=1)
    z = jnp.stack([zs[al] * zq[ga] for al in (0, 1) for ga in (0, 1)], axis=1)
    # computed once, before their consumers: fused into them, XLA's CPU backend recomputed the
    # hats in every gather of them (one per list entry; 18 against 6 ms for the increment's
    # coarse matrix at 11.6k particles)
    return PlaneHats(*jax.lax.optimization_barrier((jnp.stack([us, uq], axis=1), jnp.stack([a_s, a_q], axis=1),
                                                    nodes, z)))


def plane_coarse_matrix(sys: PoissonSystem, hz: PlaneHats, m_s: int, m_q: int):
    """Z^T A Z (m, m), m = m_s m_q, for the bilinear hats ``hz`` of :func:`plane_hats`.

    E = sum_i Z_ia d_i Z_ib - sum_ik Z_ia c_ik Z_jb: a neighbour's hats lie at offsets
    -1 .. 2 from the row's base node per axis, so each row first reduces its coefficients
    into 4 x 4 node offsets (one pass over the entries), then scatters 80 values."""
    n = hz.u.shape[0]
    m = m_s * m_q
    off = jnp.arange(-1, 3, dtype=hz.u.dtype)
    far = jnp.full((1, 2), -10.0, hz.u.dtype)
    u_pad = jnp.concatenate([jnp.where(sys.unknown[:, None], hz.u, -10.0), far])

    def offsets(arrays):  # S_i(e, f) = sum_k c_ik phi_{a_i + e}(s_j) phi_{b_i + f}(q_j), a block of rows
        nb, coef, base = arrays
        rel = u_pad[nb] - base[:, None, :].astype(u_pad.dtype)            # (rows, K, 2)
        hs = jnp.maximum(0.0, 1.0 - jnp.abs(rel[..., 0, None] - off)) * coef[..., None]
        hq = jnp.maximum(0.0, 1.0 - jnp.abs(rel[..., 1, None] - off))
        return jnp.einsum("nke,nkf->nef", hs, hq)
    # in row blocks on the CPU, whose (rows, K, 4) temporaries then stay in the cache (4.7
    # against 8.5-12 ms for all rows at once, 11.6k particles)
    S = neighbors.by_row_blocks(offsets, (sys.nb_src, sys.coef, hz.base), n).reshape(n, 16)
    ie = jnp.arange(-1, 3, dtype=hz.base.dtype)
    bs = hz.base[:, 0, None, None] + ie[None, :, None]
    bq = hz.base[:, 1, None, None] + ie[None, None, :]
    cols_off = (jnp.clip(bs, 0, m_s - 1) * m_q + jnp.clip(bq, 0, m_q - 1)).reshape(n, 16)  # clipped: zero S
    rows = jnp.concatenate([jnp.repeat(hz.nodes, 4, axis=1), jnp.repeat(hz.nodes, 16, axis=1)], axis=1)
    cols = jnp.concatenate([jnp.tile(hz.nodes, (1, 4)), jnp.tile(cols_off, (1, 4))], axis=1)
    vals = jnp.concatenate([(hz.z[:, :, None] * sys.diag[:, None, None] * hz.z[:, None, :]).reshape(n, 16),
                            (-hz.z[:, :, None] * S[:, None, :]).reshape(n, 64)], axis=1)
    E = jax.ops.segment_sum(vals.ravel(), (rows * m + cols).ravel(), num_segments=m * m)
    return E.reshape(m, m)


def plane_compatible_coarse_matrix(sys: CompatibleSystem, hz: PlaneHats, m_s: int, m_q: int):
    """Z^T (D D^T) Z (m, m) for the bilinear hats ``hz`` (:func:`compatible_coarse_matrix` on a
    node grid): (D^T Z)_j is nonzero for j's 4 x 4 nodes about its base node, held as sixteen
    2-vectors a particle; the Gram products are reduced per base node before the scatter."""
    n = hz.u.shape[0]
    m = m_s * m_q
    j = jnp.minimum(sys.nb_src, n)                                          # (N, K); n: the pad
    base_pad = jnp.concatenate([hz.base, jnp.zeros((1, 2), hz.base.dtype)])
    # row i's base node relative to its neighbour j's, + 1: r in 0..2 on both axes (the nodes
    # are at least the widest coupling apart); i's hat (alpha, gamma) is then slot
    # (r_s + alpha) 4 + r_q + gamma of j's 4 x 4. Sum each entry's four BM_ik z_c(i) per
    # (j, r) as one 8-wide row (3.8 ms at 11.6k particles, against 16-18 for a windowed
    # scatter into the slots and 20 for a scatter per hat), then fold the 9 x 4 into the 16
    # slots by a fixed 0/1 matrix
    rel = hz.base[:, None, :] - base_pad[j] + 1
    good = (j < n) & jnp.all((rel >= 0) & (rel <= 2), axis=-1)  # always, by the widths; else dropped
    seg = jnp.where(good, j * 9 + rel[..., 0] * 3 + rel[..., 1], n * 9)
    U = jax.ops.segment_sum((sys.BM[:, :, None, :] * hz.z[:, None, :, None]).reshape(-1, 8), seg.reshape(-1),
                            num_segments=(n + 1) * 9)[: n * 9].reshape(n, 36, 2)
    fold = np.zeros((36, 16))
    for r in range(9):
        for c, (al, ga) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
            fold[r * 4 + c, (r // 3 + al) * 4 + r % 3 + ga] = 1.0
    T = jnp.matmul(jnp.swapaxes(U, 1, 2), jnp.asarray(fold, U.dtype), precision=jax.lax.Precision.HIGHEST)
    T = jnp.swapaxes(T, 1, 2)                                                # (N, 16, 2)
    own = jnp.array([5, 6, 9, 10])                                          # slots (1 + alpha) 4 + 1 + gamma
    T = T.at[:, own].add(-sys.Bsum[:, None, :] * hz.z[:, :, None])
    # the Gram products as two broadcast terms (an einsum over the 2-vectors: 10x slower on the CPU)
    prod = (T[:, :, None, 0] * T[:, None, :, 0] + T[:, :, None, 1] * T[:, None, :, 1]).reshape(n, 256)
    # reduce the products over the particles of each base node first (m rows, not 256 N entries)
    cell = hz.base[:, 0] * m_q + hz.base[:, 1]
    P = jax.ops.segment_sum(prod, cell, num_segments=m)                    # (m, 256)
    ie = jnp.arange(-1, 3)
    cs, cq = jnp.arange(m) // m_q, jnp.arange(m) % m_q
    ns = cs[:, None] + ie[None, :]                                          # (m, 4)
    nq = cq[:, None] + ie[None, :]
    ins = (ns >= 0) & (ns < m_s)
    inq = (nq >= 0) & (nq < m_q)
    node = (jnp.clip(ns, 0, m_s - 1)[:, :, None] * m_q + jnp.clip(nq, 0, m_q - 1)[:, None, :]).reshape(m, 16)
    inside = (ins[:, :, None] & inq[:, None, :]).reshape(m, 16)
    P = jnp.where((inside[:, :, None] & inside[:, None, :]).reshape(m, 256), P, 0.0)
    idx = (node[:, :, None] * m + node[:, None, :]).reshape(m, 256)
    return jax.ops.segment_sum(P.ravel(), idx.ravel(), num_segments=m * m).reshape(m, m)


def _two_level_plane(minv, hz: PlaneHats, Einv):
    """r -> minv r + Z (Z^T A Z)^-1 Z^T r for the bilinear hats ``hz`` (a Partial)."""
    return Partial(_apply_two_level_plane, minv, hz, Einv)


def _apply_two_level_plane(minv, hz: PlaneHats, Einv, r):
    m = Einv.shape[0]
    rc = jax.ops.segment_sum((hz.z * r[:, None]).ravel(), hz.nodes.ravel(), num_segments=m)
    y = Einv @ rc
    return minv * r + jnp.sum(hz.z * y[hz.nodes], axis=1)


def _apply_jacobi(minv, r):
    return minv * r


def jacobi_only(minv):
    """The Jacobi preconditioner r -> minv r (a Partial)."""
    return Partial(_apply_jacobi, minv)


def jacobi(sys: PoissonSystem):
    """(N,) the Jacobi part of :func:`make_preconditioner`: 1 / diag on the unknown rows, 1 elsewhere."""
    return jnp.where(sys.unknown, 1.0 / jnp.where(sys.unknown, sys.diag, 1.0), 1.0)


class Coarse(NamedTuple):
    """A preconditioner's coarse part: the hats of its coarse space (``(a, w, z0)`` of
    :func:`coarse_space`, or :class:`PlaneHats`) and the inverses of its coarse matrices
    (one for a plain system; the compact one and the increment's for a compatible pair)."""

    hats: object
    inverses: tuple


def coarse_part(sys, s, n_nodes: int, min_width=0.0, n_across: int = 1, increment: bool = False) -> Coarse:
    """The :class:`Coarse` part of :func:`make_preconditioner` (of ``sys.compact`` for a
    compatible system) and, with ``increment``, also of the compatible increment's
    (:func:`make_compatible_preconditioners`); needs ``n_nodes`` > 1 and ``s``."""
    c = sys.compact if isinstance(sys, CompatibleSystem) else sys
    if n_across > 1:
        with jax.named_scope("coarse_space"):
            hz = plane_hats(c, s, n_nodes, n_across, min_width)
        with jax.named_scope("coarse_matrix"):
            Ec = plane_coarse_matrix(c, hz, n_nodes, n_across)
            mats = (Ec,) + ((plane_compatible_coarse_matrix(sys, hz, n_nodes, n_across) + sys.eps * Ec,)
                            if increment else ())
        hats = hz
    else:
        with jax.named_scope("coarse_space"):
            a, w, z0, Ec = coarse_space(c, s, n_nodes, min_width, invert=False)
        with jax.named_scope("coarse_matrix"):
            mats = (Ec,) + ((compatible_coarse_matrix(sys, a, w, z0, n_nodes) + sys.eps * Ec,) if increment else ())
        hats = (a, w, z0)
    with jax.named_scope("coarse_inverse"):
        return Coarse(hats, tuple(_coarse_inverse(E, s.dtype) for E in mats))


def coarse_placeholder(n: int, n_nodes: int, n_across: int, increment: bool, dtype) -> Coarse:
    """A :class:`Coarse` of zeros with the shapes of :func:`coarse_part`'s for ``n`` rows (a
    step's cache before its first build)."""
    m = n_nodes * max(n_across, 1)
    zi = lambda *sh: jnp.zeros(sh, jnp.int32)
    zf = lambda *sh: jnp.zeros(sh, dtype)
    hats = (PlaneHats(zf(n, 2), zi(n, 2), zi(n, 4), zf(n, 4)) if n_across > 1 else (zi(n), zf(n), zf(n)))
    return Coarse(hats, tuple(zf(m, m) for _ in range(2 if increment else 1)))


def two_level(minv, coarse: Coarse, k: int, unknown=None):
    """The preconditioner r -> minv r + Z E_k^-1 Z^T r of the coarse part ``coarse`` with its
    k-th coarse inverse (a Partial). ``unknown``: this step's unknown rows, where ``coarse``
    was built on an earlier step's; its hats are then cut to them, which keeps the
    preconditioner symmetric positive definite on this step's system."""
    hats, Einv = coarse.hats, coarse.inverses[k]
    if isinstance(hats, PlaneHats):
        if unknown is not None:
            hats = hats._replace(z=jnp.where(unknown[:, None], hats.z, 0.0))
        return _two_level_plane(minv, hats, Einv)
    a, w, z0 = hats
    if unknown is not None:
        w, z0 = jnp.where(unknown, w, 0.0), jnp.where(unknown, z0, 0.0)
    return _two_level(minv, a, w, z0, Einv)


def make_preconditioner(sys: PoissonSystem, s=None, n_nodes: int = 0, min_width=0.0, n_across: int = 1):
    """Jacobi (n_nodes = 0) or two-level Jacobi + axial coarse correction; returns r -> M^-1 r.
    With ``n_across`` > 1, s is (N, 2) (axial, across) and the coarse space is the bilinear
    hats of an (n_nodes, n_across) grid (:func:`plane_hats`).

    Every preconditioner of this module is a ``jax.tree_util.Partial``: a pytree of its arrays
    with a static function, which :func:`krylov_solve` passes through its derivative rule as
    data (a closure's arrays would leak from one trace into another)."""
    minv = jacobi(sys)
    if n_nodes <= 1 or s is None:
        return jacobi_only(minv)
    return two_level(minv, coarse_part(sys, s, n_nodes, min_width, n_across), 0)


def _two_level(minv, a, w, z0, Einv):
    """r -> minv r + Z (Z^T A Z)^-1 Z^T r for the hat functions (a, w, z0) and the inverse
    Einv of their coarse matrix (a Partial)."""
    return Partial(_apply_two_level, minv, a, w, z0, Einv)


def _apply_two_level(minv, a, w, z0, Einv, r):
    m = Einv.shape[0]
    rc = (jax.ops.segment_sum(z0 * r, a, num_segments=m)
          + jax.ops.segment_sum(w * r, a + 1, num_segments=m))
    y = Einv @ rc
    return minv * r + z0 * y[a] + w * y[a + 1]


@jax.named_scope("diagonal")
def compatible_diagonal(sys: CompatibleSystem):
    """(N,) the diagonal of D D^T + eps L_c on the rows, up to repeated sources.

    Row i of D holds the 2-vector D_ij = sum over i's entries k with source j of BM_ik, less
    Bsum_i for j = i; the diagonal is sum_j |D_ij|^2 + eps diag(L_c). A fluid neighbour and
    its wall image (two entries, one source) are counted as |a|^2 + |b|^2, not |a + b|^2: a
    Jacobi scaling needs the size, not the last digit.
    """
    n = sys.unknown.shape[0]
    own = sys.nb_src == jnp.arange(n, dtype=sys.nb_src.dtype)[:, None]
    other = (sys.nb_src < n) & ~own
    d_self = sys.Bsum - jnp.sum(jnp.where(own[..., None], sys.BM, 0.0), axis=1)
    dd = jnp.sum(jnp.where(other[..., None], sys.BM * sys.BM, 0.0), axis=(1, 2)) + jnp.sum(d_self * d_self, axis=-1)
    return dd + sys.eps * sys.compact.diag


def compatible_coarse_matrix(sys: CompatibleSystem, a, w, z0, m: int):
    """Z^T (D D^T) Z (m, m) for the hat-function coarse space (a, w, z0) of :func:`coarse_space`.

    (D^T Z)_j, the velocity that each hat function's pressure gives particle j, is nonzero
    for the nodes a_j - 2 .. a_j + 3 only (the coarse width keeps every coupling within two
    nodes), so it is held per particle as six 2-vectors: two scatters over the entries, then
    36 products per particle into the coarse matrix. A contribution outside the six nodes
    (a particle whose node was clipped to the ends) is left out, which keeps the result a
    Gram matrix, symmetric positive semi-definite.
    """
    n = a.shape[0]
    j = jnp.minimum(sys.nb_src, n)                           # (N, K); n: the pad
    a_pad = jnp.concatenate([a, jnp.zeros((1,), a.dtype)])
    e0 = a[:, None] - a_pad[j] + 2                           # slot of node a_i in j's six
    ok = (j < n)[..., None]
    T = jnp.zeros((n + 1, 6, 2), z0.dtype)
    for slot, z in ((e0, z0), (e0 + 1, w)):
        good = (slot >= 0) & (slot < 6)
        val = jnp.where((ok & good[..., None]), sys.BM * z[:, None, None], 0.0)
        seg = jnp.where(good, j * 6 + jnp.clip(slot, 0, 5), n * 6)
        T = T + jax.ops.segment_sum(val.reshape(-1, 2), seg.reshape(-1), num_segments=(n + 1) * 6).reshape(n + 1, 6, 2)
    T = T[:n]
    T = T.at[:, 2].add(-sys.Bsum * z0[:, None]).at[:, 3].add(-sys.Bsum * w[:, None])
    prod = jnp.einsum("nea,nfa->nef", T, T)                 # (N, 6, 6)
    node = a[:, None] + jnp.arange(-2, 4, dtype=a.dtype)[None, :]
    inside = (node >= 0) & (node < m)
    prod = jnp.where(inside[:, :, None] & inside[:, None, :], prod, 0.0)
    nc = jnp.clip(node, 0, m - 1)
    idx = nc[:, :, None] * m + nc[:, None, :]
    return jax.ops.segment_sum(prod.ravel(), idx.ravel(), num_segments=m * m).reshape(m, m)


def jacobi_of(dg, unknown):
    """(N,) 1 / dg on the unknown rows where dg > 0, 1 elsewhere."""
    ok = unknown & (dg > 0)
    return jnp.where(ok, 1.0 / jnp.where(ok, dg, 1.0), 1.0)


def compatible_jacobi(sys: CompatibleSystem):
    """(N,) the Jacobi part of the compatible increment's preconditioner: 1 / the diagonal of
    D D^T + eps L_c (:func:`compatible_diagonal`) on its unknown rows, 1 elsewhere."""
    return jacobi_of(compatible_diagonal(sys), sys.unknown)


def make_compatible_preconditioners(sys: CompatibleSystem, s=None, n_nodes: int = 0, min_width=0.0,
                                    n_across: int = 1):
    """The two preconditioners of a compatible step, on one coarse space: the compact
    Laplacian's (:func:`make_preconditioner` of ``sys.compact``, for the lift) and the
    increment's, on D D^T + eps L_c itself: Jacobi on its own diagonal
    (:func:`compatible_diagonal`) plus, with ``n_nodes`` > 1, the axial coarse correction with
    its own Galerkin matrix Z^T (D D^T + eps L_c) Z. Returns (compact, increment), each r -> M^-1 r."""
    minv_c, minv = jacobi(sys.compact), compatible_jacobi(sys)
    if n_nodes <= 1 or s is None:
        return jacobi_only(minv_c), jacobi_only(minv)
    coarse = coarse_part(sys, s, n_nodes, min_width, n_across, increment=True)
    return two_level(minv_c, coarse, 0), two_level(minv, coarse, 1)


BICGSTAB_RESTARTS = 4  # restarts of a BiCGStab solve after a breakdown or residual drift


def _start(A, b, x0):
    """(x0, b - A x0); x0 = None is a zero start, whose residual is b itself."""
    if x0 is None:
        return jnp.zeros_like(b), b
    return x0, b - A(x0)


def pcg(A, b, x0, precond, tol, max_iter, bnorm=None):
    """Jacobi-preconditioned CG as a while loop.

    Stops when ||b - A x|| <= tol ||b|| (recurrence residual; ``bnorm`` replaces ||b||)
    or after max_iter. ``x0 = None`` starts from zero (no matvec for the first residual).
    Returns (x, iterations).
    """
    bnorm = jnp.sqrt(jnp.sum(b * b)) if bnorm is None else jnp.maximum(bnorm, jnp.sqrt(jnp.sum(b * b)))
    thresh = tol * jnp.maximum(bnorm, jnp.finfo(b.dtype).tiny)
    x0, r0 = _start(A, b, x0)
    z0 = precond(r0)
    init = (x0, r0, z0, jnp.sum(r0 * z0), jnp.int32(0))

    def cond(c):
        _, r, _, _, k = c
        return (jnp.sqrt(jnp.sum(r * r)) > thresh) & (k < max_iter)

    def body(c):
        x, r, d, rz, k = c
        with jax.named_scope("matvec"):
            Ad = A(d)
        dAd = jnp.sum(d * Ad)
        alpha = jnp.where(dAd > 0, rz / jnp.where(dAd > 0, dAd, 1.0), 0.0)
        x = x + alpha * d
        r = r - alpha * Ad
        with jax.named_scope("precond"):
            z = precond(r)
        rz_new = jnp.sum(r * z)
        beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        return x, r, z + beta * d, rz_new, k + 1

    x, _, _, _, k = jax.lax.while_loop(cond, body, init)
    return x, k


def preconditioner(sys: PoissonSystem, s=None, coarse_nodes: int = 0, coarse_min_width=0.0, coarse_across: int = 1):
    """:func:`make_preconditioner` outside differentiation (it only steers CG), for reuse.

    Systems that differ only in their right-hand side (the step's correction passes)
    share one preconditioner: build it once and pass it to :func:`solve`.
    """
    sys = sys.compact if isinstance(sys, CompatibleSystem) else sys
    return make_preconditioner(jax.lax.stop_gradient(sys), None if s is None else jax.lax.stop_gradient(s),
                               coarse_nodes, coarse_min_width, coarse_across)


def compatible_preconditioners(sys: CompatibleSystem, s=None, coarse_nodes: int = 0, coarse_min_width=0.0,
                               coarse_across: int = 1):
    """:func:`make_compatible_preconditioners` (compact, increment) outside differentiation, for
    reuse (as :func:`preconditioner`)."""
    return make_compatible_preconditioners(jax.lax.stop_gradient(sys), None if s is None else jax.lax.stop_gradient(s),
                                           coarse_nodes, coarse_min_width, coarse_across)


def _drop_worse_guess(A, rhs, x0, x_zero):
    """``x0``, or ``x_zero`` (the solve's start from a zero guess) where x0's residual is larger
    than ||rhs||: a warm start worse than none (checked with the solve's own operator)."""
    r = rhs - A(x0)
    return jnp.where(jnp.sum(r * r) <= jnp.sum(rhs * rhs), x0, x_zero)


def solve(sys: PoissonSystem, rhs, p_guess, tol, max_iter, s=None, coarse_nodes: int = 0,
          coarse_min_width=0.0, precond=None, rhs_norm=None, drop_worse_guess=False):
    """Solve A p = rhs, differentiable implicitly; warm-started from ``p_guess``.

    Args:
        s: (N,) axial coordinate for the coarse preconditioner (with ``coarse_nodes`` > 1).
        coarse_min_width: smallest spacing of coarse nodes, m.
        precond: a preconditioner from :func:`preconditioner` for this ``sys`` (then ``s``,
            ``coarse_nodes`` and ``coarse_min_width`` are not used).
        rhs_norm: the norm the residual is relative to, when it is not ||rhs||
            (:func:`reference_norm`; the larger of the two is used).
        drop_worse_guess: start from zero instead where the guess's residual exceeds ||rhs||.
    Returns:
        (p (N,), iterations (int32), true relative residual ||rhs - A p|| / ||rhs||).
    """
    minv = precond if precond is not None else preconditioner(sys, s, coarse_nodes, coarse_min_width)
    sys_c, rhs_c = jax.lax.stop_gradient((sys, rhs))
    A_c = lambda q: matvec(sys_c, q)
    x0 = jnp.where(sys_c.unknown, jax.lax.stop_gradient(p_guess), rhs_c)
    if drop_worse_guess:
        with jax.named_scope("guess"):
            x0 = _drop_worse_guess(A_c, rhs_c, x0, jnp.where(sys_c.unknown, 0.0, rhs_c))
    bn = None if rhs_norm is None else jax.lax.stop_gradient(rhs_norm)
    with jax.named_scope("krylov"):
        p, iters = krylov_solve(matvec, pcg, sys, rhs, x0, minv, tol, max_iter, bn, symmetric=True)
    with jax.named_scope("residual"):
        res = _relative_residual(rhs_c - A_c(jax.lax.stop_gradient(p)), rhs_c, bn)
    return p, iters, res


def krylov_solve(matvec_fn, krylov, ops, rhs, x0, precond, tol, max_iter: int, bnorm=None, symmetric=False):
    """x with matvec_fn(ops, x) = rhs by ``krylov`` (:func:`pcg`, :func:`gmres` or
    :func:`bicgstab`) from the warm start x0, differentiable implicitly in ``ops`` (a pytree
    of arrays: the operator's data) and ``rhs``: dx = A^-1 (d rhs - dA x).

    The primal solve is the warm-started one; the derivative's solve (a
    ``lax.custom_linear_solve`` inside a ``jax.custom_jvp``) starts from zero and stops at
    ``tol`` relative to its own right-hand side, for tangents (``jax.jvp``, ``jax.jacfwd``)
    and, transposed, for cotangents (``jax.grad``). x0, ``bnorm`` (the primal's reference
    norm), ``tol`` and the preconditioner's arrays are constants of the derivative. (When a
    custom_linear_solve held the warm-started primal solve, its tangent solve started from
    the primal's warm start and stopped relative to the primal's norm: inaccurate for a
    tangent far smaller than the solution, as the derivative of a run in P is.)

    ``max_iter`` must be a Python int (static), as ``matvec_fn`` and ``krylov`` are.

    Returns (x, iterations of the primal solve).
    """
    _require_partial("krylov_solve", precond)
    bn = jnp.zeros((), rhs.dtype) if bnorm is None else bnorm
    return _krylov_solve(matvec_fn, krylov, int(max_iter), bool(symmetric), bnorm is not None,
                         ops, rhs, x0, tol, bn, jax.lax.stop_gradient(precond))


def _require_partial(where, precond):
    if not isinstance(precond, Partial):
        raise TypeError(f"{where}: precond must be a jax.tree_util.Partial (as every preconditioner of "
                        f"jslug.pressure is), got {type(precond).__name__}: wrap it, Partial(fn, *arrays)")


@partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2, 3, 4))
def _krylov_solve(matvec_fn, krylov, max_iter, symmetric, with_bnorm, ops, rhs, x0, tol, bn, precond):
    return krylov(lambda q: matvec_fn(ops, q), rhs, x0, precond, tol, max_iter, bn if with_bnorm else None)


@_krylov_solve.defjvp
def _krylov_solve_jvp(matvec_fn, krylov, max_iter, symmetric, with_bnorm, primals, tangents):
    ops, rhs, x0, tol, bn, precond = primals
    d_ops, d_rhs = tangents[0], tangents[1]
    x, k = _krylov_solve(matvec_fn, krylov, max_iter, symmetric, with_bnorm, *primals)
    _, dA_x = jax.jvp(lambda o: matvec_fn(o, x), (ops,), (d_ops,))
    zero_start = lambda A, b: krylov(A, b, None, precond, tol, max_iter)[0]
    dx = jax.lax.custom_linear_solve(lambda q: matvec_fn(ops, q), d_rhs - dA_x, zero_start, zero_start,
                                     symmetric=symmetric)
    return (x, k), (dx, np.zeros(np.shape(k), jax.dtypes.float0))


def _relative_residual(res, rhs, bnorm=None):
    den = jnp.sqrt(jnp.sum(rhs * rhs))
    if bnorm is not None:
        den = jnp.maximum(den, bnorm)
    return jnp.sqrt(jnp.sum(res * res)) / jnp.maximum(den, jnp.finfo(rhs.dtype).tiny)


class CouplingRows(NamedTuple):
    """Extra rows that replace the identity rows of some particles (the hybrid model, Eq. A6).

    Row r belongs to particle ``rows[r]`` (N: unused) and reads
    scale (p_rows[r] - sum_k w[r, k] p[src[r, k]]) = scale rhs[r].
    """

    rows: jax.Array    # (R,) int32 particle of each row, N for an unused row
    src: jax.Array     # (R, K) int32 particle each weight reads, N for pad
    w: jax.Array       # (R, K) weights
    rhs: jax.Array     # (R,) right-hand side (ghost-offset terms), Pa
    scale: jax.Array   # () row scale, about the Poisson diagonal


def coupled_matvec(sys: PoissonSystem, cpl: CouplingRows, p, row_of=None):
    """A p for the Poisson rows plus the coupling rows.

    ``row_of`` (N,): coupling row of each particle, R for none (:func:`row_index`);
    computed here when not given.
    """
    n = p.shape[0]
    if row_of is None:
        row_of = row_index(cpl, n)
    base = matvec(sys, p)
    p_pad = jnp.concatenate([p, jnp.zeros((1,), p.dtype)])
    # a coupling row replaces the identity row of its particle, where base holds p_b:
    # scale (p_b - sum_k w p_src)
    vals = jnp.concatenate([-cpl.scale * jnp.sum(cpl.w * p_pad[cpl.src], axis=1), jnp.zeros((1,), p.dtype)])
    is_row = row_of < cpl.rows.shape[0]
    return jnp.where(is_row, cpl.scale * base + vals[row_of], base)


def row_index(cpl: CouplingRows, n):
    """(N,) int32: the coupling row of each particle, R where it has none."""
    r = cpl.rows.shape[0]
    return jnp.full((n,), r, jnp.int32).at[cpl.rows].set(jnp.arange(r, dtype=jnp.int32), mode="drop")


def bicgstab(A, b, x0, precond, tol, max_iter, bnorm=None, restarts=BICGSTAB_RESTARTS):
    """Right-preconditioned BiCGStab (van der Vorst 1992) with restarts, as while loops.

    For the non-symmetric systems of the hybrid model. A sweep stops when
    ||b - A x|| <= tol ||b|| (recurrence residual), after max_iter iterations in all, or
    at a breakdown (a denominator of rho, alpha or omega at zero). Then the true
    residual is computed; while it is above the tolerance (a breakdown, or a recurrence
    residual that drifted from the true one), the iteration restarts from the current
    iterate with a fresh shadow residual, at most ``restarts`` times, within the same
    ``max_iter``. The caller sees the true residual.

    Without the restart, a breakdown ended the solve where it stood: the inviscid
    P = 1e6 Pa, D/d = 10 holdup run stopped at 5.54 m with a relative residual of
    1.75e-7 after 114 iterations; one restart took it to 4.7e-9 in 117.
    Returns (x, iterations); one iteration is two matvecs.
    """
    dot = lambda u, v: jnp.sum(u * v)
    bnorm = jnp.sqrt(dot(b, b)) if bnorm is None else jnp.maximum(bnorm, jnp.sqrt(dot(b, b)))
    thresh = tol * jnp.maximum(bnorm, jnp.finfo(b.dtype).tiny)
    one = jnp.ones((), b.dtype)
    zero = jnp.zeros_like(b)

    def safe_div(a, d):
        ok = jnp.abs(d) > 0
        return jnp.where(ok, a / jnp.where(ok, d, 1.0), 0.0), ok

    def sweep(x0, r0, k0):
        r_hat = r0

        def cond(c):
            _, r, _, _, _, _, _, k, broke = c
            return (jnp.sqrt(dot(r, r)) > thresh) & (k < max_iter) & ~broke

        def body(c):
            x, r, p, v, rho, alpha, omega, k, _ = c
            rho_new = dot(r_hat, r)
            ratio, ok1 = safe_div(rho_new, rho)
            beta = ratio * safe_div(alpha, omega)[0]
            p = r + beta * (p - omega * v)
            y = precond(p)
            v = A(y)
            alpha, ok2 = safe_div(rho_new, dot(r_hat, v))
            h = x + alpha * y
            s = r - alpha * v
            z = precond(s)
            t = A(z)
            omega, ok3 = safe_div(dot(t, s), dot(t, t))
            x_new = h + omega * z
            r_new = s - omega * t
            # s already small: take h (omega would be 0/0)
            s_done = jnp.sqrt(dot(s, s)) <= thresh
            x_new = jnp.where(s_done, h, x_new)
            r_new = jnp.where(s_done, s, r_new)
            broke = ~(ok1 & ok2 & (ok3 | s_done)) | (rho_new == 0)
            return x_new, r_new, p, v, rho_new, alpha, jnp.where(s_done, one, omega), k + 1, broke & ~s_done

        init = (x0, r0, zero, zero, one, one, one, k0, jnp.array(False))
        x, _, _, _, _, _, _, k, _ = jax.lax.while_loop(cond, body, init)
        return x, k

    def outer_cond(c):
        _, r, k, j = c
        return (jnp.sqrt(dot(r, r)) > thresh) & (k < max_iter) & (j <= restarts)

    def outer_body(c):
        x, r, k, j = c
        x, k = sweep(x, r, k)
        return x, b - A(x), k, j + 1

    x0, r0 = _start(A, b, x0)
    x, _, k, _ = jax.lax.while_loop(outer_cond, outer_body, (x0, r0, jnp.int32(0), jnp.int32(0)))
    return x, k


GMRES_RESTART = 32  # Krylov basis size of a GMRES cycle (restarted beyond it)


def _givens_column(h, hn, Q, j):
    """GMRES's new Hessenberg column h (m + 1,) (rows beyond j zero; hn, its subdiagonal entry, apart)
    rotated by the product Q (m + 1, m + 1) of the rotations of the columns before j, and the
    rotation (c_j, s_j) that zeroes hn: (the rotated column with its diagonal entry at j, Q
    with that rotation applied, c_j, s_j).

    Q is kept as a matrix, so the rotations before j cost one small product, not a loop of m
    masked rotations: that loop's steps were kernels of a few flops each, most of a hybrid
    step's kernels (25,355 -> 9,821 leaf kernels a step under the profiler at 472 particles)."""
    col = Q @ h                                  # rows beyond j: Q is the identity there
    a = col[j]
    den = jnp.sqrt(a * a + hn * hn)
    ok = den > 0
    c_j = jnp.where(ok, a / jnp.where(ok, den, 1.0), 1.0)
    s_j = jnp.where(ok, hn / jnp.where(ok, den, 1.0), 0.0)
    qa, qb = Q[j], Q[j + 1]
    Q = Q.at[j].set(c_j * qa + s_j * qb).at[j + 1].set(-s_j * qa + c_j * qb)
    return col.at[j].set(den), Q, c_j, s_j


def _upper_solve(R, g, j):
    """y (m,) with R[:j, :j] y[:j] = g[:j] for the upper-triangular R (m, m), y = 0 beyond j:
    back substitution as a fori_loop (no LAPACK call; see :func:`_coarse_inverse`)."""
    m = R.shape[0]
    idx = jnp.arange(m)
    live = idx < j
    Rl = jnp.where(live[:, None] & live[None, :], R, 0.0) + jnp.diag(jnp.where(live, 0.0, 1.0))
    diag = jnp.diagonal(Rl)
    gl = jnp.where(live, g, 0.0)

    def back(t, y):
        i = m - 1 - t
        yi = (gl[i] - jnp.sum(Rl[i] * y)) / jnp.where(diag[i] != 0, diag[i], 1.0)
        return y.at[i].set(jnp.where(diag[i] != 0, yi, 0.0))

    return jax.lax.fori_loop(0, m, back, jnp.zeros((m,), R.dtype))


def gmres(A, b, x0, precond, tol, max_iter, bnorm=None, restart=None):
    """Right-preconditioned restarted GMRES(m) (Saad and Schultz 1986), as while loops.

    For the non-symmetric systems of the hybrid model. One iteration is one matvec and
    one preconditioner application; the Krylov basis (m + 1 vectors, m = ``restart``,
    default :data:`GMRES_RESTART`) is
    orthogonalised by classical Gram-Schmidt applied twice (CGS2: two dense products with
    the basis per iteration, as accurate as modified Gram-Schmidt) and the small
    least-squares problem is kept triangular by Givens rotations, so the residual norm is
    known every iteration without forming x. With right preconditioning that norm is the
    norm of b - A x itself. A cycle ends when it is <= tol ||b|| (``bnorm`` replaces ||b||),
    when the basis is full, after ``max_iter`` iterations in all, or on a lucky breakdown
    (the new basis vector vanishes: the solution is in the space). Then x is formed and
    the true residual decides whether to run another cycle from it.

    Unlike BiCGStab the residual norm cannot grow within a cycle and there is no
    shadow residual to break down on. A BiCGStab solve of the inviscid P = 1e6 Pa,
    D/d = 10 holdup run stagnated at a relative residual of 9.9e-8 for 850 iterations.
    Returns (x, iterations).
    """
    m = int(GMRES_RESTART if restart is None else restart)
    if m < 1:
        raise ValueError(f"gmres: restart = {m} must be >= 1")
    dt = b.dtype
    dot = lambda u, v: jnp.sum(u * v)
    bnorm = jnp.sqrt(dot(b, b)) if bnorm is None else jnp.maximum(bnorm, jnp.sqrt(dot(b, b)))
    thresh = tol * jnp.maximum(bnorm, jnp.finfo(dt).tiny)

    def cycle(x0, r0, k0):
        beta = jnp.sqrt(dot(r0, r0))
        V = jnp.zeros((m + 1,) + b.shape, dt).at[0].set(r0 / jnp.where(beta > 0, beta, 1.0))
        R = jnp.zeros((m, m), dt)          # the rotated Hessenberg matrix, upper triangular
        g = jnp.zeros((m + 1,), dt).at[0].set(beta)
        Q = jnp.eye(m + 1, dtype=dt)        # the product of the Givens rotations so far

        def cond(c):
            _, _, g, _, j, k, lucky = c
            return (jnp.abs(g[j]) > thresh) & (j < m) & (k < max_iter) & ~lucky

        def body(c):
            V, R, g, Q, j, k, _ = c
            w = A(precond(V[j]))
            h = jnp.tensordot(V, w, axes=w.ndim)             # rows beyond j are zero
            w = w - jnp.tensordot(h, V, axes=1)
            h2 = jnp.tensordot(V, w, axes=w.ndim)
            w = w - jnp.tensordot(h2, V, axes=1)
            h = h + h2
            hn = jnp.sqrt(dot(w, w))
            lucky = hn <= jnp.finfo(dt).eps * jnp.sqrt(dot(h, h))
            V = V.at[j + 1].set(jnp.where(lucky, 0.0, w / jnp.where(hn > 0, hn, 1.0)))
            col, Q, c_j, s_j = _givens_column(h, hn, Q, j)
            R = R.at[:, j].set(col[:m])      # entries beyond j are zero
            gj = g[j]
            g = g.at[j].set(c_j * gj).at[j + 1].set(-s_j * gj)
            return V, R, g, Q, j + 1, k + 1, lucky

        init = (V, R, g, Q, jnp.int32(0), k0, jnp.array(False))
        V, R, g, _, j, k, _ = jax.lax.while_loop(cond, body, init)
        y = _upper_solve(R, g[:m], j)
        x = x0 + precond(jnp.tensordot(y, V[:m], axes=1))
        return x, k

    def outer_cond(c):
        _, r, k = c
        return (jnp.sqrt(dot(r, r)) > thresh) & (k < max_iter)

    def outer_body(c):
        x, r, k = c
        x, k = cycle(x, r, k)
        return x, b - A(x), k

    x0, r0 = _start(A, b, x0)
    x, _, k = jax.lax.while_loop(outer_cond, outer_body, (x0, r0, jnp.int32(0)))
    return x, k


KRYLOV_METHODS = {"gmres": gmres, "bicgstab": bicgstab}


def solve_coupled(sys: PoissonSystem, cpl: CouplingRows, rhs, p_guess, tol, max_iter, s=None,
                  coarse_nodes: int = 0, coarse_min_width=0.0, precond=None, rhs_norm=None, method="gmres",
                  drop_worse_guess=False):
    """Solve the Poisson system with coupling rows (hybrid model), differentiable implicitly.

    The coupling rows make the operator non-symmetric, so the Krylov method is
    ``method``, a key of :data:`KRYLOV_METHODS`: restarted GMRES (default, one matvec an
    iteration) or BiCGStab (two), with the same two-level preconditioner as :func:`solve`
    (built on the symmetric Poisson block; coupling rows get their diagonal, ``scale``).
    The adjoint solve runs the same method on the transposed operator, which JAX
    derives from the matvec; the preconditioner is symmetric. ``precond``: a
    :func:`preconditioner` of ``sys`` to reuse. ``drop_worse_guess``: as for :func:`solve`,
    with the coupled operator and right-hand side (a check with the Poisson rows alone
    would see the cut faces' identity rows, whose right-hand side is not their pressure,
    and drop every warm start).

    Returns:
        (p (N,), iterations, true relative residual).
    """
    try:
        krylov = KRYLOV_METHODS[method]
    except KeyError:
        raise ValueError(f"solve_coupled: method = {method!r} is not one of {', '.join(KRYLOV_METHODS)}") from None
    n = rhs.shape[0]
    base = precond if precond is not None else preconditioner(sys, s, coarse_nodes, coarse_min_width)
    row_of = jax.lax.stop_gradient(row_index(cpl, n))
    is_row = row_of < cpl.rows.shape[0]
    inv_scale = 1.0 / jax.lax.stop_gradient(cpl.scale)
    # the base preconditioner is the identity on non-Poisson rows (its coarse space is zero there)
    _require_partial("solve_coupled", base)
    precond = Partial(_apply_rows_then, is_row, inv_scale, base)
    rhs = rhs.at[cpl.rows].set(cpl.scale * cpl.rhs, mode="drop")
    sys_c, cpl_c, rhs_c = jax.lax.stop_gradient((sys, cpl, rhs))
    A_c = lambda q: coupled_matvec(sys_c, cpl_c, q, row_of)
    x0 = jnp.where(sys_c.unknown | is_row, jax.lax.stop_gradient(p_guess), rhs_c)
    if drop_worse_guess:
        x0 = _drop_worse_guess(A_c, rhs_c, x0, jnp.where(sys_c.unknown | is_row, 0.0, rhs_c))
    bn = None if rhs_norm is None else jax.lax.stop_gradient(rhs_norm)
    p, iters = krylov_solve(_coupled_matvec_of, krylov, (sys, cpl, row_of), rhs, x0, precond, tol, max_iter, bn)
    return p, iters, _relative_residual(rhs_c - A_c(jax.lax.stop_gradient(p)), rhs_c, bn)


def _apply_rows_then(is_row, inv_scale, base, r):
    return jnp.where(is_row, inv_scale * r, base(r))


def _coupled_matvec_of(ops, q):
    sys, cpl, row_of = ops
    return coupled_matvec(sys, cpl, q, row_of)
