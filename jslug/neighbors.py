"""Fixed-capacity neighbour lists on a cell grid that follows the particles.

Following jax-md's ``neighbor_list`` contract: capacities are Python ints chosen
on the host (:class:`NeighborSpec`), :func:`build` runs under ``jit`` and never
truncates silently -- it returns an ``overflow`` bitmask (one bit per capacity)
together with the counts it needed, so the host can reallocate with more room
and redo the chunk (see :mod:`jslug.simulate`).

Walls enter as *ghost* (mirror) particles: every fluid particle within the
search radius of a wall gets a mirror image in it; a particle close to two
walls (a corner) also gets the image mirrored in both. Ghost positions are
recomputed from their source particles every step; only the membership is
fixed between rebuilds.

The grid covers only the bounding box of the particles, and cells are found by
sorting cell ids (``argsort`` + ``searchsorted``), so memory is O(N) however far
the slug travels. Cell ids are column-major, so the three cells (ix, iy-1..iy+1)
are contiguous in the sorted order: one range per column, three per particle.

Lists are *Verlet* lists with a skin: they stay valid while
``2 max_i |dx_i - c| + max_w |c - R_w c| < skin`` where ``dx_i`` is the
displacement since the build, ``c`` the mean displacement and ``R_w`` the
reflection of wall w. Subtracting ``c`` makes the test blind to a uniform
translation, which is what a slug mostly does. A curved wall has no single
reflection: there the images' own displacements (less ``c``) enter instead.

Two-level lists (``NeighborSpec.candidates`` > 0): the Verlet list with its skin becomes a
*candidate* list (``NeighborList.cand``, ``candidates`` entries a particle), rebuilt as
above; every step :func:`compact` keeps the candidates within the kernel support
(``NeighborSpec.support``) at the step's positions, in their order, in ``idx``
(``max_neighbors`` entries), the list every operator reads. A larger skin then costs a
wider candidate list, read once a step, instead of a wider list read by every operator
and every PPE iteration, and the list is rebuilt less often.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._eager import compiled_when_eager
from .operators import safe_norm

OVERFLOW_NEIGHBORS = 1
OVERFLOW_CELL = 2
OVERFLOW_GHOSTS = 4
OVERFLOW_GRID = 8
OVERFLOW_CANDIDATES = 1024   # the two-level list's candidate list (jslug.status.Status.CANDIDATES)

ROW_BLOCK = 1024  # queries a block of the search's slot stage on the CPU (see _search)


@dataclass(frozen=True)
class NeighborSpec:
    """Static capacities and geometry of the neighbour search.

    Args:
        capacity: number of fluid particle slots N.
        max_neighbors: K, list entries per fluid particle.
        column_capacity: particles that may lie in one column of three cells.
        ghost_capacity: G, mirror-particle slots.
        radius: search radius (kernel support + skin), m.
        skin: Verlet skin, m.
        walls: tuple of walls (see :mod:`jslug.geometry`).
        candidates: entries per particle of a two-level list's candidate list (within
            ``radius``); 0 (default): one level, ``idx`` holds every entry within ``radius``.
        support: a two-level list's compaction radius (the kernel support), m.
    """

    capacity: int
    max_neighbors: int
    column_capacity: int
    ghost_capacity: int
    radius: float
    skin: float
    walls: tuple = ()
    candidates: int = 0
    support: float = 0.0

    def __post_init__(self):
        entries = self.capacity * max(self.max_neighbors, self.candidates)
        if entries >= 2**31:
            raise ValueError(f"NeighborSpec: capacity x list entries = {entries} does not fit the list's int32 "
                             f"flat index (< 2^31): split the run, or lower max_neighbors / candidate_capacity")
        if self.candidates and not (0.0 < self.support <= self.radius):
            raise ValueError(f"NeighborSpec: a two-level list (candidates = {self.candidates}) needs "
                             f"0 < support <= radius, got support = {self.support}, radius = {self.radius}")

    @property
    def two_level(self) -> bool:
        return self.candidates > 0

    @property
    def wall_pairs(self):
        w = len(self.walls)
        return tuple((a, b) for a in range(w) for b in range(a + 1, w))

    @property
    def n_all(self):
        """Length of the combined (fluid + ghost) array; index n_all is the pad."""
        return self.capacity + self.ghost_capacity


class Needed(NamedTuple):
    """The largest counts a neighbour build saw (int32 scalars): what capacities it needed."""

    neighbors: jax.Array   # neighbours of one particle (max_neighbors)
    column: jax.Array      # particles in one cell column (column_capacity)
    ghosts: jax.Array      # mirror images (ghost_capacity)
    candidates: jax.Array  # a two-level list's candidates of one particle (candidates; 0: one level)

    def max(self, other: "Needed") -> "Needed":
        """The element-wise largest of two records."""
        return Needed(*(jnp.maximum(a, b) for a, b in zip(self, other)))


class NeighborList(NamedTuple):
    """Neighbour list state (a pytree).

    idx: (N, K) int32 indices into the combined array [fluid, ghosts, pad];
        empty entries hold ``n_all`` (the pad row).
    ghost_src: (G,) int32 source fluid particle of each ghost (``capacity`` if empty).
    ghost_w1, ghost_w2: (G,) int32 walls of the first and second reflection (-1: none).
    x_ref: (N, 2) positions at the build, m.
    overflow: int32 bitmask of OVERFLOW_* bits.
    needed: :class:`Needed`, the largest neighbour, column, ghost and candidate counts seen.
    cand: (N, C) int32 a two-level list's candidates (entries within the search radius at the
        build, same convention as ``idx``), None for a one-level list.
    """

    idx: jax.Array
    ghost_src: jax.Array
    ghost_w1: jax.Array
    ghost_w2: jax.Array
    x_ref: jax.Array
    overflow: jax.Array
    needed: Needed
    cand: object = None

    @property
    def mask(self):
        return self.idx < (self.idx.shape[0] + self.ghost_src.shape[0])

    @property
    def ghost_valid(self):
        return self.ghost_w1 >= 0


class GhostMap(NamedTuple):
    """The wall images of one set of positions and the reflections that make them (one
    evaluation of the walls per step: every field mirrored at those positions reuses it).

    Each image is its source reflected in wall ``ghost_w1`` and, for a double image, the
    result reflected in ``ghost_w2``; a reflection in a wall with inward normal n at distance
    d maps a point x to x - 2 d n and a vector v to v - 2 (v.n) n (free slip).
    """

    x: jax.Array     # (G, 2) image positions, m
    n1: jax.Array    # (G, 2) normal of the first reflection, at the source (0: no image)
    n2: jax.Array    # (G, 2) normal of the second, at the first image (0: single image)
    d1: jax.Array    # (G,) the source's distance from the first wall, m (0: no image)
    k1: jax.Array    # (G,) that wall's curvature seen from the fluid there, 1/m


def _reflect_by_index(walls, w, x):
    """(distance, normal, curvature) of points x (G, 2) from wall number w (G,); zeros where w = -1."""
    d = jnp.zeros(x.shape[:1], x.dtype)
    k = jnp.zeros(x.shape[:1], x.dtype)
    n = jnp.zeros_like(x)
    for i, wall in enumerate(walls):
        sel = w == i
        d_i, n_i, k_i = wall.reflection(x)
        d = jnp.where(sel, d_i, d)
        n = jnp.where(sel[:, None], n_i, n)
        k = jnp.where(sel, k_i, k)
    return d, n, k


def ghost_map(spec: NeighborSpec, nl: NeighborList, x) -> GhostMap:
    """The :class:`GhostMap` of fluid positions x (N, 2), m."""
    src = jnp.minimum(nl.ghost_src, spec.capacity - 1)
    xs = x[src]
    d1, n1, k1 = _reflect_by_index(spec.walls, nl.ghost_w1, xs)
    x1 = jnp.where((nl.ghost_w1 >= 0)[:, None], xs - 2.0 * d1[:, None] * n1, xs)
    d2, n2, _ = _reflect_by_index(spec.walls, nl.ghost_w2, x1)
    x2 = jnp.where((nl.ghost_w2 >= 0)[:, None], x1 - 2.0 * d2[:, None] * n2, x1)
    return GhostMap(x2, n1, n2, d1, k1)


def mirror_velocities(spec: NeighborSpec, nl: NeighborList, gm: GhostMap, v):
    """The images' free-slip velocities (G, 2) of fluid velocities v (N, 2), by the reflections of ``gm``."""
    vs = v[jnp.minimum(nl.ghost_src, spec.capacity - 1)]
    v1 = jnp.where((nl.ghost_w1 >= 0)[:, None], vs - 2.0 * jnp.sum(vs * gm.n1, axis=-1, keepdims=True) * gm.n1, vs)
    return jnp.where((nl.ghost_w2 >= 0)[:, None], v1 - 2.0 * jnp.sum(v1 * gm.n2, axis=-1, keepdims=True) * gm.n2, v1)


@compiled_when_eager(0)
def ghost_positions(spec: NeighborSpec, nl: NeighborList, x, v=None):
    """Positions (and free-slip velocities) of the ghost particles.

    Args:
        x: (N, 2) fluid positions, m. v: optional (N, 2) velocities, m/s.
    Returns:
        (G, 2) ghost positions and (G, 2) ghost velocities (or None). Inside a step, where
        several fields are mirrored at the same positions, build the :func:`ghost_map` once
        and use :func:`mirror_velocities`.
    """
    gm = ghost_map(spec, nl, x)
    return gm.x, (None if v is None else mirror_velocities(spec, nl, gm, v))


def _select_ghosts(spec: NeighborSpec, x, active):
    """Choose mirror images: one per wall within the radius, one per close wall pair."""
    n = spec.capacity
    if not spec.walls:
        g = spec.ghost_capacity
        return (jnp.full((g,), n, jnp.int32), jnp.full((g,), -1, jnp.int32),
                jnp.full((g,), -1, jnp.int32), jnp.int32(0))
    near = jnp.stack([(w.signed_distance(x) < spec.radius) & active for w in spec.walls], axis=1)
    cand_src, cand_w1, cand_w2, cand_ok = [], [], [], []
    ids = jnp.arange(n, dtype=jnp.int32)
    for k in range(len(spec.walls)):
        cand_src.append(ids)
        cand_w1.append(jnp.full((n,), k, jnp.int32))
        cand_w2.append(jnp.full((n,), -1, jnp.int32))
        cand_ok.append(near[:, k])
    for a, b in spec.wall_pairs:
        cand_src.append(ids)
        cand_w1.append(jnp.full((n,), a, jnp.int32))
        cand_w2.append(jnp.full((n,), b, jnp.int32))
        cand_ok.append(near[:, a] & near[:, b])
    ok = jnp.concatenate(cand_ok)
    (sel,) = jnp.nonzero(ok, size=spec.ghost_capacity, fill_value=ok.shape[0])
    valid = sel < ok.shape[0]
    sel_c = jnp.minimum(sel, ok.shape[0] - 1)
    src = jnp.where(valid, jnp.concatenate(cand_src)[sel_c], n).astype(jnp.int32)
    w1 = jnp.where(valid, jnp.concatenate(cand_w1)[sel_c], -1).astype(jnp.int32)
    w2 = jnp.where(valid, jnp.concatenate(cand_w2)[sel_c], -1).astype(jnp.int32)
    return src, w1, w2, jnp.sum(ok).astype(jnp.int32)


def _ranked(keep, cand, k_max, fill):
    """(N, k_max) the kept entries of ``cand`` (N, M) in their order, ``fill`` after them, and
    each row's count of kept entries.

    One scatter into the flattened (N k_max) list, the entries past k_max sent out of bounds
    and dropped: on the CPU about half the time of a two-index scatter into an (N, k_max + 1)
    array (10k particles, 222 candidates: 7-11 against 17 ms)."""
    n = cand.shape[0]
    rank = jnp.cumsum(keep, axis=1, dtype=jnp.int32) - 1
    rows = jnp.arange(n, dtype=jnp.int32)[:, None] * k_max
    flat = jnp.where(keep & (rank < k_max), rows + rank, n * k_max)
    idx = jnp.full((n * k_max,), fill, jnp.int32).at[flat.ravel()].set(cand.ravel(), mode="drop")
    return idx.reshape(n, k_max), rank[:, -1] + 1


def _argsort_ids(cid):
    """``argsort(cid)`` (stable, int32) of int32 ids (any sign: the packed key keeps their order).

    With 64-bit types enabled the ids and their positions are packed into one int64 key and
    sorted as one array: on the CPU about a quarter of the time of the two-operand sort
    ``argsort`` makes (36.7k ids: 1.1 against 4.6 ms), same order (the position breaks ties)."""
    if jax.dtypes.canonicalize_dtype(jnp.int64) != jnp.int64:
        return jnp.argsort(cid).astype(jnp.int32)
    key = (cid.astype(jnp.int64) << 32) | jnp.arange(cid.shape[0], dtype=jnp.int64)
    return (jnp.sort(key) & 0xFFFFFFFF).astype(jnp.int32)


def _row_blocks(n):
    """How many row blocks :func:`by_row_blocks` uses for n rows: ceil(n / ROW_BLOCK) on the
    CPU (read when the function is traced), 1 on an accelerator or for n <= ROW_BLOCK."""
    if jax.default_backend() != "cpu" or n <= ROW_BLOCK:
        return 1
    return -(-n // ROW_BLOCK)


def by_row_blocks(fn, arrays, n):
    """``fn(arrays)`` for arrays with n leading rows, computed on the CPU in ``_row_blocks(n)``
    blocks of at most ROW_BLOCK rows, as even as they can be, one after the other (the rows
    past n padded with zeros, their results dropped).

    A block's temporaries then stay in the cache: the neighbour search's (rows, 3
    column_capacity) arrays at 10k particles with a two-level list, 23 against 36 ms for all
    rows at once. An accelerator, and n <= ROW_BLOCK, take all rows in one call."""
    nb = _row_blocks(n)
    if nb == 1:
        return fn(arrays)
    bs = -(-n // nb)  # the blocks as even as they can be
    pad = nb * bs - n

    def blocked(a):
        a = jnp.concatenate([a, jnp.zeros((pad,) + a.shape[1:], a.dtype)]) if pad else a
        return a.reshape((nb, bs) + a.shape[1:])
    out = jax.lax.map(fn, tuple(blocked(a) for a in arrays))
    return jax.tree_util.tree_map(lambda o: o.reshape((nb * bs,) + o.shape[2:])[:n], out)


def _search(spec: NeighborSpec, x, active) -> NeighborList:
    """Ghosts and the entries within the search radius: ``idx`` of a one-level list, ``cand``
    of a two-level one (then ``idx`` is left empty for :func:`compact`)."""
    x = jax.lax.stop_gradient(x)
    n, c_max = spec.capacity, spec.column_capacity
    k_list = spec.candidates if spec.two_level else spec.max_neighbors
    g_src, g_w1, g_w2, n_ghost = _select_ghosts(spec, x, active)
    proto = NeighborList(jnp.zeros((0, 0), jnp.int32), g_src, g_w1, g_w2, x, jnp.int32(0),
                         jnp.zeros(4, jnp.int32))
    xg, _ = ghost_positions(spec, proto, x)
    g_ok = g_w1 >= 0
    pts = jnp.concatenate([x, xg])
    ok = jnp.concatenate([active, g_ok])
    m = pts.shape[0]

    cell = spec.radius
    big = jnp.asarray(jnp.finfo(x.dtype).max / 4, x.dtype)
    lo = jnp.min(jnp.where(ok[:, None], pts, big), axis=0)
    hi = jnp.max(jnp.where(ok[:, None], pts, -big), axis=0)
    ncell = jnp.floor((hi - lo) / cell).astype(jnp.int32) + 3
    grid_overflow = ncell[0].astype(x.dtype) * ncell[1].astype(x.dtype) >= 2.0**31 - 1
    ci = jnp.floor((pts - lo) / cell).astype(jnp.int32) + 1  # >= 1 so ix-1, iy-1 exist
    ny = ncell[1]
    sentinel_id = jnp.iinfo(jnp.int32).max
    cid = jnp.where(ok, ci[:, 0] * ny + ci[:, 1], sentinel_id)
    order = _argsort_ids(cid)
    scid = cid[order]

    qi = ci[:n]
    cols = qi[:, 0:1] + jnp.arange(-1, 2, dtype=jnp.int32)[None, :]  # (N, 3)
    key_lo = cols * ny + (qi[:, 1:2] - 1)
    key_hi = cols * ny + (qi[:, 1:2] + 1)
    # a binary search per query (method "scan"): the sort-based default re-sorts the cell ids
    # with the queries, and made the build 1.3-1.5 times slower (10k particles: 86 against 58 ms)
    start = jnp.searchsorted(scid, key_lo.ravel(), side="left", method="scan").reshape(n, 3)
    end = jnp.searchsorted(scid, key_hi.ravel(), side="right", method="scan").reshape(n, 3)
    count = (end - start).astype(jnp.int32)
    # the coordinates in the sorted order, one array each: a column's slots are contiguous
    # reads there
    sx, sy = pts[:, 0][order], pts[:, 1][order]
    slot = jnp.arange(c_max, dtype=jnp.int32)

    def rows(q):
        """The list rows of a block of queries (positions, column starts and counts, active, ids)."""
        xq, start_q, count_q, act_q, id_q = q
        blocks = []
        for c in range(3):
            # each column's (rows, column_capacity) block filtered on its own: gathered in one
            # (rows, 3 column_capacity) block, XLA materialised the gathered coordinates before
            # filtering them, and the search took twice as long
            pos = jnp.minimum(start_q[:, c:c + 1] + slot, m - 1)
            dx, dy = xq[:, 0:1] - sx[pos], xq[:, 1:2] - sy[pos]
            cand_c = order[pos]
            keep_c = ((slot < count_q[:, c:c + 1]) & (dx * dx + dy * dy < cell * cell)
                      & (cand_c != id_q[:, None]) & act_q[:, None])
            blocks.append(jnp.where(keep_c, cand_c, m))
        cand = jnp.concatenate(blocks, axis=1)  # the entries kept, m elsewhere
        return _ranked(cand < m, cand, k_list, m)

    queries = (x, start, count, active, jnp.arange(n, dtype=jnp.int32))
    found, n_nb = by_row_blocks(rows, queries, n)
    max_nb = jnp.max(jnp.where(active, n_nb, 0))
    max_col = jnp.max(jnp.where(active[:, None], count, 0))
    list_bit = OVERFLOW_CANDIDATES if spec.two_level else OVERFLOW_NEIGHBORS
    overflow = (jnp.where(max_nb > k_list, list_bit, 0)
                | jnp.where(max_col > c_max, OVERFLOW_CELL, 0)
                | jnp.where(n_ghost > spec.ghost_capacity, OVERFLOW_GHOSTS, 0)
                | jnp.where(grid_overflow, OVERFLOW_GRID, 0)).astype(jnp.int32)
    z = jnp.int32(0)
    as32 = lambda c: jnp.asarray(c).astype(jnp.int32)
    if spec.two_level:
        needed = Needed(z, as32(max_col), as32(n_ghost), as32(max_nb))
        idx = jnp.full((n, spec.max_neighbors), m, jnp.int32)
        return NeighborList(idx, g_src, g_w1, g_w2, x, overflow, needed, found)
    needed = Needed(as32(max_nb), as32(max_col), as32(n_ghost), z)
    return NeighborList(found, g_src, g_w1, g_w2, x, overflow, needed)


@compiled_when_eager(0)
def compact(spec: NeighborSpec, nl: NeighborList, x, active) -> NeighborList:
    """A two-level list's ``idx`` at positions x (N, 2), m: its candidates within the kernel
    support (``spec.support``), in their order (jit-able). The count a particle needed enters
    ``needed.neighbors``; more than ``max_neighbors`` raises OVERFLOW_NEIGHBORS. A one-level
    list is returned as it is."""
    if not spec.two_level:
        return nl
    x = jax.lax.stop_gradient(x)
    m = spec.n_all
    xg = ghost_map(spec, nl, x).x
    xa = jnp.concatenate([x, xg, jnp.zeros((1, 2), x.dtype)])
    dx = x[:, None, :] - xa[nl.cand]
    # the same distance as the kernel's (jslug.operators.pair_geometry), so an entry kept here
    # is one the kernel sees inside its support
    r = safe_norm(dx)
    keep = (nl.cand < m) & (r < spec.support) & active[:, None]
    idx, n_in = _ranked(keep, nl.cand, spec.max_neighbors, m)
    max_in = jnp.max(jnp.where(active, n_in, 0)).astype(jnp.int32)
    overflow = (nl.overflow | jnp.where(max_in > spec.max_neighbors, OVERFLOW_NEIGHBORS, 0)).astype(jnp.int32)
    return nl._replace(idx=idx, overflow=overflow,
                       needed=nl.needed._replace(neighbors=jnp.maximum(nl.needed.neighbors, max_in)))


@compiled_when_eager(0)
def build(spec: NeighborSpec, x, active) -> NeighborList:
    """Build ghosts and the neighbour list of every fluid particle (jit-able).

    Args:
        spec: static capacities.
        x: (N, 2) fluid positions, m.
        active: (N,) bool, which slots hold particles.
    Returns:
        A :class:`NeighborList` (a two-level one compacted at x); check ``overflow`` before
        trusting it.
    """
    return compact(spec, _search(spec, x, active), x, active)


def rebuilt_if(spec: NeighborSpec, rebuild, nl_prev: NeighborList, x, active) -> NeighborList:
    """The step's list: searched again where ``rebuild`` (a traced bool), else ``nl_prev``;
    a two-level list then compacted at x (every step)."""
    nl = jax.lax.cond(rebuild, lambda: _search(spec, x, active), lambda: nl_prev)
    return compact(spec, nl, x, active)


def needs_rebuild(spec: NeighborSpec, nl: NeighborList, x, active):
    """True when the skin criterion (module docstring) no longer guarantees the list.

    A discrete decision: its inputs are held out of differentiation (the distances' square
    roots have no derivative at a zero displacement, the state right after a rebuild)."""
    x, nl = jax.lax.stop_gradient(x), jax.lax.stop_gradient(nl)
    disp = x - nl.x_ref
    w = active.astype(x.dtype)[:, None]
    c = jnp.sum(disp * w, axis=0) / jnp.maximum(jnp.sum(w), 1.0)
    rel = jnp.sqrt(jnp.max(jnp.sum(((disp - c) * w) ** 2, axis=-1)))
    wall_term = jnp.asarray(0.0, x.dtype)
    image_rel = jnp.asarray(0.0, x.dtype)
    for wall in spec.walls:
        if getattr(wall, "straight", True):
            # a fixed reflection R: |R d_j - c| <= |d_j - c| + |R c - c|
            wall_term = jnp.maximum(wall_term, jnp.linalg.norm(c - wall.mirror_vector(c[None], c[None])[0]))
        else:
            # a curved wall's mirror map depends on the position: bound the images' own
            # displacement relative to c, for every particle whose image can be in range
            near = active & (wall.signed_distance(x) < spec.radius)
            dimg = wall.mirror(x) - wall.mirror(nl.x_ref) - c
            image_rel = jnp.maximum(image_rel, jnp.sqrt(jnp.max(jnp.where(near, jnp.sum(dimg * dimg, -1), 0.0))))
    return rel + jnp.maximum(rel + wall_term, image_rel) >= spec.skin


def brute_force(x, active, walls, radius):
    """All-pairs reference (numpy, O(N^2)) for tests: sets of (i, image) pairs.

    Returns a list of sets; each set holds the rounded positions of every
    fluid particle or mirror image within ``radius`` of particle i.
    """
    import numpy as np
    x = np.asarray(x)
    active = np.asarray(active)
    imgs = [x]
    for w in walls:
        imgs.append(np.asarray(w.mirror(jnp.asarray(x))))
    out = []
    for i in range(x.shape[0]):
        s = set()
        if active[i]:
            for im_k, im in enumerate(imgs):
                d = np.linalg.norm(im - x[i], axis=1)
                for j in np.nonzero((d < radius) & active)[0]:
                    if im_k == 0 and j == i:
                        continue
                    s.add((round(im[j, 0], 9), round(im[j, 1], 9)))
        out.append(s)
    return out
