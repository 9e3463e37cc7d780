"""Monitor points: the pressure of Eq. (14) sampled every step, and the inner slug's velocity."""
from __future__ import annotations

import jax.numpy as jnp

from ..effects import scoped
from ..boundaries import separation_points
from ..kernels import wendland
from .pairs import PairData, image_area


@scoped("monitors")
def monitor_pressure(cfg, nl, pd: PairData, x, p, active, off_g, parked=None):
    """Eq. (14): <p_m> = sum_j p_j K(x_m - x_j, h) V_j at each monitor point (M,), Pa.

    The sum runs over the fluid particles, their wall images (pressure p_src plus the
    Neumann offset, volume with the curved-wall factor) and, with the hybrid model,
    the parked particles ``parked = (xp, pp, mask)`` with their linear pressure.
    """
    n = cfg.neighbors.capacity
    xm = jnp.asarray(cfg.monitors, x.dtype)
    src = jnp.minimum(nl.ghost_src, n - 1)
    pg = p[src] + (0.0 if off_g is None else off_g)
    vg = image_area(cfg, nl, x, pd.ghosts)
    vg = jnp.ones(src.shape, x.dtype) if vg is None else vg
    pts = [(x, p, active.astype(x.dtype)), (pd.x_all[n:], pg, jnp.where(nl.ghost_valid, vg, 0.0))]
    if parked is not None:
        xp, pp, mp = parked
        pts.append((xp, pp, mp.astype(x.dtype)))
    total = jnp.zeros((xm.shape[0],), x.dtype)
    for X, P_, Wt in pts:
        r = jnp.sqrt(jnp.sum((xm[:, None, :] - X[None, :, :]) ** 2, axis=-1))
        total = total + jnp.sum(wendland(r, cfg.H) * (P_ * Wt)[None, :], axis=1)
    return cfg.V * total


@scoped("monitors")
def inner_velocity(cfg, x, v, active, surface, upstream, hs=None):
    """Mean axial velocity of the inner slug (between the separation points), m/s.

    The particles between x_t and x_f that are not on a free surface, and the parked
    ones with the hybrid model; NaN when there are none (no inner slug).
    """
    s = cfg.conduit.axial(x)
    x_t, x_f = separation_points(s, active, surface, upstream)
    inner = active & ~surface & (s > x_t) & (s < x_f)
    u = jnp.sum(v * cfg.conduit.tangent(x), axis=-1)
    tot, cnt = jnp.sum(jnp.where(inner, u, 0.0)), jnp.sum(inner)
    if hs is not None:
        up = jnp.sum(hs.vp * cfg.conduit.tangent(hs.xp), axis=-1)
        tot, cnt = tot + jnp.sum(jnp.where(hs.parked, up, 0.0)), cnt + jnp.sum(hs.parked)
    return jnp.where(cnt > 0, tot / jnp.maximum(cnt, 1), jnp.nan)
