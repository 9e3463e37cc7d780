"""The hybrid model (Appendix A) as a part of the step: the hooks :func:`jslug.step.make_step` calls.

:class:`HybridModel` has the hooks of :class:`jslug.step.core.FullModel`, filled:

- ``init``: the first split of the whole slug into the active and parked buffers;
- ``begin``: the partition (A1) at the start of the step and the boundary layers (A2);
- ``classify_kw``: the cut faces are not free surfaces; the drive splits in the gap;
- ``friction``: Eqs. (10)-(11) in place of Eq. (3) while the model is engaged;
- ``solve``: the coupling rows (A4)-(A6) of the boundary layers, in the PPE;
- ``frozen``: the cut faces do not shift;
- ``end``: the parked update (A7)-(A9) and the buffers' bookkeeping;
- ``finish``: what the buffers needed survives a frozen step.

The host-side repack of a reallocation is :func:`jslug.hybrid.model.merge` plus ``init``
with ``inner`` and ``x_sep``.
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import neighbors, pressure
from ..effects import scope, scoped
from ..status import NEIGHBOR_OVERFLOW, Status
from ..step.core import Begin, coarse_cache, linear_system, warm_starts
from ..step.stages import pick
from ..step.surface import classify
from ..step.types import State, StepConfig
from . import model as hm


class Split(NamedTuple):
    """The hybrid model's data of one step (the ``ctx`` of the hooks)."""

    hs: hm.HybridState
    x_t: jax.Array
    x_f: jax.Array
    engaged: jax.Array
    lo: jax.Array
    hi: jax.Array
    bt: jax.Array          # (N,) tail boundary layer B_t
    bf: jax.Array          # (N,) front boundary layer B_f
    need_active: jax.Array
    counts: object = None  # (layer, strip, band) counts of the coupling rows, after ``solve``


class HybridModel:
    """Appendix A: the straight inner part of the slug leaves the 2D solve (see the module docstring)."""

    def __init__(self, cfg: StepConfig, scheme, linear_solver):
        self.cfg, self.scheme, self.linear, self.spec = cfg, scheme, linear_solver, cfg.hybrid

    # ------------------------------------------------------------ init and (A1)-(A2)
    def _first_split(self, x, active, prm):
        """Separation points and inner set on the whole slug (one neighbour search over all)."""
        cfg, spec = self.cfg, self.spec
        spec_full = replace(cfg.neighbors, capacity=spec.total, ghost_capacity=spec.full_ghost_capacity)
        cfg_full = replace(cfg, neighbors=spec_full)
        nl_full = neighbors.build(spec_full, x, active)
        pd_full = self.scheme.pair_data(cfg_full, nl_full, x)
        surf_full, up_full, _, _, _ = classify(cfg_full, pd_full, x, active, prm.P, nl=nl_full)
        s_full = cfg.conduit.axial(x)
        x_t, x_f = hm.separation_points(s_full, active, surf_full, up_full)
        engaged, lo, hi = hm.inner_window(spec, x_t, x_f, prm.hybrid_margin, cfg.conduit)
        inner = active & (s_full > lo) & (s_full < hi)
        # the first search's ghosts are sized from these very positions; its other
        # capacities are the active buffer's, which grow on overflow as usual
        status = nl_full.overflow & ~int(Status.GHOSTS)
        return x_t, x_f, engaged, lo, hi, inner, status, nl_full.needed._replace(ghosts=jnp.int32(0))

    def init(self, x, v, active, prm, inner=None, x_sep=None) -> State:
        """Split the scene's particles (``spec.total``) into the buffers, or, given ``inner``
        and ``x_sep``, repack an existing split into these buffers."""
        cfg, spec = self.cfg, self.spec
        n, total = cfg.neighbors.capacity, spec.total
        x = jnp.where(active[:, None], x, 0.0)
        v = jnp.where(active[:, None], v, 0.0)
        z = jnp.int32(0)
        if inner is None:
            x_t, x_f, engaged, lo, hi, inner, full_status, full_needed = self._first_split(x, active, prm)
        else:
            x_t, x_f = x_sep
            engaged, lo, hi = hm.inner_window(spec, x_t, x_f, prm.hybrid_margin, cfg.conduit)
            engaged = engaged | jnp.any(inner)
            inner = inner & active
            full_status, full_needed = jnp.int32(0), neighbors.Needed(z, z, z, z)
        outer = active & ~inner
        (ia,) = jnp.nonzero(outer, size=n, fill_value=total)
        (ip,) = jnp.nonzero(inner, size=total, fill_value=total)
        va_ok, vp_ok = ia < total, ip < total
        pick = lambda arr, idx, ok: jnp.where(ok.reshape(ok.shape + (1,) * (arr.ndim - 1)),
                                              arr[jnp.minimum(idx, total - 1)], 0)
        xa, vaa = pick(x, ia, va_ok), pick(v, ia, va_ok)
        act = va_ok
        nl = neighbors.build(cfg.neighbors, xa, act)
        pd = self.scheme.pair_data(cfg, nl, xa)
        bt, bf = hm.layers(spec, cfg.conduit.axial(xa), act, x_t, x_f, engaged)
        surface, upstream, p_known, _, _ = classify(cfg, pd, xa, act, prm.P, exclude=bt | bf,
                                                    split=(engaged, 0.5 * (lo + hi)), nl=nl)
        n_out = jnp.sum(outer).astype(jnp.int32)
        hs = hm.HybridState(
            pid=jnp.where(va_ok, ia, -1).astype(jnp.int32), xp=pick(x, ip, vp_ok), vp=pick(v, ip, vp_ok),
            pp=jnp.zeros((total,), x.dtype), parked=vp_ok, pidp=jnp.where(vp_ok, ip, -1).astype(jnp.int32),
            x_t=x_t, x_f=x_f, engaged=engaged, delta_s=jnp.where(engaged, hi - lo, 0.0),
            volume_error=jnp.zeros((), x.dtype), moves=z, needed=hm.HybridNeeded(n_out, z, z, z))
        status = (nl.overflow | full_status | jnp.where(n_out > n, Status.HYBRID_OVERFLOW, 0)).astype(jnp.int32)
        nl = nl._replace(needed=nl.needed.max(full_needed), overflow=status & NEIGHBOR_OVERFLOW)
        return State(xa, vaa, p_known, act, surface, upstream, jnp.zeros((), x.dtype), z, nl, status,
                     jnp.full((3,), -1, jnp.int32), z, hs, warm_starts(cfg, p_known),
                     coarse_cache(cfg, self.linear, n, x.dtype, self.scheme))

    @scoped("hybrid")
    def begin(self, state: State, prm) -> Begin:
        """(A1): park the inner set S, release parked particles outside it; the layers (A2)."""
        cfg, spec = self.cfg, self.spec
        x, v, active, p_prev, p_aux, hs = state.x, state.v, state.active, state.p, state.p_aux, state.hyb
        s0 = cfg.conduit.axial(x)
        x_t, x_f = hm.separation_points(s0, active, state.surface, state.upstream)
        engaged, lo, hi = hm.inner_window(spec, x_t, x_f, prm.hybrid_margin, cfg.conduit)
        sp = cfg.conduit.axial(hs.xp)
        to_park = active & (s0 > lo) & (s0 < hi)
        to_act = hs.parked & ~((sp > lo) & (sp < hi))
        need_active = (jnp.sum(active & ~to_park) + jnp.sum(to_act)).astype(jnp.int32)
        # most steps move nobody: skip the buffer-sized scatters then
        x, v, p_prev, active, hs, moved, over = jax.lax.cond(
            jnp.any(to_park) | jnp.any(to_act),
            lambda: hm.repartition(x, v, p_prev, active, hs, to_park, to_act),
            lambda: (x, v, p_prev, active, hs, jnp.int32(0), jnp.array(False)))
        hs = hs._replace(moves=hs.moves + moved)
        force = moved > 0
        if p_aux is not None:
            # slots were reassigned: the passes' warm starts fall back to the moved pressure
            p_aux = jnp.where(force, jnp.broadcast_to(p_prev, p_aux.shape), p_aux)
        status = jnp.where(over, Status.HYBRID_OVERFLOW, 0)
        bt, bf = hm.layers(spec, cfg.conduit.axial(x), active, x_t, x_f, engaged)
        return Begin(x, v, p_prev, active, p_aux, force, status,
                     Split(hs, x_t, x_f, engaged, lo, hi, bt, bf, need_active))

    def classify_kw(self, ctx: Split) -> dict:
        return {"exclude": ctx.bt | ctx.bf, "split": (ctx.engaged, 0.5 * (ctx.lo + ctx.hi))}

    # ------------------------------------------------------------ Eqs. (10)-(11)
    def friction(self, ctx: Split, fr, prm, tangent, a_fric):
        """The parked particles' mean speed u_avg decelerates every particle by (f / 2D) u_avg^2
        (a particle slower than u_avg by the share u / u_avg of it)."""
        with scope("hybrid"):
            hs = ctx.hs
            n_park = jnp.sum(hs.parked)
            speed = jnp.sqrt(jnp.sum(hs.vp * hs.vp, axis=-1))
            u_avg = jnp.sum(jnp.where(hs.parked, speed, 0.0)) / jnp.maximum(n_park, 1)
            u_i = jnp.sum(fr.v * tangent, axis=-1)
            share = jnp.clip(u_i / jnp.maximum(u_avg, 1e-30), 0.0, 1.0)
            a_h = (-(prm.f / (2.0 * prm.D)) * u_avg * u_avg * share)[:, None] * tangent
            return jnp.where(ctx.engaged & (n_park > 0), a_h, a_fric)

    # ------------------------------------------------------------ (A4)-(A6)
    def solve(self, ctx: Split, fr, prm, nl, s_ax, nb_off, passes, coarse=None):
        """The PPE passes with the boundary layers' rows of Eq. (A6) while engaged (returns as
        :meth:`jslug.step.core.FullModel.solve`)."""
        cfg, spec = self.cfg, self.spec
        unknown = fr.active & ~fr.surface
        probes, strip_n = hm.strips(spec, cfg.conduit, fr.x, s_ax, unknown, ctx.x_t, ctx.x_f, cfg.H,
                                    prm.rho, prm.g, cfg.has("gravity"))
        c_rows, c_src, c_w, c_rhs, layer_n, band_n, support_n = hm.coupling_rows(
            spec, cfg.conduit, fr.x, ctx.bt, ctx.bf, probes, ctx.x_t, ctx.x_f, cfg.H, cfg.V,
            cfg.neighbors.max_neighbors)
        engaged = ctx.engaged
        # one system and one set of passes for both modes: the cut faces are unknown columns
        # (whose rows are the coupling rows) only while engaged (hm.layers leaves bt and bf
        # empty otherwise), and each solve picks its Krylov method, so the passes are traced
        # once, not once a branch of a cond
        cut = ctx.bt | ctx.bf
        (sys0, parts, pc), part = linear_system(self.linear, cfg, self.scheme.poisson(cfg, fr, nb_off, unknown & ~cut, cut),
                                                s_ax, fr.x, coarse)
        _, _, plain = self.linear.solver(cfg, prm, (sys0, parts, pc))

        def coupled(system, b, x0, rhs_norm, p_known, drop_worse_guess):
            scale = jnp.sum(jnp.where(sys0.unknown, sys0.diag, 0.0)) / jnp.maximum(jnp.sum(sys0.unknown), 1)
            cpl = pressure.CouplingRows(c_rows, c_src, c_w, c_rhs, scale)
            return pressure.solve_coupled(system, pressure.coupling_in_unknowns(system, cpl, p_known), b, x0,
                                          prm.cg_tol, cfg.pressure.max_cg_iter, precond=pick(pc, system),
                                          rhs_norm=rhs_norm, method=spec.krylov,
                                          drop_worse_guess=drop_worse_guess)

        def solve(system, b, x0, rhs_norm=None, p_known=None, drop_worse_guess=False):
            return jax.lax.cond(engaged, lambda: coupled(system, b, x0, rhs_norm, p_known, drop_worse_guess),
                                lambda: plain(system, b, x0, rhs_norm, p_known, drop_worse_guess))

        over_b = ((layer_n > spec.b_capacity) | (strip_n > spec.strip_capacity) | (band_n > spec.band_capacity))
        # a probe support wider than a neighbour list: grow the lists (as for a particle's)
        nl = nl._replace(overflow=nl.overflow | jnp.where(engaged & (support_n > cfg.neighbors.max_neighbors),
                                                           Status.NEIGHBORS, 0).astype(jnp.int32),
                         needed=nl.needed._replace(neighbors=jnp.maximum(nl.needed.neighbors,
                                                                         jnp.where(engaged, support_n, 0).astype(jnp.int32))))
        status = jnp.where(engaged & over_b, Status.HYBRID_OVERFLOW, 0)
        sol = passes((sys0, parts, solve))
        return sol, nl, status, ctx._replace(counts=(layer_n, strip_n, band_n)), part

    def frozen(self, ctx: Split):
        # a cut face is not a surface: its one-sided support would shift it into the gap
        return ctx.bt | ctx.bf

    # ------------------------------------------------------------ (A7)-(A9)
    @scoped("hybrid")
    def _advance_parked(self, ctx: Split, fr, x_new, v_new, p, s_ax, prm):
        """(A7)-(A9) and Eq. (8) for the parked particles (and, with ``cut_faces = 'block'``,
        for the boundary layers); output pressure; volume bookkeeping. Returns
        (HybridState, x_new, v_new)."""
        cfg, spec, hs, dt = self.cfg, self.spec, ctx.hs, fr.dt
        bt, bf, engaged = ctx.bt, ctx.bf, ctx.engaged
        axis = jnp.asarray(cfg.conduit.axis, x_new.dtype)
        y_new = hm.transverse(cfg.conduit, x_new)
        u_new = jnp.sum(v_new * axis, axis=-1)
        eta_t, zeta_t, ok_t = hm.layer_fit(y_new, u_new, bt, spec.velocity_fit)
        eta_f, zeta_f, ok_f = hm.layer_fit(y_new, u_new, bf, spec.velocity_fit)
        both = ok_t & ok_f
        eta = jnp.where(both, 0.5 * (eta_t + eta_f), jnp.where(ok_t, eta_t, eta_f))
        zeta = jnp.where(both, 0.5 * (zeta_t + zeta_f), jnp.where(ok_t, zeta_t, zeta_f))
        yp = hm.transverse(cfg.conduit, hs.xp)
        vp_new = jnp.where(hs.parked[:, None], (eta * yp + zeta)[:, None] * axis, 0.0)
        xp_new = jnp.where(hs.parked[:, None], hs.xp + 0.5 * (hs.vp + vp_new) * dt, hs.xp)
        if spec.cut_faces == "block":
            # the cut faces move on with the block they bound (their 2D velocities went
            # into the fits): the parked particles beside them keep their distance, and
            # the 2D solve sees B_t and B_f as moving boundaries of the tail and front
            cut = ((bt | bf) & engaged & (ok_t | ok_f))[:, None]
            vb = (eta * y_new + zeta)[:, None] * axis
            v_new = jnp.where(cut, vb, v_new)
            x_new = jnp.where(cut, fr.x + 0.5 * (fr.v + vb) * dt, x_new)
        mean = lambda f, m: jnp.sum(jnp.where(m, f, 0.0)) / jnp.maximum(jnp.sum(m), 1)
        pt, pf = mean(p, bt), mean(p, bf)
        st, sf = mean(s_ax, bt), mean(s_ax, bf)
        sp = cfg.conduit.axial(hs.xp)
        lam_s = jnp.clip((sp - st) / jnp.where(sf > st, sf - st, 1.0), 0.0, 1.0)
        pp = jnp.where(hs.parked, pt + (pf - pt) * lam_s, 0.0)
        dvol = jnp.where(engaged & both, prm.D * dt * (mean(u_new, bf) - mean(u_new, bt)), 0.0)
        hs = hs._replace(xp=xp_new, vp=vp_new, pp=pp, x_t=ctx.x_t, x_f=ctx.x_f, engaged=engaged,
                         delta_s=jnp.where(engaged, ctx.hi - ctx.lo, 0.0), volume_error=hs.volume_error + dvol)
        return hs, x_new, v_new

    @scoped("hybrid")
    def end(self, ctx: Split, state, fr, x_new, v_new, p, prm, s_ax):
        """The parked update; returns (x_new, v_new, HybridState, status bits, non-finite parked
        value, parked (x, p, mask) for the monitors, HybridState for the records)."""
        xp_before = ctx.hs.xp
        hs, x_new, v_new = self._advance_parked(ctx, fr, x_new, v_new, p, s_ax, prm)
        bad = jnp.any(hs.parked & ~jnp.all(jnp.isfinite(hs.xp) & jnp.isfinite(hs.vp), axis=-1))
        layer_n, strip_n, band_n = ctx.counts
        counts = hm.HybridNeeded(*(jnp.asarray(c).astype(jnp.int32) for c in (ctx.need_active, layer_n, strip_n, band_n)))
        hs = hs._replace(needed=state.hyb.needed.max(counts))
        status = jnp.where(ctx.need_active > self.cfg.neighbors.capacity, Status.HYBRID_OVERFLOW, 0)
        return x_new, v_new, hs, status, bad, (xp_before, hs.pp, hs.parked), hs

    def finish(self, out: State, new: State) -> State:
        # what the buffers needed survives the freeze, so the host can size the reallocation
        return out._replace(hyb=out.hyb._replace(needed=new.hyb.needed))

    # ------------------------------------------------------------ host side: the repack
    def particles(self, state: State) -> dict:
        """The active and parked buffers merged in scene order (numpy)."""
        return hm.merge(state.hyb, state.x, state.v, state.p, state.active, state.surface, state.upstream,
                        self.spec.total)

    def carry_over(self, init, state: State, prm, old_model) -> State:
        """Merge the old buffers and repack them into these capacities, keeping the split."""
        full = old_model.particles(state)
        dtype = state.x.dtype
        fresh = init(jnp.asarray(full["x"], dtype), jnp.asarray(full["v"], dtype), jnp.asarray(full["active"]),
                     prm, jnp.asarray(full["parked"]), (state.hyb.x_t, state.hyb.x_f))
        hyb = fresh.hyb._replace(volume_error=state.hyb.volume_error, moves=state.hyb.moves)
        return fresh._replace(t=state.t, step=state.step, rebuilds=state.rebuilds, hyb=hyb)

    def carry_over_batch(self, runner, state: State, prm, old_model) -> State:
        """Each member's buffers merged and repacked into the new capacities, stacked again."""
        n = int(state.status.shape[0])
        pick = lambda tree, i: jax.tree_util.tree_map(lambda a: a[i], tree)
        each = [self.carry_over(runner.init, pick(state, i), pick(prm, i), old_model) for i in range(n)]
        return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *each)

    def restart(self, init, x, v, p, active, parked, prm, x_sep) -> State:
        """A state from stored arrays: the stored split (parked particles, separation points)
        is repacked as it was."""
        return init(x, v, active | parked, prm, parked, x_sep)

    def grow(self, state: State, grown) -> dict:
        spec, cap = self.spec, self.cfg.neighbors.capacity
        hn = state.hyb.needed
        out = {"hybrid_capacity": min(spec.total, grown(cap, int(hn.active))),
               "hybrid_b_capacity": grown(spec.b_capacity, int(hn.layer)),
               "hybrid_strip_capacity": grown(spec.strip_capacity, int(hn.strip)),
               "hybrid_band_capacity": grown(spec.band_capacity, int(hn.band))}
        if out["hybrid_capacity"] > cap:
            # mirror slots scale with the active buffer
            out["ghost_capacity"] = int(math.ceil(self.cfg.neighbors.ghost_capacity * out["hybrid_capacity"] / cap))
        return out

    def shrink(self, state: State) -> dict | None:
        """Smaller buffers once the model has engaged, or None.

        A slug that starts outside the hybrid model's straight piece (Sec. 5: in the dip)
        fills the whole active buffer until the model engages; from then on the front and
        tail need a fraction of it. Every array of the step is as long as the buffer, so
        the run is rebuilt once with room for the active particles plus 50 % (the holdup
        film keeps growing; rounded up to 256 slots, so that repeated shrinks reuse one
        compiled step) and twice the current wall images.
        """
        if not bool(state.hyb.engaged):
            return None
        spec, nspec = self.spec, self.cfg.neighbors
        n_act = int(jnp.sum(state.active))
        want = int(math.ceil((1.5 * n_act + 64) / 256.0)) * 256
        if want > 0.6 * nspec.capacity:
            return None
        n_ghost = int(jnp.sum(state.nbr.ghost_valid))
        return {"max_neighbors": nspec.max_neighbors, "column_capacity": nspec.column_capacity,
                "candidate_capacity": nspec.candidates,
                "ghost_capacity": max(16, int(math.ceil((2.0 * n_ghost + 64) / 64.0)) * 64),
                "hybrid_capacity": want, "hybrid_b_capacity": spec.b_capacity,
                "hybrid_strip_capacity": spec.strip_capacity, "hybrid_band_capacity": spec.band_capacity}
