"""Conduit geometry: straight walls, and pipes whose centreline bends in circular arcs.

A geometry is a tuple of walls. Every wall answers, for points in the fluid:
its signed distance (positive on the fluid side), the mirror image of a point
and of a vector (Sec. 3.1: walls by mirror particles), its inward normal and
its curvature (zero for a straight wall). The conduit also provides the axial
(arc-length) coordinate and the axial tangent that the diagnostics and friction
(Eq. 3) use. All methods are pure jax functions of arrays, so walls can be
captured when a step is built.

Bent pipes (Sec. 5): a :class:`Centreline` is a chain of straight pieces and
circular arcs joined with a common tangent; a :class:`PipeConduit` has two
:class:`PipeWall` s at distance D/2 on either side of it. A point is located by
its nearest centreline piece, which gives its arc length s, its lateral offset q
(positive to the left of the flow) and the local tangent. The walls of an arc
are concentric circles, so mirroring through the wall along the normal is
mirroring along the radius, r_m = 2R - r (docs/theory.md, section 5). The first and
last pieces extend without end (the pipe has no closed ends).
"""
from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from ._eager import compiled_when_eager
from .errors import SceneError, check_keys

try:  # the current trace tells results of inner traces (cond branches, loop bodies) apart
    from jax._src.core import trace_ctx as _trace_ctx
except ImportError:  # pragma: no cover - another jax: no memo, every call computes
    _trace_ctx = None

#: per thread, while a step is traced (:func:`located_once`): ``memo``, a dict
#: (centreline, points, trace) -> locate's result (threads trace steps side by side when a
#: sweep is farmed out to a thread pool)
_LOCATE = threading.local()


@contextlib.contextmanager
def located_once():
    """Within this context :meth:`Centreline.locate` computes each (centreline, point array)
    once per trace: a bent step locates its start positions about ten times (the axial
    coordinate, friction's tangent, the rebuild test's mirrors and distances, the
    diagnostics) and each call is a few dozen traced operations. Results are kept per
    trace, so one computed inside a cond branch or loop body is not used outside it; the
    memo holds its keys alive and is dropped when the context ends."""
    outer = getattr(_LOCATE, "memo", None)
    if outer is None and _trace_ctx is not None:
        _LOCATE.memo = {}
    try:
        yield
    finally:
        _LOCATE.memo = outer


def unit_vector(vec, name: str) -> tuple:
    """``vec`` scaled to length 1, as a tuple of floats; ``name`` is named if it cannot be."""
    a = np.asarray(vec, dtype=float)
    norm = float(np.hypot(*a))
    if not np.isfinite(norm) or norm == 0.0:
        raise ValueError(f"{name} must be a nonzero finite vector, got {vec}")
    return tuple(float(c) for c in a / norm)


def free_slip(v, n):
    """A vector ``v`` (..., 2) mirrored in a wall with unit normal ``n`` (..., 2): v - 2 (v.n) n."""
    return v - 2.0 * jnp.sum(v * n, axis=-1, keepdims=True) * n


@dataclass(frozen=True)
class LineWall:
    """An infinite straight wall through ``point`` with unit ``normal`` into the fluid.

    Args:
        point: (2,) a point on the wall, m.
        normal: (2,) normal pointing into the fluid (normalised here).
    """

    point: tuple
    normal: tuple

    straight = True  # one fixed reflection for every point

    def __post_init__(self):
        object.__setattr__(self, "normal", unit_vector(self.normal, "LineWall.normal"))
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

    def curvature_at(self, x):
        """Wall curvature seen from the fluid (zero: a straight wall), 1/m."""
        return jnp.zeros(x.shape[:-1], x.dtype)

    def mirror(self, x):
        """Mirror image of points (..., 2) in the wall: x - 2 ((x - x_w).n) n."""
        n = jnp.asarray(self.normal, dtype=x.dtype)
        return x - 2.0 * self.signed_distance(x)[..., None] * n

    def mirror_vector(self, x, v):
        """Mirror a vector attached at x: v - 2 (v.n) n (free slip)."""
        return free_slip(v, self.normal_at(x))

    def reflection(self, x):
        """(signed distance (...,), inward normal (..., 2), curvature (...,)) at points x: the
        mirror image is x - 2 d n and a mirrored vector v - 2 (v.n) n."""
        return self.signed_distance(x), self.normal_at(x), self.curvature_at(x)

    def to_dict(self):
        return {"type": "line", "point": list(self.point), "normal": list(self.normal)}


def wall_from_dict(d: dict):
    """Rebuild a wall from :meth:`LineWall.to_dict` output (TOML / HDF5)."""
    kind = d.get("type")
    if kind == "line":
        check_keys("wall", d, ("type", "point", "normal"))
        for key in ("point", "normal"):
            if key not in d:
                raise SceneError(f"a line wall needs {key} = [x, y] (point: on the wall, m; normal: into the fluid)")
        return LineWall(point=tuple(d["point"]), normal=tuple(d["normal"]))
    raise SceneError(f"unknown wall type {kind!r}; known: 'line' (a wall is {{ type = \"line\", point = [x, y], "
                     f"normal = [nx, ny] }})")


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
        object.__setattr__(self, "axis", unit_vector(self.axis, "Conduit.axis"))
        object.__setattr__(self, "origin", tuple(float(c) for c in self.origin))
        object.__setattr__(self, "walls", tuple(self.walls))

    def axial(self, x):
        """Axial coordinate s(x) along the conduit, m."""
        a = jnp.asarray(self.axis, dtype=x.dtype)
        o = jnp.asarray(self.origin, dtype=x.dtype)
        return jnp.sum((x - o) * a, axis=-1)

    def across(self, x):
        """Coordinate across the conduit, to the left of the axis, m (the coarse space's second axis)."""
        a = jnp.asarray(self.axis, dtype=x.dtype)
        o = jnp.asarray(self.origin, dtype=x.dtype)
        return (x[..., 1] - o[1]) * a[0] - (x[..., 0] - o[0]) * a[1]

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


def gravity_vector(g, theta):
    """Gravity in the pipe frame for a pipe rising at angle theta (rad): g (-sin, -cos), m/s^2.

    The one place theta becomes a vector: floats give a tuple of floats (a scene's
    value); arrays (traced, or a batch (B,)) give an array (..., 2).
    """
    if isinstance(theta, (int, float, np.floating)) and isinstance(g, (int, float, np.floating)):
        return (-g * float(np.sin(theta)), -g * float(np.cos(theta)))
    return g * jnp.stack([-jnp.sin(theta), -jnp.cos(theta)], axis=-1)


# ---------------------------------------------------------------- bent pipes
def _rot90(v):
    """Rotate vectors (..., 2) by +90 degrees (the left normal of a tangent)."""
    return jnp.stack([-v[..., 1], v[..., 0]], axis=-1)


def _in_order(blocks, order, axis):
    """The pieces' columns of ``blocks`` (lines, then arcs, along ``axis``) in piece order."""
    v = blocks[0] if len(blocks) == 1 else jnp.concatenate(blocks, axis=axis)
    if order == tuple(range(len(order))):
        return v
    return jnp.take(v, jnp.asarray(order), axis=axis)


@dataclass(frozen=True)
class Centreline:
    """A pipe centreline: straight pieces and circular arcs joined tangentially.

    Args:
        start: (2,) the first piece's start point, m.
        heading: direction of the first piece, rad (0: +x).
        pieces: tuple of ``("line", L)`` (length L, m) and ``("arc", R, turn)``
            (centreline radius R, m, and turning angle, rad: positive turns left,
            counter-clockwise; |turn| <= pi).

    The first and last pieces extend without end beyond the chain (a pipe without
    closed ends); s = 0 at ``start`` and s < 0 upstream of it.
    """

    start: tuple = (0.0, 0.0)
    heading: float = 0.0
    pieces: tuple = (("line", 1.0),)

    def __post_init__(self):
        object.__setattr__(self, "start", tuple(float(c) for c in self.start))
        object.__setattr__(self, "heading", float(self.heading))
        clean = []
        if not self.pieces:
            raise ValueError("Centreline.pieces must hold at least one piece")
        for k, pc in enumerate(self.pieces):
            pc = tuple(pc)
            kind = pc[0] if pc else None
            if kind == "line" and len(pc) == 2:
                L = float(pc[1])
                if not (np.isfinite(L) and L > 0):
                    raise ValueError(f"Centreline piece {k}: line length must be positive, got {pc[1]!r} m")
                clean.append(("line", L))
            elif kind == "arc" and len(pc) == 3:
                R, turn = float(pc[1]), float(pc[2])
                if not (np.isfinite(R) and R > 0):
                    raise ValueError(f"Centreline piece {k}: arc radius must be positive, got {pc[1]!r} m")
                if not (np.isfinite(turn) and 0 < abs(turn) <= np.pi):
                    raise ValueError(f"Centreline piece {k}: arc turn must satisfy 0 < |turn| <= pi rad, "
                                     f"got {pc[2]!r}; split a longer turn into several arcs")
                clean.append(("arc", R, turn))
            else:
                raise ValueError(f"Centreline piece {k} must be ('line', L) or ('arc', R, turn), got {pc!r}")
        object.__setattr__(self, "pieces", tuple(clean))

    # host-side table of the pieces
    def table(self):
        """Per piece: kind (0 line, 1 arc), start point a, start tangent e, length, s0,
        arc centre c, radius R, turn sign, turn angle. numpy arrays."""
        a = np.array(self.start, float)
        phi = self.heading
        rows = []
        s0 = 0.0
        for pc in self.pieces:
            e = np.array([np.cos(phi), np.sin(phi)])
            nl = np.array([-e[1], e[0]])
            if pc[0] == "line":
                L = pc[1]
                rows.append((0, a.copy(), e, L, s0, a.copy(), np.inf, 0.0, 0.0))
                a = a + L * e
            else:
                R, turn = pc[1], pc[2]
                sgn = 1.0 if turn > 0 else -1.0
                c = a + sgn * R * nl
                L = R * abs(turn)
                rows.append((1, a.copy(), e, L, s0, c, R, sgn, turn))
                phi = phi + turn
                u = (a - c) / R
                cs, sn = np.cos(turn), np.sin(turn)
                a = c + R * np.array([cs * u[0] - sn * u[1], sn * u[0] + cs * u[1]])
            s0 += L
        return rows

    @property
    def length(self) -> float:
        """Arc length of the chain, m."""
        return float(sum(r[3] for r in self.table()))

    def section_bounds(self):
        """List of (kind, s_start, s_end) per piece ('line' or 'arc'), m."""
        return [("line" if r[0] == 0 else "arc", r[4], r[4] + r[3]) for r in self.table()]

    @compiled_when_eager(0)  # a plain call (validation, plots): one program per shape
    def locate(self, x):
        """Pipe coordinates of points x (..., 2): (s, q, tangent, curvature).

        s: arc length of the nearest centreline point, m; q: lateral offset, positive
        to the left of the flow, m; tangent (..., 2); curvature k of the centreline
        there, 1/m (positive for a left turn). Ties between pieces (at a joint)
        give the same values, since pieces join with a common tangent.

        All straight pieces are evaluated as one array operation, and all arcs as another
        (:meth:`_piece_arrays`), so the traced program does not grow with the number of
        pieces: a Bozkuş layout's step compiles as fast as a straight pipe's.
        """
        memo = getattr(_LOCATE, "memo", None)
        if memo is not None:
            trace = _trace_ctx.trace
            key = (id(self), id(x), id(trace))
            hit = memo.get(key)
            if hit is not None and hit[0] is self and hit[1] is x and hit[2] is trace:
                return hit[3]
            out = self._locate(x)
            memo[key] = (self, x, trace, out)
            return out
        return self._locate(x)

    def _locate(self, x):
        P = self._piece_arrays()
        dt = x.dtype
        xe = x[..., None, :]                                        # (..., 1, 2)
        cols = []                                                   # (dist, s, q, t, k) per group
        if P["line"] is not None:
            a, e, s0, lo, hi = (jnp.asarray(v, dt) for v in P["line"])
            rel = xe - a                                            # (..., Pl, 2)
            t_loc = jnp.sum(rel * e, axis=-1)
            near = a + jnp.clip(t_loc, lo, hi)[..., None] * e
            dvec = xe - near
            cols.append((jnp.sqrt(jnp.sum(dvec * dvec, axis=-1)), s0 + t_loc, jnp.sum(rel * _rot90(e), axis=-1),
                         jnp.broadcast_to(e, rel.shape), jnp.zeros(t_loc.shape, dt)))
        if P["arc"] is not None:
            a, c, u0, end, s0, R, sgn, turn = (jnp.asarray(v, dt) for v in P["arc"])
            rel = xe - c
            r = jnp.sqrt(jnp.sum(rel * rel, axis=-1))
            ang = jnp.arctan2(u0[:, 0] * rel[..., 1] - u0[:, 1] * rel[..., 0], jnp.sum(rel * u0, axis=-1))
            trav = sgn * ang  # travelled angle from the start radius, in (-pi, pi]
            inside = (trav >= 0) & (trav <= turn)
            rs = jnp.where(r > 0, r, 1.0)
            u = rel / rs[..., None]
            # outside the angular range the nearest arc point is an end point
            d0 = jnp.sqrt(jnp.sum((xe - a) ** 2, axis=-1))
            d1 = jnp.sqrt(jnp.sum((xe - end) ** 2, axis=-1))
            cols.append((jnp.where(inside, jnp.abs(r - R), jnp.minimum(d0, d1)), s0 + R * jnp.clip(trav, 0.0, turn),
                         sgn * (R - r), sgn[:, None] * _rot90(u), jnp.broadcast_to(sgn / R, r.shape)))
        order = P["order"]
        ss, qs, ts, ks, dist = (_in_order([c_[i] for c_ in cols], order, -2 if i == 3 else -1)
                                for i in (1, 2, 3, 4, 0))
        if len(order) == 1:
            return ss[..., 0], qs[..., 0], ts[..., 0, :], ks[..., 0]
        pick = jnp.argmin(dist, axis=-1)
        sel = lambda v: jnp.take_along_axis(v, pick[..., None], axis=-1)[..., 0]
        t = jnp.take_along_axis(ts, pick[..., None, None], axis=-2)[..., 0, :]
        return sel(ss), sel(qs), t, sel(ks)

    def _piece_arrays(self):
        """Host-side arrays of the pieces for :meth:`locate`: ``line`` (start a, tangent e,
        s0, clip bounds lo, hi; the first piece extends upstream without end, the last
        downstream), ``arc`` (start a, centre c, start radius direction u0, end point, s0,
        R, turn sign, |turn|), each None if there is no such piece, and ``order``: the
        columns of [lines, arcs] in piece order."""
        rows = self.table()
        last = len(rows) - 1
        lines = [(k, r) for k, r in enumerate(rows) if r[0] == 0]
        arcs = [(k, r) for k, r in enumerate(rows) if r[0] != 0]
        line = arc = None
        if lines:
            line = (np.stack([r[1] for _, r in lines]), np.stack([r[2] for _, r in lines]),
                    np.array([r[4] for _, r in lines]),
                    np.array([-np.inf if k == 0 else 0.0 for k, _ in lines]),
                    np.array([np.inf if k == last else r[3] for k, r in lines]))
        if arcs:
            u0 = [(r[1] - r[5]) / r[6] for _, r in arcs]
            end = [r[5] + r[6] * np.array([np.cos(r[8]) * u[0] - np.sin(r[8]) * u[1],
                                           np.sin(r[8]) * u[0] + np.cos(r[8]) * u[1]])
                   for (_, r), u in zip(arcs, u0)]
            arc = (np.stack([r[1] for _, r in arcs]), np.stack([r[5] for _, r in arcs]), np.stack(u0), np.stack(end),
                   np.array([r[4] for _, r in arcs]), np.array([r[6] for _, r in arcs]),
                   np.array([r[7] for _, r in arcs]), np.array([abs(r[8]) for _, r in arcs]))
        pos = [k for k, _ in lines] + [k for k, _ in arcs]
        return {"line": line, "arc": arc, "order": tuple(int(i) for i in np.argsort(pos))}

    def point(self, s, q=0.0):
        """Host-side: the point at arc length s (array) and lateral offset q, m -> (..., 2)."""
        s = np.asarray(s, float)
        q = np.broadcast_to(np.asarray(q, float), s.shape)
        out = np.zeros(s.shape + (2,))
        rows = self.table()
        for k, (kind, a, e, L, s0, c, R, sgn, turn) in enumerate(rows):
            m = (s >= s0) if k > 0 else np.ones(s.shape, bool)
            if k < len(rows) - 1:
                m &= s < s0 + L
            ds = s[m] - s0
            if kind == 0:
                nl = np.array([-e[1], e[0]])
                out[m] = a + ds[:, None] * e + q[m][:, None] * nl
            else:
                u0 = (a - c) / R
                ang = sgn * ds / R
                u = np.stack([np.cos(ang) * u0[0] - np.sin(ang) * u0[1],
                              np.sin(ang) * u0[0] + np.cos(ang) * u0[1]], axis=-1)
                out[m] = c + (R - sgn * q[m])[:, None] * u
        return out

    def to_dict(self):
        return {"start": list(self.start), "heading": self.heading, "pieces": [list(p) for p in self.pieces]}

    @staticmethod
    def from_dict(d: dict) -> "Centreline":
        return Centreline(start=tuple(d.get("start", (0.0, 0.0))), heading=float(d.get("heading", 0.0)),
                          pieces=tuple(tuple(p) for p in d["pieces"]))


@dataclass(frozen=True)
class PipeWall:
    """One wall of a bent pipe: the centreline offset by D/2 to one side.

    Args:
        centreline: the pipe's :class:`Centreline`.
        D: pipe diameter, m.
        side: +1 the left wall (seen in the flow direction), -1 the right wall.
    """

    centreline: Centreline
    D: float
    side: int

    straight = False  # its mirror map is not one fixed reflection

    def reflection(self, x):
        """(signed distance (...,), inward normal (..., 2), curvature seen from the fluid (...,))
        at points x, from one :meth:`Centreline.locate`: the mirror image is x - 2 d n (radial
        in an arc: r_m = 2R - r) and a mirrored vector v - 2 (v.n) n. The curvature is
        positive where the wall is concave (the outer wall of a bend, centre on the fluid
        side), negative where it is convex (the inner wall), zero on straight pieces."""
        _, q, t, k = self.centreline.locate(x)
        sk = self.side * k
        return 0.5 * self.D - self.side * q, -self.side * _rot90(t), -sk / (1.0 - sk * 0.5 * self.D)

    def signed_distance(self, x):
        return self.reflection(x)[0]

    def normal_at(self, x):
        return self.reflection(x)[1]

    def curvature_at(self, x):
        """Curvature of the wall as seen from the fluid, 1/m (:meth:`reflection`)."""
        return self.reflection(x)[2]

    def mirror(self, x):
        """Mirror image through the wall along its normal (radial in an arc: r_m = 2R - r)."""
        d, n, _ = self.reflection(x)
        return x - 2.0 * d[..., None] * n

    def mirror_vector(self, x, v):
        """Mirror a vector attached at x: v - 2 (v.n) n (free slip)."""
        return free_slip(v, self.normal_at(x))

    def outline(self, n_per_piece: int = 64, extend: float = 0.0):
        """Host-side polyline (M, 2) of the wall for drawing, extended ``extend`` m at both ends."""
        b = self.centreline.section_bounds()
        s = [np.linspace(b[0][1] - extend, b[0][2], n_per_piece)]
        for k, (_, s0, s1) in enumerate(b[1:], start=1):
            s.append(np.linspace(s0, s1 + (extend if k == len(b) - 1 else 0.0), n_per_piece))
        s = np.concatenate(s)
        return self.centreline.point(s, self.side * 0.5 * self.D)

    def to_dict(self):
        return {"type": "pipe", "centreline": self.centreline.to_dict(), "D": self.D, "side": self.side}


@dataclass(frozen=True)
class PipeConduit:
    """A pipe of diameter D round a :class:`Centreline` (straight pieces and bends).

    The axial coordinate is the centreline's arc length. ``hybrid_piece`` names the
    straight piece in which the hybrid model (Appendix A) may park an inner slug
    (default: the longest straight piece); ``axis`` and ``origin`` are that piece's
    direction and the point of its right wall where it starts, so that its pipe frame
    has the wall at y = 0 and the other at y = D, as a straight pipe's.

    Args:
        centreline: the pipe's centreline.
        D: diameter, m.
        hybrid_piece: index of a straight piece, or None for the longest one.
    """

    centreline: Centreline
    D: float
    hybrid_piece: int | None = None

    def __post_init__(self):
        if not (np.isfinite(self.D) and self.D > 0):
            raise ValueError(f"PipeConduit.D (pipe diameter) must be a positive length in m, got {self.D}")
        object.__setattr__(self, "D", float(self.D))
        rows = self.centreline.table()
        for k, r in enumerate(rows):
            if r[0] == 1 and r[6] <= 0.5 * self.D:
                raise ValueError(f"Centreline piece {k}: bend radius {r[6]} m must exceed D/2 = {0.5 * self.D} m "
                                 "(the inner wall would fold over itself); use a larger radius")
        lines = [k for k, r in enumerate(rows) if r[0] == 0]
        hp = self.hybrid_piece
        if hp is None and lines:
            hp = max(lines, key=lambda k: rows[k][3])
        if hp is not None and (hp not in lines):
            raise ValueError(f"PipeConduit.hybrid_piece = {self.hybrid_piece} is not a straight piece; "
                             f"straight pieces: {lines}")
        object.__setattr__(self, "hybrid_piece", hp)

    @property
    def walls(self):
        return (PipeWall(self.centreline, self.D, +1), PipeWall(self.centreline, self.D, -1))

    @property
    def curved(self) -> bool:
        return any(p[0] == "arc" for p in self.centreline.pieces)

    def _piece(self):
        return self.centreline.table()[self.hybrid_piece if self.hybrid_piece is not None else 0]

    @property
    def axis(self):
        return tuple(float(c) for c in self._piece()[2])

    @property
    def origin(self):
        _, a, e, *_ = self._piece()
        return tuple(float(c) for c in a - 0.5 * self.D * np.array([-e[1], e[0]]))

    def axial(self, x):
        s, _, _, _ = self.centreline.locate(x)
        return s

    def across(self, x):
        """Lateral offset from the centreline, positive to the left of the flow, m."""
        _, q, _, _ = self.centreline.locate(x)
        return q

    def tangent(self, x):
        _, _, t, _ = self.centreline.locate(x)
        return t

    def hybrid_range(self):
        """(s_start, s_end) of the piece the hybrid model may use, m (None: none)."""
        if self.hybrid_piece is None:
            return None
        r = self._piece()
        lo = -np.inf if self.hybrid_piece == 0 else r[4]
        hi = np.inf if self.hybrid_piece == len(self.centreline.pieces) - 1 else r[4] + r[3]
        return lo, hi

    def straight_between(self, s_lo, s_hi):
        """Whether [s_lo, s_hi] lies in the hybrid piece (traced bool)."""
        rng = self.hybrid_range()
        if rng is None:
            return jnp.asarray(False)
        return (s_lo >= rng[0]) & (s_hi <= rng[1])

    def to_dict(self):
        """A flat table (TOML-friendly): type, D, start, heading, pieces, hybrid_piece."""
        out = {"type": "pipe", "D": self.D, **self.centreline.to_dict()}
        if self.hybrid_piece is not None:
            out["hybrid_piece"] = self.hybrid_piece
        return out


def conduit_from_dict(d: dict):
    """Rebuild a :class:`Conduit` or :class:`PipeConduit` from its ``to_dict`` output."""
    kind = d.get("type")
    if kind not in (None, "pipe"):
        raise SceneError(f"unknown conduit type {kind!r}: use type = \"pipe\" (a bent pipe: D, start, heading, "
                         f"pieces) or leave type out (straight walls: axis, origin, walls)")
    if kind == "pipe":
        check_keys("pipe conduit", d, ("type", "D", "start", "heading", "pieces", "hybrid_piece", "centreline"))
        cl = d["centreline"] if "centreline" in d else d
        if "centreline" in d:
            check_keys("centreline", cl, ("start", "heading", "pieces"))
        for key, where in (("D", d), ("pieces", cl)):
            if key not in where:
                raise SceneError(f"a pipe conduit needs {key} ("
                                 + ("diameter, m)" if key == "D" else "[[\"line\", length], [\"arc\", radius, turn], "
                                                                     "...])"))
    else:
        check_keys("conduit", d, ("type", "axis", "origin", "walls"))
    if kind == "pipe":
        return PipeConduit(Centreline.from_dict(cl), float(d["D"]), d.get("hybrid_piece"))
    return Conduit.from_dict(d)
