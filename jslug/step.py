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

from . import boundaries, free_surface, hybrid, neighbors, operators, pressure
from .effects import scope, scoped
from .friction import friction_acceleration
from .geometry import Conduit
from .kernels import wendland
from .shifting import shift_displacement

# status bits (neighbour overflow bits 1, 2, 4, 8 come from jslug.neighbors)
OVERFLOW_MASK = 15
NAN = 16
CG_NOT_CONVERGED = 32
WALL_CROSSED = 64
CFL_EXCEEDED = 128
HYBRID_OVERFLOW = hybrid.HYBRID_OVERFLOW  # 256: active buffer, boundary layer or probe strip full
DT_COLLAPSED = 512
OVERFLOW_MASK = OVERFLOW_MASK | HYBRID_OVERFLOW

FAULT_NAMES = {
    neighbors.OVERFLOW_NEIGHBORS: "neighbour list overflow (max_neighbors)",
    neighbors.OVERFLOW_CELL: "cell overflow (column_capacity)",
    neighbors.OVERFLOW_GHOSTS: "mirror-particle overflow (ghost_capacity)",
    neighbors.OVERFLOW_GRID: "cell grid index overflow (particles spread too far)",
    NAN: "non-finite value",
    CG_NOT_CONVERGED: "pressure CG did not converge",
    WALL_CROSSED: "particle crossed a wall",
    CFL_EXCEEDED: "time step past the CFL limit",
    HYBRID_OVERFLOW: "hybrid buffer overflow (hybrid_capacity)",
    DT_COLLAPSED: "adaptive time step collapsed below solver.dt_floor x dt (a particle runs away)",
}
QUANTITIES = {0: "", 1: "position", 2: "velocity", 3: "pressure"}

TRACES = {"step": 0}



KNOWN_EFFECTS = ("gravity", "friction", "free_surface", "shifting", "drive", "viscosity", "hybrid", "bends",
                 "monitors")
FUTURE_EFFECTS: dict = {}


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
        projection_guard: an interior particle next to the surface with a truncated support and a
            wrong-signed projection self-coupling is a Dirichlet row
            (:func:`jslug.free_surface.dirichlet_rows`; False: Marrone's classification alone).
        adaptive_dt: choose dt from the CFL limit each step (``Params.dt`` is then the maximum).
        cfl_max: CFL number dt max|v| / h above which a fixed-dt run stops.
        cfl_target: CFL number an adaptive run steps at.
        dt_floor: an adaptive run stops when its CFL step falls below dt_floor times the
            maximum dt (a run-away particle would otherwise stall the run).
        shift_max_fraction: largest shift per step, in units of h.
        wall_gap: distance (units of d) below which a particle moving towards a wall collides with it.
        detached_min_neighbors: fewer neighbours than this: "detached" particle.
        hybrid: settings of the hybrid model (:class:`jslug.hybrid.HybridSpec`) when the
            'hybrid' effect is declared; ``neighbors.capacity`` is then the active buffer.
        monitors: monitor points ((x, y), ...) in m, sampled every step by Eq. (14) when the
            'monitors' effect is declared.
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
    projection_guard: bool = True
    density_relaxation: float = 0.0
    sigma_ref: float = 1.0
    adaptive_dt: bool = False
    cfl_max: float = 0.5
    cfl_target: float = 0.25
    dt_floor: float = 1e-3
    shift_max_fraction: float = 0.1
    wall_gap: float = 0.25
    detached_min_neighbors: int = 6
    hybrid: hybrid.HybridSpec | None = None
    monitors: tuple = ()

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
    hybrid_margin: jax.Array  # extra inner length before the hybrid model engages, m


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
    hyb: object = None   # jslug.hybrid.HybridState when the 'hybrid' effect is declared
    p_aux: object = None  # (C, N) pressure after each of the step's first C PPE solves, Pa
    #                      (C = pressure_corrections): the next step's warm starts (None: C = 0)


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
    monitor_p: jax.Array   # (M,) Eq. (14) at the monitor points, Pa ((0,) without 'monitors')
    inner_u: jax.Array     # mean axial velocity of the inner slug, m/s (0 without 'monitors')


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
    if cfg.has("bends"):
        # fold the images' area factor into their kernel values
        jac = _ghost_area_factor(cfg, nl, x)
        vol = operators.gather(jnp.concatenate([jnp.ones((spec.capacity,), x.dtype), jac]), nl.idx)
        pairs = pairs._replace(w=pairs.w * vol, gw=pairs.gw * vol[..., None])
    G = operators.gamma_matrix(pairs, cfg.V)
    Ginv, _ = operators.regularized_inverse(G)
    return Geometry(pairs, nb_src, src_all, x_all, G, Ginv)


def _mirror_table(cfg: StepConfig, nl, x):
    """(n_all + 1, 2, 2) linear map from each particle's source velocity to its own: the
    identity for fluid particles (and the pad), the free-slip mirror for images."""
    spec = cfg.neighbors
    n = spec.capacity
    _, ex = neighbors.ghost_positions(spec, nl, x, jnp.broadcast_to(jnp.array([1.0, 0.0], x.dtype), x.shape))
    _, ey = neighbors.ghost_positions(spec, nl, x, jnp.broadcast_to(jnp.array([0.0, 1.0], x.dtype), x.shape))
    eye = jnp.broadcast_to(jnp.eye(2, dtype=x.dtype), (n, 2, 2))
    return jnp.concatenate([eye, jnp.stack([ex, ey], axis=-1), eye[:1]])


def _guard_ratio(cfg: StepConfig, geo: Geometry, nl, x, candidates, coef=None):
    """Projection self-coupling (N,) at the candidate rows (1 elsewhere).

    The candidates (a few per cent of the particles) are evaluated in blocks of N/32 rows
    (at least 32) in a loop that runs as many blocks as there are candidates: one block in
    a usual step, every candidate however many there are, and one copy of the code in the
    compiled step. The ratio classifies rows, so it is a constant of the derivative (its
    inputs are stopped), as the free-surface flags are.
    """
    n = cfg.neighbors.capacity
    if coef is None:
        coef = operators.laplacian_coefficients(geo.pairs, cfg.V, cfg.h)
    sg = jax.lax.stop_gradient
    pairs, ginv, coef, xs = sg(geo.pairs), sg(geo.Ginv), sg(coef), sg(x)
    R_all = _mirror_table(cfg, nl, xs)
    cap = min(n, max(32, n // 32))
    n_blocks = -(-n // cap)
    (ids_all,) = jnp.nonzero(candidates, size=n_blocks * cap, fill_value=n)
    ids_all = ids_all.astype(geo.nb_src.dtype)
    count = jnp.sum(candidates.astype(jnp.int32))

    def block(k, ratio):
        ids = jax.lax.dynamic_slice(ids_all, (k * cap,), (cap,))
        r = free_surface.projection_self_coupling(pairs, geo.nb_src, ginv, cfg.V, coef, R_all, xs, cfg.H, ids)
        return ratio.at[ids].set(r, mode="drop")

    return jax.lax.fori_loop(0, (count + cap - 1) // cap, block, jnp.ones((n,), x.dtype))


def classify(cfg: StepConfig, geo: Geometry, x, active, P, exclude=None, split=None, return_extra=False,
             nl=None, coef=None):
    """Free surface and Dirichlet values. Returns (surface, upstream, p_known, lam, normal).

    ``surface`` holds the Dirichlet rows: Marrone's surface and the guarded rows next to it
    (:func:`jslug.free_surface.dirichlet_rows`, with ``cfg.projection_guard`` on, which
    needs the neighbour list ``nl``); with ``return_extra`` a sixth item is the guarded
    part (N,) bool, rows that lie a layer or more inside the fluid. ``coef``: the step's
    Laplacian coefficients, when it has them (else the guard computes them).

    ``exclude`` (N,) clears the flag of particles that only look like surface (the
    hybrid model's cut faces); ``split = (use, position)`` overrides the
    upstream/downstream split position where ``use`` is true (the middle of the gap).
    """
    if cfg.has("free_surface"):
        surface, lam, normal = free_surface.detect(geo.pairs, geo.G, geo.Ginv, cfg.V, 0.5 * cfg.H)
        surface = surface & active
        if exclude is not None:
            surface = surface & ~exclude
        marrone = surface
        if cfg.projection_guard:
            if nl is None:
                raise ValueError("classify needs the neighbour list (nl=...) when projection_guard is on")
            near = near_free_surface(geo, surface)
            cand = active & ~surface & near & (lam <= free_surface.LAMBDA_INTERIOR)
            ratio = _guard_ratio(cfg, geo, nl, x, cand, coef)
            surface = free_surface.dirichlet_rows(surface, lam, near, ratio) & active
            if exclude is not None:
                surface = surface & ~exclude
        extra = surface & ~marrone
    else:
        surface = jnp.zeros_like(active)
        extra = surface
        lam = jnp.ones(active.shape, x.dtype)
        normal = jnp.zeros_like(x)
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


def _ghost_wall_data(cfg, nl, x):
    """Per ghost (G,): its source's distance from the first reflecting wall, m, that wall's
    curvature seen from the fluid, 1/m, and the wall's inward normal (G, 2)."""
    n = cfg.neighbors.capacity
    xs = x[jnp.minimum(nl.ghost_src, n - 1)]
    d = jnp.zeros(xs.shape[:1], x.dtype)
    k = jnp.zeros(xs.shape[:1], x.dtype)
    nrm = jnp.zeros_like(xs)
    for w, wall in enumerate(cfg.conduit.walls):
        sel = nl.ghost_w1 == w
        d = jnp.where(sel, wall.signed_distance(xs), d)
        k = jnp.where(sel, wall.curvature_at(xs), k)
        nrm = jnp.where(sel[:, None], wall.normal_at(xs), nrm)
    return d, k, nrm


@scoped("bends")
def _ghost_area_factor(cfg, nl, x):
    """Area of each mirror image relative to its source (G,): (1 + k d) / (1 - k d) across a
    wall of curvature k (r_m / r_i in an arc), 1 for a straight wall and for double images."""
    d_w, k_w, _ = _ghost_wall_data(cfg, nl, x)
    return jnp.where(nl.ghost_w2 >= 0, 1.0, (1.0 + k_w * d_w) / (1.0 - k_w * d_w))


def _ghost_offset_values(cfg, nl, x, geo, prm, v=None):
    """Pressure offset (G,) of every ghost, Pa, or None where there is none: the wall Neumann term.

    p_ghost = p_src + rho g.(x_ghost - x_src) + 2 d rho k u_t^2: the second term is
    the centripetal part of dp/dn = rho (g.n - k u_t^2) on a curved wall (curvature
    k seen from the fluid, tangential velocity u_t of the source, distance d), present
    only with the 'bends' effect (PHYSICS.md section 6).
    """
    n = cfg.neighbors.capacity
    bends = cfg.has("bends") and v is not None
    if not ((cfg.has("gravity") or bends) and cfg.conduit.walls):
        return None
    src = jnp.minimum(nl.ghost_src, n - 1)
    off_g = jnp.zeros(src.shape, x.dtype)
    if cfg.has("gravity"):
        off_g = boundaries.ghost_pressure_offset(geo.x_all[n:], x[src], prm.rho, prm.g)
    if bends:
        d_w, k_w, n_w = _ghost_wall_data(cfg, nl, x)
        vs = v[src]
        vn = jnp.sum(vs * n_w, axis=-1)
        ut2 = jnp.sum(vs * vs, axis=-1) - vn * vn
        off_g = off_g + jnp.where(nl.ghost_w2 >= 0, 0.0,
                                  boundaries.centripetal_offset(d_w, k_w, ut2, prm.rho))
    return off_g


def _ghost_offsets(cfg, nl, x, geo, prm, v=None):
    """:func:`_ghost_offset_values` gathered onto every neighbour entry (N, K), Pa."""
    n = cfg.neighbors.capacity
    off_g = _ghost_offset_values(cfg, nl, x, geo, prm, v)
    if off_g is None:
        return jnp.zeros(nl.idx.shape, x.dtype)
    off_all = jnp.concatenate([jnp.zeros((n,), x.dtype), off_g])
    return operators.gather(off_all, nl.idx)


@scoped("monitors")
def monitor_pressure(cfg: StepConfig, nl, geo, x, p, active, off_g, parked=None):
    """Eq. (14): <p_m> = sum_j p_j K(x_m - x_j, h) V_j at each monitor point (M,), Pa.

    The sum runs over the fluid particles, their wall images (pressure p_src plus the
    Neumann offset, volume with the curved-wall factor) and, with the hybrid model,
    the parked particles ``parked = (xp, pp, mask)`` with their linear pressure.
    """
    n = cfg.neighbors.capacity
    xm = jnp.asarray(cfg.monitors, x.dtype)
    src = jnp.minimum(nl.ghost_src, n - 1)
    pg = p[src] + (0.0 if off_g is None else off_g)
    vg = _ghost_area_factor(cfg, nl, x) if cfg.has("bends") else jnp.ones(src.shape, x.dtype)
    pts = [(x, p, active.astype(x.dtype)), (geo.x_all[n:], pg, jnp.where(nl.ghost_valid, vg, 0.0))]
    if parked is not None:
        xp, pp, mp = parked
        pts.append((xp, pp, mp.astype(x.dtype)))
    total = jnp.zeros((xm.shape[0],), x.dtype)
    for X, P_, Wt in pts:
        r = jnp.sqrt(jnp.sum((xm[:, None, :] - X[None, :, :]) ** 2, axis=-1))
        total = total + jnp.sum(wendland(r, cfg.H) * (P_ * Wt)[None, :], axis=1)
    return cfg.V * total


def make_step(cfg: StepConfig):
    """Build ``init(x, v, active, prm) -> State`` and ``step(state, prm, t_stop) -> (State, StepInfo)``.

    ``t_stop`` (s) limits an adaptive step so that output times are hit exactly;
    a fixed-dt step ignores it. With the hybrid model, ``init`` takes the scene's
    particles (``cfg.hybrid.total`` of them) and splits them into the active and
    parked buffers itself.
    """
    spec = cfg.neighbors
    n = spec.capacity
    hspec = cfg.hybrid
    if hspec is not None and not cfg.has("hybrid"):
        raise ValueError("StepConfig.hybrid is set but 'hybrid' is not among the effects")
    if cfg.has("hybrid") and hspec is None:
        raise ValueError("the 'hybrid' effect needs StepConfig.hybrid (build the config with Scene.build)")

    def _layers_and_split(x, active, x_t, x_f, engaged, lo, hi):
        s = cfg.conduit.axial(x)
        bt, bf = hybrid.layers(hspec, s, active, x_t, x_f, engaged)
        return bt, bf, (engaged, 0.5 * (lo + hi))

    def _aux(p0):
        c = cfg.pressure_corrections
        return jnp.broadcast_to(p0, (c,) + p0.shape) if c else None

    def init(x, v, active, prm: Params, inner=None, x_sep=None) -> State:
        x = jnp.where(active[:, None], x, 0.0)
        v = jnp.where(active[:, None], v, 0.0)
        z = jnp.int32(0)
        if hspec is None:
            nl = neighbors.build(spec, x, active)
            geo = _geometry(cfg, nl, x)
            surface, upstream, p_known, _, _ = classify(cfg, geo, x, active, prm.P, nl=nl)
            return State(x, v, p_known, active, surface, upstream,
                         jnp.zeros((), x.dtype), z, nl, nl.overflow, jnp.full((3,), -1, jnp.int32), z,
                         None, _aux(p_known))
        # hybrid: find the separation points on the whole slug, then split the buffers
        # (or, given ``inner`` and ``x_sep``, repack an existing split into these buffers)
        total = hspec.total
        s_full = cfg.conduit.axial(x)
        full_status = jnp.int32(0)
        full_needed = jnp.zeros(3, jnp.int32)
        if inner is None:
            from dataclasses import replace
            spec_full = replace(spec, capacity=total, ghost_capacity=hspec.full_ghost_capacity)
            cfg_full = replace(cfg, neighbors=spec_full)
            nl_full = neighbors.build(spec_full, x, active)
            geo_full = _geometry(cfg_full, nl_full, x)
            surf_full, up_full, _, _, _ = classify(cfg_full, geo_full, x, active, prm.P, nl=nl_full)
            x_t, x_f = hybrid.separation_points(s_full, active, surf_full, up_full)
            engaged, lo, hi = hybrid.inner_window(hspec, x_t, x_f, prm.hybrid_margin, cfg.conduit)
            inner = active & (s_full > lo) & (s_full < hi)
            # the first search's ghosts are sized from these very positions; its other
            # capacities are the active buffer's, which grow on overflow as usual
            full_status = nl_full.overflow & ~neighbors.OVERFLOW_GHOSTS
            full_needed = nl_full.needed.at[2].set(0)
        else:
            x_t, x_f = x_sep
            engaged, lo, hi = hybrid.inner_window(hspec, x_t, x_f, prm.hybrid_margin, cfg.conduit)
            engaged = engaged | jnp.any(inner)
            inner = inner & active
        outer = active & ~inner
        (ia,) = jnp.nonzero(outer, size=n, fill_value=total)
        (ip,) = jnp.nonzero(inner, size=total, fill_value=total)
        va_ok, vp_ok = ia < total, ip < total
        pick = lambda arr, idx, ok: jnp.where(ok.reshape(ok.shape + (1,) * (arr.ndim - 1)),
                                              arr[jnp.minimum(idx, total - 1)], 0)
        xa, vaa = pick(x, ia, va_ok), pick(v, ia, va_ok)
        act = va_ok
        nl = neighbors.build(spec, xa, act)
        geo = _geometry(cfg, nl, xa)
        bt, bf, split = _layers_and_split(xa, act, x_t, x_f, engaged, lo, hi)
        surface, upstream, p_known, _, _ = classify(cfg, geo, xa, act, prm.P, exclude=bt | bf, split=split,
                                                    nl=nl)
        n_out = jnp.sum(outer).astype(jnp.int32)
        hs = hybrid.HybridState(
            pid=jnp.where(va_ok, ia, -1).astype(jnp.int32), xp=pick(x, ip, vp_ok), vp=pick(v, ip, vp_ok),
            pp=jnp.zeros((total,), x.dtype), parked=vp_ok, pidp=jnp.where(vp_ok, ip, -1).astype(jnp.int32),
            x_t=x_t, x_f=x_f, engaged=engaged, delta_s=jnp.where(engaged, hi - lo, 0.0),
            volume_error=jnp.zeros((), x.dtype), moves=z, needed=jnp.stack([n_out, z, z, z]))
        status = (nl.overflow | full_status | jnp.where(n_out > n, HYBRID_OVERFLOW, 0)).astype(jnp.int32)
        nl = nl._replace(needed=jnp.maximum(nl.needed, full_needed), overflow=status & 15)
        return State(xa, vaa, p_known, act, surface, upstream, jnp.zeros((), x.dtype), z, nl, status,
                     jnp.full((3,), -1, jnp.int32), z, hs, _aux(p_known))

    def step(state: State, prm: Params, t_stop=None):
        TRACES["step"] += 1  # runs only while tracing: counts compilations in tests
        x, v, active = state.x, state.v, state.active
        p_prev = state.p
        p_aux = state.p_aux
        hs = state.hyb
        h_status = jnp.int32(0)
        force = jnp.array(False)
        if hspec is not None:
            # Appendix A: remove the inner set S (A1) before the auxiliary velocities
            s0 = cfg.conduit.axial(x)
            x_t, x_f = hybrid.separation_points(s0, active, state.surface, state.upstream)
            engaged, lo, hi = hybrid.inner_window(hspec, x_t, x_f, prm.hybrid_margin, cfg.conduit)
            sp = cfg.conduit.axial(hs.xp)
            to_park = active & (s0 > lo) & (s0 < hi)
            to_act = hs.parked & ~((sp > lo) & (sp < hi))
            need_active = (jnp.sum(active & ~to_park) + jnp.sum(to_act)).astype(jnp.int32)
            # most steps move nobody: skip the buffer-sized scatters then
            x, v, p_prev, active, hs, moved, over = jax.lax.cond(
                jnp.any(to_park) | jnp.any(to_act),
                lambda: hybrid.repartition(x, v, p_prev, active, hs, to_park, to_act),
                lambda: (x, v, p_prev, active, hs, jnp.int32(0), jnp.array(False)))
            hs = hs._replace(moves=hs.moves + moved)
            force = moved > 0
            if p_aux is not None:
                # slots were reassigned: the passes' warm starts fall back to the moved pressure
                p_aux = jnp.where(force, jnp.broadcast_to(p_prev, p_aux.shape), p_aux)
            h_status = jnp.where(over, HYBRID_OVERFLOW, 0)
        rebuild = neighbors.needs_rebuild(spec, state.nbr, x, active) | force
        nl = jax.lax.cond(rebuild, lambda: neighbors.build(spec, x, active), lambda: state.nbr)
        geo = _geometry(cfg, nl, x)
        coef = operators.laplacian_coefficients(geo.pairs, cfg.V, cfg.h)
        if hspec is not None:
            bt, bf, split = _layers_and_split(x, active, x_t, x_f, engaged, lo, hi)
            cut = bt | bf
            surface, upstream, p_known, lam, normal, extra = classify(cfg, geo, x, active, prm.P, exclude=cut,
                                                                      split=split, return_extra=True, nl=nl,
                                                                      coef=coef)
        else:
            surface, upstream, p_known, lam, normal, extra = classify(cfg, geo, x, active, prm.P,
                                                                      return_extra=True, nl=nl, coef=coef)

        if cfg.adaptive_dt:
            vmax = jnp.sqrt(jnp.max(jnp.sum(v * v, axis=-1)))
            dt = jnp.minimum(prm.dt, cfg.cfl_target * cfg.h / jnp.maximum(vmax, 1e-12))
            h_status = h_status | jnp.where(dt < cfg.dt_floor * prm.dt, DT_COLLAPSED, 0)
            if t_stop is not None:
                dt = jnp.minimum(dt, jnp.maximum(t_stop - state.t, 0.0))
        else:
            dt = prm.dt

        # (4) auxiliary velocity: gravity and wall friction (3) as body forces
        acc = jnp.zeros_like(v)
        if cfg.has("gravity"):
            with scope("gravity"):
                acc = acc + prm.g
        if cfg.has("friction"):
            tang = cfg.conduit.tangent(x)
            a_fric = friction_acceleration(v, tang, prm.f, prm.D)
            if hspec is not None:
                # Eqs. (10)-(11): the parked particles' mean speed decelerates every particle
                n_park = jnp.sum(hs.parked)
                speed = jnp.sqrt(jnp.sum(hs.vp * hs.vp, axis=-1))
                u_avg = jnp.sum(jnp.where(hs.parked, speed, 0.0)) / jnp.maximum(n_park, 1)
                u_i = jnp.sum(v * tang, axis=-1)
                share = jnp.clip(u_i / jnp.maximum(u_avg, 1e-30), 0.0, 1.0)
                a_h = (-(prm.f / (2.0 * prm.D)) * u_avg * u_avg * share)[:, None] * tang
                a_fric = jnp.where(engaged & (n_park > 0), a_h, a_fric)
            acc = acc + a_fric
        if cfg.has("viscosity"):
            # laminar viscosity (Morris et al. 1997) with the PPE's Laplacian coefficients;
            # mirror ghosts carry free-slip velocities, so walls exert no shear
            with scope("viscosity"):
                _, vg0 = neighbors.ghost_positions(spec, nl, x, v)
                v_nb = operators.gather(jnp.concatenate([v, vg0]), nl.idx)
                acc = acc - prm.nu * jnp.einsum("nk,nka->na", coef, v[:, None, :] - v_nb)
        v_star = jnp.where(active[:, None], v + acc * dt, 0.0)

        # (5) pressure Poisson equation
        # ghosts mirror v^n and the wall-parallel accelerations; gravity is not mirrored,
        # its normal part is carried by the pressure offset of the Neumann condition
        if cfg.has("gravity"):
            with scope("gravity"):
                _, vg = neighbors.ghost_positions(spec, nl, x, v_star - prm.g * dt)
                vg = vg + prm.g * dt
        else:
            _, vg = neighbors.ghost_positions(spec, nl, x, v_star)
        div = operators.divergence(geo.pairs, v_star, jnp.concatenate([v_star, vg]), geo.Ginv, cfg.V)
        nb_off = _ghost_offsets(cfg, nl, x, geo, prm, v)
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
        s_ax = cfg.conduit.axial(x)
        pc_kw = dict(s=s_ax, coarse_nodes=cfg.coarse_nodes, coarse_min_width=4.0 * cfg.H)

        # the passes change only the right-hand side: one operator, one preconditioner per step
        def plain_solver():
            sys0, parts = pressure.operator(coef, geo.nb_src, nb_off, unknown)
            pc = pressure.preconditioner(sys0, **pc_kw)

            def solve(src, pk, guess):
                return pressure.solve(sys0, pressure.rhs(sys0, parts, pk, src), guess, prm.cg_tol,
                                      cfg.max_cg_iter, precond=pc)
            return solve

        if hspec is not None:
            # boundary layers get the rows of Eq. (A6) instead of Poisson rows
            probes, strip_n = hybrid.strips(hspec, cfg.conduit, x, s_ax, active & ~surface, x_t, x_f, cfg.H,
                                            prm.rho, prm.g, cfg.has("gravity"))
            c_rows, c_src, c_w, c_rhs, layer_n, band_n, support_n = hybrid.coupling_rows(
                hspec, cfg.conduit, x, bt, bf, probes, x_t, x_f, cfg.H, cfg.V, spec.max_neighbors)

            def coupled_solver():
                sys0, parts = pressure.operator(coef, geo.nb_src, nb_off, unknown & ~cut, unknown_cols=cut)
                scale = jnp.sum(jnp.where(sys0.unknown, sys0.diag, 0.0)) / jnp.maximum(jnp.sum(sys0.unknown), 1)
                cpl = pressure.CouplingRows(c_rows, c_src, c_w, c_rhs, scale)
                pc = pressure.preconditioner(sys0, **pc_kw)

                def solve(src, pk, guess):
                    return pressure.solve_coupled(sys0, cpl, pressure.rhs(sys0, parts, pk, src), guess,
                                                  prm.cg_tol, cfg.max_cg_iter, precond=pc)
                return solve

            over_b = ((layer_n > hspec.b_capacity) | (strip_n > hspec.strip_capacity)
                      | (band_n > hspec.band_capacity))
            # a probe support wider than a neighbour list: grow the lists (as for a particle's)
            nl = nl._replace(overflow=nl.overflow | jnp.where(engaged & (support_n > spec.max_neighbors),
                                                               neighbors.OVERFLOW_NEIGHBORS, 0).astype(jnp.int32),
                             needed=nl.needed.at[0].max(jnp.where(engaged, support_n, 0)))
            h_status = h_status | jnp.where(engaged & over_b, HYBRID_OVERFLOW, 0)

        if cfg.pressure_corrections:
            depth = _surface_depth(cfg, geo, x, surface, normal)
            m_i = jnp.einsum("nk,nka->na", coef, -geo.pairs.dx)

        def corrected_problem(p_):
            """Right-hand side and Dirichlet values corrected with the gradient of ``p_``."""
            g = _pressure_gradient(geo, p_, _with_ghosts(p_, nl, n), nb_off, cfg.V)
            # Dirichlet value at the particle, not at the outer layer: p = P - delta (grad p . n),
            # on the upstream surface only. The tail face is Rayleigh-Taylor unstable under the
            # drive and needs it; on the (stable) front, a particle ahead of the face would make
            # its neighbours "deeper", raise their pressure and push itself further out.
            # The guarded rows of dirichlet_rows lie a layer or more deep: they take the value
            # at their depth on every surface.
            pk = jnp.where(upstream | extra, p_known - depth * jnp.sum(g * normal, axis=-1), p_known)
            # first-order defect of the Laplacian where the support is truncated
            return source - jnp.sum(m_i * g, axis=-1), pk

        # each solve starts from its own result of the previous step: a pass moves the pressure
        # far from the previous solve's (about 50 CG iterations from there), but little from
        # the same pass one step earlier
        warm = [p_aux[k] for k in range(cfg.pressure_corrections)] + [p_prev]

        def passes(solve):
            p_, iters_, res_ = solve(source, p_known, warm[0])
            cap = iters_ >= cfg.max_cg_iter
            seen = []
            for k in range(cfg.pressure_corrections):
                seen.append(p_)
                src_k, pk_k = corrected_problem(p_)
                p_, it_k, res_ = solve(src_k, pk_k, warm[k + 1])
                iters_ = iters_ + it_k
                cap = cap | (it_k >= cfg.max_cg_iter)
            return p_, iters_, res_, cap, (jnp.stack(seen) if seen else None)

        if hspec is None:
            p, iters, res, hit_cap, p_aux = passes(plain_solver())
        else:
            p, iters, res, hit_cap, p_aux = jax.lax.cond(engaged, lambda: passes(coupled_solver()),
                                                         lambda: passes(plain_solver()))
        cg_failed = (res > prm.cg_tol * 10.0) | (hit_cap & (res > prm.cg_tol))

        # (6) accelerations with the corrected gradient
        grad_p = _pressure_gradient(geo, p, _with_ghosts(p, nl, n), nb_off, cfg.V)
        a = -grad_p / prm.rho

        # (7), (8)
        v_new = jnp.where(active[:, None], v_star + a * dt, 0.0)
        x_new = jnp.where(active[:, None], x + 0.5 * (v + v_new) * dt, x)

        limited = jnp.int32(0)
        if cfg.has("shifting"):
            with scope("shifting"):
                dr, limited = shift_displacement(geo.pairs, v_new, lam, normal, cfg.V, cfg.h, cfg.d,
                                                 dt, prm.shift_A, max_fraction=cfg.shift_max_fraction)
                dr = jnp.where(active[:, None], dr, 0.0)
                if hspec is not None:
                    # a cut face is not a surface: its one-sided support would shift it into the gap
                    dr = jnp.where(cut[:, None], 0.0, dr)
                _, vgn = neighbors.ghost_positions(spec, nl, x, v_new)
                gv = operators.corrected_vector_gradient(geo.pairs, v_new, jnp.concatenate([v_new, vgn]),
                                                         geo.Ginv, cfg.V)
                v_new = v_new + jnp.einsum("nab,nb->na", gv, dr)
                x_new = x_new + dr

        x_new, v_new, collisions = boundaries.wall_collisions(cfg.conduit.walls, x_new, v_new, active,
                                                              cfg.wall_gap * cfg.d)

        extra_bad = jnp.array(False)
        if hspec is not None:
            xp_before = hs.xp
            hs = _advance_parked(hs, x_new, v_new, p, s_ax, bt, bf, engaged, x_t, x_f, lo, hi, prm, dt)
            extra_bad = jnp.any(hs.parked & ~jnp.all(jnp.isfinite(hs.xp) & jnp.isfinite(hs.vp), axis=-1))
            hs = hs._replace(needed=jnp.maximum(state.hyb.needed, jnp.stack([need_active, layer_n, strip_n, band_n])))
            h_status = h_status | jnp.where(need_active > n, HYBRID_OVERFLOW, 0)

        if cfg.has("monitors"):
            off_g = _ghost_offset_values(cfg, nl, x, geo, prm, v)
            parked = None if hspec is None else (xp_before, hs.pp, hs.parked)
            mon = monitor_pressure(cfg, nl, geo, x, p, active, off_g, parked)
            inner_u = _inner_velocity(cfg, x, v_new, active, surface, upstream, hs)
        else:
            mon, inner_u = jnp.zeros((0,), x.dtype), jnp.zeros((), x.dtype)

        cfl = dt * jnp.sqrt(jnp.max(jnp.sum(v_new * v_new, axis=-1))) / cfg.h
        status, fault = _check(cfg, state, nl, x_new, v_new, p, active, cg_failed, cfl, h_status, extra_bad)
        fatal = status != 0
        new = State(x_new, v_new, p, active, surface, upstream, state.t + dt, state.step + 1, nl,
                    status, fault, state.rebuilds + rebuild.astype(jnp.int32), hs, p_aux)
        keep = state._replace(status=status, fault=fault)
        out = jax.tree_util.tree_map(lambda a_, b_: jnp.where(fatal, a_, b_), keep, new)
        # what a failed build needed survives the freeze, so the host can size the reallocation
        out = out._replace(nbr=out.nbr._replace(needed=jnp.maximum(state.nbr.needed, nl.needed)))
        if hspec is not None:
            out = out._replace(hyb=out.hyb._replace(needed=hs.needed))
        info = StepInfo(out.t, dt, iters, res, cfl, rebuild, limited, collisions, mon, inner_u)
        return out, info

    @scoped("hybrid")
    def _advance_parked(hs, x_new, v_new, p, s_ax, bt, bf, engaged, x_t, x_f, lo, hi, prm, dt):
        """(A7)-(A9) and Eq. (8) for the parked particles; output pressure; volume bookkeeping."""
        axis = jnp.asarray(cfg.conduit.axis, x_new.dtype)
        y_new = hybrid.transverse(cfg.conduit, x_new)
        u_new = jnp.sum(v_new * axis, axis=-1)
        eta_t, zeta_t, ok_t = hybrid.layer_fit(y_new, u_new, bt, hspec.velocity_fit)
        eta_f, zeta_f, ok_f = hybrid.layer_fit(y_new, u_new, bf, hspec.velocity_fit)
        both = ok_t & ok_f
        eta = jnp.where(both, 0.5 * (eta_t + eta_f), jnp.where(ok_t, eta_t, eta_f))
        zeta = jnp.where(both, 0.5 * (zeta_t + zeta_f), jnp.where(ok_t, zeta_t, zeta_f))
        yp = hybrid.transverse(cfg.conduit, hs.xp)
        vp_new = jnp.where(hs.parked[:, None], (eta * yp + zeta)[:, None] * axis, 0.0)
        xp_new = jnp.where(hs.parked[:, None], hs.xp + 0.5 * (hs.vp + vp_new) * dt, hs.xp)
        mean = lambda f, m: jnp.sum(jnp.where(m, f, 0.0)) / jnp.maximum(jnp.sum(m), 1)
        pt, pf = mean(p, bt), mean(p, bf)
        st, sf = mean(s_ax, bt), mean(s_ax, bf)
        sp = cfg.conduit.axial(hs.xp)
        lam_s = jnp.clip((sp - st) / jnp.where(sf > st, sf - st, 1.0), 0.0, 1.0)
        pp = jnp.where(hs.parked, pt + (pf - pt) * lam_s, 0.0)
        dvol = jnp.where(engaged & both, prm.D * dt * (mean(u_new, bf) - mean(u_new, bt)), 0.0)
        return hs._replace(xp=xp_new, vp=vp_new, pp=pp, x_t=x_t, x_f=x_f, engaged=engaged,
                           delta_s=jnp.where(engaged, hi - lo, 0.0), volume_error=hs.volume_error + dvol)

    return init, step


@scoped("monitors")
def _inner_velocity(cfg, x, v, active, surface, upstream, hs=None):
    """Mean axial velocity of the inner slug (between the separation points), m/s.

    The particles between x_t and x_f that are not on a free surface, and the parked
    ones with the hybrid model; NaN when there are none (no inner slug).
    """
    s = cfg.conduit.axial(x)
    x_t, x_f = hybrid.separation_points(s, active, surface, upstream)
    inner = active & ~surface & (s > x_t) & (s < x_f)
    u = jnp.sum(v * cfg.conduit.tangent(x), axis=-1)
    tot, cnt = jnp.sum(jnp.where(inner, u, 0.0)), jnp.sum(inner)
    if hs is not None:
        up = jnp.sum(hs.vp * cfg.conduit.tangent(hs.xp), axis=-1)
        tot, cnt = tot + jnp.sum(jnp.where(hs.parked, up, 0.0)), cnt + jnp.sum(hs.parked)
    return jnp.where(cnt > 0, tot / jnp.maximum(cnt, 1), jnp.nan)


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


def _check(cfg: StepConfig, state: State, nl, x_new, v_new, p, active, cg_failed, cfl,
           extra_status=0, extra_nan=False):
    """Status bits and first-fault record for the step just taken.

    ``extra_status``: bits raised elsewhere (hybrid overflow); ``extra_nan``: a non-finite
    value outside the active buffer (parked particles).
    """
    bad_x = active & ~jnp.all(jnp.isfinite(x_new), axis=-1)
    bad_v = active & ~jnp.all(jnp.isfinite(v_new), axis=-1)
    bad_p = active & ~jnp.isfinite(p)
    outside = jnp.zeros_like(active)
    for wall in cfg.conduit.walls:
        outside = outside | (active & (wall.signed_distance(x_new) < 0))
    nan = jnp.any(bad_x | bad_v | bad_p) | extra_nan
    status = nl.overflow | extra_status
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
