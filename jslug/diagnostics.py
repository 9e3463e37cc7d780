"""Diagnostics at output times (Sec. 4 and Appendix A), jitted once per scene.

Definitions (s is the axial coordinate of the conduit):
- detached: fewer than ``detached_min_neighbors`` neighbours (fluid or mirror)
  within the kernel support: isolated particles and small droplets.
- front_position / tail_position: largest / smallest s of attached particles.
- front_velocity: mean axial velocity of the attached free-surface particles
  downstream of the slug body (Sec. 4.1).
- x_t, x_f: flow-separation points (Appendix A): the largest s of the attached
  upstream surface particles and the smallest s of the attached downstream
  ones; inner_length = x_f - x_t (Sec. 4.2).
- fluid_volume: sum of V sigma_ref / sigma_i over interior particles with no
  free-surface neighbour plus V over the others, sigma_i the kernel sum and
  sigma_ref its initial median: it measures compression, which N V alone cannot.
- max_div_v: largest |div v| over interior particles, 1/s.
- kinetic_energy: rho V sum |v|^2 / 2 per unit depth, J/m.
- n_active, n_parked: particles in the 2D solve and parked in the hybrid model's inner
  part; hybrid_engaged (0/1), delta_s (length of the parked inner part, m) and
  inner_volume_error (D int (u_Bf - u_Bt) dt, m^2: see :mod:`jslug.hybrid`).
  Parked particles count in fluid_volume (as V each), kinetic_energy and
  mean_axial_velocity; the other quantities are those of the active particles.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import neighbors, operators
from .boundaries import separation_points
from .step import StepConfig, near_free_surface, pair_data

UNITS = {
    "time": "s", "front_position": "m", "front_velocity": "m/s", "tail_position": "m",
    "x_t": "m", "x_f": "m", "inner_length": "m", "n_interior": "1", "n_surface": "1",
    "n_detached": "1", "cg_iters": "1", "cg_residual": "1", "cg_iters_max": "1",
    "max_div_v": "1/s", "fluid_volume": "m^2", "kinetic_energy": "J/m", "mean_axial_velocity": "m/s",
    "cfl_max": "1", "rebuilds": "1", "steps": "1", "n_active": "1", "n_parked": "1", "hybrid_engaged": "1",
    "delta_s": "m", "inner_volume_error": "m^2",
}
# the diagnostics that are counts (or 0/1): integers in results and result files
COUNTS = frozenset({"n_interior", "n_surface", "n_detached", "cg_iters_max", "rebuilds", "steps", "n_active",
                    "n_parked", "hybrid_engaged"})


def make_diagnostics(cfg: StepConfig, sigma_ref: float):
    """Return ``diag(state, prm) -> dict`` of scalar diagnostics."""
    spec = cfg.neighbors

    def diag(state, prm):
        x, v, active, surface = state.x, state.v, state.active, state.surface
        nl = state.nbr
        geo = pair_data(cfg, nl, x)
        pairs = geo.pairs
        n_nb = jnp.sum(pairs.mask, axis=1)
        detached = active & (n_nb < cfg.particles.detached_min_neighbors)
        attached = active & ~detached
        s = cfg.conduit.axial(x)
        u = jnp.sum(v * cfg.conduit.tangent(x), axis=-1)
        big = jnp.asarray(jnp.inf, x.dtype)
        front_surface = attached & surface & ~state.upstream
        n_front = jnp.sum(front_surface)
        front_velocity = jnp.where(n_front > 0, jnp.sum(jnp.where(front_surface, u, 0.0))
                                   / jnp.maximum(n_front, 1), jnp.nan)
        x_t, x_f = separation_points(s, attached, surface, state.upstream)
        interior = active & ~surface
        _, vg = neighbors.ghost_positions(spec, nl, x, v)
        div = operators.divergence(pairs, v, jnp.concatenate([v, vg]), geo.Ginv, cfg.V)
        sigma = operators.kernel_sum(pairs, cfg.V, cfg.H)
        # only particles whose whole support is fluid or mirror measure compression; next
        # to a free surface the kernel sum is truncated and they count as V
        deep = interior & ~near_free_surface(geo, surface)
        hs = state.hyb
        if hs is not None:
            # the cut faces of the hybrid model have one-sided supports too
            dw = cfg.hybrid.delta_omega
            deep = deep & ~(hs.engaged & (s > hs.x_t + dw) & (s < hs.x_f - dw))
        vol = (jnp.sum(jnp.where(deep, cfg.V * sigma_ref / jnp.maximum(sigma, 1e-12), 0.0))
               + cfg.V * jnp.sum(active & ~deep))
        ke = 0.5 * prm.rho * cfg.V * jnp.sum(jnp.where(active[:, None], v * v, 0.0))
        u_sum = jnp.sum(jnp.where(active, u, 0.0))
        n_act = jnp.sum(active)
        if hs is not None:
            n_park = jnp.sum(hs.parked)
            vol = vol + cfg.V * n_park
            ke = ke + 0.5 * prm.rho * cfg.V * jnp.sum(jnp.where(hs.parked[:, None], hs.vp * hs.vp, 0.0))
            u_sum = u_sum + jnp.sum(jnp.where(hs.parked, jnp.sum(hs.vp * cfg.conduit.tangent(hs.xp), axis=-1), 0.0))
            extra = {"n_parked": n_park, "hybrid_engaged": hs.engaged.astype(x.dtype), "delta_s": hs.delta_s,
                     "inner_volume_error": hs.volume_error}
        else:
            n_park = jnp.int32(0)
            extra = {"n_parked": n_park}
        return {
            "time": state.t,
            "front_position": jnp.max(jnp.where(attached, s, -big)),
            "tail_position": jnp.min(jnp.where(attached, s, big)),
            "front_velocity": front_velocity,
            "x_t": jnp.where(jnp.isfinite(x_t), x_t, jnp.nan),
            "x_f": jnp.where(jnp.isfinite(x_f), x_f, jnp.nan),
            "inner_length": jnp.where(jnp.isfinite(x_f - x_t), x_f - x_t, jnp.nan),
            "n_interior": jnp.sum(interior & attached),
            "n_surface": jnp.sum(surface & attached),
            "n_detached": jnp.sum(detached),
            "max_div_v": jnp.max(jnp.where(interior, jnp.abs(div), 0.0)),
            "fluid_volume": vol,
            "kinetic_energy": ke,
            "mean_axial_velocity": u_sum / jnp.maximum(n_act + n_park, 1),
            "n_active": n_act,
            **extra,
        }

    return diag


@functools.lru_cache(maxsize=None)
def _median_kernel_sum(cfg: StepConfig):
    """The jitted median kernel sum of one step configuration (one compilation per cfg)."""
    def median_sum(nbr, x, active, surface):
        geo = pair_data(cfg, nbr, x)
        sigma = operators.kernel_sum(geo.pairs, cfg.V, cfg.H)
        med = jnp.nanmedian(jnp.where(active & ~surface, sigma, jnp.nan))
        return jnp.where(jnp.isfinite(med), med, 1.0)
    return jax.jit(median_sum)


def reference_kernel_sum(cfg: StepConfig, state) -> float:
    """Median kernel sum over interior particles of the initial state (sigma_ref).

    Jitted as one program, cached per step configuration: run op by op, its few dozen
    operations each compiled on their own (a new scene's shapes miss every cache) and cost
    several seconds of every run's set-up."""
    return float(_median_kernel_sum(cfg)(state.nbr, state.x, state.active, state.surface))


def moving_average(t_end, dt, values, window):
    """Eq. (15): mean of a sampled signal over a time window starting at each sample.

    Samples are piecewise constant: sample n holds ``values[n]`` over
    (t_end[n] - dt[n], t_end[n]]. The paper averages the 50 samples i = n .. n + 49
    (5 ms); this takes the window in time, whatever the sampling. Returns
    (t_start, mean) for the windows that end inside the record, s and the units of values.
    """
    t_end, dt, values = (np.asarray(a, float) for a in (t_end, dt, values))
    if not (np.isfinite(window) and window > 0):
        raise ValueError(f"window (averaging time, s) must be positive, got {window}")
    if len(t_end) == 0:
        return np.zeros(0), np.zeros(0)
    t0 = t_end - dt
    F = np.concatenate([[0.0], np.cumsum(values * dt)])
    edges = np.concatenate([[t0[0]], t_end])
    ok = t0 + window <= edges[-1] * (1 + 1e-12)
    F_at = lambda tq: np.interp(tq, edges, F)
    starts = t0[ok]
    return starts, (F_at(starts + window) - F_at(starts)) / window
