"""Neighbour lists (jslug.neighbors) against all-pairs references, overflow, skin, reallocation."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jslug
from jslug import neighbors
from jslug.geometry import LineWall
from jslug.kernels import smoothing_length, support_radius
from jslug.scene import Solver

D_SPACING = 1e-3
RADIUS = support_radius(smoothing_length(D_SPACING)) + 0.4 * D_SPACING
SKIN = 0.4 * D_SPACING


def _channel(height):
    return (LineWall((0.0, 0.0), (0.0, 1.0)), LineWall((0.0, height), (0.0, -1.0)))


def _corner():
    # floor y = 0 and left wall x = 0: corner particles get double mirrors
    return (LineWall((0.0, 0.0), (0.0, 1.0)), LineWall((0.0, 0.0), (1.0, 0.0)))


def _random_particles(rng, n, lo, hi, n_inactive=0):
    x = rng.uniform(lo, hi, size=(n + n_inactive, 2))
    active = np.ones(n + n_inactive, bool)
    if n_inactive:
        active[rng.choice(n + n_inactive, n_inactive, replace=False)] = False
    return x, active


def _spec(n, walls, k=None, col=None, ghosts=None, radius=RADIUS, skin=SKIN, cand=0):
    return neighbors.NeighborSpec(capacity=n, max_neighbors=k or n, column_capacity=col or n,
                                  ghost_capacity=ghosts or 3 * n, radius=radius, skin=skin,
                                  walls=tuple(walls), candidates=cand,
                                  support=radius - skin if cand else 0.0)


def _np_mirror(wall, x):
    p = np.asarray(wall.point)
    nrm = np.asarray(wall.normal)
    return x - 2.0 * ((x - p) @ nrm)[:, None] * nrm


def _reference_keys(x, active, walls, radius):
    """All-pairs reference including single and double (pair a < b, a first) mirror images.

    Each neighbour is keyed (source, first wall, second wall) with -1 for "none";
    images exist only for sources within ``radius`` of the mirroring walls, as in
    the build's ghost selection.
    """
    x = np.asarray(x)
    n = len(x)
    near = [((x - np.asarray(w.point)) @ np.asarray(w.normal) < radius) & active for w in walls]
    images = [(np.arange(n), -1, -1, x, active)]
    for k, w in enumerate(walls):
        images.append((np.arange(n), k, -1, _np_mirror(w, x), near[k]))
    for a in range(len(walls)):
        for b in range(a + 1, len(walls)):
            images.append((np.arange(n), a, b, _np_mirror(walls[b], _np_mirror(walls[a], x)),
                           near[a] & near[b]))
    out = []
    for i in range(n):
        s = set()
        if active[i]:
            for src, w1, w2, pos, ok in images:
                dist = np.linalg.norm(pos - x[i], axis=1)
                for j in np.nonzero((dist < radius) & ok)[0]:
                    if w1 < 0 and j == i:
                        continue
                    s.add((int(j), int(w1), int(w2)))
        out.append(s)
    return out


def _build_keys(spec, nl):
    idx = np.asarray(nl.idx)
    src = np.asarray(nl.ghost_src)
    w1 = np.asarray(nl.ghost_w1)
    w2 = np.asarray(nl.ghost_w2)
    n = spec.capacity
    out = []
    for i in range(n):
        s = set()
        for j in idx[i]:
            if j >= spec.n_all:
                continue
            key = (int(j), -1, -1) if j < n else (int(src[j - n]), int(w1[j - n]), int(w2[j - n]))
            assert key not in s, f"duplicate neighbour {key} of particle {i}"
            s.add(key)
        out.append(s)
    return out


def _build_positions(spec, nl, x):
    xg, _ = neighbors.ghost_positions(spec, nl, jnp.asarray(x))
    xa = np.concatenate([np.asarray(x), np.asarray(xg)])
    idx = np.asarray(nl.idx)
    out = []
    for i in range(spec.capacity):
        js = idx[i][idx[i] < spec.n_all]
        out.append({(round(xa[j, 0], 9), round(xa[j, 1], 9)) for j in js})
    return out


_build = jax.jit(neighbors.build, static_argnums=0)


@pytest.mark.parametrize("walls_kind", ["channel", "corner", "narrow_channel"])
def test_build_matches_brute_force(rng, walls_kind):
    if walls_kind == "channel":
        height = 8e-3
        walls = _channel(height)
        x, active = _random_particles(rng, 300, (0.0, 1e-4), (0.03, height - 1e-4), n_inactive=7)
    elif walls_kind == "narrow_channel":
        # narrower than the search radius: every particle is near both walls -> double mirrors
        height = 0.8 * RADIUS
        walls = _channel(height)
        x, active = _random_particles(rng, 80, (0.0, 1e-5), (0.02, height - 1e-5))
    else:
        walls = _corner()
        x, active = _random_particles(rng, 250, (1e-5, 1e-5), (0.012, 0.012), n_inactive=5)
    n = len(x)
    spec = _spec(n, walls)
    nl = _build(spec, jnp.asarray(x), jnp.asarray(active))
    assert int(nl.overflow) == 0
    got = _build_keys(spec, nl)
    want = _reference_keys(x, active, walls, RADIUS)
    assert sum(len(s) for s in want) > 10 * n  # the comparison is not vacuous
    n_double = sum(1 for s in want for key in s if key[2] >= 0)
    if walls_kind != "channel":
        assert n_double > 0
    for i in range(n):
        assert got[i] == want[i], f"particle {i}: missing {want[i] - got[i]}, extra {got[i] - want[i]}"
    # inactive slots have no neighbours and are no one's neighbour
    idx = np.asarray(nl.idx)
    assert np.all(idx[~active] == spec.n_all)
    inactive_ids = set(np.nonzero(~active)[0].tolist())
    src = np.asarray(nl.ghost_src)[np.asarray(nl.ghost_valid)]
    assert not inactive_ids & set(src.tolist())
    assert not inactive_ids & set(idx[idx < n].tolist())

    # positions against the module's brute_force (single mirrors only): exclude double ghosts
    pos_got = _build_positions(spec, nl, x)
    ref = neighbors.brute_force(jnp.asarray(x), jnp.asarray(active), walls, RADIUS)
    if walls_kind != "channel":
        xg, _ = neighbors.ghost_positions(spec, nl, jnp.asarray(x))
        xg = np.asarray(xg)
        dbl = np.asarray(nl.ghost_w2) >= 0
        dbl_pos = {(round(p[0], 9), round(p[1], 9)) for p in xg[dbl]}
        pos_got = [s - dbl_pos for s in pos_got]
    for i in range(n):
        assert pos_got[i] == ref[i], f"particle {i}"


@pytest.mark.parametrize("cand", [0, 150])
def test_search_in_row_blocks_equals_one_block(rng, monkeypatch, cand):
    """The search's slot stage in blocks of rows (the CPU path for n > ROW_BLOCK, the last block
    padded) gives the lists of one block, and they match the all-pairs reference."""
    height = 8e-3
    walls = _channel(height)
    x, active = _random_particles(rng, 300, (0.0, 1e-4), (0.03, height - 1e-4), n_inactive=7)
    n = len(x)
    spec = _spec(n, walls, cand=cand, radius=RADIUS + (D_SPACING if cand else 0.0))
    xs, acts = jnp.asarray(x), jnp.asarray(active)
    one = jax.jit(lambda a, b: neighbors.build(spec, a, b))(xs, acts)
    monkeypatch.setattr(neighbors, "ROW_BLOCK", 64)  # 5 blocks of 62 rows, 3 of them padding
    if jax.default_backend() == "cpu":  # an accelerator takes all rows in one block
        assert neighbors._row_blocks(n) == 5
    blocked = jax.jit(lambda a, b: neighbors.build(spec, a, b))(xs, acts)
    assert int(blocked.overflow) == 0
    for name in ("idx", "ghost_src", "ghost_w1", "ghost_w2") + (("cand",) if cand else ()):
        np.testing.assert_array_equal(np.asarray(getattr(blocked, name)), np.asarray(getattr(one, name)), err_msg=name)
    assert [int(v) for v in blocked.needed] == [int(v) for v in one.needed]
    if not cand:
        want = _reference_keys(x, active, walls, RADIUS)
        got = _build_keys(spec, blocked)
        assert sum(len(s) for s in want) > 10 * n
        assert all(got[i] == want[i] for i in range(n))


def test_argsort_ids_is_the_stable_argsort(rng):
    """The packed-key sort of cell ids gives numpy's stable argsort, ties and sentinels included."""
    cid = rng.integers(0, 50, 5000).astype(np.int32)
    cid[rng.random(5000) < 0.3] = np.iinfo(np.int32).max
    got = np.asarray(jax.jit(neighbors._argsort_ids)(jnp.asarray(cid)))
    np.testing.assert_array_equal(got, np.argsort(cid, kind="stable"))


def test_squeezed_overflows_then_rebuilds(rng):
    height = 0.01
    walls = _channel(height)
    # capacities sized for the hexagonal lattice at spacing D_SPACING (as Scene.build does)
    V = D_SPACING**2 * math.sqrt(3) / 2
    k_auto = int(math.ceil(1.3 * math.pi * RADIUS**2 / V)) + 4
    col_auto = int(math.ceil(1.5 * 3 * RADIUS**2 / V)) + 4
    # a block packed at a third of that spacing
    s = D_SPACING / 3
    gx, gy = np.meshgrid(np.arange(30) * s + 1e-3, np.arange(15) * s + 3e-3)
    x = np.stack([gx.ravel(), gy.ravel()], axis=1) + rng.uniform(-0.05, 0.05, (gx.size, 2)) * s
    active = np.ones(len(x), bool)
    n = len(x)
    spec = _spec(n, walls, k=k_auto, col=col_auto, ghosts=n)
    nl = _build(spec, jnp.asarray(x), jnp.asarray(active))
    ov = int(nl.overflow)
    assert ov & neighbors.OVERFLOW_NEIGHBORS
    assert ov & neighbors.OVERFLOW_CELL
    assert not ov & neighbors.OVERFLOW_GHOSTS
    needed = np.asarray(nl.needed)
    assert needed[0] > k_auto and needed[1] > col_auto

    # the rebuilt spec: the column capacity first, then the neighbour count it reveals
    spec2 = _spec(n, walls, k=k_auto, col=int(needed[1]) + 1, ghosts=n)
    nl2 = _build(spec2, jnp.asarray(x), jnp.asarray(active))
    assert not int(nl2.overflow) & neighbors.OVERFLOW_CELL
    needed2 = np.asarray(nl2.needed)
    spec3 = _spec(n, walls, k=int(needed2[0]), col=int(needed[1]), ghosts=n)
    nl3 = _build(spec3, jnp.asarray(x), jnp.asarray(active))
    assert int(nl3.overflow) == 0
    assert np.asarray(nl3.needed)[0] == spec3.max_neighbors  # exactly enough
    got = _build_keys(spec3, nl3)
    want = _reference_keys(x, active, walls, RADIUS)
    for i in range(n):
        assert got[i] == want[i], f"particle {i}"
    # one slot fewer overflows again
    spec4 = _spec(n, walls, k=int(needed2[0]) - 1, col=int(needed[1]), ghosts=n)
    assert int(_build(spec4, jnp.asarray(x), jnp.asarray(active)).overflow) == neighbors.OVERFLOW_NEIGHBORS


def test_ghost_overflow_bit(rng):
    walls = _channel(5e-3)
    x, active = _random_particles(rng, 100, (0.0, 1e-4), (0.01, 5e-3 - 1e-4))
    spec = _spec(len(x), walls, ghosts=4)
    nl = _build(spec, jnp.asarray(x), jnp.asarray(active))
    assert int(nl.overflow) & neighbors.OVERFLOW_GHOSTS
    assert int(np.asarray(nl.needed)[2]) > 4


def test_needs_rebuild(rng):
    height = 0.01
    walls = _channel(height)
    x, active = _random_particles(rng, 120, (0.0, 2e-3), (0.02, height - 2e-3))
    spec = _spec(len(x), walls)
    nl = _build(spec, jnp.asarray(x), jnp.asarray(active))
    xj, aj = jnp.asarray(x), jnp.asarray(active)
    assert not bool(neighbors.needs_rebuild(spec, nl, xj, aj))
    # uniform translation along the walls, much larger than the skin: the list is still valid
    shift = np.array([25.0 * SKIN, 0.0])
    assert not bool(neighbors.needs_rebuild(spec, nl, xj + shift, aj))
    # the same translation across the walls is not (mirror images move the other way)
    assert bool(neighbors.needs_rebuild(spec, nl, xj + np.array([0.0, 0.6 * SKIN]), aj))
    # one particle moved relative to the rest by more than skin / 2
    y = x.copy()
    y[17] += np.array([0.6 * SKIN, 0.0])
    assert bool(neighbors.needs_rebuild(spec, nl, jnp.asarray(y), aj))
    assert bool(neighbors.needs_rebuild(spec, nl, jnp.asarray(y) + shift, aj))
    # ... but not by less than skin / 2 (minus what the mean moved)
    y = x.copy()
    y[17] += np.array([0.4 * SKIN, 0.0])
    assert not bool(neighbors.needs_rebuild(spec, nl, jnp.asarray(y) + shift, aj))
    # an inactive slot's motion is ignored
    act2 = active.copy(); act2[5] = False
    nl2 = _build(spec, xj, jnp.asarray(act2))
    y = x.copy(); y[5] += 10 * SKIN
    assert not bool(neighbors.needs_rebuild(spec, nl2, jnp.asarray(y), jnp.asarray(act2)))


def test_verlet_list_valid_within_skin(rng):
    """Within the skin criterion every pair inside the kernel support is still listed."""
    height = 0.01
    walls = _channel(height)
    x, active = _random_particles(rng, 200, (0.0, 1e-3), (0.02, height - 1e-3))
    spec = _spec(len(x), walls)
    nl = _build(spec, jnp.asarray(x), jnp.asarray(active))
    H = RADIUS - SKIN
    y = x + rng.normal(size=x.shape) * 0.1 * SKIN + np.array([7 * SKIN, 0.0])
    assert not bool(neighbors.needs_rebuild(spec, nl, jnp.asarray(y), jnp.asarray(active)))
    # the list built at x, evaluated at y, contains everything within H at y
    xg, _ = neighbors.ghost_positions(spec, nl, jnp.asarray(y))
    xa = np.concatenate([y, np.asarray(xg)])
    idx = np.asarray(nl.idx)
    fresh = _reference_keys(y, active, walls, H)
    listed = _build_keys(spec, nl)
    for i in range(len(y)):
        assert fresh[i] <= listed[i], f"particle {i} lost {fresh[i] - listed[i]}"
    del xa, idx


_rebuilt_if = jax.jit(neighbors.rebuilt_if, static_argnums=0)


def _cand_keys(spec, nl):
    return _build_keys(spec, nl._replace(idx=nl.cand))


@pytest.mark.parametrize("walls_kind", ["channel", "corner"])
def test_two_level_list_is_the_support_at_every_position_within_the_skin(rng, walls_kind):
    """The compacted list holds exactly the pairs within the kernel support, at the build and
    after moves the skin criterion allows (no rebuild): nothing missing, nothing beyond."""
    skin = 1.2 * D_SPACING
    radius = RADIUS - SKIN + skin
    H = radius - skin
    if walls_kind == "channel":
        walls = _channel(0.01)
        x, active = _random_particles(rng, 250, (0.0, 1e-3), (0.02, 0.01 - 1e-3), n_inactive=5)
    else:
        walls = _corner()  # (the moves below stay inside the walls)
        x, active = _random_particles(rng, 250, (1e-3, 1e-3), (0.012, 0.012), n_inactive=5)
    n = len(x)
    spec = _spec(n, walls, radius=radius, skin=skin, cand=n)
    nl = _build(spec, jnp.asarray(x), jnp.asarray(active))
    assert int(nl.overflow) == 0 and nl.cand.shape == (n, n)
    assert _cand_keys(spec, nl) == _reference_keys(x, active, walls, radius)
    want = _reference_keys(x, active, walls, H)
    assert sum(len(s) for s in want) > 10 * n
    assert _build_keys(spec, nl) == want
    assert int(nl.needed.neighbors) == max(len(s) for s in want)
    assert int(nl.needed.candidates) == max(len(s) for s in _reference_keys(x, active, walls, radius))
    # moves within the criterion: compacted at the new positions, the list is the support there
    y = x + rng.normal(size=x.shape) * 0.12 * skin
    aj = jnp.asarray(active)
    assert not bool(neighbors.needs_rebuild(spec, nl, jnp.asarray(y), aj))
    nl_y = _rebuilt_if(spec, jnp.array(False), nl, jnp.asarray(y), aj)
    assert np.array_equal(np.asarray(nl_y.cand), np.asarray(nl.cand))  # not searched again
    got, fresh = _build_keys(spec, nl_y), _reference_keys(y, active, walls, H)
    assert sum(len(a ^ b) for a, b in zip(_build_keys(spec, nl), fresh)) > 0  # the support changed
    for i in range(n):
        assert got[i] == fresh[i], f"particle {i}: missing {fresh[i] - got[i]}, extra {got[i] - fresh[i]}"
    # with rebuild=True the candidates are searched at y
    nl_r = _rebuilt_if(spec, jnp.array(True), nl, jnp.asarray(y), aj)
    assert _cand_keys(spec, nl_r) == _reference_keys(y, active, walls, radius)
    assert _build_keys(spec, nl_r) == fresh


def test_two_level_overflow_bits_and_counts(rng):
    walls = _channel(0.01)
    x, active = _random_particles(rng, 200, (0.0, 1e-3), (0.02, 0.01 - 1e-3))
    xj, aj = jnp.asarray(x), jnp.asarray(active)
    skin = 1.0 * D_SPACING
    radius = RADIUS - SKIN + skin
    spec_ample = _spec(len(x), walls, radius=radius, skin=skin, cand=len(x))
    ample = _build(spec_ample, xj, aj)
    k_in, k_out = int(ample.needed.neighbors), int(ample.needed.candidates)
    assert 0 < k_in < k_out
    # exactly enough room: no overflow, and the same list
    spec_exact = _spec(len(x), walls, k=k_in, radius=radius, skin=skin, cand=k_out)
    exact = _build(spec_exact, xj, aj)
    assert int(exact.overflow) == 0
    assert _build_keys(spec_exact, exact) == _build_keys(spec_ample, ample)
    short_c = _build(_spec(len(x), walls, k=k_in, radius=radius, skin=skin, cand=k_out - 1), xj, aj)
    assert int(short_c.overflow) == neighbors.OVERFLOW_CANDIDATES
    assert int(short_c.needed.candidates) == k_out
    short_k = _build(_spec(len(x), walls, k=k_in - 1, radius=radius, skin=skin, cand=k_out), xj, aj)
    assert int(short_k.overflow) == neighbors.OVERFLOW_NEIGHBORS
    assert int(short_k.needed.neighbors) == k_in
    with pytest.raises(ValueError, match="support"):
        neighbors.NeighborSpec(capacity=4, max_neighbors=4, column_capacity=4, ghost_capacity=4,
                               radius=radius, skin=skin, candidates=8)


def _small_slug(**solver):
    return jslug.scenes.horizontal_slug("coarse", L0=0.03, P=2e4, f=0.02, dt=5e-5, t_end=0.002,
                                        output_interval=0.001, solver=Solver(**solver))


def test_simulate_reallocates_neighbors():
    small = jslug.simulate(_small_slug(max_neighbors=8, candidate_capacity=8))
    # room from the start: the capacities the small run grew to (the same compiled step)
    grown = {k: small.reallocations[-1][k] for k in ("max_neighbors", "candidate_capacity", "column_capacity",
                                                     "ghost_capacity")}
    ample = jslug.simulate(_small_slug(**grown))
    assert small.status == "completed" and ample.status == "completed"
    assert len(small.reallocations) >= 1
    assert small.reallocations[0]["candidate_capacity"] > 8
    assert small.reallocations[-1]["max_neighbors"] > 8
    assert not ample.reallocations
    xs, xa = small.snapshots["x"][-1], ample.snapshots["x"][-1]
    assert np.max(np.abs(xs - ample.snapshots["x"][0])) > 1e-5  # the slug moved
    np.testing.assert_allclose(xs, xa, rtol=0, atol=1e-10)
    np.testing.assert_allclose(small.snapshots["p"][-1], ample.snapshots["p"][-1],
                               rtol=0, atol=1e-8 * np.max(np.abs(ample.snapshots["p"][-1])))
    assert int(small.timing["steps"]) == int(ample.timing["steps"]) == 40
    # the two-level list (the default) drops only entries beyond the kernel support (zero
    # weight): the run is the one-level list's to round-off (sums over fewer entries)
    one = jslug.simulate(_small_slug(neighbor_list="one_level", skin=0.4))
    assert ample.scene.solver.neighbor_list == "two_level" and one.status == "completed"
    np.testing.assert_allclose(xa, one.snapshots["x"][-1], rtol=0, atol=1e-12)
    p1 = one.snapshots["p"][-1]
    np.testing.assert_allclose(ample.snapshots["p"][-1], p1, rtol=0, atol=1e-9 * np.max(np.abs(p1)))

