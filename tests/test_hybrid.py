"""The hybrid 1D-2D model (Appendix A): solver pieces, buffers, one compilation, and
hybrid against full on the Sec. 3.2 slug and a frictional Sec. 4 slug at coarse d
(whose full run also holds the full model to (B1) over one length, and whose hybrid run
is the reference of a hybrid sweep)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jslug
from jslug import hybrid, pressure
from jslug import step as step_mod
from jslug.scene import SceneError
from jslug.driver import runner_for

from conftest import sec32_scene


# ---------------------------------------------------------------- coupled solve
def _coupled_problem(rng, n=40, k=6, n_rows=5):
    """A small SPD 'Poisson' block plus coupling rows that read far-away unknowns."""
    nb = np.full((n, k), n, np.int32)
    coef = np.zeros((n, k))
    for i in range(n):
        for m, j in enumerate((i - 1, i + 1, i - 2, i + 2)):
            if 0 <= j < n:
                nb[i, m] = j
                coef[i, m] = 1.0 if abs(j - i) == 1 else 0.3
    unknown = np.ones(n, bool)
    unknown[0] = unknown[n - 1] = False         # Dirichlet rows (a free surface on each side)
    rows = np.arange(10, 10 + n_rows, dtype=np.int32)
    unknown[rows] = False
    src = np.stack([(rows + 15 + m) % n for m in range(3)], axis=1).astype(np.int32)
    src[src == 0] = 1
    w = rng.uniform(0.1, 0.4, src.shape)
    w /= w.sum(axis=1, keepdims=True)
    return nb, coef, unknown, rows, src, w


def _coupled_system(rng):
    """:func:`_coupled_problem` assembled, Dirichlet values 2 and -1 at the ends and a random
    source: (problem, cols, p_known, source, sys, rhs)."""
    prob = nb, coef, unknown, rows, _, _ = _coupled_problem(rng)
    n = len(unknown)
    cols = np.zeros(n, bool)
    cols[rows] = True
    p_known = np.zeros(n)
    p_known[0], p_known[-1] = 2.0, -1.0
    source = rng.normal(size=n)
    sys, rhs = pressure.assemble(jnp.asarray(coef), jnp.asarray(nb), jnp.zeros((n, nb.shape[1])),
                                 jnp.asarray(unknown), jnp.asarray(p_known), jnp.asarray(source),
                                 unknown_cols=jnp.asarray(cols))
    return prob, cols, p_known, source, sys, rhs


@pytest.mark.parametrize("method", ["gmres", "bicgstab"])
def test_coupled_solve_matches_dense_and_its_gradient(rng, method):
    (nb, coef, unknown, rows, src, w), cols, p_known, source, sys, rhs = _coupled_system(rng)
    n = len(unknown)
    c_rhs = jnp.asarray(rng.normal(size=len(rows)))
    cpl = pressure.CouplingRows(jnp.asarray(rows), jnp.asarray(src), jnp.asarray(w), c_rhs, jnp.asarray(3.0))
    p, iters, res = pressure.solve_coupled(sys, cpl, rhs, jnp.zeros(n), 1e-12, 500, method=method)
    # dense reference of the same equations
    A = np.zeros((n, n))
    b = np.zeros(n)
    for i in range(n):
        if unknown[i]:
            A[i, i] = coef[i].sum()
            for m in range(nb.shape[1]):
                j = nb[i, m]
                if j < n and (unknown[j] or cols[j]):
                    A[i, j] -= coef[i, m]
                elif j < n:
                    b[i] += coef[i, m] * p_known[j]
            b[i] += source[i]
        else:
            A[i, i] = 1.0
            b[i] = p_known[i]
    for r, i in enumerate(rows):
        A[i, :] = 0.0
        A[i, i] = 1.0
        for m in range(src.shape[1]):
            A[i, src[r, m]] -= w[r, m]
        b[i] = float(c_rhs[r])
    assert np.max(np.abs(A - A.T)) > 0.1          # the system really is non-symmetric
    p_ref = np.linalg.solve(A, b)
    np.testing.assert_allclose(np.asarray(p), p_ref, rtol=1e-9, atol=1e-9)
    assert float(res) < 1e-11 and 0 < int(iters) < 100

    # implicit differentiation (the adjoint solve, the same method) against central differences
    def loss(src_vec):
        q, _, _ = pressure.solve_coupled(sys, cpl, rhs.at[3].add(src_vec[0]) * (1 + src_vec[1]), jnp.zeros(n),
                                         1e-12, 500, method=method)
        return jnp.sum(q * q * jnp.arange(n))
    grad = jax.jit(jax.grad(loss))
    loss = jax.jit(loss)  # one program for the four differences (op by op, each compiles)
    z = jnp.array([0.1, 0.05])
    g = grad(z)
    eps = 1e-6
    for a in range(2):
        e = jnp.zeros(2).at[a].set(eps)
        fd = (loss(z + e) - loss(z - e)) / (2 * eps)
        np.testing.assert_allclose(float(g[a]), float(fd), rtol=1e-6)

    # in the operator too (the dA p term: the Poisson coefficients and the coupling weights),
    # forward mode against reverse mode and a central difference, from a warm start
    def loss_op(t):
        sys_t, rhs_t = pressure.assemble(jnp.asarray(coef) * (1 + t), jnp.asarray(nb), jnp.zeros((n, nb.shape[1])),
                                         jnp.asarray(unknown), jnp.asarray(p_known), jnp.asarray(source),
                                         unknown_cols=jnp.asarray(cols))
        cpl_t = cpl._replace(w=cpl.w * (1 + 2 * t))
        q, _, _ = pressure.solve_coupled(sys_t, cpl_t, rhs_t, jax.lax.stop_gradient(p) * 0.99, 1e-12, 500,
                                         method=method)
        return jnp.sum(q * q * jnp.arange(n))
    t0 = 0.05
    rev = float(jax.jit(jax.grad(loss_op))(t0))
    fwd = float(jax.jit(lambda t: jax.jvp(loss_op, (t,), (1.0,))[1])(t0))
    f_op = jax.jit(loss_op)
    fd = (float(f_op(t0 + eps)) - float(f_op(t0 - eps))) / (2 * eps)
    # measured |fwd / rev - 1| 1.1e-13 (gmres), 2.6e-12 (bicgstab); |rev / fd - 1| 3.5e-10, 8e-10
    np.testing.assert_allclose(fwd, rev, rtol=8e-12)
    np.testing.assert_allclose(rev, fd, rtol=2.5e-9)


def test_coupled_solve_keeps_a_good_warm_start_and_drops_a_bad_one(rng):
    """``drop_worse_guess`` judges a warm start with the coupled operator. Judged with the
    Poisson rows alone, the cut faces' identity rows (right-hand side: the Dirichlet value,
    not the face's pressure) made every warm start look worse than none, and the compatible
    scheme's hybrid passes all started from zero (71 GMRES iterations a correction pass at
    1.5k active particles, where a warm start takes 3-46)."""
    (_, _, unknown, rows, src, w), _, _, _, sys, rhs = _coupled_system(rng)
    n = len(unknown)
    cpl = pressure.CouplingRows(jnp.asarray(rows), jnp.asarray(src), jnp.asarray(w),
                                jnp.asarray(50.0 + rng.normal(size=len(rows))), jnp.asarray(3.0))
    p, k_cold, _ = pressure.solve_coupled(sys, cpl, rhs, jnp.zeros(n), 1e-10, 500)
    assert np.max(np.abs(np.asarray(p)[rows])) > 10.0   # the faces' pressures are far from their rhs rows
    # the solution as its own warm start: kept (no iteration), and the Poisson-only check drops it
    _, k_warm, res = pressure.solve_coupled(sys, cpl, rhs, p, 1e-10, 500, drop_worse_guess=True)
    assert int(k_warm) == 0 and float(res) <= 1e-10
    r_plain = rhs - pressure.matvec(sys, jnp.where(sys.unknown, p, rhs))
    assert float(jnp.sum(r_plain * r_plain)) > float(jnp.sum(rhs * rhs))
    # a guess worse than none: replaced by the cold start (the same iterations as from zero)
    bad = p + 1e3 * jnp.asarray(rng.normal(size=n))
    _, k_bad, _ = pressure.solve_coupled(sys, cpl, rhs, bad, 1e-10, 500, drop_worse_guess=True)
    _, k_kept, _ = pressure.solve_coupled(sys, cpl, rhs, bad, 1e-10, 500)
    assert int(k_bad) == int(k_cold) and int(k_kept) != int(k_cold)


# ---------------------------------------------------------------- buffers
def _state_with(n_act, n_park, cap_a, cap_p):
    x = jnp.zeros((cap_a, 2)).at[:n_act, 0].set(jnp.arange(n_act, dtype=float))
    active = jnp.arange(cap_a) < n_act
    xp = jnp.zeros((cap_p, 2)).at[:n_park, 0].set(100.0 + jnp.arange(n_park, dtype=float))
    parked = jnp.arange(cap_p) < n_park
    hs = hybrid.HybridState(
        pid=jnp.where(active, jnp.arange(cap_a), -1).astype(jnp.int32), xp=xp, vp=jnp.ones((cap_p, 2)),
        pp=jnp.zeros(cap_p), parked=parked,
        pidp=jnp.where(parked, 1000 + jnp.arange(cap_p), -1).astype(jnp.int32),
        x_t=jnp.zeros(()), x_f=jnp.zeros(()), engaged=jnp.array(True), delta_s=jnp.zeros(()),
        volume_error=jnp.zeros(()), moves=jnp.int32(0), needed=jslug.hybrid.HybridNeeded(*(jnp.int32(0),) * 4))
    return x, jnp.zeros((cap_a, 2)), jnp.zeros(cap_a), active, hs


def test_repartition_keeps_every_particle_and_flags_overflow():
    x, v, p, active, hs = _state_with(6, 5, cap_a=8, cap_p=10)
    to_park = active & (x[:, 0] >= 4)             # two leave the active buffer
    to_act = hs.parked & (hs.xp[:, 0] >= 103)     # two come back
    x2, v2, p2, act2, hs2, moved, over = jax.jit(hybrid.repartition)(x, v, p, active, hs, to_park, to_act)
    assert x2.shape == x.shape and hs2.xp.shape == hs.xp.shape
    assert int(moved) == 4 and not bool(over)
    ids_before = set(np.asarray(hs.pid)[np.asarray(active)]) | set(np.asarray(hs.pidp)[np.asarray(hs.parked)])
    ids_after = set(np.asarray(hs2.pid)[np.asarray(act2)]) | set(np.asarray(hs2.pidp)[np.asarray(hs2.parked)])
    assert ids_before == ids_after and len(ids_after) == 11
    # positions travel with their particles
    pos_a = {int(i): float(xx) for i, xx, a in zip(hs2.pid, x2[:, 0], act2) if a}
    pos_p = {int(i): float(xx) for i, xx, a in zip(hs2.pidp, hs2.xp[:, 0], hs2.parked) if a}
    assert pos_p[4] == 4.0 and pos_p[5] == 5.0 and pos_a[1003] == 103.0 and pos_a[1004] == 104.0
    # four parked particles wanting back into an active buffer with two free slots: overflow
    to_act = hs.parked & (hs.xp[:, 0] >= 101)
    *_, over = jax.jit(hybrid.repartition)(x, v, p, active, hs, jnp.zeros_like(active), to_act)
    assert bool(over)


def test_layer_fit_recovers_a_linear_profile():
    y = jnp.linspace(0.0, 0.1, 12)
    u = 3.0 * y + 2.0
    mask = jnp.ones(12, bool).at[0].set(False)
    for method in ("extremes", "least_squares"):
        eta, zeta, ok = hybrid.layer_fit(y, u, mask, method)
        assert bool(ok)
        np.testing.assert_allclose([float(eta), float(zeta)], [3.0, 2.0], rtol=1e-12)


# ---------------------------------------------------------------- scenes
def _hybrid(scene, **solver):
    sc = scene.replace(effects=tuple(scene.effects) + ("hybrid",))
    return sc.replace(solver=solver) if solver else sc


def test_hybrid_settings_are_validated():
    sc = sec32_scene(True)
    with pytest.raises(SceneError, match="hybrid_delta_b"):
        sc.replace(solver=dict(hybrid_delta_b=1.0)).validate()
    with pytest.raises(SceneError, match="hybrid_delta_omega"):
        sc.replace(solver=dict(hybrid_delta_omega=5.0)).validate()
    with pytest.raises(SceneError, match="hybrid_velocity_fit"):
        sc.replace(solver=dict(hybrid_velocity_fit="median")).validate()
    with pytest.raises(SceneError, match="hybrid_capacity"):
        sc.replace(solver=dict(hybrid_capacity=-3)).validate()
    with pytest.raises(SceneError, match="hybrid_cut_faces"):
        sc.replace(solver=dict(hybrid_cut_faces="rigid")).validate()
    with pytest.raises(SceneError, match="hybrid_krylov must be 'gmres'"):
        sc.replace(solver=dict(hybrid_krylov="cg")).validate()
    with pytest.raises(SceneError, match="'drive'"):
        sc.replace(P=0.0, nu=0.0, effects=("gravity", "free_surface", "hybrid")).validate()


def _compile_once_scene():
    return _hybrid(jslug.scenes.horizontal_slug("sec3.2", L0=1.0, d=0.01, dt=1e-4, t_end=0.01,
                                                output_interval=0.01))


# the two tests below build the same step (the buffer sized for every particle): one worker
# runs both, and the second reuses the first one's compiled chunk
@pytest.mark.xdist_group("hybrid_total")
def test_step_compiles_once_whether_hybrid_is_on_off_or_switching():
    """Engage, release (margin raised past the slug) and engage again: one trace of the step."""
    sc = _compile_once_scene()
    total = sc.build()[0].hybrid.total
    cfg, prm, x, v, act = sc.build(grow={"hybrid_capacity": total})   # room for every particle
    runner = runner_for(cfg)
    state = runner.init(x, v, act, prm)
    assert bool(state.hyb.engaged) and int(jnp.sum(state.hyb.parked)) > 0
    chunk = runner.fixed(3)
    n0 = step_mod.TRACES["step"]
    counts = []
    for margin in (0.0, 10.0, 0.0):
        state, info = chunk(state, prm._replace(hybrid_margin=jnp.asarray(margin, prm.hybrid_margin.dtype)))
        assert int(state.status) == 0, step_mod.describe_fault(state.fault)
        counts.append((int(jnp.sum(state.active)), int(jnp.sum(state.hyb.parked))))
    assert step_mod.TRACES["step"] - n0 <= 1
    (a1, p1), (a2, p2), (a3, p3) = counts
    assert p1 > 0 and p2 == 0 and a2 == total and p3 > 0        # on, off, on again
    assert a1 + p1 == a3 + p3 == total


def _on_parked_profile(state, tol=1e-12):
    """Active particles whose velocity lies on the parked block's profile u = eta y + zeta, v = 0."""
    hs = state.hyb
    park = np.asarray(hs.parked)
    yp, up = np.asarray(hs.xp)[park, 1], np.asarray(hs.vp)[park, 0]
    eta, zeta = np.polyfit(yp, up, 1)
    assert np.max(np.abs(up - (eta * yp + zeta))) < tol       # the block is one linear profile
    act = np.asarray(state.active)
    x, v = np.asarray(state.x), np.asarray(state.v)
    on = act & (np.abs(v[:, 0] - (eta * x[:, 1] + zeta)) < tol) & (v[:, 1] == 0.0)
    return on, x


# 'block' (the default) builds the step of test_active_buffer_overflow_grows_never_drops
# (default buffers, 3-step chunk), so both run in one worker; 'solved' is the only test of
# the paper's cut faces since the golden hybrid run moved to the default
@pytest.mark.xdist_group("hybrid_total")
@pytest.mark.parametrize("cut_faces", ["solved", "block"])
def test_block_cut_faces_move_with_the_parked_block(cut_faces):
    """``hybrid_cut_faces = 'block'``: the boundary layers B_t and B_f move on with the parked
    block's velocity (A8), so the active particles beside the gap meet a moving boundary the
    2D solve sees, and no parked particle drifts into them. 'solved' (the paper's) moves the
    layers with their own 2D velocities, which lie off the block's profile."""
    sc = _compile_once_scene().replace(solver=dict(hybrid_cut_faces=cut_faces))
    cfg, prm, x, v, act = sc.build()
    runner = runner_for(cfg)
    state, _ = runner.fixed(3)(runner.init(x, v, act, prm), prm)
    assert int(state.status) == 0, step_mod.describe_fault(state.fault)
    assert bool(state.hyb.engaged)
    on, xa = _on_parked_profile(state)
    s, spec = xa[:, 0], cfg.hybrid
    x_t, x_f = float(state.hyb.x_t), float(state.hyb.x_f)
    near_t = (s > x_t + spec.delta_omega - cfg.d) & (s < x_t + spec.delta_omega + spec.delta_b + cfg.d)
    near_f = (s > x_f - spec.delta_omega - spec.delta_b - cfg.d) & (s < x_f - spec.delta_omega + cfg.d)
    if cut_faces == "solved":
        assert np.sum(on) == 0
        return
    # each layer spans the pipe: at least one particle per lattice row of the section
    rows = int(sc.D / (cfg.d * np.sqrt(3) / 2))
    assert np.sum(on & near_t) >= rows and np.sum(on & near_f) >= rows
    assert np.all((near_t | near_f)[on])                        # and nothing else rides with the block


def _hausdorff(a, b):
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return max(d.min(axis=1).max(), d.min(axis=0).max())


@pytest.mark.xdist_group("sec32")
def test_hybrid_matches_full_on_sec32(sec32_pair):
    full, hyb, _, _ = sec32_pair
    d = full.scene.d
    assert hyb["n_parked"][-1] > 0.5 * hyb["n_active"][-1]     # the inner part really left the solve
    assert hyb["n_active"][0] < 0.5 * full["n_active"][0]
    for key in ("front_position", "tail_position", "x_t", "x_f"):
        np.testing.assert_allclose(hyb[key], full[key], atol=2 * d, err_msg=key)
    # the front moved: the comparison is not between two resting slugs
    assert full["front_position"][-1] - full["front_position"][0] > 0.15
    for k in range(len(full.times)):
        sf, sh = full.snapshots, hyb.snapshots
        a = sf["x"][k][sf["surface"][k] & sf["active"][k]]
        b = sh["x"][k][sh["surface"][k] & sh["active"][k]]
        assert _hausdorff(a, b) < 2 * d
    # every particle is in the output, in scene order
    assert hyb.snapshots["x"].shape == full.snapshots["x"].shape
    assert np.all(hyb.snapshots["active"])
    vol = hyb["fluid_volume"]
    assert abs(vol[-1] / vol[0] - 1) < 0.005
    # the gap bookkeeping is small against the parked volume
    v_parked = hyb["n_parked"][-1] * hyb.scene.volume_per_particle
    assert abs(hyb["inner_volume_error"][-1]) < 0.005 * v_parked


SLUG03 = dict(L0=0.3, t_end=0.05, output_interval=0.005)


def _slug03(hybrid_on: bool, **solver):
    """Sec. 4 parameters (D = 0.01 m, f = 0.02, P = 1e5 Pa, gravity) at coarse d, L0 = 0.3 m."""
    sc = jslug.scenes.horizontal_slug("coarse", **SLUG03).replace(solver=dict(cg_tol=1e-6, **solver))
    return _hybrid(sc) if hybrid_on else sc


@pytest.fixture(scope="module")
def slug03_pair():
    """Full and hybrid runs of the 0.3 m slug over one length of travel (0.05 s), run once."""
    return jslug.simulate(_slug03(False)), jslug.simulate(_slug03(True))


@pytest.mark.xdist_group("slug03")
def test_hybrid_friction_front_velocity_within_two_percent(slug03_pair):
    full, hyb = slug03_pair
    assert np.all(hyb["hybrid_engaged"][1:] == 1)
    assert np.all(hyb["n_parked"][1:] > hyb["n_active"][1:])
    uf, uh = full["front_velocity"][1:], hyb["front_velocity"][1:]
    np.testing.assert_array_less(np.abs(uh / uf - 1), 0.02)
    # friction did act: the frictionless velocity P t / (rho L0) is clearly higher
    assert uf[-1] < 0.99 * 1e5 * full.times[-1] / (1000 * 0.3)


@pytest.mark.xdist_group("slug03")
def test_full_model_slug_follows_b1_over_one_length(slug03_pair):
    """The full 2D model (every particle in the solve) against (B1) while the front travels
    one slug length (tests/test_slug.py's checks; the paper's 1 m slugs run hybrid there)."""
    from test_slug import check_against_b1
    full, _ = slug03_pair
    check_against_b1(full.scene, result=full)
    assert "hybrid" not in full.scene.effects and np.all(full["n_active"] == full.snapshots["x"].shape[1])


@pytest.mark.xdist_group("slug03")
def test_hybrid_sweep_members_park_and_regrow_like_single_runs(slug03_pair):
    """The hybrid model in a sweep (jslug.sweep): each member parks its own inner part, a
    neighbour overflow mid-run (max_neighbors at the initial need) repacks every member's
    active and parked buffers, and the member at the fixture's P equals its single run."""
    _, single = slug03_pair
    # the one-level list (support plus skin) at its initial need overflows mid-run; the
    # default two-level list's support count stays within its initial need over these steps.
    # The single run has the two-level list: the two agree to round-off
    sc = _slug03(True, max_neighbors=37, neighbor_list="one_level", skin=0.4)
    Ps = [1e5, 1.6e5]
    res = jslug.sweep(sc, P=Ps, t_end=0.01)
    assert res.status == ["completed", "completed"], res.faults
    assert any(r["time"] > 0 and r["max_neighbors"] > 37 for r in res.reallocations)
    d = res.diagnostics
    assert np.all(d["hybrid_engaged"][1:] == 1)
    assert np.all(d["n_parked"][-1] > d["n_active"][-1])           # the inner part left the solve
    np.testing.assert_array_equal(d["n_active"][-1] + d["n_parked"][-1], d["n_active"][0] + d["n_parked"][0])
    assert np.all(np.abs(res.summary["volume_change"]) < 1e-3)
    m = len(d["time"])
    for key in ("front_position", "front_velocity", "tail_position", "x_t", "x_f"):
        np.testing.assert_allclose(d[key][:, 0], single.diagnostics[key][:m], rtol=1e-5, atol=1e-9, err_msg=key)
    # (B1) early: the velocity grows with the drive
    assert d["front_velocity"][-1, 1] > 1.4 * d["front_velocity"][-1, 0]


@pytest.mark.xdist_group("hybrid_total")
def test_active_buffer_overflow_grows_never_drops():
    """The model releases its parked particles mid-run into too small an active buffer: the
    step freezes with the whole last good state, the buffer grows, the run resumes."""
    from jslug.driver import carry_over, full_state, grow_capacities
    sc = _compile_once_scene()
    # mid-run: the margin is raised past the slug, every parked particle wants back in
    cfg, prm, x, v, act = sc.build()
    runner = runner_for(cfg)
    state, _ = runner.fixed(3)(runner.init(x, v, act, prm), prm)
    assert int(state.status) == 0 and cfg.neighbors.capacity < cfg.hybrid.total
    before = full_state(cfg, state)
    off = prm._replace(hybrid_margin=jnp.asarray(10.0, prm.hybrid_margin.dtype))  # same type: no recompile
    frozen, _ = runner.fixed(3)(state, off)
    assert int(frozen.status) & step_mod.Status.HYBRID_OVERFLOW
    assert "hybrid buffer overflow" in step_mod.describe_fault(frozen.fault)
    kept = full_state(cfg, frozen)
    np.testing.assert_array_equal(kept["x"], before["x"])          # the last good state, whole
    grow = grow_capacities(cfg, frozen)
    assert grow["hybrid_capacity"] == cfg.hybrid.total
    cfg2, prm2, *_ = sc.build(grow={"hybrid_capacity": grow["hybrid_capacity"]})  # as compiled above
    runner2 = runner_for(cfg2)
    resumed = carry_over(runner2, cfg, state, off)
    after, _ = runner2.fixed(3)(resumed, off)
    assert int(after.status) == 0
    assert int(jnp.sum(after.active)) == cfg.hybrid.total and int(jnp.sum(after.hyb.parked)) == 0
    assert float(after.t) > float(state.t)
