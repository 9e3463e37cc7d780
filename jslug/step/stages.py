"""The named stages of one ISPH step (Eqs. 4-8), each a pure function of a small context.

:class:`Frame` holds what the stages after the classification share: positions,
velocities, the neighbour list, pair data, Laplacian coefficients, Dirichlet rows
and values, and dt. The discrete operators come from a :class:`Scheme`, the PPE
solve from a linear solver part (:class:`PCG` by default): both are chosen when the
step is built, so another scheme or preconditioner plugs in without a branch here.
"""
from __future__ import annotations

import contextlib
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from .. import boundaries, neighbors, operators, pressure
from ..effects import registry as effect_registry
from ..effects import scope
from ..shifting import carried_velocity, shift_displacement
from ..status import Status
from .pairs import PairData, compatible_pair_data, ghost_offsets, near_free_surface, pair_data, with_ghosts
from .surface import surface_depth


class Scheme(NamedTuple):
    """The discretisation of a step: pair data and the operators of the projection.

    pair_data(cfg, nl, x) -> PairData;  laplacian(cfg, pd) -> (N, K) compact Laplacian
    coefficients c_ij (the classification guard, the preconditioner, and the paper's PPE);
    divergence(cfg, pd, v_i, v_all) -> (N,);  gradient(cfg, pd, f_i, f_all, offset) -> (N, 2);
    vector_gradient(cfg, pd, v_i, v_all) -> (N, 2, 2);
    poisson(cfg, fr, nb_off, rows, cols) -> (system, rhs parts) of Eq. (5) on the rows
    (``cols``: extra unknown columns, the hybrid model's cut faces, or None);
    pressure_gradient(cfg, fr, sol, nb_off) -> (N, 2), the gradient of Eqs. (6)-(7);
    passes(cfg, scheme, fr, source, nb_off, corr, warm, solver, prm) -> PressureSolution:
    Eq. (5) with its correction passes (:func:`pressure_passes`, :func:`compatible_passes`).
    """

    name: str
    pair_data: Callable
    laplacian: Callable
    divergence: Callable
    gradient: Callable
    vector_gradient: Callable
    poisson: Callable
    pressure_gradient: Callable
    passes: Callable


_MEMBERS_AXIS: list = []   # the vmap axis name of a sweep's members while its step is traced


@contextlib.contextmanager
def members_axis(name: str):
    """While tracing inside, the step runs under ``jax.vmap(..., axis_name=name)`` (a sweep):
    :func:`shared_across_members` then makes a step's choices the members' common one."""
    _MEMBERS_AXIS.append(name)
    try:
        yield
    finally:
        _MEMBERS_AXIS.pop()


def shared_across_members(flag):
    """``flag`` (bool), or inside :func:`members_axis` true for every member where it is true for
    any: an unbatched predicate, so that a ``lax.cond`` on it runs one branch (a batched one
    is a select, which runs both)."""
    if not _MEMBERS_AXIS:
        return flag
    return jax.lax.pmax(flag.astype(jnp.int32), _MEMBERS_AXIS[-1]) > 0


class PCG:
    """The default PPE solve: Jacobi plus axial coarse-space preconditioned CG (jslug.pressure).

    A compatible scheme's increment is preconditioned on its own operator D D^T + eps L_c
    (:func:`jslug.pressure.compatible_preconditioners`: its diagonal and its Galerkin coarse
    matrix), the lift on the compact Laplacian. ``matched=False`` preconditions both on the
    compact Laplacian, the earlier default (the same solution to the tolerance, 1.04-2.2 times
    the iterations per step in benchmarks/preconditioner.py; kept for its before and after).
    """

    def __init__(self, matched: bool = True):
        self.matched = matched

    def system(self, cfg, op, s, x, coarse=None):
        """(operator, right-hand-side parts, preconditioner) of one step's Poisson rows; ``op`` is
        the scheme's (system, rhs parts) (:attr:`Scheme.poisson`), ``s`` the axial coordinate,
        ``x`` the positions (for the across coordinate of a plane coarse space).

        ``coarse``: None builds the whole preconditioner now. Otherwise (the part an earlier
        step built, refresh): a step with ``refresh`` builds it anew, the others take the
        earlier one (``cfg.pressure.coarse_refresh``): its coarse space, coarse inverses and
        the increment's diagonal, cut to this step's unknown rows, with this step's compact
        diagonal; the return is then ((operator, parts, preconditioner), this step's part)."""
        sys0, parts = op
        pcfg = cfg.pressure
        compatible = isinstance(sys0, pressure.CompatibleSystem)
        increment = compatible and self.matched
        with jax.named_scope("preconditioner"):
            sys_c = jax.lax.stop_gradient(sys0)   # a preconditioner only steers the solve
            unknown = sys_c.unknown
            minv_c = pressure.jacobi(sys_c.compact if compatible else sys_c)
            if pcfg.coarse_across > 1:
                s = jnp.stack([s, cfg.conduit.across(x)], axis=-1)
            with_coarse = pcfg.coarse_nodes > 1

            def build():
                return (pressure.coarse_part(sys_c, jax.lax.stop_gradient(s), pcfg.coarse_nodes, 4.0 * cfg.H,
                                             pcfg.coarse_across, increment) if with_coarse else None,
                        pressure.compatible_diagonal(sys_c) if increment else None)

            if coarse is None:
                part = build()
            else:
                kept = coarse[0]
                want = jax.eval_shape(lambda: self.coarse_placeholder(cfg, unknown.shape[0], minv_c.dtype,
                                                                      "compatible" if compatible else "paper"))
                if _shapes(kept) != _shapes(want):
                    raise ValueError(
                        "the state's preconditioner cache (State.coarse) was made for another scheme or coarse "
                        f"space than this step's ({'compatible' if compatible else 'paper'} scheme, "
                        f"coarse_nodes = {pcfg.coarse_nodes} x {pcfg.coarse_across}): make the state with this "
                        "step's init, or set solver.coarse_refresh = 1")
                part = jax.lax.cond(coarse[1], build, lambda: kept)
            crs, dg = part
            minv = pressure.jacobi_of(dg, unknown) if increment else minv_c
            cut = None if coarse is None else unknown
            pc_c = pressure.two_level(minv_c, crs, 0, cut) if with_coarse else pressure.jacobi_only(minv_c)
            if not increment:
                pc = (pc_c, pc_c)
            else:
                pc = (pc_c, pressure.two_level(minv, crs, 1, cut) if with_coarse else pressure.jacobi_only(minv))
        return (sys0, parts, pc) if coarse is None else ((sys0, parts, pc), part)

    def coarse_placeholder(self, cfg, n: int, dtype, scheme: str | None = None):
        """The part :meth:`system` returns for ``n`` rows, as zeros (a state's cache before its
        first step builds it); ``scheme``: the name of the step's scheme (default ``cfg``'s)."""
        pcfg = cfg.pressure
        increment = (pcfg.scheme if scheme is None else scheme) == "compatible" and self.matched
        crs = (pressure.coarse_placeholder(n, pcfg.coarse_nodes, pcfg.coarse_across, increment, dtype)
               if pcfg.coarse_nodes > 1 else None)
        return crs, (jnp.zeros((n,), dtype) if increment else None)

    def solver(self, cfg, prm, system):
        """(system, rhs parts, solve) with solve(system, rhs, x0, rhs_norm=None, p_known=None,
        drop_worse_guess=False) -> (x, iterations (int32), relative residual): PCG with this step's
        preconditioner on ``system`` (the scheme's system or the compact one inside it);
        ``drop_worse_guess``: a warm start whose residual exceeds ||rhs|| is replaced by zero."""
        sys0, parts, pc = system

        def solve(system_, b, x0, rhs_norm=None, p_known=None, drop_worse_guess=False):
            return pressure.solve(system_, b, x0, prm.cg_tol, cfg.pressure.max_cg_iter, precond=pick(pc, system_),
                                  rhs_norm=rhs_norm, drop_worse_guess=drop_worse_guess)
        return sys0, parts, solve


def _shapes(tree):
    """(structure, the leaves' shapes and dtypes) of a pytree."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, [(tuple(a.shape), str(a.dtype)) for a in leaves]


def pick(pc, system):
    """The preconditioner of ``system`` from a :meth:`PCG.system` pair (compact, increment)."""
    return pc[1] if isinstance(system, pressure.CompatibleSystem) else pc[0]


class Frame(NamedTuple):
    """What the stages after the classification share (one step)."""

    x: jax.Array          # (N, 2) positions, m
    v: jax.Array          # (N, 2) velocities v^n, m/s
    active: jax.Array     # (N,) bool
    nl: neighbors.NeighborList
    pd: PairData
    coef: jax.Array       # (N, K) Laplacian coefficients
    surface: jax.Array    # (N,) Dirichlet rows
    upstream: jax.Array   # (N,) rows at the driving pressure
    p_known: jax.Array    # (N,) Dirichlet values, Pa
    lam: jax.Array        # (N,) Marrone's smallest eigenvalue of Gamma
    normal: jax.Array     # (N, 2) surface normal
    extra: jax.Array      # (N,) guarded rows (a layer or more inside)
    dt: jax.Array         # s
    ctx: object = None    # the model's data of this step (the hybrid model's split; None: full model)


class PressureSolution(NamedTuple):
    p: jax.Array          # (N,) pressure, Pa
    p_aux: object         # (C, N) the passes' pressures (next step's warm starts) or None
    iters: jax.Array      # CG iterations of all passes
    residual: jax.Array   # relative residual of the last pass
    failed: jax.Array     # bool: a pass did not converge
    x: object = None      # (N,) the last solve's unknowns: p, or the compatible scheme's increment
    cut: object = None    # (N,) bool the hybrid model's cut faces (compatible scheme), or None


# ---------------------------------------------------------------- 0. neighbours, dt

def neighbours(cfg, nl_prev, x, active, force):
    """The neighbour list, rebuilt only when the Verlet skin is used up (or ``force``); a
    two-level list is compacted to the kernel support every step."""
    spec = cfg.neighbors
    rebuild = neighbors.needs_rebuild(spec, nl_prev, x, active) | force
    return neighbors.rebuilt_if(spec, rebuild, nl_prev, x, active), rebuild


# the last steps before an output that share its remaining time evenly
LANDING_STEPS = 8


def time_step(cfg, prm, v, t, t_stop):
    """(dt, status bits): the fixed dt, or the CFL step of an adaptive run, landing on t_stop.

    Within LANDING_STEPS CFL steps of ``t_stop`` the time left is split evenly over the steps
    it needs (as many as clipping the last one would take, at a steady CFL step), so the last
    step is at least 7/8 of the one before, not a sliver. A sliver would spike the pressure:
    the divergence the step before left behind (its wall collisions, its move to the new
    configuration), sized by that step's length, is removed by a pressure of size 1/dt, and
    the output written after the sliver would show it (up to 600 bar on a 5 bar drive at the
    Bozkus elbow).
    """
    if not cfg.time.adaptive_dt:
        return prm.dt, jnp.int32(0)
    vmax = operators.safe_sqrt(jnp.max(jnp.sum(v * v, axis=-1)))  # zero at rest
    dt = jnp.minimum(prm.dt, cfg.time.cfl_target * cfg.h / jnp.maximum(vmax, 1e-12))
    status = jnp.where(dt < cfg.time.dt_floor * prm.dt, Status.DT_COLLAPSED, 0)
    if t_stop is not None:
        left = jnp.maximum(t_stop - t, 0.0)
        # t_stop - t carries the round-off of t_stop: above a whole number of steps by that
        # much is not a step more (the split then exceeds the CFL step by the round-off)
        slack = 8.0 * jnp.finfo(jnp.result_type(left)).eps * jnp.abs(t_stop)
        steps = jnp.ceil(jnp.maximum(left - slack, 0.0) / dt)
        dt = jnp.where(steps <= LANDING_STEPS, left / jnp.maximum(steps, 1.0), dt)
    return dt, status


# ---------------------------------------------------------------- 2. Eq. (4)

def auxiliary_velocity(cfg, forces, fr: Frame, prm, model):
    """Eq. (4): v* = v^n + (sum of body forces) dt on the active particles.

    ``forces``: ((name, force), ...) of the declared effects (:func:`jslug.effects.registry.body_forces`),
    each traced under its effect's name scope.
    """
    acc = jnp.zeros_like(fr.v)
    for name, force in forces:
        with scope(name):
            acc = acc + force(cfg, fr, prm, model)
    return jnp.where(fr.active[:, None], fr.v + acc * fr.dt, 0.0)


# ---------------------------------------------------------------- 3. Eq. (5)

def pressure_source(cfg, scheme: Scheme, fr: Frame, v_star, prm):
    """Right-hand side of Eq. (5), -rho/dt div v* (N,), Pa/m^2, and the ghosts' pressure offsets (N, K).

    Ghosts mirror v* minus gravity: its normal part is carried by the pressure offset of the
    Neumann condition. With ``density_relaxation`` (Shao & Lo 2003) a particle with a full
    support whose kernel sum drifts from the lattice value is pushed back, so volume errors
    do not accumulate over thousands of steps.
    """
    spec, nl, x, dt = cfg.neighbors, fr.nl, fr.x, fr.dt
    unmirrored = None
    for name, part in effect_registry.hooks(cfg, "image_velocity"):
        with scope(name):
            u = part(cfg, fr, prm)
        unmirrored = u if unmirrored is None else unmirrored + u
    if unmirrored is None:
        vg = neighbors.mirror_velocities(spec, nl, fr.pd.ghosts, v_star)
    else:
        vg = neighbors.mirror_velocities(spec, nl, fr.pd.ghosts, v_star - unmirrored) + unmirrored
    div = scheme.divergence(cfg, fr.pd, v_star, jnp.concatenate([v_star, vg]))
    if cfg.pressure.end_of_step:
        # D v^{n+1} = dt tr(grad v grad v) on the start configuration is D v^{n+1} = 0 on the
        # end one, to first order in dt (d/dt div v = div(dv/dt) - tr(grad v grad v) along
        # the particles); grad v of v^n, its images mirrored at the start
        vgn = neighbors.mirror_velocities(spec, nl, fr.pd.ghosts, fr.v)
        gv = scheme.vector_gradient(cfg, fr.pd, fr.v, jnp.concatenate([fr.v, vgn]))
        div = div - dt * jnp.einsum("nab,nba->n", gv, gv)
    nb_off = ghost_offsets(cfg, nl, x, fr.pd, prm, fr.v)
    source = -(prm.rho / dt) * div
    if cfg.pressure.density_relaxation:
        sigma = operators.kernel_sum(fr.pd.pairs, cfg.V, cfg.H)
        deep = (fr.active & ~fr.surface) & ~near_free_surface(fr.pd, fr.surface)
        source = source + jnp.where(deep, cfg.pressure.density_relaxation * prm.rho * (sigma - cfg.pressure.sigma_ref)
                                    / (cfg.pressure.sigma_ref * dt * dt), 0.0)
    return source, nb_off


class Corrections(NamedTuple):
    """What the correction passes of Eq. (5) need besides the pressure: surface depth, first-order defect."""

    depth: jax.Array      # (N,) depth of each surface particle below the outermost layer, m
    m_i: jax.Array        # (N, 2) first-order moment of the Laplacian, sum_j c_ij (x_j - x_i)


def correction_terms(cfg, fr: Frame):
    """:class:`Corrections` of the step (None without correction passes)."""
    if not cfg.pressure.pressure_corrections:
        return None
    return Corrections(surface_depth(fr.pd, fr.x, fr.surface, fr.normal),
                       jnp.einsum("nk,nka->na", fr.coef, -fr.pd.pairs.dx))


def _correct_with(cfg, scheme: Scheme, fr: Frame, nb_off, corr, source, p_):
    """Right-hand side and Dirichlet values corrected with the gradient of ``p_``."""
    n = cfg.neighbors.capacity
    g = scheme.gradient(cfg, fr.pd, p_, with_ghosts(p_, fr.nl, n), nb_off)
    # on the upstream surface only: the tail face is Rayleigh-Taylor unstable under the
    # drive and needs it; on the (stable) front, a particle ahead of the face would make
    # its neighbours "deeper", raise their pressure and push itself further out. The
    # guarded rows lie a layer or more deep: they take the value at their depth everywhere.
    pk = jnp.where(fr.upstream | fr.extra, fr.p_known - corr.depth * jnp.sum(g * fr.normal, axis=-1), fr.p_known)
    return source - jnp.sum(corr.m_i * g, axis=-1), pk


def pressure_passes(cfg, scheme: Scheme, fr: Frame, source, nb_off, corr, warm, solver, prm) -> PressureSolution:
    """Eq. (5) and ``cfg.pressure.pressure_corrections`` correction passes with one operator.

    Each pass evaluates the free-surface Dirichlet value at each upstream surface particle's
    depth, p = P - delta (grad p . n), and moves the Laplacian's first-order defect
    m_i . grad p to the right-hand side (``corr``, :func:`correction_terms`). ``warm`` holds
    one start per solve: each solve starts from its own result of the previous step (a pass
    moves the pressure far from the previous solve's, but little from the same pass one
    step earlier). ``solver``: (system, rhs parts, solve) of the linear-solver part.
    """
    sys0, parts, solve = solver

    def one(src, pk, guess):
        return solve(sys0, pressure.rhs(sys0, parts, pk, src), guess, None, pk)

    p_, seen, iters, cap, res, _ = _pass_loop(cfg, scheme, fr, nb_off, corr, source, source, warm, one)
    return PressureSolution(p_, seen, iters, res, cap)


def _pass_loop(cfg, scheme, fr, nb_off, corr, base, first, warm, one):
    """The first solve (source ``first``) and the correction passes (each from ``base`` and the
    previous pass's pressure): (p, the passes' pressures, iterations, iteration cap hit,
    last residual, last Dirichlet values).

    The passes are one ``lax.scan`` over the C + 1 solves, so the solve is compiled once
    whatever C (each copy of a Krylov loop costs seconds of compile time); the correction
    after the last solve is skipped by a ``lax.cond``, not computed and dropped."""
    c, cap_at = cfg.pressure.pressure_corrections, cfg.pressure.max_cg_iter
    if c == 0:
        p_, iters, res = one(first, fr.p_known, warm[0])
        return p_, None, iters, iters >= cap_at, res, fr.p_known

    def one_pass(carry, xs):
        src, pk, iters, cap = carry
        k, guess = xs
        p_, it_k, res = one(src, pk, guess)
        src, pk = jax.lax.cond(k < c, lambda: _correct_with(cfg, scheme, fr, nb_off, corr, base, p_),
                               lambda: (src, pk))
        return (src, pk, iters + it_k, cap | (it_k >= cap_at)), (p_, res)

    start = (first, fr.p_known, jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    (_, pk, iters, cap), (ps, res) = jax.lax.scan(one_pass, start, (jnp.arange(c + 1), jnp.stack(warm[:c + 1])))
    return ps[c], ps[:c], iters, cap, res[c], pk


def compatible_passes(cfg, scheme: Scheme, fr: Frame, source, nb_off, corr, warm, solver, prm) -> PressureSolution:
    """The compatible scheme's PPE: the lift, then the increment (:class:`jslug.pressure.CompatibleSystem`).

    The lift solves the compact Laplacian with the Dirichlet values and wall offsets and no
    source, with the correction passes of :func:`pressure_passes` (each pass evaluates the
    upstream Dirichlet values at depth and removes the Laplacian's first-order defect, both
    with the previous lift's gradient): it depends on the positions alone, not on v*, so
    v* -> v stays the compatible projection. The increment then makes the velocity
    divergence-free with D D^T + eps L_c.
    """
    sys0, parts, solve = solver
    compact = sys0.compact
    zero = src0 = jnp.zeros_like(source)
    if cfg.has("gravity"):
        # the hydrostatic gradient rho g is known: its first-order defect starts the passes,
        # so the lift holds a hydrostatic field exactly whatever the number of passes
        m_i = corr.m_i if corr is not None else jnp.einsum("nk,nka->na", fr.coef, -fr.pd.pairs.dx)
        src0 = -jnp.sum(m_i * (prm.rho * prm.g), axis=-1)

    # a warm start worse than none is dropped (by the solver, with its own operator: the
    # hybrid model's coupled one has other rows at the cut faces): the lift's later passes and
    # the increment have right-hand sides that can vanish (a steady state), against which the
    # previous step's values are noise no relative tolerance can reach
    def lift_pass(src, pk, guess):
        b = pressure.rhs(compact, parts, pk, src)
        return solve(compact, b, guess, None, pk, drop_worse_guess=True)

    with jax.named_scope("lift"):
        lift, seen, iters, cap, _, pk = _pass_loop(cfg, scheme, fr, nb_off, corr, zero, src0, warm, lift_pass)
    with jax.named_scope("increment"):
        sys_ = pressure.with_lift(sys0, lift)
        b, ref = pressure.compatible_rhs(sys_, pk, source, with_norm=True)
        dp, it_k, res = solve(sys_, b, pressure.unknowns_of(sys_, warm[-1], pk), ref, pk, drop_worse_guess=True)
    cap = cap | (it_k >= cfg.pressure.max_cg_iter)
    return PressureSolution(pressure.pressure_of(sys_, dp, pk), seen, iters + it_k, res, cap, dp, sys_.cut)


def pressure_failed(sol: PressureSolution, prm):
    """The PPE did not converge: residual 10x the tolerance, or the iteration cap hit above it."""
    return (sol.residual > prm.cg_tol * 10.0) | (sol.failed & (sol.residual > prm.cg_tol))


# ---------------------------------------------------------------- 4.-6. Eqs. (6)-(8)

def correct(cfg, scheme: Scheme, fr: Frame, v_star, sol: PressureSolution, nb_off, prm):
    """Eqs. (6)-(8): a = -grad p / rho with the corrected gradient, v^{n+1} = v* + a dt,
    x^{n+1} = x^n + (v^n + v^{n+1}) dt / 2.

    Eq. (7) as printed adds the pressure acceleration to v^n; gravity then would cancel
    out of the dynamics (the divergence of g dt is zero), so, as in every projection
    method, it is added to v*.
    """
    grad_p = scheme.pressure_gradient(cfg, fr, sol, nb_off)
    a = -grad_p / prm.rho
    v_new = jnp.where(fr.active[:, None], v_star + a * fr.dt, 0.0)
    x_new = jnp.where(fr.active[:, None], fr.x + 0.5 * (fr.v + v_new) * fr.dt, fr.x)
    return x_new, v_new


# ---------------------------------------------------------------- 7. shifting, walls, checks

def shift(cfg, scheme: Scheme, fr: Frame, x_new, v_new, prm, frozen=None):
    """Particle shifting (the remedy for particle chains), the velocity carried along to first
    order, the carry weighted from 1 in the interior to 0 at the surface
    (:func:`jslug.shifting.carried_velocity`). ``frozen`` (N,) marks particles that must not
    shift. Returns (x, v, shift_limited)."""
    dr, limited = shift_displacement(fr.pd.pairs, v_new, fr.lam, fr.normal, cfg.V, cfg.h, cfg.d, fr.dt,
                                     prm.shift_A, max_fraction=cfg.particles.shift_max_fraction)
    dr = jnp.where(fr.active[:, None], dr, 0.0)
    if frozen is not None:
        dr = jnp.where(frozen[:, None], 0.0, dr)
    vgn = neighbors.mirror_velocities(cfg.neighbors, fr.nl, fr.pd.ghosts, v_new)
    gv = scheme.vector_gradient(cfg, fr.pd, v_new, jnp.concatenate([v_new, vgn]))
    return x_new + dr, carried_velocity(v_new, gv, dr, fr.lam), limited


def walls(cfg, x_new, v_new, active):
    """Collisions with the walls: (x, v, number of collisions)."""
    return boundaries.wall_collisions(cfg.conduit.walls, x_new, v_new, active, cfg.particles.wall_gap * cfg.d)


def check(cfg, state, nl, x_new, v_new, p, active, cg_failed, cfl, extra_status=0, extra_nan=False):
    """Status bits and first-fault record for the step just taken.

    ``extra_status``: bits raised elsewhere (dt collapse, hybrid overflow); ``extra_nan``: a
    non-finite value outside the active buffer (parked particles).
    """
    bad_x = active & ~jnp.all(jnp.isfinite(x_new), axis=-1)
    bad_v = active & ~jnp.all(jnp.isfinite(v_new), axis=-1)
    bad_p = active & ~jnp.isfinite(p)
    outside = jnp.zeros_like(active)
    for wall in cfg.conduit.walls:
        outside = outside | (active & (wall.signed_distance(x_new) < 0))
    nan = jnp.any(bad_x | bad_v | bad_p) | extra_nan
    status = nl.overflow | extra_status
    status = status | jnp.where(nan, Status.NAN, 0)
    status = status | jnp.where(cg_failed, Status.CG_NOT_CONVERGED, 0)
    status = status | jnp.where(jnp.any(outside), Status.WALL_CROSSED, 0)
    if not cfg.time.adaptive_dt:
        status = status | jnp.where(cfl > cfg.time.cfl_max, Status.CFL_EXCEEDED, 0)
    status = status.astype(jnp.int32)
    particle = jnp.where(jnp.any(bad_x), jnp.argmax(bad_x),
                         jnp.where(jnp.any(bad_v), jnp.argmax(bad_v),
                                   jnp.where(jnp.any(bad_p), jnp.argmax(bad_p),
                                             jnp.where(jnp.any(outside), jnp.argmax(outside), -1))))
    quantity = jnp.where(jnp.any(bad_x), 1, jnp.where(jnp.any(bad_v), 2, jnp.where(jnp.any(bad_p), 3, 0)))
    first_bit = status & (-status)
    new_fault = jnp.stack([state.step + 1, particle.astype(jnp.int32),
                           (first_bit | (quantity << 16)).astype(jnp.int32)])
    fault = jnp.where((state.fault[0] < 0) & (status != 0), new_fault, state.fault)
    return status, fault.astype(jnp.int32)


def commit(state, new, status, fault):
    """The new state, or (a bit raised) the previous one with the bit set: the last good state
    is kept. What a failed build needed survives, so the host can size the reallocation."""
    fatal = status != 0
    keep = state._replace(status=status, fault=fault)
    out = jax.tree_util.tree_map(lambda a_, b_: jnp.where(fatal, a_, b_), keep, new)
    return out._replace(nbr=out.nbr._replace(needed=state.nbr.needed.max(new.nbr.needed)))


# ---------------------------------------------------------------- the schemes

def _paper_gradient(cfg, fr, sol, nb_off):
    return operators.corrected_gradient(fr.pd.pairs, sol.p, with_ghosts(sol.p, fr.nl, cfg.neighbors.capacity),
                                        fr.pd.Ginv, cfg.V, nb_off)


#: the paper's scheme: corrected gradient (Eq. 6) and divergence, Shao-Lo Laplacian (Eq. 5)
CORRECTED_ISPH = Scheme(
    name="paper",
    pair_data=pair_data,
    laplacian=lambda cfg, pd: operators.laplacian_coefficients(pd.pairs, cfg.V, cfg.h),
    divergence=lambda cfg, pd, v, v_all: operators.divergence(pd.pairs, v, v_all, pd.Ginv, cfg.V),
    gradient=lambda cfg, pd, f, f_all, off: operators.corrected_gradient(pd.pairs, f, f_all, pd.Ginv, cfg.V, off),
    vector_gradient=lambda cfg, pd, v, v_all: operators.corrected_vector_gradient(pd.pairs, v, v_all, pd.Ginv,
                                                                                  cfg.V),
    poisson=lambda cfg, fr, nb_off, rows, cols: pressure.operator(fr.coef, fr.pd.nb_src, nb_off, rows,
                                                                  unknown_cols=cols),
    pressure_gradient=_paper_gradient,
    passes=pressure_passes,
)


def _compatible_poisson(cfg, fr, nb_off, rows, cols):
    B, BM, Bsum = fr.pd.weights
    return pressure.compatible_operator(B, BM, Bsum, fr.coef, fr.pd.nb_src, nb_off, rows, jnp.zeros_like(fr.lam),
                                        cfg.pressure.stabilization, unknown_cols=cols)


def _compatible_gradient(cfg, fr, sol, nb_off):
    """grad(lift) with the corrected gradient plus -D^T of the increment (the compatible part);
    on the hybrid model's cut faces the corrected gradient of the whole pressure."""
    B, BM, Bsum = fr.pd.weights
    dp = sol.x
    g = operators.weighted_gradient(B, fr.pd.nb_src, sol.p, nb_off)
    g_inc = g - operators.weighted_gradient(B, fr.pd.nb_src, dp) \
        - operators.weighted_divergence_transpose(BM, Bsum, fr.pd.nb_src, dp)
    if sol.cut is None:
        return g_inc
    # the hybrid model's cut faces: the corrected gradient of the whole pressure
    # (jslug.pressure.CompatibleSystem)
    return jnp.where(sol.cut[:, None], g, g_inc)


#: the compatible scheme: the corrected divergence D (with free-slip wall images) and its
#: negative adjoint -D^T as the gradient of the pressure increment, so that the PPE operator
#: D D^T (+ a compact-Laplacian stabilisation) is SPD and the projection cannot amplify
#: (:class:`jslug.pressure.CompatibleSystem`)
COMPATIBLE_ISPH = CORRECTED_ISPH._replace(
    name="compatible",
    pair_data=compatible_pair_data,
    divergence=lambda cfg, pd, v, v_all: operators.weighted_divergence(pd.weights[1], pd.weights[2], pd.nb_src, v),
    poisson=_compatible_poisson,
    pressure_gradient=_compatible_gradient,
    passes=compatible_passes,
)

#: the schemes a scene may name (``solver.scheme``)
SCHEMES = {"paper": CORRECTED_ISPH, "compatible": COMPATIBLE_ISPH}


def scheme_for(cfg) -> Scheme:
    """The scheme ``cfg.pressure.scheme`` names."""
    try:
        return SCHEMES[cfg.pressure.scheme]
    except KeyError:
        raise ValueError(f"unknown scheme {cfg.pressure.scheme!r}; known: {', '.join(SCHEMES)}") from None
