"""Pair data of a step: kernel values and gradients over fluid and mirror particles, Gamma (9),
and what the walls add to each pair (area factors on curved walls, Neumann pressure offsets)."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import neighbors, operators
from ..effects import registry as effect_registry
from ..effects import scope, scoped
from .._eager import compiled_when_eager


class PairData(NamedTuple):
    """Kernel data of one step over the neighbour list (fluid and mirror entries)."""

    pairs: operators.Pairs
    nb_src: jax.Array      # (N, K) fluid source of each neighbour (N: pad)
    src_all: jax.Array     # (n_all,) fluid source of fluid and ghost entries
    x_all: jax.Array       # (n_all, 2) positions of fluid and ghost entries, m
    G: jax.Array           # (N, 2, 2) Gamma of Eq. (9)
    Ginv: jax.Array        # (N, 2, 2) its regularised inverse
    weights: object = None  # (B, BM, Bsum) of operators.divergence_weights (compatible scheme), or None
    ghosts: object = None   # neighbors.GhostMap of the step's positions: mirror fields with it


@compiled_when_eager(0)
def pair_data(cfg, nl, x) -> PairData:
    """Pairs, sources, Gamma (Eq. 9) and its regularised inverse for positions ``x`` (N, 2), m."""
    spec = cfg.neighbors
    gm = neighbors.ghost_map(spec, nl, x)
    xg = gm.x
    x_all = jnp.concatenate([x, xg])
    pairs = operators.pair_geometry(x, x_all, nl.idx, spec.n_all, cfg.H)
    src_all = jnp.concatenate([jnp.arange(spec.capacity, dtype=jnp.int32), nl.ghost_src])
    src_pad = jnp.concatenate([src_all, jnp.array([spec.capacity], jnp.int32)])
    nb_src = src_pad[nl.idx]
    jac = image_area(cfg, nl, x, gm)
    if jac is not None:
        # fold the images' area factor into their kernel values
        vol = operators.gather(jnp.concatenate([jnp.ones((spec.capacity,), x.dtype), jac]), nl.idx)
        pairs = pairs._replace(w=pairs.w * vol, gw=pairs.gw * vol[..., None])
    G = operators.gamma_matrix(pairs, cfg.V)
    Ginv, _ = operators.regularized_inverse(G)
    return PairData(pairs, nb_src, src_all, x_all, G, Ginv, ghosts=gm)


@compiled_when_eager(0)
def compatible_pair_data(cfg, nl, x) -> PairData:
    """:func:`pair_data` with the weights of the corrected divergence and gradient as linear maps
    (:func:`jslug.operators.divergence_weights`), for the compatible scheme."""
    pd = pair_data(cfg, nl, x)
    table = mirror_table(cfg, nl, x, pd.ghosts)
    return pd._replace(weights=operators.divergence_weights(pd.pairs, pd.Ginv, cfg.V, table))


def image_area(cfg, nl, x, ghosts):
    """Area of each wall image relative to its source (G,) from the declared effects' hooks
    (curved walls), or None where every image has its source's area. ``ghosts``: the
    :class:`jslug.neighbors.GhostMap` of x."""
    jac = None
    for name, area in effect_registry.hooks(cfg, "image_area"):
        with scope(name):
            a = area(cfg, nl, x, ghosts)
        jac = a if jac is None else jac * a
    return jac


def mirror_table(cfg, nl, x, ghosts=None):
    """(n_all + 1, 2, 2) linear map from each particle's source velocity to its own: the
    identity for fluid particles (and the pad), the free-slip mirror for images."""
    spec = cfg.neighbors
    n = spec.capacity
    gm = neighbors.ghost_map(spec, nl, x) if ghosts is None else ghosts
    ex = neighbors.mirror_velocities(spec, nl, gm, jnp.broadcast_to(jnp.array([1.0, 0.0], x.dtype), x.shape))
    ey = neighbors.mirror_velocities(spec, nl, gm, jnp.broadcast_to(jnp.array([0.0, 1.0], x.dtype), x.shape))
    eye = jnp.broadcast_to(jnp.eye(2, dtype=x.dtype), (n, 2, 2))
    return jnp.concatenate([eye, jnp.stack([ex, ey], axis=-1), eye[:1]])


def turned_weights(cfg, nl, x, pd: PairData, v, dt) -> PairData:
    """``pd`` with the compatible divergence's image velocities mirrored in the wall normals
    the declared effects turn to the end of the step (``mirror_turn``: curved walls), or
    ``pd`` itself where no effect turns them."""
    hooks = effect_registry.hooks(cfg, "mirror_turn")
    if pd.weights is None or not hooks or not cfg.pressure.end_of_step:
        return pd
    gm = pd.ghosts
    for name, turn in hooks:
        with scope(name):
            gm = gm._replace(n1=turn(cfg, nl, gm, v, dt))
    table = mirror_table(cfg, nl, x, gm)
    B, _, Bsum = pd.weights
    return pd._replace(weights=(B, operators.mirrored_weights(B, table, pd.pairs.idx), Bsum))


def ghost_wall_data(ghosts):
    """Per ghost (G,) of a :class:`jslug.neighbors.GhostMap`: its source's distance from the
    first reflecting wall, m, that wall's curvature seen from the fluid, 1/m, and the wall's
    inward normal (G, 2) (zeros for an empty slot)."""
    return ghosts.d1, ghosts.k1, ghosts.n1


@scoped("bends")
def ghost_area_factor(nl, ghosts):
    """Area of each mirror image relative to its source (G,): (1 + k d) / (1 - k d) across a
    wall of curvature k (r_m / r_i in an arc), 1 for a straight wall and for double images."""
    d_w, k_w, _ = ghost_wall_data(ghosts)
    return jnp.where(nl.ghost_w2 >= 0, 1.0, (1.0 + k_w * d_w) / (1.0 - k_w * d_w))


def ghost_offset_values(cfg, nl, x, pd: PairData, prm, v=None):
    """Pressure offset (G,) of every ghost, Pa, or None where there is none: the wall Neumann term.

    p_ghost = p_src + rho g.(x_ghost - x_src) + 2 d rho k u_t^2: the second term is
    the centripetal part of dp/dn = rho (g.n - k u_t^2) on a curved wall (curvature
    k seen from the fluid, tangential velocity u_t of the source, distance d), present
    only with the 'bends' effect.
    """
    hooks = effect_registry.ghost_offsets(cfg)
    if not (hooks and cfg.conduit.walls):
        return None
    src = jnp.minimum(nl.ghost_src, cfg.neighbors.capacity - 1)
    off_g = None
    for name, offset in hooks:
        with scope(name):
            o = offset(cfg, nl, x, pd, prm, v, src)
        if o is not None:
            off_g = o if off_g is None else off_g + o
    return off_g


def ghost_offsets(cfg, nl, x, pd: PairData, prm, v=None):
    """:func:`ghost_offset_values` gathered onto every neighbour entry (N, K), Pa."""
    n = cfg.neighbors.capacity
    off_g = ghost_offset_values(cfg, nl, x, pd, prm, v)
    if off_g is None:
        return jnp.zeros(nl.idx.shape, x.dtype)
    off_all = jnp.concatenate([jnp.zeros((n,), x.dtype), off_g])
    return operators.gather(off_all, nl.idx)


def with_ghosts(p, nl, n):
    """Pressure of fluid then ghost entries (ghosts: their source's; offsets are added per pair)."""
    return jnp.concatenate([p, p[jnp.minimum(nl.ghost_src, n - 1)]])


def near_free_surface(pd: PairData, surface):
    """(N,) bool: some free-surface particle (or its mirror) lies within the kernel support."""
    n = surface.shape[0]
    surf_pad = jnp.concatenate([surface, jnp.zeros((1,), bool)])
    return jnp.any(pd.pairs.mask & surf_pad[jnp.minimum(pd.nb_src, n)], axis=1)
