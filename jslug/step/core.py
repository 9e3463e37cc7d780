"""One ISPH time step, Eqs. (4)-(8), composed of named stages and built once per scene.

:func:`make_step` captures the scene's structure (capacities, walls, declared
effects) and returns pure functions ``init`` and ``step``; physical scalars travel
in :class:`Params` as arrays, so another P, f, rho, theta or dt does not retrace.
Effects not declared are not traced at all: the choice of body forces, offsets and
stages runs when the step is built.

Three parts are passed in when the step is built:
- ``scheme`` (:class:`~jslug.step.stages.Scheme`): the discrete operators;
- ``linear_solver`` (:class:`~jslug.step.stages.PCG` by default): the PPE solve;
- ``model``: what takes part in the 2D solve: :class:`FullModel` (every particle) or the
  hybrid model of Appendix A (:class:`jslug.hybrid.part.HybridModel`), chosen from the
  scene's effects. The model's hooks are the only places the hybrid reduction enters.

Failure is data: ``State.status`` carries :class:`jslug.status.Status` bits and
``State.fault`` the first fault's (step, particle, code). A step that raises a bit
returns the previous state unchanged (with the bit set), so the last good state is
kept and the host can diagnose or reallocate.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import geometry, neighbors, operators
from ..effects import registry as effect_registry
from ..effects import scope
from . import stages
from .stages import PCG, Frame, scheme_for
from .pairs import turned_weights
from .surface import classify
from .types import CoarseCache, Params, State, StepConfig, StepInfo

TRACES = {"step": 0}
STAGE_PREFIX = "jslug.stage."


def stage(name: str):
    """Context manager: the operations traced inside belong to the step's stage ``name``
    (a JAX name scope ``jslug.stage.<name>``, seen in a profiler's op names)."""
    return jax.named_scope(STAGE_PREFIX + name)


class Begin(NamedTuple):
    """The particles a step works on, after the model's start-of-step hook."""

    x: jax.Array
    v: jax.Array
    p_prev: jax.Array
    active: jax.Array
    p_aux: object
    force_rebuild: jax.Array   # bool: slots were reassigned, rebuild the neighbour list
    status: jax.Array          # int32 bits raised so far
    ctx: object                # the model's data for its later hooks (None: full model)


def coarse_cache(cfg, linear_solver, n: int, dtype, scheme=None):
    """The preconditioner cache of a fresh state (built at its first step), or None where every
    step builds its whole preconditioner (``cfg.pressure.coarse_refresh`` = 1, neither a coarse
    space nor the compatible increment's diagonal to keep, or a linear-solver part without
    :meth:`PCG.coarse_placeholder`). ``scheme``: the step's :class:`Scheme` (its name decides
    whether the increment's parts are kept; default: the one ``cfg`` names)."""
    k = cfg.pressure.coarse_refresh
    make = getattr(linear_solver, "coarse_placeholder", None)
    name = cfg.pressure.scheme if scheme is None else scheme.name
    part = make(cfg, n, dtype, name) if (k > 1 and make is not None) else None
    if part is None or all(leaf is None for leaf in part):
        return None
    return CoarseCache(jnp.int32(k), part)


def warm_starts(cfg, p0):
    """(C, N) the correction passes' first warm starts (None without passes)."""
    c = cfg.pressure.pressure_corrections
    return jnp.broadcast_to(p0, (c,) + p0.shape) if c else None


def linear_system(linear_solver, cfg, op, s_ax, x, coarse):
    """(system, coarse part) from the linear-solver part: ``coarse`` None builds the system as
    it always has (part None), else the cached part and whether to build it anew."""
    if coarse is None:
        return linear_solver.system(cfg, op, s_ax, x), None
    return linear_solver.system(cfg, op, s_ax, x, coarse)


class FullModel:
    """Every particle takes part in the 2D solve: the hooks of the hybrid model, left empty."""

    def __init__(self, cfg: StepConfig, scheme, linear_solver):
        self.cfg, self.scheme, self.linear = cfg, scheme, linear_solver

    def init(self, x, v, active, prm: Params) -> State:
        cfg = self.cfg
        x = jnp.where(active[:, None], x, 0.0)
        v = jnp.where(active[:, None], v, 0.0)
        z = jnp.int32(0)
        nl = neighbors.build(cfg.neighbors, x, active)
        pd = self.scheme.pair_data(cfg, nl, x)
        surface, upstream, p_known, _, _ = classify(cfg, pd, x, active, prm.P, nl=nl)
        return State(x, v, p_known, active, surface, upstream, jnp.zeros((), x.dtype), z, nl, nl.overflow,
                     jnp.full((3,), -1, jnp.int32), z, None, warm_starts(cfg, p_known),
                     coarse_cache(cfg, self.linear, x.shape[0], x.dtype, self.scheme))

    def begin(self, state: State, prm) -> Begin:
        return Begin(state.x, state.v, state.p, state.active, state.p_aux, jnp.array(False), jnp.int32(0), None)

    def classify_kw(self, ctx) -> dict:
        return {}

    def friction(self, ctx, fr, prm, tangent, a_fric):
        return a_fric

    def solve(self, ctx, fr, prm, nl, s_ax, nb_off, passes, coarse=None):
        """(PressureSolution, neighbour list, status bits, ctx, coarse part) of the step's PPE
        passes; ``coarse``: (the cached coarse part, refresh) or None (:meth:`PCG.system`)."""
        with jax.named_scope("system"):
            op = self.scheme.poisson(self.cfg, fr, nb_off, fr.active & ~fr.surface, None)
        system, part = linear_system(self.linear, self.cfg, op, s_ax, fr.x, coarse)
        return passes(self.linear.solver(self.cfg, prm, system)), nl, jnp.int32(0), ctx, part

    def frozen(self, ctx):
        return None

    def end(self, ctx, state, fr, x_new, v_new, p, prm, s_ax):
        """(x_new, v_new, model state, status bits, non-finite outside the buffer, monitor extras,
        model state for records)."""
        return x_new, v_new, None, jnp.int32(0), jnp.array(False), None, None

    def finish(self, out: State, new: State) -> State:
        return out

    # ---------------------------------------------------------------- host side, between chunks
    def particles(self, state: State) -> dict:
        """Particle arrays in scene order (numpy): x, v, p, surface, upstream, active, parked."""
        import numpy as np
        return {"x": np.asarray(state.x), "v": np.asarray(state.v), "p": np.asarray(state.p),
                "surface": np.asarray(state.surface), "upstream": np.asarray(state.upstream),
                "active": np.asarray(state.active), "parked": np.zeros(state.active.shape, bool)}

    def carry_over(self, init, state: State, prm, old_model) -> State:
        """A state of these capacities (``init`` is this model's jitted init) from a running one."""
        fresh = init(state.x, state.v, state.active, prm)
        return fresh._replace(p=state.p, p_aux=state.p_aux, t=state.t, step=state.step, rebuilds=state.rebuilds)

    def carry_over_batch(self, runner, state: State, prm, old_model) -> State:
        """:meth:`carry_over` for the stacked members of a sweep (``runner``: a driver.Runner)."""
        fresh = runner.batched("init_each")(state.x, state.v, state.active, prm)
        return fresh._replace(p=state.p, p_aux=state.p_aux, t=state.t, step=state.step, rebuilds=state.rebuilds)

    def restart(self, init, x, v, p, active, parked, prm, x_sep) -> State:
        """A state from stored particle arrays (scene order; ``parked`` and ``x_sep``, the stored
        separation points, matter to the hybrid model): the pressure is the stored one and the
        correction passes start from it."""
        st = init(x, v, active, prm)
        st = st._replace(p=jnp.where(st.active, p, st.p))
        if st.p_aux is not None:
            st = st._replace(p_aux=jnp.broadcast_to(st.p, st.p_aux.shape))
        return st

    def grow(self, state: State, grown) -> dict:
        """Capacities of the model's own buffers after an overflow (``grown(old, need)`` sizes one)."""
        return {}

    def shrink(self, state: State) -> dict | None:
        """Smaller capacities the model can run on from here, or None."""
        return None


def make_step(cfg: StepConfig, *, scheme=None, linear_solver=None, model=None):
    """Build ``init(x, v, active, prm) -> State`` and ``step(state, prm, t_stop) -> (State, StepInfo)``.

    ``t_stop`` (s) limits an adaptive step so that output times are hit exactly;
    a fixed-dt step ignores it. With the hybrid model, ``init`` takes the scene's
    particles (``cfg.hybrid.total`` of them) and splits them into the active and
    parked buffers itself (``init(x, v, active, prm, inner, x_sep)`` repacks a split).

    Args:
        scheme: the discrete operators (default: the one ``cfg.pressure.scheme`` names,
            :data:`jslug.step.stages.SCHEMES`).
        linear_solver: the PPE solve (default :class:`jslug.step.stages.PCG`).
        model: the part that decides what the 2D solve holds (default: from the effects).
    """
    linear_solver = PCG() if linear_solver is None else linear_solver
    scheme = scheme_for(cfg) if scheme is None else scheme
    if model is None:
        model = default_model(cfg, scheme, linear_solver)
    forces = effect_registry.body_forces(cfg)
    after_correction = effect_registry.hooks(cfg, "after_correction")
    recorders = effect_registry.hooks(cfg, "record")

    def step(state: State, prm: Params, t_stop=None):
        TRACES["step"] += 1  # runs only while tracing: counts compilations in tests
        with geometry.located_once():
            return _step(state, prm, t_stop)

    def _step(state: State, prm: Params, t_stop=None):
        with stage("begin"):
            b = model.begin(state, prm)                                    # (A1) with the hybrid model
        with stage("neighbours"):
            nl, rebuilt = stages.neighbours(cfg, state.nbr, b.x, b.active, b.force_rebuild)
        with stage("pair_data"):
            pd = scheme.pair_data(cfg, nl, b.x)                            # kernel data, Gamma (9)
            coef = scheme.laplacian(cfg, pd)
        with stage("classify"):
            surface, upstream, p_known, lam, normal, extra = classify(     # free surface, P at the tail
                cfg, pd, b.x, b.active, prm.P, return_extra=True, nl=nl, coef=coef, **model.classify_kw(b.ctx))
        with stage("time_step"):
            dt, dt_status = stages.time_step(cfg, prm, b.v, state.t, t_stop)
            pd = turned_weights(cfg, nl, b.x, pd, b.v, dt)                 # curved walls (compatible)
        fr = Frame(b.x, b.v, b.active, nl, pd, coef, surface, upstream, p_known, lam, normal, extra, dt, b.ctx)
        with stage("auxiliary_velocity"):
            v_star = stages.auxiliary_velocity(cfg, forces, fr, prm, model)   # (4) with the body forces
        with stage("pressure_source"):
            source, nb_off = stages.pressure_source(cfg, scheme, fr, v_star, prm)
            s_ax = cfg.conduit.axial(b.x)
            corr = stages.correction_terms(cfg, fr)
        warm = [b.p_aux[k] for k in range(cfg.pressure.pressure_corrections)] + [b.p_prev]
        with stage("solve"):                                               # (5) and its correction passes
            sol, nl, solve_status, ctx, cache = solve_stage(
                cfg, model, state.coarse, b, fr, prm, nl, s_ax, nb_off,
                lambda solver: scheme.passes(cfg, scheme, fr, source, nb_off, corr, warm, solver, prm))
        with stage("correct"):
            x_new, v_new = stages.correct(cfg, scheme, fr, v_star, sol, nb_off, prm)   # (6)-(8)
        rec = {"shift_limited": jnp.int32(0), "monitor_p": jnp.zeros((0,), b.x.dtype),
               "inner_u": jnp.zeros((), b.x.dtype)}
        for name, post in after_correction:                                # shifting
            with scope(name):
                x_new, v_new, r = post(cfg, scheme, fr, x_new, v_new, prm, model.frozen(ctx))
            rec.update(r)
        with stage("walls"):
            x_new, v_new, collisions = stages.walls(cfg, x_new, v_new, b.active)
        with stage("end"):
            x_new, v_new, hs, end_status, bad_outside, parked, hs_rec = model.end(
                ctx, state, fr, x_new, v_new, sol.p, prm, s_ax)
        for name, record in recorders:                                     # Eq. (14)
            with scope(name):
                rec.update(record(cfg, fr, sol.p, v_new, parked, hs_rec, prm))
        with stage("check"):
            cfl = dt * operators.safe_sqrt(jnp.max(jnp.sum(v_new * v_new, axis=-1))) / cfg.h
            status, fault = stages.check(cfg, state, nl, x_new, v_new, sol.p, b.active,
                                         stages.pressure_failed(sol, prm), cfl,
                                         b.status | dt_status | solve_status | end_status, bad_outside)
            new = State(x_new, v_new, sol.p, b.active, surface, upstream, state.t + dt, state.step + 1, nl,
                        status, fault, state.rebuilds + rebuilt.astype(jnp.int32), hs, sol.p_aux, cache)
            out = model.finish(stages.commit(state, new, status, fault), new)
        return out, StepInfo(out.t, dt, sol.iters, sol.residual, cfl, rebuilt, rec["shift_limited"], collisions,
                             rec["monitor_p"], rec["inner_u"])

    return model.init, step


def solve_stage(cfg, model, cache, b: Begin, fr, prm, nl, s_ax, nb_off, passes):
    """The model's PPE passes with the state's preconditioner cache ``cache`` (None: none):
    (PressureSolution, neighbour list, status bits, ctx, the next cache). The coarse part is
    built anew every ``coarse_refresh`` steps and when slots moved (``b.force_rebuild``), for
    all of a sweep's members at once; a model written to the earlier hooks (``solve`` without
    ``coarse``, four results) is called as before where the state has no cache."""
    if cache is None:
        sol, nl, status, ctx = model.solve(b.ctx, fr, prm, nl, s_ax, nb_off, passes)[:4]
        return sol, nl, status, ctx, None
    refresh = stages.shared_across_members(b.force_rebuild | (cache.age + 1 >= cfg.pressure.coarse_refresh))
    sol, nl, status, ctx, part = model.solve(b.ctx, fr, prm, nl, s_ax, nb_off, passes, coarse=(cache.part, refresh))
    return sol, nl, status, ctx, CoarseCache(jnp.where(refresh, 0, cache.age + 1).astype(jnp.int32), part)


def default_model(cfg: StepConfig, scheme=None, linear_solver=None):
    """The model the scene's effects call for: the hybrid one with 'hybrid', else the full one."""
    linear_solver = PCG() if linear_solver is None else linear_solver
    scheme = scheme_for(cfg) if scheme is None else scheme
    if cfg.hybrid is not None and not cfg.has("hybrid"):
        raise ValueError("StepConfig.hybrid is set but 'hybrid' is not among the effects")
    if cfg.has("hybrid"):
        if cfg.hybrid is None:
            raise ValueError("the 'hybrid' effect needs StepConfig.hybrid (build the config with Scene.build)")
        from ..hybrid.part import HybridModel
        return HybridModel(cfg, scheme, linear_solver)
    return FullModel(cfg, scheme, linear_solver)
