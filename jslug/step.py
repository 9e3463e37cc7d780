"""One ISPH time step, Eqs. (4)-(8), built once per scene.

:func:`make_step` captures the scene's structure (capacities, walls, declared
effects) and returns pure functions ``init`` and ``step``; physical scalars
travel in :class:`Params` as arrays, so another P, f, rho, theta or dt does not
retrace. Effects not declared are not traced at all: the Python ``if`` on the
frozen effect set runs when the step is built.

The step reads like the paper's list:

0. neighbour list: rebuilt only when the Verlet skin is used up;
1. kernel data, Gamma (9) and its regularised inverse; free surface (Marrone);
2. auxiliary velocity v* = v^n + (g + a_friction) dt            (Eq. 4, Eq. 3);
3. pressure Poisson equation by PCG                             (Eq. 5),
   then ``pressure_corrections`` passes that evaluate the free-surface Dirichlet
   value at each upstream surface particle's depth, p = P - delta (grad p . n), and move
   the Laplacian's first-order defect m_i . grad p to the right-hand side
   (without them a hexagonal tail face goes unstable within ~10 ms, see the
   README);
4. accelerations with the corrected gradient                    (Eq. 6);
5. v^{n+1} = v* + a dt                                          (Eq. 7);
6. x^{n+1} = x^n + (v^n + v^{n+1}) dt / 2                        (Eq. 8);
7. particle shifting (if declared); checks.

Eq. (7) as printed adds the pressure acceleration to v^n; gravity then would
cancel out of the dynamics (the divergence of g dt is zero), so, as in every
projection method, it is added to v*.

Failure is data: ``State.status`` carries bits (overflow, NaN, wall crossing,
CFL, CG) and ``State.fault`` the first fault's (step, particle, code). A step
that raises a bit returns the previous state unchanged (with the bit set), so
the last good state is kept and the host can diagnose or reallocate.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import boundaries, free_surface, neighbors, operators, pressure
from .friction import friction_acceleration
from .geometry import Conduit
from .shifting import shift_displacement

# status bits (neighbour overflow bits 1, 2, 4, 8 come from jslug.neighbors)
OVERFLOW_MASK = 15
NAN = 16
CG_NOT_CONVERGED = 32
WALL_CROSSED = 64
CFL_EXCEEDED = 128

FAULT_NAMES = {
    neighbors.OVERFLOW_NEIGHBORS: "neighbour list overflow (max_neighbors)",
    neighbors.OVERFLOW_CELL: "cell overflow (column_capacity)",
    neighbors.OVERFLOW_GHOSTS: "mirror-particle overflow (ghost_capacity)",
    neighbors.OVERFLOW_GRID: "cell grid index overflow (particles spread too far)",
    NAN: "non-finite value",
    CG_NOT_CONVERGED: "pressure CG did not converge",
    WALL_CROSSED: "particle crossed a wall",
    CFL_EXCEEDED: "time step past the CFL limit",
}
QUANTITIES = {0: "", 1: "position", 2: "velocity", 3: "pressure"}

TRACES = {"step": 0}



KNOWN_EFFECTS = ("gravity", "friction", "free_surface", "shifting", "drive", "viscosity")
FUTURE_EFFECTS = {"hybrid": "issue 4 (hybrid 1D-2D model)", "bends": "issue 5 (curved walls)",
                  "monitors": "issue 5 (monitor points)"}


@dataclass(frozen=True)
class StepConfig:
    """Static structure of a step (hashable; changing it rebuilds and recompiles).

    Args:
        neighbors: capacities of the neighbour search.
        conduit: walls and axial direction.
        d: particle spacing, m.  h: smoothing length, m.  H: support radius, m.
        V: particle volume, m^2.
        effects: declared effects, a subset of KNOWN_EFFECTS.
        max_cg_iter: iteration cap of the PPE solve.
        coarse_nodes: axial coarse-space size of the PPE preconditioner (0: Jacobi only).
        density_relaxation: fraction of the kernel-sum error removed per step (0: off).
        sigma_ref: kernel sum of the undisturbed lattice.
        pressure_corrections: extra PPE passes that move the Dirichlet value to the
            particle's depth and remove the Laplacian's first-order defect (0: the plain scheme).
        adaptive_dt: choose dt from the CFL limit each step (``Params.dt`` is then the maximum).
        cfl_max: CFL number dt max|v| / h above which a fixed-dt run stops.
        cfl_target: CFL number an adaptive run steps at.
        shift_max_fraction: largest shift per step, in units of h.
        wall_gap: distance (units of d) below which a particle moving towards a wall collides with it.
        detached_min_neighbors: fewer neighbours than this: "detached" particle.
    """

    neighbors: neighbors.NeighborSpec
    conduit: Conduit
    d: float
    h: float
    H: float
    V: float
    effects: frozenset = field(default_factory=frozenset)
    max_cg_iter: int = 1000
    coarse_nodes: int = 64
    pressure_corrections: int = 2
    density_relaxation: float = 0.0
    sigma_ref: float = 1.0
    adaptive_dt: bool = False
    cfl_max: float = 0.5
    cfl_target: float = 0.25
    shift_max_fraction: float = 0.1
    wall_gap: float = 0.25
    detached_min_neighbors: int = 6

    def has(self, effect: str) -> bool:
        return effect in self.effects


class Params(NamedTuple):
    """Physical scalars, traced (a sweep over them compiles once). SI units."""

    P: jax.Array        # driving pressure at the tail, Pa
    rho: jax.Array      # density, kg/m^3
    f: jax.Array        # Darcy-Weisbach friction factor
    D: jax.Array        # hydraulic diameter in Eq. (3), m
    g: jax.Array        # (2,) gravity in the computational frame, m/s^2
    dt: jax.Array       # time step (maximum time step when adaptive), s
    shift_A: jax.Array  # shifting coefficient A
    cg_tol: jax.Array   # relative residual tolerance of the PPE
    nu: jax.Array       # kinematic (artificial) viscosity, m^2/s


class State(NamedTuple):
    """Simulation state (a pytree). N = particle capacity."""

    x: jax.Array         # (N, 2) positions, m
    v: jax.Array         # (N, 2) velocities, m/s
    p: jax.Array         # (N,) pressure, Pa (also the CG warm start)
    active: jax.Array    # (N,) bool: slot holds a particle
    surface: jax.Array   # (N,) bool: free-surface particle (last step)
    upstream: jax.Array  # (N,) bool: surface particle at the driving pressure
    t: jax.Array         # time, s
    step: jax.Array      # int32 steps taken
    nbr: neighbors.NeighborList
    status: jax.Array    # int32 bitmask (see module docstring)
    fault: jax.Array     # (3,) int32: step, particle, status bit of the first fault (-1: none)
    rebuilds: jax.Array  # int32 neighbour rebuilds so far


class StepInfo(NamedTuple):
    """Per-step record (stacked by ``lax.scan``)."""

    t: jax.Array
    dt: jax.Array
    cg_iters: jax.Array
    cg_residual: jax.Array
    cfl: jax.Array
    rebuilt: jax.Array
    shift_limited: jax.Array
    wall_collisions: jax.Array


class Geometry(NamedTuple):
    pairs: operators.Pairs
    nb_src: jax.Array      # (N, K) fluid source of each neighbour (N: pad)
    src_all: jax.Array     # (n_all,) fluid source of fluid and ghost entries
    x_all: jax.Array
    G: jax.Array
    Ginv: jax.Array


def _geometry(cfg: StepConfig, nl, x):
    spec = cfg.neighbors
    xg, _ = neighbors.ghost_positions(spec, nl, x)
    x_all = jnp.concatenate([x, xg])
    pairs = operators.pair_geometry(x, x_all, nl.idx, spec.n_all, cfg.H)
    src_all = jnp.concatenate([jnp.arange(spec.capacity, dtype=jnp.int32), nl.ghost_src])
    src_pad = jnp.concatenate([src_all, jnp.array([spec.capacity], jnp.int32)])
    nb_src = src_pad[nl.idx]
    G = operators.gamma_matrix(pairs, cfg.V)
    Ginv, _ = operators.regularized_inverse(G)
    return Geometry(pairs, nb_src, src_all, x_all, G, Ginv)


def classify(cfg: StepConfig, geo: Geometry, x, active, P):
    """Free surface and Dirichlet values. Returns (surface, upstream, p_known, lam, normal)."""
    if cfg.has("free_surface"):
        surface, lam, normal = free_surface.detect(geo.pairs, x, geo.x_all, geo.G, geo.Ginv,
                                                   cfg.V, 0.5 * cfg.H)
        surface = surface & active
    else:
        surface = jnp.zeros_like(active)
        lam = jnp.ones(active.shape, x.dtype)
        normal = jnp.zeros_like(x)
    if cfg.has("drive"):
        s = cfg.conduit.axial(x)
        p_known, upstream = boundaries.surface_pressure(s, active, surface, P)
    else:
        p_known, upstream = jnp.zeros(active.shape, x.dtype), jnp.zeros_like(active)
    return surface, upstream, p_known, lam, normal


def near_free_surface(geo: Geometry, surface):
    """(N,) bool: some free-surface particle (or its mirror) lies within the kernel support."""
    n = surface.shape[0]
    surf_pad = jnp.concatenate([surface, jnp.zeros((1,), bool)])
    return jnp.any(geo.pairs.mask & surf_pad[jnp.minimum(geo.nb_src, n)], axis=1)


def _surface_depth(cfg, geo, x, surface, normal):
    """Depth delta_i (N,) of each surface particle below the outermost surface layer, m.

    delta_i = max over surface neighbours j of (x_j - x_i) . n_i (zero for the
    outermost particles). Marrone's test flags both columns of a staggered
    (hexagonal) face; the inner column lies about d/2 deeper.
    """
    n = x.shape[0]
    fluid_nb = geo.pairs.idx < n
    src_surface = jnp.concatenate([surface, jnp.zeros((1,), bool)])[jnp.minimum(geo.nb_src, n)] & fluid_nb
    out = jnp.einsum("nka,na->nk", -geo.pairs.dx, normal)
    depth = jnp.max(jnp.where(geo.pairs.mask & src_surface, jnp.maximum(out, 0.0), 0.0), axis=1)
    return jnp.where(surface, depth, 0.0)


def _ghost_offsets(cfg, nl, x, geo, prm):
    """Pressure offset of every neighbour entry (N, K): the wall Neumann term."""
    n = cfg.neighbors.capacity
    if not (cfg.has("gravity") and cfg.conduit.walls):
        return jnp.zeros(nl.idx.shape, x.dtype)
    src = jnp.minimum(nl.ghost_src, n - 1)
    off_g = boundaries.ghost_pressure_offset(geo.x_all[n:], x[src], prm.rho, prm.g)
    off_all = jnp.concatenate([jnp.zeros((n,), x.dtype), off_g])
    return operators.gather(off_all, nl.idx)


def make_step(cfg: StepConfig):
    """Build ``init(x, v, active, prm) -> State`` and ``step(state, prm, t_stop) -> (State, StepInfo)``.

    ``t_stop`` (s) limits an adaptive step so that output times are hit exactly;
    a fixed-dt step ignores it.
    """
    spec = cfg.neighbors
    n = spec.capacity

    def init(x, v, active, prm: Params) -> State:
        x = jnp.where(active[:, None], x, 0.0)
        nl = neighbors.build(spec, x, active)
        geo = _geometry(cfg, nl, x)
        surface, upstream, p_known, _, _ = classify(cfg, geo, x, active, prm.P)
        z = jnp.int32(0)
        return State(x, jnp.where(active[:, None], v, 0.0), p_known, active, surface, upstream,
                     jnp.zeros((), x.dtype), z, nl, nl.overflow, jnp.full((3,), -1, jnp.int32), z)

    def step(state: State, prm: Params, t_stop=None):
        TRACES["step"] += 1  # runs only while tracing: counts compilations in tests
        x, v, active = state.x, state.v, state.active
        rebuild = neighbors.needs_rebuild(spec, state.nbr, x, active)
        nl = jax.lax.cond(rebuild, lambda: neighbors.build(spec, x, active), lambda: state.nbr)
        geo = _geometry(cfg, nl, x)
        surface, upstream, p_known, lam, normal = classify(cfg, geo, x, active, prm.P)

        if cfg.adaptive_dt:
            vmax = jnp.sqrt(jnp.max(jnp.sum(v * v, axis=-1)))
            dt = jnp.minimum(prm.dt, cfg.cfl_target * cfg.h / jnp.maximum(vmax, 1e-12))
            if t_stop is not None:
                dt = jnp.minimum(dt, jnp.maximum(t_stop - state.t, 0.0))
        else:
            dt = prm.dt

        # (4) auxiliary velocity: gravity and wall friction (3) as body forces
        acc = jnp.zeros_like(v)
        if cfg.has("gravity"):
            acc = acc + prm.g
        if cfg.has("friction"):
            acc = acc + friction_acceleration(v, cfg.conduit.tangent(x), prm.f, prm.D)
        coef = operators.laplacian_coefficients(geo.pairs, cfg.V, cfg.h)
        if cfg.has("viscosity"):
            # laminar viscosity (Morris et al. 1997) with the PPE's Laplacian coefficients;
            # mirror ghosts carry free-slip velocities, so walls exert no shear
            _, vg0 = neighbors.ghost_positions(spec, nl, x, v)
            v_nb = operators.gather(jnp.concatenate([v, vg0]), nl.idx)
            acc = acc - prm.nu * jnp.einsum("nk,nka->na", coef, v[:, None, :] - v_nb)
        v_star = jnp.where(active[:, None], v + acc * dt, 0.0)

        # (5) pressure Poisson equation
        # ghosts mirror v^n and the wall-parallel accelerations; gravity is not mirrored,
        # its normal part is carried by the pressure offset of the Neumann condition
        if cfg.has("gravity"):
            _, vg = neighbors.ghost_positions(spec, nl, x, v_star - prm.g * dt)
            vg = vg + prm.g * dt
        else:
            _, vg = neighbors.ghost_positions(spec, nl, x, v_star)
        div = operators.divergence(geo.pairs, v_star, jnp.concatenate([v_star, vg]), geo.Ginv, cfg.V)
        nb_off = _ghost_offsets(cfg, nl, x, geo, prm)
        unknown = active & ~surface
        source = -(prm.rho / dt) * div
        if cfg.density_relaxation:
            # density invariance (Shao & Lo 2003): where the kernel sum of a particle with a
            # full support drifts from the lattice value, the PPE pushes it back, so volume
            # errors do not accumulate over thousands of steps
            sigma = operators.kernel_sum(geo.pairs, cfg.V, cfg.H)
            deep = unknown & ~near_free_surface(geo, surface)
            source = source + jnp.where(deep, cfg.density_relaxation * prm.rho * (sigma - cfg.sigma_ref)
                                        / (cfg.sigma_ref * dt * dt), 0.0)
        solve = lambda src, pk, guess: pressure.solve(
            *pressure.assemble(coef, geo.nb_src, nb_off, unknown, pk, src), guess, prm.cg_tol,
            cfg.max_cg_iter, s=cfg.conduit.axial(x), coarse_nodes=cfg.coarse_nodes,
            coarse_min_width=4.0 * cfg.H)
        p, iters, res = solve(source, p_known, state.p)
        hit_cap = iters >= cfg.max_cg_iter
        if cfg.pressure_corrections:
            depth = _surface_depth(cfg, geo, x, surface, normal)
            m_i = jnp.einsum("nk,nka->na", coef, -geo.pairs.dx)
        for _ in range(cfg.pressure_corrections):
            g = _pressure_gradient(geo, p, _with_ghosts(p, nl, n), nb_off, cfg.V)
            # Dirichlet value at the particle, not at the outer layer: p = P - delta (grad p . n),
            # on the upstream surface only. The tail face is Rayleigh-Taylor unstable under the
            # drive and needs it; on the (stable) front, a particle ahead of the face would make
            # its neighbours "deeper", raise their pressure and push itself further out.
            p_known_k = jnp.where(upstream, p_known - depth * jnp.sum(g * normal, axis=-1), p_known)
            # first-order defect of the Laplacian where the support is truncated
            p, it_k, res = solve(source - jnp.sum(m_i * g, axis=-1), p_known_k, p)
            iters = iters + it_k
            hit_cap = hit_cap | (it_k >= cfg.max_cg_iter)
        cg_failed = (res > prm.cg_tol * 10.0) | (hit_cap & (res > prm.cg_tol))

        # (6) accelerations with the corrected gradient
        grad_p = _pressure_gradient(geo, p, _with_ghosts(p, nl, n), nb_off, cfg.V)
        a = -grad_p / prm.rho

        # (7), (8)
        v_new = jnp.where(active[:, None], v_star + a * dt, 0.0)
        x_new = jnp.where(active[:, None], x + 0.5 * (v + v_new) * dt, x)

        limited = jnp.int32(0)
        if cfg.has("shifting"):
            dr, limited = shift_displacement(geo.pairs, v_new, lam, normal, cfg.V, cfg.h, cfg.d,
                                             dt, prm.shift_A, max_fraction=cfg.shift_max_fraction)
            dr = jnp.where(active[:, None], dr, 0.0)
            _, vgn = neighbors.ghost_positions(spec, nl, x, v_new)
            gv = operators.corrected_vector_gradient(geo.pairs, v_new, jnp.concatenate([v_new, vgn]),
                                                     geo.Ginv, cfg.V)
            v_new = v_new + jnp.einsum("nab,nb->na", gv, dr)
            x_new = x_new + dr

        x_new, v_new, collisions = boundaries.wall_collisions(cfg.conduit.walls, x_new, v_new, active,
                                                              cfg.wall_gap * cfg.d)

        cfl = dt * jnp.sqrt(jnp.max(jnp.sum(v_new * v_new, axis=-1))) / cfg.h
        status, fault = _check(cfg, state, nl, x_new, v_new, p, active, cg_failed, cfl)
        fatal = status != 0
        new = State(x_new, v_new, p, active, surface, upstream, state.t + dt, state.step + 1, nl,
                    status, fault, state.rebuilds + rebuild.astype(jnp.int32))
        keep = state._replace(status=status, fault=fault)
        out = jax.tree_util.tree_map(lambda a_, b_: jnp.where(fatal, a_, b_), keep, new)
        # what a failed build needed survives the freeze, so the host can size the reallocation
        out = out._replace(nbr=out.nbr._replace(needed=jnp.maximum(state.nbr.needed, nl.needed)))
        info = StepInfo(out.t, dt, iters, res, cfl, rebuild, limited, collisions)
        return out, info

    return init, step


def _with_ghosts(p, nl, n):
    """Pressure of fluid then ghost entries (ghosts: their source's; offsets are added per pair)."""
    return jnp.concatenate([p, p[jnp.minimum(nl.ghost_src, n - 1)]])


def _pressure_gradient(geo: Geometry, p, p_all, nb_off, V):
    """Corrected pressure gradient; ghost pressures carry the wall offset (Eq. 6)."""
    pairs = geo.pairs
    pj = operators.gather(p_all, pairs.idx) + nb_off
    dp = jnp.where(pairs.mask, pj - p[:, None], 0.0)
    s = V * jnp.einsum("nk,nka->na", dp, pairs.gw)
    return jnp.einsum("nab,nb->na", geo.Ginv, s)


def _check(cfg: StepConfig, state: State, nl, x_new, v_new, p, active, cg_failed, cfl):
    """Status bits and first-fault record for the step just taken."""
    bad_x = active & ~jnp.all(jnp.isfinite(x_new), axis=-1)
    bad_v = active & ~jnp.all(jnp.isfinite(v_new), axis=-1)
    bad_p = active & ~jnp.isfinite(p)
    outside = jnp.zeros_like(active)
    for wall in cfg.conduit.walls:
        outside = outside | (active & (wall.signed_distance(x_new) < 0))
    nan = jnp.any(bad_x | bad_v | bad_p)
    status = nl.overflow
    status = status | jnp.where(nan, NAN, 0)
    status = status | jnp.where(cg_failed, CG_NOT_CONVERGED, 0)
    status = status | jnp.where(jnp.any(outside), WALL_CROSSED, 0)
    if not cfg.adaptive_dt:
        status = status | jnp.where(cfl > cfg.cfl_max, CFL_EXCEEDED, 0)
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


def describe_fault(fault) -> str:
    """Human-readable diagnosis of ``State.fault``."""
    step, particle, code = (int(c) for c in fault)
    if step < 0:
        return "no fault"
    bit, quantity = code & 0xFFFF, code >> 16
    what = FAULT_NAMES.get(bit, f"status bit {bit}")
    q = QUANTITIES.get(quantity, "")
    part = f", particle {particle}" if particle >= 0 else ""
    qs = f" in {q}" if q else ""
    return f"step {step}: {what}{qs}{part}"
