"""Scenes: geometry, fluid, physics, solver settings and declared effects.

A :class:`Scene` is plain data. :meth:`Scene.validate` checks it and raises a
:class:`SceneError` naming the parameter and the fix; :meth:`Scene.build`
turns it into the static :class:`~jslug.step.StepConfig`, the traced
:class:`~jslug.step.Params` and the initial particle arrays. Scenes round-trip
through TOML (:meth:`Scene.to_toml`, :func:`load_scene`).

Time-step limit (stated once, used in validation and at run time): the CFL
number ``C = dt U / h`` must not exceed ``solver.cfl_max`` (default 0.5; the
paper's Sec. 4 runs reach about 0.37). Before a run, U is estimated as the
largest of the initial speed, the dynamic-pressure speed ``sqrt(2 |P| / rho)``
and the free-fall speed ``sqrt(2 |g| extent)`` over the fluid's extent; during
a fixed-dt run the measured max speed is used and the run stops past the limit.

Artificial viscosity rule (``nu = "auto"``): nu = NU_ALPHA h sqrt(2 |P| / rho), with
NU_ALPHA = 0.02 and h = 1.5 d (:func:`auto_viscosity`; why, in :mod:`jslug.scenes`).
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace

import jax.numpy as jnp
import numpy as np

from . import neighbors
from .effects import registry as effect_registry
from .errors import SceneError, check_keys
from .geometry import Conduit, conduit_from_dict, gravity_vector, straight_pipe
from .kernels import SUPPORT_PER_H, smoothing_length
from .step import Params, StepConfig
from .step.types import ParticleSettings, PressureSettings, TimeSettings


@dataclass
class Block:
    """A rectangle [x0, x0 + length] x [y0, y0 + height] (m) filled on the hexagonal lattice.

    Rows are ``d sqrt(3)/2`` apart and centred in the height; each row holds
    ``round(length / d) + 1`` particles starting at x0, odd rows shifted by ``d/2``
    (so the lattice spans [x0, x0 + length + d/2]). This reproduces the paper's
    counts: 9223 for 2 m x 0.1 m at d = 5 mm, 46,023 for 1 m x 0.01 m at 0.5 mm.
    """

    x0: float
    y0: float
    length: float
    height: float
    velocity: tuple = (0.0, 0.0)


def hex_block(block: Block, d: float):
    """Particle positions (n, 2) of a :class:`Block` on the hexagonal lattice with spacing d."""
    dy = d * math.sqrt(3.0) / 2.0
    rows = int(math.floor(block.height / dy + 1e-9))
    cols = int(round(block.length / d)) + 1
    if rows < 1 or cols < 1:
        raise SceneError(f"Block {block} holds no particle at d = {d}: make it larger than d")
    y_margin = (block.height - (rows - 1) * dy) / 2.0
    x_margin = 0.0
    pts = []
    for r in range(rows):
        xs = block.x0 + x_margin + (d / 2.0 if r % 2 else 0.0) + d * np.arange(cols)
        pts.append(np.stack([xs, np.full(cols, block.y0 + y_margin + r * dy)], axis=1))
    return np.concatenate(pts)


@dataclass
class Solver:
    """Numerical settings. Capacities left at 0 are sized automatically.

    Named presets (:data:`SOLVER_PRESETS`: 'fast', 'balanced', 'accurate'):
    ``Solver.from_preset('fast')``, ``solver.with_preset('fast')``, ``Scene(solver='fast')``,
    ``solver = "fast"`` in a scene file, ``jslug run --solver fast``.

    cg_tol: relative PPE residual; max_cg_iter: CG iteration cap.
    coarse_nodes: axial coarse-space size of the CG preconditioner (0: Jacobi only); 'auto'
        (default): one node per 4 kernel supports of the particles' initial axial extent, plus 2,
        between COARSE_NODES_MIN and COARSE_NODES_MAX (:meth:`Scene.coarse_node_count`).
    coarse_nodes_across: nodes of the coarse space across the conduit (1: hats of the axial
        coordinate only); 'auto' (default): one per 4 kernel supports of the initial particles'
        extent across, plus 1 (bilinear hats on a grid), or 1 where that gives fewer than 3
        (a pipe at D/d of 12 or less); 'auto' keeps the grid to COARSE_NODES_MAX nodes by fewer
        nodes across (a long slug falls back to axial hats; :meth:`Scene.coarse_grid`).
    coarse_refresh: the preconditioner's coarse part (its hats, coarse inverses and the compatible
        increment's diagonal) is built every coarse_refresh steps (default 8) and on every move
        of particles between buffer slots (the hybrid model); the steps between reuse it with
        their own unknown rows and compact diagonal. It only steers CG, which stops at the same
        tolerance; 1 builds it every step.
    pressure_corrections: extra PPE passes (surface depth, Laplacian defect); 0: plain scheme.
    projection_guard: an interior particle next to the free surface with a truncated support
        (lambda <= 0.75) and a wrong-signed projection self-coupling (D G)_ii becomes a
        free-surface (Dirichlet) row; False leaves Marrone's classification alone; 'auto'
        (default): on with the paper's scheme, off with the compatible one
        (:attr:`guard_on`). With interior rows there the paper's discrete projection amplifies
        velocity fields every step (particles run away at ragged tails); the compatible
        scheme's cannot, so it needs no guard. See jslug/free_surface.py, jslug/stability.py.
    scheme: the discrete operators: 'compatible' (default: the gradient of the pressure
        increment is the negative adjoint of the corrected divergence, a projection that cannot
        amplify velocity fields on any particle configuration; docs/theory.md) or 'paper' (the
        corrected divergence and gradient of Eqs. 5-6 with the compact Laplacian, as printed).
    stabilization: the compatible scheme's pressure stabilisation eps > 0 (the compact Laplacian
        added to D D^T; without it D D^T is singular on the wide stencil's checkerboard modes).
    divergence_at: where the compatible projection's constraint D v = 0 holds: 'start'
        (default: on the step's start configuration, as the paper's scheme) or 'end' (to
        first order in dt on the end configuration: curved-wall images' velocities mirrored in
        the wall normal where each particle ends the step, and in the interior
        D v = dt tr(grad v grad v), the divergence on the start configuration of a field that
        is divergence-free on the end one). 'end' carries the centripetal pressure of bends
        (docs/theory.md, section 5); compatible scheme only.
    density_relaxation: share of a particle's kernel-sum error the PPE removes per step (0: off).
        Only for lattices that fit the walls (rows dy/2 from each wall): a mismatched
        wall row reads as a density error and is pushed violently into place. Validation
        refuses a misfit and names the nearest fitting d = D / (n sqrt(3)/2).
    adaptive_dt: pick dt each step from cfl_target (scene dt is the maximum).
    dt_floor: an adaptive run stops (status 'failed', with the fault) when the CFL step
        falls below dt_floor x dt: a particle has run away.
    wall_gap: a particle closer to a wall than wall_gap d while moving towards it collides
        (loses its normal velocity and is put back at wall_gap d).
    cfl_max: fixed-dt runs stop above this CFL number dt max|v| / h.
    skin: Verlet skin in units of d (default 0.8).  shift_A: shifting coefficient A.
    neighbor_list: 'two_level' (default: the Verlet list holds candidates, ``candidate_capacity``
        a particle, and every step they are compacted to the entries within the kernel
        support, ``max_neighbors`` a particle, which the operators read; a wider skin then
        costs one pass a step; jslug/neighbors.py) or 'one_level' (one Verlet list, entries
        within the kernel support plus the skin, read by every operator; skin 0.4 suits it).
    candidate_capacity: a two-level list's candidates per particle (0: sized automatically).
    dtype: 'float64' (default) or 'float32'.
    hybrid_delta_omega, hybrid_delta_b: the hybrid model's Dw and Db (Appendix A) in units
        of h (paper: 20 and 2). Db must cover the kernel support (>= sqrt(18/5)).
    hybrid_margin: inner length beyond 2 (Dw + Db), in units of h, before the model engages.
    hybrid_capacity: active-buffer slots (0: the front and tail parts plus 15%); it grows
        on overflow. hybrid_velocity_fit: 'extremes' (paper, A7) or 'least_squares'.
    hybrid_cut_faces: how the boundary layers B_t, B_f move: 'block' (default: with the
        parked block's velocity, Eq. A8, after their 2D velocities made the fits, so the 2D
        solve sees the cut faces as moving boundaries and no parked particle meets an
        active one) or 'solved' (the paper: with their 2D velocities, while the parked
        particles beside them move with the fit).
    hybrid_krylov: the Krylov method of the coupled (A6) system, which the coupling rows make
        non-symmetric: 'gmres' (default: restarted GMRES(32), one matvec an iteration, a
        residual that cannot grow within a cycle) or 'bicgstab' (two matvecs an iteration;
        it can break down or stagnate, and restarts).
    monitor_window: length of the moving time average of the monitor pressure (Eq. 15), s.
    """

    cg_tol: float = 1e-8
    max_cg_iter: int = 1000
    coarse_nodes: int | str = "auto"
    coarse_nodes_across: int | str = "auto"
    coarse_refresh: int = 8
    pressure_corrections: int = 2
    projection_guard: bool | str = "auto"
    scheme: str = "compatible"
    stabilization: float = 0.1
    divergence_at: str = "start"
    density_relaxation: float = 0.0
    adaptive_dt: bool = False
    cfl_max: float = 0.5
    cfl_target: float = 0.25
    dt_floor: float = 1e-3
    wall_gap: float = 0.25
    skin: float = 0.8
    shift_A: float = 1.0
    shift_max_fraction: float = 0.1
    dtype: str = "float64"
    max_neighbors: int = 0
    neighbor_list: str = "two_level"
    candidate_capacity: int = 0
    column_capacity: int = 0
    ghost_capacity: int = 0
    hybrid_delta_omega: float = 20.0
    hybrid_delta_b: float = 2.0
    hybrid_margin: float = 4.0
    hybrid_capacity: int = 0
    hybrid_velocity_fit: str = "extremes"
    hybrid_cut_faces: str = "block"
    hybrid_krylov: str = "gmres"
    monitor_window: float = 5e-3

    @property
    def guard_on(self) -> bool:
        """Whether the projection guard is applied: ``projection_guard``, with 'auto' resolved
        (on with the paper's scheme, off with the compatible one)."""
        if self.projection_guard == "auto":
            return self.scheme == "paper"
        return bool(self.projection_guard)

    @classmethod
    def from_preset(cls, name: str, **overrides) -> "Solver":
        """Default settings with the named preset (:data:`SOLVER_PRESETS`) and then ``overrides`` applied."""
        return cls().with_preset(name, **overrides)

    def with_preset(self, name: str, **overrides) -> "Solver":
        """A copy with the preset's fields set (the others kept), then ``overrides``."""
        if name not in SOLVER_PRESETS:
            raise SceneError(f"unknown solver preset {name!r}; known presets: {', '.join(SOLVER_PRESETS)}")
        check_keys("solver", overrides, {f.name for f in fields(Solver)})
        return replace(self, **{**SOLVER_PRESETS[name]["fields"], **overrides})


# Named solver settings, from the accuracy-cost study (benchmarks/accuracy_cost.py,
# benchmarks/results/accuracy_cost.md). They set the pressure solve only: the error a run
# makes is mostly the particle spacing d's and the time step dt's, which are the scene's
# (the study's table gives their cost). Error and cost are those measured in the study.
SOLVER_PRESETS = {
    "fast": {"fields": {"cg_tol": 1e-4, "pressure_corrections": 1},
             "summary": "loose PPE tolerance, one correction pass"},
    "balanced": {"fields": {"cg_tol": 1e-6, "pressure_corrections": 2},
                 "summary": "PPE to 1e-6, both correction passes"},
    "accurate": {"fields": {"cg_tol": 1e-10, "pressure_corrections": 2, "max_cg_iter": 4000},
                 "summary": "PPE to 1e-10, both correction passes"},
}


#: the Solver fields that size the neighbour search's buffers (0: sized automatically), and with
#: the hybrid model's active buffer all the capacities a scene may set (a reallocation grows them)
NEIGHBOR_CAPACITIES = ("max_neighbors", "candidate_capacity", "column_capacity", "ghost_capacity")
CAPACITY_FIELDS = NEIGHBOR_CAPACITIES + ("hybrid_capacity",)

DEFAULT_EFFECTS = ("gravity", "friction", "free_surface", "shifting", "drive")

#: ``coarse_nodes = "auto"``: the fewest and the most axial coarse-space nodes. Past about 512 the
#: dense coarse inverses (two a build, every solver.coarse_refresh steps) and their products (one an
#: iteration) cost more than they save.
COARSE_NODES_MIN, COARSE_NODES_MAX = 16, 512
#: ``coarse_nodes_across``: the most nodes across (an explicit value; 'auto' keeps to the same bound)
COARSE_ACROSS_MAX = 32
#: ``coarse_refresh``: the most steps between two builds of the preconditioner's coarse part
COARSE_REFRESH_MAX = 64

#: the artificial viscosity's coefficient: nu = NU_ALPHA h sqrt(2 |P| / rho) (``nu = "auto"``)
NU_ALPHA = 0.02

#: a wall row fits when its distance from the wall differs from half the row spacing dy by
#: at most this fraction of dy (per wall: the presets' test |D - n dy| < 0.05 dy)
WALL_ROW_TOLERANCE = 0.025


def auto_viscosity(d: float, P: float, rho: float) -> float:
    """The presets' artificial viscosity nu = NU_ALPHA h sqrt(2 |P| / rho), m^2/s (h = 1.5 d, m;
    P in Pa, rho in kg/m^3): what ``nu = "auto"`` resolves to."""
    h = smoothing_length(d)
    return NU_ALPHA * h * math.sqrt(2.0 * abs(P) / rho)


@dataclass
class Scene:
    """Everything a run needs. SI units.

    Args:
        name: label stored with results.
        d: initial particle spacing, m (required in a scene file).
        D: conduit height (hydraulic diameter in Eq. 3), m; ``None`` for no conduit.
        conduit: walls and axial direction; default: straight pipe of height D.
        blocks: fluid blocks filled on the hexagonal lattice.
        positions, velocities: explicit particles (n, 2) in addition to blocks.
        rho: density, kg/m^3.  P: driving pressure at the tail, Pa.  f: friction factor.
        g: gravitational acceleration, m/s^2.  theta: conduit inclination, rad
            (gravity is (-g sin theta, -g cos theta) in the pipe frame).
        nu: kinematic viscosity of the 'viscosity' effect, m^2/s, or ``"auto"``: the presets'
            rule nu = NU_ALPHA h sqrt(2 |P| / rho) with NU_ALPHA = 0.02 and h = 1.5 d
            (:func:`auto_viscosity`), resolved when the scene is built (:attr:`resolved_nu`),
            so that it follows d, P and rho when they are changed. A sweep over P or rho
            resolves it per member; :func:`jslug.gradients.run_function` holds it at the
            scene's value.
        dt: time step, s.  t_end: end time, s.  output_interval: time between outputs, s.
        effects: declared effects (one name may be given as a string), from
            :data:`jslug.effects.registry.KNOWN_EFFECTS`: 'gravity', 'friction' (Eq. 3),
            'free_surface' (required), 'shifting', 'drive' (P at the tail), 'viscosity' (nu),
            'hybrid' (Appendix A), 'bends' (curved walls), 'monitors' (Eqs. 14-15). Undeclared effects are not computed (their code is not traced).
        solver: :class:`Solver` settings, a dict of its fields (the others at their defaults),
            or the name of a preset (:data:`SOLVER_PRESETS`: 'fast', 'balanced', 'accurate').
        particle_volume: volume (area) per particle, m^2; default the hexagonal
            lattice's d^2 sqrt(3)/2. Set it for explicit positions on another
            lattice (d^2 for a square one).
        monitors: monitor points [(x, y), ...], m, where the pressure of Eq. (14) is
            recorded every step (needs the 'monitors' effect).
    """

    name: str = "scene"
    d: float = 1e-3
    D: float | None = None
    conduit: Conduit | None = None
    blocks: list = field(default_factory=list)
    positions: np.ndarray | None = None
    velocities: np.ndarray | None = None
    rho: float = 1000.0
    P: float = 0.0
    f: float = 0.0
    g: float = 9.81
    theta: float = 0.0
    nu: float | str = 0.0
    dt: float = 1e-5
    t_end: float = 0.1
    output_interval: float = 0.01
    effects: tuple = DEFAULT_EFFECTS
    solver: Solver = field(default_factory=Solver)
    particle_volume: float | None = None
    monitors: list = field(default_factory=list)

    # ------------------------------------------------------------------ derived
    def __post_init__(self):
        if isinstance(self.solver, str):
            self.solver = Solver.from_preset(self.solver)
        elif isinstance(self.solver, dict):  # the defaults with these fields set
            check_keys("solver", self.solver, {f.name for f in fields(Solver)})
            self.solver = Solver(**self.solver)
        if isinstance(self.effects, str):  # effects = "gravity": one effect, not its letters
            self.effects = (self.effects,)

    @property
    def resolved_nu(self) -> float:
        """Kinematic viscosity nu, m^2/s: ``nu``, or the value of ``nu = "auto"``
        (:func:`auto_viscosity` of d, P, rho; NaN while one of them is invalid)."""
        if isinstance(self.nu, str) and self.nu == "auto":
            try:
                return auto_viscosity(self.d, self.P, self.rho)
            except (TypeError, ValueError, ZeroDivisionError):
                return math.nan
        return self.nu

    @property
    def h(self) -> float:
        return smoothing_length(self.d)

    @property
    def H(self) -> float:
        return SUPPORT_PER_H * self.h

    @property
    def volume_per_particle(self) -> float:
        """Particle volume V, m^2: ``particle_volume`` or the hexagonal-lattice area d^2 sqrt(3)/2."""
        if self.particle_volume is not None:
            return float(self.particle_volume)
        return self.d * self.d * math.sqrt(3.0) / 2.0

    def lattice_kernel_sum(self) -> float:
        """Kernel sum sum_j V K_ij of the undisturbed lattice (hexagonal, or square when
        ``particle_volume`` is d^2): the reference of the density relaxation."""
        from .kernels import wendland
        k = np.arange(-8, 9)
        if self.particle_volume is not None and abs(self.particle_volume - self.d**2) < 1e-12 * self.d**2:
            X, Y = np.meshgrid(k * self.d, k * self.d)
        else:
            I, J = np.meshgrid(k, k)
            X, Y = (I + 0.5 * (J % 2)) * self.d, J * self.d * math.sqrt(3.0) / 2.0
        r = np.hypot(X, Y).ravel()
        return float(self.volume_per_particle * np.sum(np.asarray(wendland(jnp.asarray(r), self.H))))

    def get_conduit(self) -> Conduit:
        if self.conduit is not None:
            return self.conduit
        if self.D is None:
            return Conduit()
        return straight_pipe(self.D)

    def particles(self):
        """Initial positions (n, 2) and velocities (n, 2) of all particles, m and m/s."""
        xs, vs = [], []
        for b in self.blocks:
            if not isinstance(b, Block):
                raise SceneError(f"blocks must hold jslug.scene.Block objects, got {type(b).__name__}")
            p = hex_block(b, self.d)
            xs.append(p)
            vs.append(np.broadcast_to(np.asarray(b.velocity, float), p.shape))
        if self.positions is not None:
            p = np.asarray(self.positions, float).reshape(-1, 2)
            xs.append(p)
            v = np.zeros_like(p) if self.velocities is None else np.asarray(self.velocities, float).reshape(-1, 2)
            if v.shape != p.shape:
                raise SceneError(f"velocities has shape {v.shape} but positions has {p.shape}: give one velocity per particle")
            vs.append(v)
        if not xs:
            raise SceneError("the scene has no fluid: add a Block to `blocks` or give `positions`")
        return np.concatenate(xs), np.concatenate(vs)

    def gravity(self) -> tuple:
        return gravity_vector(self.g, self.theta)

    def velocity_scale(self) -> float:
        """Speed U used by the pre-run CFL check (module docstring), m/s."""
        x, v = self.particles()
        extent = float(np.max(np.ptp(x, axis=0))) if len(x) > 1 else 0.0
        u = float(np.max(np.hypot(v[:, 0], v[:, 1]))) if len(v) else 0.0
        g = abs(self.g) if "gravity" in self.effects else 0.0
        p = abs(self.P) if "drive" in self.effects else 0.0
        return max(u, math.sqrt(2.0 * p / self.rho), math.sqrt(2.0 * g * extent))

    def max_stable_dt(self) -> float:
        """Largest dt the pre-run CFL check accepts, s."""
        U = self.velocity_scale()
        return math.inf if U == 0 else self.solver.cfl_max * self.h / U

    # --------------------------------------------------------------- validation
    def validate(self) -> "Scene":
        """Check every parameter; raise :class:`SceneError` naming the first bad one."""
        def finite_pos(name, val, allow_zero=False):
            if not isinstance(val, (int, float)) or isinstance(val, bool) or not math.isfinite(val) \
                    or (val < 0 if allow_zero else val <= 0):
                need = "non-negative" if allow_zero else "positive"
                raise SceneError(f"{name} must be a {need} finite number, got {val!r}")

        finite_pos("d (particle spacing, m)", self.d)
        finite_pos("rho (density, kg/m^3)", self.rho)
        finite_pos("dt (time step, s)", self.dt)
        finite_pos("t_end (end time, s)", self.t_end)
        finite_pos("output_interval (s)", self.output_interval)
        finite_pos("f (friction factor)", self.f, allow_zero=True)
        finite_pos("g (gravitational acceleration, m/s^2)", self.g, allow_zero=True)
        if self.particle_volume is not None:
            finite_pos("particle_volume (m^2)", self.particle_volume)
        if not (isinstance(self.P, (int, float)) and math.isfinite(self.P)):
            raise SceneError(f"P (driving pressure, Pa) must be finite, got {self.P!r}")
        if isinstance(self.nu, str):
            if self.nu != "auto":
                raise SceneError(f"nu (kinematic viscosity, m^2/s) must be a non-negative number or \"auto\" "
                                 f"(the presets' rule NU_ALPHA h sqrt(2 |P| / rho)), got {self.nu!r}")
        else:
            finite_pos("nu (kinematic viscosity, m^2/s)", self.nu, allow_zero=True)
        if not (isinstance(self.theta, (int, float)) and math.isfinite(self.theta) and abs(self.theta) <= math.pi / 2):
            raise SceneError(f"theta (inclination, rad) must be within [-pi/2, pi/2], got {self.theta!r}")
        if self.D is not None:
            finite_pos("D (conduit diameter, m)", self.D)
            if self.D / self.d < 6.0:
                raise SceneError(
                    f"d = {self.d} m is too coarse for the conduit D = {self.D} m: {self.D / self.d:.1f} "
                    f"particles across, at least 6 needed; choose d <= {self.D / 6:.3g} m")
        self._validate_blocks()
        self._validate_solver(finite_pos)
        s = self.solver
        effect_registry.validate(self)
        if self.output_interval < self.dt * (1 - 1e-9):
            raise SceneError(f"output_interval = {self.output_interval} s is shorter than dt = {self.dt} s: "
                             "make it at least one time step")
        if not s.adaptive_dt:
            ratio = self.output_interval / self.dt
            if abs(ratio - round(ratio)) > 1e-6 * ratio:
                raise SceneError(f"output_interval = {self.output_interval} s is not a whole number of "
                                 f"time steps dt = {self.dt} s: choose a multiple of dt")
        x, v = self.particles()
        if not np.all(np.isfinite(x)) or not np.all(np.isfinite(v)):
            raise SceneError("particle positions and velocities must be finite")
        conduit = self.get_conduit()
        gaps = []
        for k, wall in enumerate(conduit.walls):
            sd = np.asarray(wall.signed_distance(jnp.asarray(x)))
            if np.any(sd <= 0):
                i = int(np.argmin(sd))
                raise SceneError(f"particle {i} at {x[i].tolist()} lies outside wall {k} ({wall}) by "
                                 f"{-sd[i]:.3g} m: move the fluid inside the conduit")
            gaps.append(float(np.min(sd)))
        if s.density_relaxation > 0:
            self._check_wall_rows(gaps)
        dmin, i, j = _closest_pair(x, self.d)
        if dmin < 0.5 * self.d:
            raise SceneError(f"particles {i} and {j} overlap (distance {dmin:.3g} m < d/2 = {self.d / 2:.3g} m): "
                             "blocks must not overlap and explicit positions must be at least d/2 apart")
        if not s.adaptive_dt and self.dt > self.max_stable_dt() * (1 + 1e-9):
            raise SceneError(
                f"dt = {self.dt} s is past the stability estimate: CFL = dt U / h with U = "
                f"{self.velocity_scale():.3g} m/s and h = {self.h:.3g} m gives "
                f"{self.dt * self.velocity_scale() / self.h:.3g} > solver.cfl_max = {s.cfl_max}; "
                f"use dt <= {self.max_stable_dt():.3g} s or solver.adaptive_dt = true")
        return self

    def _validate_blocks(self):
        """Every block: a finite corner, a positive finite length and height, a finite velocity."""
        def num(v):
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        for n, b in enumerate(self.blocks):
            if not isinstance(b, Block):
                raise SceneError(f"blocks must hold jslug.scene.Block objects, got {type(b).__name__}")
            for key in ("x0", "y0"):
                if not num(getattr(b, key)):
                    raise SceneError(f"blocks[{n}].{key} (corner, m) must be a finite number, got {getattr(b, key)!r}")
            for key, what in (("length", "along the pipe"), ("height", "across it")):
                val = getattr(b, key)
                if not (num(val) and val > 0):
                    eg = self.D if key == "height" and self.D else 10 * self.d
                    raise SceneError(f"blocks[{n}].{key} (m, {what}) must be a positive finite number, got {val!r}: "
                                     f"give the fluid rectangle its size (e.g. {key} = {eg:.3g}) or remove the block")
            vel = b.velocity
            if not (isinstance(vel, (tuple, list)) and len(vel) == 2 and all(num(c) for c in vel)):
                raise SceneError(f"blocks[{n}].velocity (m/s) must be two finite numbers [vx, vy], got {vel!r}")

    def _lattice_rows(self):
        """(square lattice?, row spacing dy, m) of this scene's lattice."""
        square = self.particle_volume is not None and abs(self.particle_volume - self.d**2) < 1e-12 * self.d**2
        return square, (self.d if square else self.d * math.sqrt(3.0) / 2.0)

    def _check_wall_rows(self, gaps):
        """Density relaxation needs wall rows dy/2 from every wall the particles reach (``gaps``:
        the particles' smallest distance from each wall, m); raise naming both fixes."""
        square, dy = self._lattice_rows()
        for k, gap in enumerate(gaps):
            if gap >= self.H or abs(gap - 0.5 * dy) <= WALL_ROW_TOLERANCE * dy:
                continue  # out of the kernel's reach, or a fitting row
            s = self.solver
            msg = (f"solver.density_relaxation = {s.density_relaxation} needs a lattice that fits the walls "
                   f"(the outer rows half a row spacing, {0.5 * dy:.4g} m, from each wall), but at d = {self.d} m "
                   f"the particles nearest wall {k} are {gap:.4g} m from it: the density relaxation reads the "
                   f"misfit as a density error and pushes the wall rows violently into place (the run stops "
                   f"within a few steps on the CFL check). Set solver.density_relaxation = 0")
            if self.D:
                rule = "D / n" if square else "D / (n sqrt(3)/2)"
                n0 = self.D / dy
                per = (lambda n: self.D / n) if square else (lambda n: self.D / (n * math.sqrt(3.0) / 2.0))
                ns = [n for n in sorted({max(1, math.floor(n0)), max(1, math.ceil(n0))})
                      if abs(per(n) - self.d) > 1e-9 * self.d]
                if ns:
                    near = " or ".join(f"{per(n):.10g} m ({n} rows)" for n in ns)
                    msg += f", or choose d = {rule} for a whole number n of rows across D = {self.D} m: d = {near}"
                else:  # d fits D: the fluid does not fill the pipe's height
                    msg += (f", or let the fluid fill the pipe's height (a block with y0 = 0 and height = D = "
                            f"{self.D} m)")
            else:
                msg += ", or place the outer rows half a row spacing from the walls"
            raise SceneError(msg)

    def _validate_solver(self, finite_pos):
        """The solver settings (Solver's fields)."""
        s = self.solver
        if not isinstance(s, Solver):
            raise SceneError(f"solver must be a jslug.Solver or a preset name ({', '.join(SOLVER_PRESETS)}), "
                             f"got {type(s).__name__}")
        if s.dtype not in ("float64", "float32"):
            raise SceneError(f"solver.dtype must be 'float64' or 'float32', got {s.dtype!r}")
        finite_pos("solver.cg_tol", s.cg_tol)
        if s.dtype == "float32" and s.cg_tol < 1e-6:
            # the residual of a float32 PPE stalls near its rounding level (eps = 1.2e-7 times
            # the operator's condition): CG would run to its cap at the first step
            raise SceneError(f"solver.cg_tol = {s.cg_tol:g} cannot be met in float32 (solver.dtype), whose "
                             f"residuals stall near 1e-7: set solver.cg_tol = 1e-5 (tested) or looser, "
                             f"or use float64")
        finite_pos("solver.cfl_max", s.cfl_max)
        finite_pos("solver.cfl_target", s.cfl_target)
        if not (isinstance(s.wall_gap, (int, float)) and 0 <= s.wall_gap < 1):
            raise SceneError(f"solver.wall_gap must be in [0, 1) (units of d), got {s.wall_gap!r}")
        if not (isinstance(s.dt_floor, (int, float)) and 0 <= s.dt_floor < 1):
            raise SceneError(f"solver.dt_floor must be in [0, 1) (a fraction of dt), got {s.dt_floor!r}")
        finite_pos("solver.skin (in units of d)", s.skin)
        if s.neighbor_list not in ("one_level", "two_level"):
            raise SceneError(f"solver.neighbor_list must be 'two_level' (the default: a Verlet list of candidates "
                             f"compacted to the kernel support every step) or 'one_level' (one Verlet list), "
                             f"got {s.neighbor_list!r}")
        for name in NEIGHBOR_CAPACITIES:
            val = getattr(s, name)
            if not (isinstance(val, int) and not isinstance(val, bool) and val >= 0):
                raise SceneError(f"solver.{name} must be a whole number >= 0 (0: sized automatically), got {val!r}")
        if s.candidate_capacity and s.neighbor_list != "two_level":
            raise SceneError(f"solver.candidate_capacity = {s.candidate_capacity} sizes a two-level list's "
                             f"candidates: set solver.neighbor_list = 'two_level', or leave candidate_capacity "
                             f"at 0")
        finite_pos("solver.shift_A", s.shift_A, allow_zero=True)
        finite_pos("solver.density_relaxation", s.density_relaxation, allow_zero=True)
        if not (isinstance(s.projection_guard, bool) or s.projection_guard == "auto"):
            raise SceneError(f"solver.projection_guard must be true, false (Marrone's free-surface "
                             f"classification alone) or 'auto' (on with the paper's scheme only), "
                             f"got {s.projection_guard!r}")
        from .step.stages import SCHEMES
        if s.scheme not in SCHEMES:
            raise SceneError(f"solver.scheme must be one of {', '.join(repr(k) for k in SCHEMES)}, got {s.scheme!r}")
        if s.divergence_at not in ("start", "end"):
            raise SceneError(f"solver.divergence_at must be 'start' (the projection's constraint on the step's "
                             f"start configuration, the default) or 'end' (on its end configuration, to first "
                             f"order in dt), got {s.divergence_at!r}")
        if s.divergence_at == "end" and s.scheme != "compatible":
            raise SceneError("solver.divergence_at = 'end' is a form of the compatible scheme's projection: "
                             f"set solver.scheme = 'compatible' (got {s.scheme!r}) or divergence_at = 'start'")
        if not (isinstance(s.stabilization, (int, float)) and math.isfinite(s.stabilization)
                and 0 < s.stabilization <= 10):
            raise SceneError(f"solver.stabilization must be a number in (0, 10] (the compatible scheme's "
                             f"pressure stabilisation, e.g. 0.1; 0 leaves D D^T singular on the wide stencil's "
                             f"checkerboard modes and CG does not converge), got {s.stabilization!r}")
        if s.density_relaxation > 0.5:
            raise SceneError(f"solver.density_relaxation = {s.density_relaxation} overcorrects (values above "
                             "0.5 oscillate): use a value in [0, 0.5], e.g. 0.05")
        if not (s.coarse_nodes == "auto" or (isinstance(s.coarse_nodes, int) and not isinstance(s.coarse_nodes, bool)
                                             and (s.coarse_nodes == 0 or s.coarse_nodes >= 2))):
            raise SceneError(f"solver.coarse_nodes must be 'auto', 0 (Jacobi only) or an integer >= 2, "
                             f"got {s.coarse_nodes!r}")
        ca = s.coarse_nodes_across
        if not (ca == "auto" or (isinstance(ca, int) and not isinstance(ca, bool) and 1 <= ca <= COARSE_ACROSS_MAX)):
            raise SceneError(f"solver.coarse_nodes_across must be 'auto' or an integer from 1 (axial hats only) "
                             f"to {COARSE_ACROSS_MAX}, got {ca!r}")
        if not (isinstance(s.coarse_refresh, int) and not isinstance(s.coarse_refresh, bool)
                and 1 <= s.coarse_refresh <= COARSE_REFRESH_MAX):
            raise SceneError(f"solver.coarse_refresh must be an integer from 1 (the preconditioner's coarse part "
                             f"built every step) to {COARSE_REFRESH_MAX}, got {s.coarse_refresh!r}; e.g. 8")
        if not (isinstance(s.pressure_corrections, int) and 0 <= s.pressure_corrections <= 5):
            raise SceneError(f"solver.pressure_corrections must be an integer from 0 to 5, got {s.pressure_corrections!r}")
        if not (isinstance(s.max_cg_iter, int) and s.max_cg_iter >= 1):
            raise SceneError(f"solver.max_cg_iter must be a positive integer, got {s.max_cg_iter!r}")

    def hybrid_spec(self, n_total: int, x=None, grow: dict | None = None):
        """(HybridSpec, active capacity) for this scene's particles ``x`` (n_total of them)."""
        from .hybrid import HybridSpec
        s, grow = self.solver, grow or {}
        h, d = self.h, self.d
        dw, db = s.hybrid_delta_omega * h, s.hybrid_delta_b * h
        V = self.volume_per_particle
        if x is None:
            x, _ = self.particles()
        conduit = self.get_conduit()
        sx = np.asarray(conduit.axial(jnp.asarray(x)))
        width = self.D if self.D else float(np.ptp(np.asarray(jnp.asarray(x) @ jnp.asarray(conduit.axis)[::-1])))
        per_strip = (db + 2 * self.H) * width / V
        b_cap = grow.get("hybrid_b_capacity", int(math.ceil(1.4 * db * width / V)) + 16)
        strip_cap = grow.get("hybrid_strip_capacity", int(math.ceil(1.4 * per_strip)) + 16)
        # a probe's band |y - y_q| < H of a strip, doubled where wall images fall in it
        band_cap = grow.get("hybrid_band_capacity", int(math.ceil(2.0 * 2 * self.H * (db + 2 * self.H) / V)) + 16)
        reach = dw + db
        rng = conduit.hybrid_range() if hasattr(conduit, "hybrid_range") else (-math.inf, math.inf)
        in_piece = rng is not None and len(sx) and sx.min() >= rng[0] and sx.max() <= rng[1]
        if not in_piece:
            # the slug starts outside the straight piece the model may use (Sec. 5: in the
            # dip): every particle is active until it engages (simulate shrinks the buffer then)
            auto = n_total
        elif np.ptp(sx) > 2 * reach + s.hybrid_margin * h:
            outer = int(np.sum((sx <= sx.min() + reach + 2 * d) | (sx >= sx.max() - reach - 2 * d)))
            auto = min(n_total, int(math.ceil(1.15 * outer)) + 32)
        else:
            auto = n_total
        na = grow.get("hybrid_capacity", s.hybrid_capacity or auto)
        return HybridSpec(total=n_total, delta_omega=dw, delta_b=db, b_capacity=b_cap, strip_capacity=strip_cap,
                          band_capacity=band_cap,
                          velocity_fit=s.hybrid_velocity_fit, cut_faces=s.hybrid_cut_faces,
                          krylov=s.hybrid_krylov), int(na)

    # ------------------------------------------------------------------- build
    def coarse_node_count(self, x=None) -> int:
        """The axial coarse space's node count: ``solver.coarse_nodes``, or for 'auto'
        ceil(extent / (4 H)) + 2 between COARSE_NODES_MIN and COARSE_NODES_MAX, the extent being
        that of the initial particles' axial coordinate (x: those particles, default
        :meth:`particles`).

        The preconditioner's nodes are at least 4 H apart (closer ones hold too few
        particles); with 64 fixed nodes a slug longer than 63 such widths got wider ones, and
        its CG iterations grew with its length (a 40k-particle slug at D/d = 8, L0 = 5.6 m:
        126 iterations a step with 64 nodes, 46 with 393)."""
        cn = self.solver.coarse_nodes
        if cn != "auto":
            return int(cn)
        if x is None:
            x, _ = self.particles()
        s = np.asarray(self.get_conduit().axial(jnp.asarray(x)))
        extent = float(s.max() - s.min()) if len(s) else 0.0
        return int(min(COARSE_NODES_MAX, max(COARSE_NODES_MIN, math.ceil(extent / (4.0 * self.H)) + 2)))

    def coarse_grid(self, x=None) -> tuple:
        """(axial nodes, nodes across) of the PPE preconditioner's coarse space.

        Axial: :meth:`coarse_node_count`. Across: ``solver.coarse_nodes_across``, or for
        'auto' ceil(extent / (4 H)) + 1 of the initial particles' across coordinate, at most
        COARSE_ACROSS_MAX and at most COARSE_NODES_MAX // axial (the grid's coarse matrix is
        dense; the axial nodes keep their count, which a hybrid slug's active ends need), and 1
        (axial hats only) where that gives fewer than 3: within 4 H across (a pipe at D/d of
        12 or less) two nodes across did not lower the iterations (the study slug at D/d = 8:
        91.5 against 93.5 a step). With the axial count 0 (Jacobi only) there is no grid.
        Hats across the pipe make the iterations flat in the resolution: the study slug at
        D/d = 40, 197 CG iterations a step with axial hats only, 88 with 5 across (94 at
        D/d = 8)."""
        if x is None:
            x, _ = self.particles()
        m_s = self.coarse_node_count(x)
        ca = self.solver.coarse_nodes_across
        if m_s == 0:
            return 0, 1
        if ca == "auto":
            q = np.asarray(self.get_conduit().across(jnp.asarray(x)))
            extent = float(q.max() - q.min()) if len(q) else 0.0
            ca = int(min(COARSE_ACROSS_MAX, math.ceil(extent / (4.0 * self.H)) + 1, COARSE_NODES_MAX // m_s))
            ca = 1 if ca < 3 else ca  # within 4 H across: axial hats (2 across measured no gain)
        elif m_s * ca > COARSE_NODES_MAX:
            raise SceneError(f"solver.coarse_nodes_across = {ca} with {m_s} axial coarse nodes makes a grid of "
                             f"{m_s * ca} nodes, more than {COARSE_NODES_MAX} (its coarse matrix is dense and "
                             f"inverted at every build): set coarse_nodes_across = 'auto' or at most "
                             f"{max(1, COARSE_NODES_MAX // m_s)}, or fewer solver.coarse_nodes")
        return m_s, int(ca)

    def build(self, n_capacity: int | None = None, grow: dict | None = None, validate: bool = True):
        """Static config, traced params and initial arrays for :func:`jslug.step.make_step`.

        Args:
            n_capacity: particle slots (default: the particle count).
            grow: capacities from a previous overflow, keys of :class:`Solver`.
            validate: run :meth:`validate` first (skip it only for a scene already validated).
        Returns:
            (StepConfig, Params, x (N, 2), v (N, 2), active (N,)).
        """
        if validate:
            self.validate()
        x, v = self.particles()
        n = len(x) if n_capacity is None else n_capacity
        s = self.solver
        hspec = None
        if "hybrid" in self.effects:
            hspec, n_active = self.hybrid_spec(n, x, grow)
        dtype = jnp.float64 if s.dtype == "float64" else jnp.float32
        V = self.volume_per_particle
        radius = self.H + s.skin * self.d
        per_area = 1.0 / V
        two_level = s.neighbor_list == "two_level"
        # 15 % above the area estimate: a denser spot overflows, and simulate() grows the lists
        k_auto = int(math.ceil(1.15 * math.pi * radius**2 * per_area)) + 4
        cand_auto = k_auto
        if two_level:  # the list the operators read holds the kernel support only
            k_auto = int(math.ceil(1.15 * math.pi * self.H**2 * per_area)) + 4
        col_auto = int(math.ceil(1.5 * 3 * radius**2 * per_area)) + 4
        conduit = self.get_conduit()
        n_near = 0
        for wall in conduit.walls:
            n_near += int(np.sum(np.asarray(wall.signed_distance(jnp.asarray(x))) < 2 * radius))
        g_auto = max(16, int(math.ceil(1.5 * n_near)) + 16) if conduit.walls else 1
        if hspec is not None:
            # the active buffer holds front and tail only; the first split sees every particle
            from dataclasses import replace as _replace
            hspec = _replace(hspec, full_ghost_capacity=g_auto)
            g_auto = max(16, int(math.ceil(1.5 * n_near * min(1.0, n_active / max(n, 1)))) + 16) if conduit.walls else 1
        grow = grow or {}
        spec = neighbors.NeighborSpec(
            capacity=n if hspec is None else n_active,
            max_neighbors=grow.get("max_neighbors", s.max_neighbors or k_auto),
            column_capacity=grow.get("column_capacity", s.column_capacity or col_auto),
            ghost_capacity=grow.get("ghost_capacity", s.ghost_capacity or g_auto),
            radius=radius, skin=s.skin * self.d, walls=conduit.walls,
            candidates=grow.get("candidate_capacity", s.candidate_capacity or cand_auto) if two_level else 0,
            support=self.H if two_level else 0.0)
        m_s, m_q = self.coarse_grid(x)
        cfg = StepConfig(neighbors=spec, conduit=conduit, d=self.d, h=self.h, H=self.H, V=V,
                         effects=frozenset(self.effects),
                         pressure=PressureSettings(max_cg_iter=s.max_cg_iter, coarse_nodes=m_s, coarse_across=m_q,
                                                   coarse_refresh=s.coarse_refresh,
                                                   pressure_corrections=s.pressure_corrections,
                                                   projection_guard=s.guard_on,
                                                   scheme=s.scheme, stabilization=float(s.stabilization),
                                                   end_of_step=s.divergence_at == "end",
                                                   density_relaxation=float(s.density_relaxation),
                                                   sigma_ref=self.lattice_kernel_sum()),
                         time=TimeSettings(adaptive_dt=s.adaptive_dt, cfl_max=s.cfl_max, cfl_target=s.cfl_target,
                                           dt_floor=float(s.dt_floor)),
                         particles=ParticleSettings(wall_gap=float(s.wall_gap),
                                                    shift_max_fraction=s.shift_max_fraction), hybrid=hspec,
                         monitors=tuple(tuple(float(c) for c in m) for m in (self.monitors or []))
                         if "monitors" in self.effects else ())
        prm = self.params(dtype)
        xa = np.zeros((n, 2)); va = np.zeros((n, 2)); act = np.zeros(n, bool)
        xa[: len(x)] = x; va[: len(x)] = v; act[: len(x)] = True
        return cfg, prm, jnp.asarray(xa, dtype), jnp.asarray(va, dtype), jnp.asarray(act)

    def params(self, dtype=None) -> Params:
        """The traced physical scalars of this scene."""
        if dtype is None:
            dtype = jnp.float64 if self.solver.dtype == "float64" else jnp.float32
        a = lambda val: jnp.asarray(val, dtype)
        return Params(P=a(self.P), rho=a(self.rho), f=a(self.f), D=a(self.D if self.D else 1.0),
                      g=jnp.asarray(self.gravity(), dtype), dt=a(self.dt), shift_A=a(self.solver.shift_A),
                      cg_tol=a(self.solver.cg_tol), nu=a(self.resolved_nu),
                      hybrid_margin=a(self.solver.hybrid_margin * self.h))

    # -------------------------------------------------------------------- TOML
    def to_dict(self) -> dict:
        out = {k: getattr(self, k) for k in ("name", "d", "rho", "P", "f", "g", "theta", "nu", "dt", "t_end",
                                             "output_interval")}
        if self.D is not None:
            out["D"] = self.D
        if self.particle_volume is not None:
            out["particle_volume"] = self.particle_volume
        out["effects"] = list(self.effects)
        out["solver"] = asdict(self.solver)
        out["blocks"] = [{"x0": b.x0, "y0": b.y0, "length": b.length, "height": b.height,
                          "velocity": list(b.velocity)} for b in self.blocks]
        if self.conduit is not None:
            out["conduit"] = self.conduit.to_dict()
        if self.monitors:
            out["monitors"] = [[float(c) for c in m] for m in self.monitors]
        if self.positions is not None:
            out["positions"] = np.asarray(self.positions, float).tolist()
            if self.velocities is not None:
                out["velocities"] = np.asarray(self.velocities, float).tolist()
        return out

    def to_toml(self) -> str:
        return _dump_toml(self.to_dict())

    def save(self, path):
        with open(path, "w") as fh:
            fh.write(self.to_toml())

    @staticmethod
    def from_dict(d: dict) -> "Scene":
        d = dict(d)
        check_keys("scene", d, {f.name for f in fields(Scene)})
        if "d" not in d:
            # the spacing sets the particle count, the resolution and the CFL limit: no silent default
            D = d.get("D")
            typical = (f"d = {D / 10:g} (D / 10: 10 particles across D; at least 6 are needed)"
                       if isinstance(D, (int, float)) and D > 0 else "d = 0.001 (1 mm)")
            raise SceneError(f"the scene has no d (initial particle spacing, m), which is required: add a line "
                             f"such as {typical}")
        if "solver" in d:
            sv = d["solver"]
            if isinstance(sv, str):  # solver = "fast"
                sv = {"preset": sv}
            sv = dict(sv)
            preset = sv.pop("preset", None)
            check_keys("solver", sv, {f.name for f in fields(Solver)}, extra=("preset",))
            # [solver] preset = "fast" plus keys: the preset first, the keys over it
            d["solver"] = Solver.from_preset(preset, **sv) if preset is not None else Solver(**sv)
        if "blocks" in d:
            bk = {f.name for f in fields(Block)}
            blocks = []
            for n, b in enumerate(d["blocks"]):
                check_keys("block", b, bk)
                for key in ("x0", "y0", "length", "height"):
                    if key not in b:
                        raise SceneError(f"blocks[{n}] has no {key} (m): a block needs x0, y0, length and height")
                b = dict(b)
                if "velocity" in b:
                    b["velocity"] = tuple(b["velocity"])
                blocks.append(Block(**b))
            d["blocks"] = blocks
        if "conduit" in d:
            d["conduit"] = conduit_from_dict(d["conduit"])
        if "monitors" in d:
            d["monitors"] = [list(m) for m in d["monitors"]]
        if "effects" in d:
            e = d["effects"]
            d["effects"] = (e,) if isinstance(e, str) else tuple(e)
        for key in ("positions", "velocities"):
            if key in d:
                d[key] = np.asarray(d[key], float)
        return Scene(**d)

    def replace(self, **kw) -> "Scene":
        """A copy with some fields replaced.

        ``solver`` may be a :class:`Solver`, a dict of solver fields (the others kept), or a
        preset name (its fields set over the current solver, the others kept).
        """
        check_keys("scene", kw, {f.name for f in fields(Scene)})
        if isinstance(kw.get("solver"), str):
            kw["solver"] = self.solver.with_preset(kw["solver"])
        elif isinstance(kw.get("solver"), dict):
            check_keys("solver", kw["solver"], {f.name for f in fields(Solver)})
            kw["solver"] = replace(self.solver, **kw["solver"])
        return replace(self, **kw)


def load_scene(path) -> Scene:
    """Read a scene from a TOML file."""
    with open(path, "rb") as fh:
        return Scene.from_dict(tomllib.load(fh))


def _closest_pair(x, d):
    """Smallest pairwise distance among particles (cell sort, O(N log N))."""
    if len(x) < 2:
        return math.inf, -1, -1
    cell = d
    keys = np.floor(x / cell).astype(np.int64)
    order = np.lexsort((keys[:, 1], keys[:, 0]))
    best = (math.inf, -1, -1)
    from collections import defaultdict
    buckets = defaultdict(list)
    for i in order:
        buckets[(keys[i, 0], keys[i, 1])].append(i)
    for (cx, cy), members in buckets.items():
        near = []
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                near.extend(buckets.get((cx + dx, cy + dy), ()))
        near = np.asarray(near)
        for i in members:
            dd = np.hypot(*(x[near] - x[i]).T)
            dd[near == i] = np.inf
            k = int(np.argmin(dd))
            if dd[k] < best[0]:
                best = (float(dd[k]), int(i), int(near[k]))
    return best


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _dump_toml(d: dict) -> str:
    """A small TOML writer for the scene layout (scalars, lists, tables, arrays of tables)."""
    lines, tables, arrays = [], [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            arrays.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in tables:
        sub = {kk: vv for kk, vv in v.items() if not (isinstance(vv, list) and vv and isinstance(vv[0], dict))}
        lines.append(f"\n[{k}]")
        lines.extend(f"{kk} = {_toml_value(vv)}" for kk, vv in sub.items())
        for kk, vv in v.items():
            if isinstance(vv, list) and vv and isinstance(vv[0], dict):
                for item in vv:
                    lines.append(f"\n[[{k}.{kk}]]")
                    lines.extend(f"{a} = {_toml_value(b)}" for a, b in item.items())
    for k, v in arrays:
        for item in v:
            lines.append(f"\n[[{k}]]")
            lines.extend(f"{a} = {_toml_value(b)}" for a, b in item.items())
    return "\n".join(lines) + "\n"
