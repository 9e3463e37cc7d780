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

    @property
    def message(self) -> str:
        return _MESSAGES.get(int(self), f"status bit {int(self)}")


_MESSAGES = {
    1: "neighbour list overflow (max_neighbors)",
    2: "cell overflow (column_capacity)",
    4: "mirror-particle overflow (ghost_capacity)",
    8: "cell grid index overflow (particles spread too far)",
    16: "non-finite value",
    32: "pressure CG did not converge",
    64: "particle crossed a wall",
    128: "time step past the CFL limit",
    256: "hybrid buffer overflow (hybrid_capacity)",
    512: "adaptive time step collapsed below solver.dt_floor x dt (a particle runs away)",
}

#: the bits of the neighbour search (its ``NeighborList.overflow``)
NEIGHBOR_OVERFLOW = int(Status.NEIGHBORS | Status.CELL | Status.GHOSTS | Status.GRID)
#: bits that mean "reallocate and redo the chunk"
OVERFLOW = NEIGHBOR_OVERFLOW | int(Status.HYBRID_OVERFLOW)

#: the quantity field of a fault record
QUANTITIES = {0: "", 1: "position", 2: "velocity", 3: "pressure"}


def is_overflow(code) -> bool:
    """True when a status code holds a buffer overflow (the chunk is redone with room)."""
    return bool(int(code) & OVERFLOW)


def describe_fault(fault) -> str:
    """Human-readable diagnosis of ``State.fault`` (step, particle, bit | quantity << 16)."""
    step, particle, code = (int(c) for c in fault)
    if step < 0:
        return "no fault"
    bit, quantity = code & 0xFFFF, code >> 16
    what = Status(bit).message if bit in _MESSAGES else f"status bit {bit}"
    q = QUANTITIES.get(quantity, "")
    part = f", particle {particle}" if particle >= 0 else ""
    qs = f" in {q}" if q else ""
    return f"step {step}: {what}{qs}{part}"


def names(code) -> list:
    """The names of the bits set in a status code, e.g. ['NAN', 'CFL_EXCEEDED']."""
    code = int(code)
    return [s.name for s in Status if code & s]
