"""The status of a step: one typed set of bits, each with its message, and the fault record.

Failure is data inside jit: a step raises bits in ``State.status`` (int32) and records
its first fault in ``State.fault`` = (step, particle, bit | quantity << 16). The host
reads them once per chunk. Bits in :data:`OVERFLOW` mean "a buffer was too small": the
chunk is redone with larger capacities. Every other bit stops the run with the
diagnosis :func:`describe_fault` gives.
"""
from __future__ import annotations

import enum


class Status(enum.IntFlag):
    """Status bits of a step. ``Status.X.message`` says what went wrong and which setting helps."""

    NEIGHBORS = 1       # neighbour list overflow
    CELL = 2            # cell overflow
    GHOSTS = 4          # mirror-particle overflow
    GRID = 8            # cell grid index overflow
    NAN = 16
    CG_NOT_CONVERGED = 32
    WALL_CROSSED = 64
    CFL_EXCEEDED = 128
    HYBRID_OVERFLOW = 256
    DT_COLLAPSED = 512
    CANDIDATES = 1024   # two-level neighbour list: candidate list overflow

    @property
    def message(self) -> str:
        return _MESSAGES.get(int(self), f"status bit {int(self)}")


_MESSAGES = {
    1: "neighbour list overflow (max_neighbors)",
    2: "cell overflow (column_capacity)",
    4: "mirror-particle overflow (ghost_capacity)",
    8: "cell grid index overflow (particles spread too far)",
    16: "non-finite value",
    32: "the pressure solve did not converge (CG; for the hybrid model's coupled system GMRES or BiCGStab, solver.hybrid_krylov)",
    64: "particle crossed a wall",
    128: "time step past the CFL limit",
    256: "hybrid buffer overflow (hybrid_capacity)",
    512: "adaptive time step collapsed below solver.dt_floor x dt (a particle runs away)",
    1024: "neighbour candidate list overflow (candidate_capacity)",
}

#: the bits of the neighbour search (its ``NeighborList.overflow``)
NEIGHBOR_OVERFLOW = int(Status.NEIGHBORS | Status.CELL | Status.GHOSTS | Status.GRID | Status.CANDIDATES)
#: bits that mean "reallocate and redo the chunk"
OVERFLOW = NEIGHBOR_OVERFLOW | int(Status.HYBRID_OVERFLOW)

#: the quantity field of a fault record
QUANTITIES = {0: "", 1: "position", 2: "velocity", 3: "pressure"}


def is_overflow(code) -> bool:
    """True when a status code holds a buffer overflow (the chunk is redone with room)."""
    return bool(int(code) & OVERFLOW)


def _grid_across(scene) -> int:
    """Nodes across the conduit of the scene's coarse space (1: axial hats only, or no scene)."""
    if scene is None:
        return 1
    try:
        return int(scene.coarse_grid()[1])
    except ValueError:  # a scene whose coarse grid is itself invalid (a SceneError): no advice on it
        return 1


def describe_fault(fault, scene=None, cfl=None) -> str:
    """Human-readable diagnosis of ``State.fault`` (step, particle, bit | quantity << 16).

    Args:
        fault: (3,) int, the fault record.
        scene: the run's :class:`jslug.Scene`; with it the diagnosis names the likely fix
            (:func:`fault_fix`).
        cfl: the CFL numbers dt max|v| / h of the chunk's steps (scalar or array), to size
            the dt a CFL fault needs.
    """
    step, particle, code = (int(c) for c in fault)
    if step < 0:
        return "no fault"
    bit, quantity = code & 0xFFFF, code >> 16
    what = Status(bit).message if bit in _MESSAGES else f"status bit {bit}"
    q = QUANTITIES.get(quantity, "")
    part = f", particle {particle}" if particle >= 0 else ""
    qs = f" in {q}" if q else ""
    fix = fault_fix(bit, scene, cfl) if scene is not None else ""
    return f"step {step}: {what}{qs}{part}" + (f"; {fix}" if fix else "")


def _run_away_fixes(scene) -> str:
    """What helps against a particle that runs away (docs/limitations.md, jslug/stability.py),
    leaving out what the scene already does."""
    s = scene.solver
    tries = []
    if s.scheme != "compatible":
        tries.append("solver.scheme = 'compatible' (its projection cannot amplify velocities)")
    if s.scheme == "paper" and not s.guard_on:
        tries.append("solver.projection_guard = true")
    nu = scene.resolved_nu if "viscosity" in scene.effects else 0.0
    if not nu > 0:
        tries.append("a viscosity (nu = \"auto\" with 'viscosity' in effects: it damps the tail's "
                     "particle-scale instability)")
    else:
        tries.append(f"a larger viscosity nu (now {nu:.3g} m^2/s)")
    if "shifting" not in scene.effects:
        tries.append("'shifting' in effects")
    return "try " + ", ".join(tries)


def fault_fix(bit: int, scene, cfl=None) -> str:
    """The likely fix of a fault with status ``bit`` in a run of ``scene`` ('' if none is known).

    A run-away particle (the projection amplifying a velocity field on a ragged surface) is
    not cured by a smaller dt (smaller steps fail sooner, jslug/stability.py); a CFL fault
    whose speed is far above the scene's speed scale is read as one.
    """
    import math

    import numpy as np
    s = scene.solver
    if bit == Status.CFL_EXCEEDED:
        c = float(np.nanmax(np.asarray(cfl, float))) if cfl is not None and np.size(cfl) else math.nan
        if not (math.isfinite(c) and c > 0):
            return f"lower dt (now {scene.dt:.3g} s) or set solver.adaptive_dt = true"
        speed = c * scene.h / scene.dt
        try:
            U = scene.velocity_scale()
        except Exception:  # a scene that no longer builds: give the plain fix
            U = math.inf
        if speed > 3.0 * U:
            return (f"the fastest particle moved at {speed:.3g} m/s, {speed / U:.0f} times the scene's speed "
                    f"scale {U:.3g} m/s: a particle runs away, which a smaller dt does not cure; "
                    + _run_away_fixes(scene))
        # 20 % below the limit at this speed: an accelerating flow gets faster still
        return (f"the step reached CFL {c:.4g} > solver.cfl_max = {s.cfl_max} at {speed:.3g} m/s: lower dt to "
                f"{0.8 * scene.dt * s.cfl_max / c:.2g} s (20 % below the limit at this speed), or set "
                f"solver.adaptive_dt = true (dt then follows the speed)")
    if bit == Status.DT_COLLAPSED:
        return _run_away_fixes(scene)
    smaller = (f"lower solver.cfl_target (now {s.cfl_target})" if s.adaptive_dt
               else f"lower dt (now {scene.dt:.3g} s) or set solver.adaptive_dt = true")
    if bit in (Status.NAN, Status.GRID):
        fix = f"{smaller}; if a particle ran away first, " + _run_away_fixes(scene)
        return fix + ("; in float32 try solver.dtype = 'float64'" if s.dtype == "float32" else "")
    if bit == Status.CG_NOT_CONVERGED:
        fix = (f"raise solver.max_cg_iter (now {s.max_cg_iter}) or loosen solver.cg_tol (now {s.cg_tol:g})"
               + ("; set solver.coarse_nodes = 'auto' (the coarse-space preconditioner)" if s.coarse_nodes == 0 else "")
               + ("; a solve that stalls (more iterations do not help) may converge with solver.coarse_nodes_across"
                  " = 1 (axial hats only, not the grid across the conduit)"
                  if _grid_across(scene) > 1 else ""))
        return (fix + "; a solve that fails after a particle ran away points at the run-away instead; a run "
                "written to a file continues with changed solver settings: jslug run --resume FILE "
                "--solver-option KEY=VALUE, or jslug.resume(path, solver={...})")
    if bit == Status.WALL_CROSSED:
        return (f"a particle moved through a wall in one step: {smaller}; raise solver.wall_gap (now "
                f"{s.wall_gap}: particles closer than wall_gap d moving towards a wall collide)")
    return ""


def names(code) -> list:
    """The names of the bits set in a status code, e.g. ['NAN', 'CFL_EXCEEDED']."""
    code = int(code)
    return [s.name for s in Status if code & s]
