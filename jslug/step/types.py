"""The data of a step: its static configuration, traced parameters, state and per-step record."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from .. import neighbors
from ..geometry import Conduit, gravity_vector
from ..hybrid.model import HybridSpec, HybridState

from ..effects.registry import KNOWN_EFFECTS  # noqa: F401 (the effects a scene may declare)


@dataclass(frozen=True)
class PressureSettings:
    """The PPE and its right-hand side.

    Args:
        max_cg_iter: iteration cap of the PPE solve.
        coarse_nodes: axial coarse-space size of the PPE preconditioner (0: Jacobi only); a
            scene's 'auto' arrives here resolved (:meth:`jslug.scene.Scene.coarse_grid`).
        coarse_across: coarse-space nodes across the conduit (1: hats of the axial coordinate
            only; more: bilinear hats on a coarse_nodes x coarse_across grid of the axial and
            across coordinates, :func:`jslug.pressure.plane_hats`).
        pressure_corrections: extra PPE passes that move the Dirichlet value to the
            particle's depth and remove the Laplacian's first-order defect (0: the plain scheme).
        projection_guard: an interior particle next to the surface with a truncated support and a
            wrong-signed projection self-coupling is a Dirichlet row
            (:func:`jslug.free_surface.dirichlet_rows`; False, the default, which the compatible
            scheme needs: Marrone's classification alone).
        density_relaxation: fraction of the kernel-sum error removed per step (0: off).
        sigma_ref: kernel sum of the undisturbed lattice.
        scheme: the discrete operators, a key of :data:`jslug.step.stages.SCHEMES`: 'compatible'
            (default: the gradient of the pressure increment is the negative adjoint of the
            corrected divergence, so the projection cannot amplify;
            :class:`jslug.pressure.CompatibleSystem`) or 'paper' (Eqs. 5-6: corrected divergence
            and gradient, compact Laplacian).
        stabilization: the compatible scheme's weight eps of the compact Laplacian added to
            D D^T (keeps checkerboard pressure modes out; > 0 for a run, 0 only for the dense
            projection matrix of :mod:`jslug.stability`).
        end_of_step: the compatible projection's constraint on the step's end configuration,
            to first order in dt: curved-wall images' velocities mirrored in the normal where
            each source ends the step (the 'bends' effect's ``mirror_turn``) and the interior
            source dt tr(grad v grad v) (:func:`jslug.step.stages.pressure_source`); False
            (default): D v = 0 on the start configuration.
        coarse_refresh: the preconditioner's coarse part (its hats, coarse inverses and the
            compatible increment's diagonal) is built every this many steps and whenever the
            hybrid model moves particles between buffer slots; the steps between take the last
            one, carried in ``State.coarse``, cut to their own unknown rows, with their own
            compact diagonal (1, this dataclass's default: built every step, no cache; a
            scene's ``solver.coarse_refresh`` defaults to 8). A sweep's members refresh together
            (:func:`jslug.step.stages.shared_across_members`), so the choice stays a cond there.
    """

    max_cg_iter: int = 1000
    coarse_nodes: int = 64
    coarse_across: int = 1
    pressure_corrections: int = 2
    projection_guard: bool = False
    density_relaxation: float = 0.0
    sigma_ref: float = 1.0
    scheme: str = "compatible"
    stabilization: float = 0.1
    end_of_step: bool = False
    coarse_refresh: int = 1


@dataclass(frozen=True)
class TimeSettings:
    """The time step.

    Args:
        adaptive_dt: choose dt from the CFL limit each step (``Params.dt`` is then the maximum).
        cfl_max: CFL number dt max|v| / h above which a fixed-dt run stops.
        cfl_target: CFL number an adaptive run steps at.
        dt_floor: an adaptive run stops when its CFL step falls below dt_floor times the
            maximum dt (a run-away particle would otherwise stall the run).
    """

    adaptive_dt: bool = False
    cfl_max: float = 0.5
    cfl_target: float = 0.25
    dt_floor: float = 1e-3


@dataclass(frozen=True)
class ParticleSettings:
    """Particle motion near walls and surfaces.

    Args:
        shift_max_fraction: largest shift per step, in units of h.
        wall_gap: distance (units of d) below which a particle moving towards a wall collides with it.
        detached_min_neighbors: fewer neighbours than this: "detached" particle (diagnostics).
    """

    shift_max_fraction: float = 0.1
    wall_gap: float = 0.25
    detached_min_neighbors: int = 6


@dataclass(frozen=True)
class StepConfig:
    """Static structure of a step, nested by concern (hashable; changing it rebuilds and recompiles).

    Args:
        neighbors: capacities of the neighbour search.
        conduit: walls and axial direction.
        d: particle spacing, m.  h: smoothing length, m.  H: support radius, m.
        V: particle volume, m^2.
        effects: declared effects, a subset of KNOWN_EFFECTS.
        pressure: :class:`PressureSettings`.  time: :class:`TimeSettings`.
        particles: :class:`ParticleSettings`.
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
    pressure: PressureSettings = PressureSettings()
    time: TimeSettings = TimeSettings()
    particles: ParticleSettings = ParticleSettings()
    hybrid: HybridSpec | None = None
    monitors: tuple = ()

    def has(self, effect: str) -> bool:
        return effect in self.effects

    def replace(self, **kw) -> "StepConfig":
        """A copy with fields replaced; a nested group's field may be named directly, e.g.
        ``cfg.replace(projection_guard=False, V=1e-4)``."""
        groups = {}
        for group in ("pressure", "time", "particles"):
            sub = getattr(self, group)
            names = {f.name for f in dataclasses.fields(sub)}
            mine = {k: kw.pop(k) for k in list(kw) if k in names}
            if mine:
                groups[group] = dataclasses.replace(sub, **mine)
        return dataclasses.replace(self, **groups, **kw)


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


def with_values(prm: Params, g0: float, dtype, **values) -> Params:
    """``prm`` with physical values replaced: any of P, f, rho, nu (scalars or (B,) arrays)
    and theta, which sets g = g0 (-sin theta, -cos theta). The one place the traced
    parameters of a sweep member or a differentiated run are made."""
    known = ("P", "f", "rho", "nu", "theta")
    unknown = set(values) - set(known)
    if unknown:
        raise ValueError(f"unknown parameter(s) {sorted(unknown)}: the traced physical values are {known}")
    out = prm._replace(**{k: jnp.asarray(values[k], dtype) for k in ("P", "f", "rho", "nu") if k in values})
    if "theta" in values:
        out = out._replace(g=gravity_vector(g0, jnp.asarray(values["theta"], dtype)))
    return out


class State(NamedTuple):
    """Simulation state (a pytree). N = particle capacity (the active buffer with the hybrid model)."""

    x: jax.Array         # (N, 2) positions, m
    v: jax.Array         # (N, 2) velocities, m/s
    p: jax.Array         # (N,) pressure, Pa (also the CG warm start)
    active: jax.Array    # (N,) bool: slot holds a particle
    surface: jax.Array   # (N,) bool: Dirichlet (free-surface) row of the last step
    upstream: jax.Array  # (N,) bool: surface particle at the driving pressure
    t: jax.Array         # time, s
    step: jax.Array      # int32 steps taken
    nbr: neighbors.NeighborList
    status: jax.Array    # int32 bits of jslug.status.Status
    fault: jax.Array     # (3,) int32: step, particle, status bit of the first fault (-1: none)
    rebuilds: jax.Array  # int32 neighbour rebuilds so far
    hyb: Optional[HybridState] = None  # the parked buffer when the 'hybrid' effect is declared
    p_aux: Optional[jax.Array] = None  # (C, N) pressure after each of the step's first C PPE solves, Pa
    #                                    (C = pressure_corrections): the next step's warm starts
    coarse: Optional["CoarseCache"] = None  # the preconditioner's coarse part (coarse_refresh > 1)


class CoarseCache(NamedTuple):
    """The PPE preconditioner's coarse part carried from the step that built it."""

    age: jax.Array   # int32 steps since it was built (coarse_refresh: build at the next step)
    part: object     # (jslug.pressure.Coarse or None, the increment's diagonal (N,) or None)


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
