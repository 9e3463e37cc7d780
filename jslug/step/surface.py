"""Free surface and Dirichlet rows of a step: Marrone's detection, the projection guard, the
driving pressure on the upstream surface (P) and zero gauge pressure downstream."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import boundaries, free_surface, operators
from .pairs import PairData, mirror_table, near_free_surface
from .._eager import compiled_when_eager


def guard_ratio(cfg, pd: PairData, nl, x, candidates, coef=None):
    """Projection self-coupling (N,) at the candidate rows (1 elsewhere).

    The candidates (a few per cent of the particles) are evaluated in blocks of N/32 rows
    (at least 32) in a loop that runs as many blocks as there are candidates: one block in
    a usual step, every candidate however many there are, and one copy of the code in the
    compiled step. The ratio classifies rows, so it is a constant of the derivative (its
    inputs are stopped), as the free-surface flags are.
    """
    n = cfg.neighbors.capacity
    if coef is None:
        coef = operators.laplacian_coefficients(pd.pairs, cfg.V, cfg.h)
    sg = jax.lax.stop_gradient
    pairs, ginv, coef, xs = sg(pd.pairs), sg(pd.Ginv), sg(coef), sg(x)
    R_all = mirror_table(cfg, nl, xs)
    cap = min(n, max(32, n // 32))
    n_blocks = -(-n // cap)
    (ids_all,) = jnp.nonzero(candidates, size=n_blocks * cap, fill_value=n)
    ids_all = ids_all.astype(pd.nb_src.dtype)
    count = jnp.sum(candidates.astype(jnp.int32))

    def block(k, ratio):
        ids = jax.lax.dynamic_slice(ids_all, (k * cap,), (cap,))
        r = free_surface.projection_self_coupling(pairs, pd.nb_src, ginv, cfg.V, coef, R_all, xs, cfg.H, ids)
        return ratio.at[ids].set(r, mode="drop")

    return jax.lax.fori_loop(0, (count + cap - 1) // cap, block, jnp.ones((n,), x.dtype))


def _dirichlet_rows(cfg, pd: PairData, x, active, exclude, nl, coef):
    """(surface, lam, normal, extra): Dirichlet rows, Marrone's eigenvalue and normal, guarded part."""
    if not cfg.has("free_surface"):
        surface = jnp.zeros_like(active)
        return surface, jnp.ones(active.shape, x.dtype), jnp.zeros_like(x), surface
    surface, lam, normal = free_surface.detect(pd.pairs, pd.G, pd.Ginv, cfg.V, 0.5 * cfg.H)
    surface = surface & active
    if exclude is not None:
        surface = surface & ~exclude
    marrone = surface
    if cfg.pressure.projection_guard:
        if nl is None:
            raise ValueError("classify needs the neighbour list (nl=...) when projection_guard is on")
        near = near_free_surface(pd, surface)
        cand = active & ~surface & near & (lam <= free_surface.LAMBDA_INTERIOR)
        ratio = guard_ratio(cfg, pd, nl, x, cand, coef)
        surface = free_surface.dirichlet_rows(surface, lam, near, ratio) & active
        if exclude is not None:
            surface = surface & ~exclude
    return surface, lam, normal, surface & ~marrone


@compiled_when_eager(0, static_argnames=("return_extra",))
def classify(cfg, pd: PairData, x, active, P, exclude=None, split=None, return_extra=False, nl=None, coef=None):
    """Free surface and Dirichlet values. Returns (surface, upstream, p_known, lam, normal).

    ``surface`` holds the Dirichlet rows: Marrone's surface and the guarded rows next to it
    (:func:`jslug.free_surface.dirichlet_rows`, with ``cfg.pressure.projection_guard`` on, which
    needs the neighbour list ``nl``); with ``return_extra`` a sixth item is the guarded
    part (N,) bool, rows that lie a layer or more inside the fluid. ``coef``: the step's
    Laplacian coefficients, when it has them (else the guard computes them).

    ``exclude`` (N,) clears the flag of particles that only look like surface (the
    hybrid model's cut faces); ``split = (use, position)`` overrides the
    upstream/downstream split position where ``use`` is true (the middle of the gap).
    """
    surface, lam, normal, extra = _dirichlet_rows(cfg, pd, x, active, exclude, nl, coef)
    if cfg.has("drive"):
        s = cfg.conduit.axial(x)
        where = None
        if split is not None:
            use, mid = split
            where = jnp.where(use, mid, boundaries.split_position(s, active, surface))
        p_known, upstream = boundaries.surface_pressure(s, active, surface, P, where)
    else:
        p_known, upstream = jnp.zeros(active.shape, x.dtype), jnp.zeros_like(active)
    if return_extra:
        return surface, upstream, p_known, lam, normal, extra
    return surface, upstream, p_known, lam, normal


def surface_depth(pd: PairData, x, surface, normal):
    """Depth delta_i (N,) of each surface particle below the outermost surface layer, m.

    delta_i = max over surface neighbours j of (x_j - x_i) . n_i (zero for the
    outermost particles). Marrone's test flags both columns of a staggered
    (hexagonal) face; the inner column lies about d/2 deeper.
    """
    n = x.shape[0]
    fluid_nb = pd.pairs.idx < n
    src_surface = jnp.concatenate([surface, jnp.zeros((1,), bool)])[jnp.minimum(pd.nb_src, n)] & fluid_nb
    out = -operators.dot2(pd.pairs.dx, normal[:, None, :])
    depth = jnp.max(jnp.where(pd.pairs.mask & src_surface, jnp.maximum(out, 0.0), 0.0), axis=1)
    return jnp.where(surface, depth, 0.0)
