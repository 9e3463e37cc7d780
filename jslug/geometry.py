"""Conduit geometry: straight walls now, circular arcs later.

A geometry is a tuple of walls. Every wall answers, for points in the fluid:
its signed distance (positive on the fluid side), the mirror image of a point
and of a vector (Sec. 3.1: walls by mirror particles), and its inward normal.
The conduit also provides the axial (arc-length) coordinate and the axial
tangent that the diagnostics and friction (Eq. 3) use. All methods are pure
jax functions of arrays, so walls can be captured when a step is built.

A circular-arc wall (issue 5) implements the same four methods, mirroring
along the radius; nothing else in the solver depends on walls being straight.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np


@dataclass(frozen=True)
class LineWall:
    """An infinite straight wall through ``point`` with unit ``normal`` into the fluid.

    Args:
        point: (2,) a point on the wall, m.
        normal: (2,) normal pointing into the fluid (normalised here).
    """

    point: tuple
    normal: tuple

    def __post_init__(self):
        n = np.asarray(self.normal, dtype=float)
        norm = float(np.hypot(*n))
        if not np.isfinite(norm) or norm == 0.0:
            raise ValueError(f"LineWall.normal must be a nonzero finite vector, got {self.normal}")
        object.__setattr__(self, "normal", tuple(float(c) for c in n / norm))
        object.__setattr__(self, "point", tuple(float(c) for c in self.point))

    def signed_distance(self, x):
        """Distance of points (..., 2) from the wall, positive on the fluid side, m."""
        p = jnp.asarray(self.point, dtype=x.dtype)
        n = jnp.asarray(self.normal, dtype=x.dtype)
        return jnp.sum((x - p) * n, axis=-1)

    def normal_at(self, x):
        """Inward unit normal (..., 2) at the wall point nearest to x."""
        n = jnp.asarray(self.normal, dtype=x.dtype)
        return jnp.broadcast_to(n, x.shape)

    def mirror(self, x):
        """Mirror image of points (..., 2) in the wall: x - 2 ((x - x_w).n) n."""
        n = jnp.asarray(self.normal, dtype=x.dtype)
        return x - 2.0 * self.signed_distance(x)[..., None] * n

    def mirror_vector(self, x, v):
        """Mirror a vector attached at x: v - 2 (v.n) n (free slip)."""
        n = self.normal_at(x)
        return v - 2.0 * jnp.sum(v * n, axis=-1, keepdims=True) * n

    def to_dict(self):
        return {"type": "line", "point": list(self.point), "normal": list(self.normal)}


def wall_from_dict(d: dict):
    """Rebuild a wall from :meth:`LineWall.to_dict` output (TOML / HDF5)."""
    kind = d.get("type")
    if kind == "line":
        return LineWall(point=tuple(d["point"]), normal=tuple(d["normal"]))
    raise ValueError(f"unknown wall type {kind!r}; known: 'line'")


@dataclass(frozen=True)
class Conduit:
    """Walls plus the axial direction used for front/tail and friction.

    Args:
        walls: tuple of walls (may be empty: free flight).
        axis: (2,) unit axial direction (the flow direction of the slug).
        origin: (2,) point where the axial coordinate is zero, m.
    """

    walls: tuple = ()
    axis: tuple = (1.0, 0.0)
    origin: tuple = (0.0, 0.0)

    def __post_init__(self):
        a = np.asarray(self.axis, dtype=float)
        norm = float(np.hypot(*a))
        if not np.isfinite(norm) or norm == 0.0:
            raise ValueError(f"Conduit.axis must be a nonzero finite vector, got {self.axis}")
        object.__setattr__(self, "axis", tuple(float(c) for c in a / norm))
        object.__setattr__(self, "origin", tuple(float(c) for c in self.origin))
        object.__setattr__(self, "walls", tuple(self.walls))

    def axial(self, x):
        """Axial coordinate s(x) along the conduit, m."""
        a = jnp.asarray(self.axis, dtype=x.dtype)
        o = jnp.asarray(self.origin, dtype=x.dtype)
        return jnp.sum((x - o) * a, axis=-1)

    def straight_between(self, s_lo, s_hi):
        """Whether the conduit is straight for axial positions in [s_lo, s_hi] (traced bool).

        The hybrid model (Appendix A) only parks an inner part that lies wholly in a
        straight section. This conduit is straight everywhere; one with bends answers
        from its sections.
        """
        return jnp.asarray(True)

    def tangent(self, x):
        """Unit axial tangent at x, (..., 2)."""
        a = jnp.asarray(self.axis, dtype=x.dtype)
        return jnp.broadcast_to(a, x.shape)

    def to_dict(self):
        return {"axis": list(self.axis), "origin": list(self.origin),
                "walls": [w.to_dict() for w in self.walls]}

    @staticmethod
    def from_dict(d: dict) -> "Conduit":
        return Conduit(walls=tuple(wall_from_dict(w) for w in d.get("walls", [])),
                       axis=tuple(d.get("axis", (1.0, 0.0))), origin=tuple(d.get("origin", (0.0, 0.0))))


def straight_pipe(D: float, theta: float = 0.0) -> Conduit:
    """A straight 2D conduit of height D with walls y = 0 and y = D (pipe frame).

    The pipe frame has x along the axis; inclination enters through the
    direction of gravity (see :func:`gravity_vector`), as in the paper's Fig. 7.
    """
    if not (np.isfinite(D) and D > 0):
        raise ValueError(f"D (conduit diameter) must be a positive finite length in m, got {D}")
    return Conduit(walls=(LineWall((0.0, 0.0), (0.0, 1.0)), LineWall((0.0, D), (0.0, -1.0))))


def gravity_vector(g: float, theta: float) -> tuple:
    """Gravity in the pipe frame for a pipe rising at angle theta (rad): g (-sin, -cos)."""
    return (-g * float(np.sin(theta)), -g * float(np.cos(theta)))
