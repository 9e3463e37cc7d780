"""The compatible scheme (solver.scheme = 'compatible'): a projection that cannot amplify.

The gradient of the pressure increment is the negative adjoint of the corrected divergence
(jslug.pressure.CompatibleSystem): the PPE operator D D^T + eps L_c is symmetric positive
definite and v* -> v is I - G (G^T G + eps L_c)^-1 G^T, with eigenvalues in (0, 1] on any
particle configuration. These tests check the algebra on the stored ragged tail (where the
paper's scheme amplifies by 1.16 a step), the hydrostatic tank, and inviscid runs with the
projection guard off: a driven slug against (B1) at two CFL numbers, and the dam break.
"""
from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jslug
from jslug import neighbors, operators, pressure, stability
from jslug import step as S
from jslug.oned import tanh_velocity

DATA = Path(__file__).parent / "data" / "ragged_tail_dd8.npz"
sys.path.insert(0, str(Path(__file__).parent.parent / "benchmarks"))


def _ragged(**solver):
    from accuracy_cost import scene
    sc, _ = scene(D_over_d=8.0, cfl=0.1)
    sc = sc.replace(solver=dataclasses.replace(sc.solver, max_neighbors=64, pressure_corrections=0,
                                               scheme="compatible", projection_guard=False, **solver))
    cfg, prm, _, _, _ = sc.build(validate=False)
    d = np.load(DATA)
    n = cfg.neighbors.capacity
    x, act = np.zeros((n, 2)), np.zeros(n, bool)
    x[: len(d["x"])], act[: len(d["x"])] = d["x"], d["active"]
    return cfg, prm, x, act


@pytest.fixture(scope="module")
def ragged():
    return _ragged()


def _operators(cfg, prm, x, act):
    x, act = jnp.asarray(x), jnp.asarray(act)
    nl = neighbors.build(cfg.neighbors, x, act)
    pd = S.compatible_pair_data(cfg, nl, x)
    surface = S.classify(cfg, pd, x, act, prm.P, nl=nl)[0]
    return nl, pd, surface


def _compatible_system(cfg, prm, x, act):
    """The ragged state's compatible system on its interior rows, and its pair data."""
    _, pd, surface = _operators(cfg, prm, x, act)
    coef = operators.laplacian_coefficients(pd.pairs, cfg.V, cfg.h)
    B, BM, Bsum = pd.weights
    sys0, _ = pressure.compatible_operator(B, BM, Bsum, coef, pd.nb_src, jnp.zeros_like(coef), act & ~surface,
                                           jnp.zeros(x.shape[0]), cfg.pressure.stabilization)
    return sys0, pd


def test_divergence_weights_reproduce_the_corrected_divergence_and_its_transpose(ragged):
    cfg, prm, x, act = ragged

    @jax.jit
    def compare(x, act, v, q):
        nl, pd, _ = _operators(cfg, prm, x, act)
        B, BM, Bsum = pd.weights
        _, vg = neighbors.ghost_positions(cfg.neighbors, nl, x, v)
        ref = operators.divergence(pd.pairs, v, jnp.concatenate([v, vg]), pd.Ginv, cfg.V)
        div = operators.weighted_divergence(BM, Bsum, pd.nb_src, v)
        lhs = jnp.sum(q * div)
        rhs = jnp.sum(operators.weighted_divergence_transpose(BM, Bsum, pd.nb_src, q) * v)
        g = operators.weighted_gradient(B, pd.nb_src, q)
        g_ref = operators.corrected_gradient(pd.pairs, q, S.with_ghosts(q, nl, x.shape[0]), pd.Ginv, cfg.V)
        return div, ref, lhs, rhs, g, g_ref

    v = jnp.where(jnp.asarray(act)[:, None], jax.random.normal(jax.random.PRNGKey(0), x.shape), 0.0)
    q = jnp.where(jnp.asarray(act), jax.random.normal(jax.random.PRNGKey(1), (x.shape[0],)), 0.0)
    div, ref, lhs, rhs, g, g_ref = (np.asarray(a) for a in compare(jnp.asarray(x), jnp.asarray(act), v, q))
    np.testing.assert_allclose(div, ref, rtol=1e-12, atol=1e-9 * np.max(np.abs(ref)))
    # <q, D v> = <D^T q, v>: the gradient -D^T is the negative adjoint of the divergence
    assert abs(lhs - rhs) <= 1e-12 * abs(lhs)
    # the corrected gradient from the same weights
    np.testing.assert_allclose(g, g_ref, rtol=1e-12, atol=1e-12 * np.max(np.abs(g_ref)))


def test_compatible_operator_is_symmetric_positive_definite(ragged):
    cfg, prm, x, act = ragged
    n = x.shape[0]

    @jax.jit
    def dense(x, act):
        sys0, _ = _compatible_system(cfg, prm, x, act)
        return jax.vmap(lambda e: pressure.matvec(sys0, e))(jnp.eye(n)).T, sys0.unknown

    A, rows = dense(jnp.asarray(x), jnp.asarray(act))
    A, rows = np.asarray(A), np.asarray(rows)
    Au = A[np.ix_(rows, rows)]
    np.testing.assert_allclose(Au, Au.T, atol=1e-12 * np.abs(Au).max())
    ev = np.linalg.eigvalsh(Au)
    assert ev.min() > 0, ev.min()
    # the rows that are not unknowns are identity rows
    np.testing.assert_array_equal(A[~rows][:, ~rows], np.eye(int((~rows).sum())))


def test_increment_preconditioner_is_built_on_its_own_operator(ragged):
    """The increment's preconditioner (jslug.pressure.compatible_preconditioners) is built on
    D D^T + eps L_c itself: its Jacobi part is that operator's diagonal (exact on rows where no
    two list entries share a source; a fluid neighbour and its wall image are summed in squares)
    and its coarse matrix is the Galerkin product Z^T A Z of the hat functions. On the ragged
    tail CG then needs fewer iterations than with the compact Laplacian's preconditioner, for
    the same solution."""
    cfg, prm, x, act = ragged
    n = x.shape[0]
    m = cfg.pressure.coarse_nodes

    @jax.jit
    def parts(x, act):
        sys0, pd = _compatible_system(cfg, prm, x, act)
        A = jax.vmap(lambda e: pressure.matvec(sys0, e))(jnp.eye(n)).T
        s = cfg.conduit.axial(x)
        a, w, z0, Ec = pressure.coarse_space(sys0.compact, s, m, 4.0 * cfg.H, invert=False)
        E = pressure.compatible_coarse_matrix(sys0, a, w, z0, m) + sys0.eps * Ec
        b = jnp.where(sys0.unknown, jax.random.normal(jax.random.PRNGKey(2), (n,)), 0.0)
        compact_pc, increment_pc = pressure.compatible_preconditioners(sys0, s, m, 4.0 * cfg.H)
        runs = [pressure.solve(sys0, b, jnp.zeros(n), 1e-10, 2000, precond=pc) for pc in (increment_pc, compact_pc)]
        return A, pressure.compatible_diagonal(sys0), sys0.unknown, pd.nb_src, a, w, z0, E, runs

    A, dg, rows, nb_src, a, w, z0, E, runs = jax.tree_util.tree_map(np.asarray, parts(jnp.asarray(x), jnp.asarray(act)))
    own = np.diag(A)
    src = np.where(nb_src < n, nb_src, -1 - np.arange(nb_src.shape[1])[None, :])
    single = np.array([len(set(r)) == len(r) for r in src]) & rows
    assert single.sum() > 100 and (rows & ~single).sum() > 100  # both kinds on this state (239, 477)
    np.testing.assert_allclose(dg[single], own[single], rtol=1e-12)
    ratio = dg[rows & ~single] / own[rows & ~single]
    print("diagonal with repeated sources / exact:", ratio.min(), ratio.max())
    assert 0.7 < ratio.min() and ratio.max() < 1.15  # measured 0.763-1.069
    Z = np.zeros((n, m))
    Z[np.arange(n), a] += z0
    Z[np.arange(n), a + 1] += w
    E_ref = Z.T @ A @ Z
    np.testing.assert_allclose(E, E_ref, atol=1e-12 * np.abs(E_ref).max())
    (p_m, it_m, res_m), (p_c, it_c, res_c) = runs
    print("CG iterations, matched / compact:", it_m, it_c)
    assert res_m < 1e-9 and res_c < 1e-9
    np.testing.assert_allclose(p_m, p_c, atol=1e-8 * np.abs(p_c).max())
    assert it_m < 0.8 * it_c, (it_m, it_c)


def test_plane_coarse_matrices_are_the_galerkin_products(ragged, monkeypatch):
    """The bilinear coarse space (solver.coarse_nodes_across > 1, jslug.pressure.plane_hats):
    both of its coarse matrices, the compact Laplacian's (reduced per row into 4 x 4 node
    offsets, then scattered) and the increment's (sixteen 2-vectors a particle, reduced per
    base node), equal Z^T A Z built densely from the hats; every unknown row's weights sum to
    one; the two-level preconditioner is SPD and CG reaches the same solution as Jacobi."""
    cfg, prm, x, act = ragged
    n = x.shape[0]
    m_s, m_q = 7, 3
    # the compact matrix's row reduction runs in row blocks on the CPU: 4 uneven ones here
    monkeypatch.setattr(neighbors, "ROW_BLOCK", n // 4 + 1)
    assert jax.default_backend() != "cpu" or neighbors._row_blocks(n) == 4

    @jax.jit
    def parts(x, act):
        sys0, _ = _compatible_system(cfg, prm, x, act)
        A = jax.vmap(lambda e: pressure.matvec(sys0, e))(jnp.eye(n)).T
        Ac = jax.vmap(lambda e: pressure.matvec(sys0.compact, e))(jnp.eye(n)).T
        st = jnp.stack([cfg.conduit.axial(x), cfg.conduit.across(x)], axis=1)
        hz = pressure.plane_hats(sys0.compact, st, m_s, m_q, 4.0 * cfg.H)
        Ec = pressure.plane_coarse_matrix(sys0.compact, hz, m_s, m_q)
        E = pressure.plane_compatible_coarse_matrix(sys0, hz, m_s, m_q) + sys0.eps * Ec
        b = jnp.where(sys0.unknown, jax.random.normal(jax.random.PRNGKey(3), (n,)), 0.0)
        _, pc = pressure.compatible_preconditioners(sys0, st, m_s, 4.0 * cfg.H, coarse_across=m_q)
        _, jac = pressure.compatible_preconditioners(sys0, st, 0)
        _, ax = pressure.compatible_preconditioners(sys0, st[:, 0], m_s, 4.0 * cfg.H)
        runs = [pressure.solve(sys0, b, jnp.zeros(n), 1e-10, 3000, precond=p_) for p_ in (pc, jac, ax)]
        r = jnp.where(sys0.unknown[None, :], jax.random.normal(jax.random.PRNGKey(4), (8, n)), 0.0)
        return A, Ac, sys0.unknown, hz, Ec, E, runs, r, jax.vmap(pc)(r)

    A, Ac, rows, hz, Ec, E, runs, r, Mr = jax.tree_util.tree_map(np.asarray, parts(jnp.asarray(x), jnp.asarray(act)))
    Z = np.zeros((n, m_s * m_q))
    for c in range(4):
        np.add.at(Z, (np.arange(n), hz.nodes[:, c]), hz.z[:, c])
    np.testing.assert_allclose(Z[rows].sum(axis=1), 1.0, rtol=1e-12)
    assert np.all(Z[~rows] == 0)
    assert len(np.unique(hz.base[rows, 1])) == m_q - 1 and len(np.unique(hz.base[rows, 0])) >= 4
    Ac_u, A_u = Ac.copy(), A.copy()
    Ac_u[~rows], A_u[~rows] = 0.0, 0.0  # identity rows are not in the Poisson block (Z is zero there)
    Ec_ref = Z.T @ Ac_u @ Z
    np.testing.assert_allclose(Ec, Ec_ref, atol=1e-12 * np.abs(Ec_ref).max())
    E_ref = Z.T @ A_u @ Z
    np.testing.assert_allclose(E, E_ref, atol=1e-12 * np.abs(E_ref).max())
    assert np.all(np.sum(r * Mr, axis=1) > 0)
    sym = r @ Mr.T  # (r_a . M r_b): symmetric for a symmetric preconditioner
    np.testing.assert_allclose(sym, sym.T, rtol=0, atol=1e-12 * np.abs(sym).max())
    (p_pl, it_pl, res_pl), (p_j, it_j, res_j), (_, it_ax, _) = runs
    print("CG iterations, plane coarse space / axial / Jacobi:", it_pl, it_ax, it_j)
    assert res_pl < 1e-9 and res_j < 1e-9
    np.testing.assert_allclose(p_pl, p_j, atol=1e-7 * np.abs(p_j).max())
    # at D/d = 8 hats across add little to the axial ones (33 against 32 iterations here);
    # tests/test_pressure.py measures the plane space where the axial one falls short
    assert it_pl < 0.7 * it_j and it_pl <= it_ax + 2, (it_pl, it_ax, it_j)


def test_cut_faces_take_the_consistent_gradient(ragged):
    """The hybrid model's cut faces (unknown columns with Eq. (A6) rows) take the corrected
    gradient of the increment: on a one-sided support the sum-form -D^T is not consistent, and
    with a cut face's increment far from zero it drove a growing velocity (the D/d = 14 Sec. 4
    slug stopped at t = 25 ms). Here the free-surface particles of the ragged tail stand in for a
    cut face: an axial linear field's gradient is exact on them with the cut, and not without."""
    cfg, prm, x, act = ragged
    n = x.shape[0]

    @jax.jit
    def grads(x, act, q):
        _, pd, surface = _operators(cfg, prm, x, act)
        coef = operators.laplacian_coefficients(pd.pairs, cfg.V, cfg.h)
        B, BM, Bsum = pd.weights
        rows = act & ~surface
        with_cut, _ = pressure.compatible_operator(B, BM, Bsum, coef, pd.nb_src, jnp.zeros_like(coef), rows,
                                                   jnp.zeros(n), cfg.pressure.stabilization, unknown_cols=surface)
        no_cut, _ = pressure.compatible_operator(B, BM, Bsum, coef, pd.nb_src, jnp.zeros_like(coef), act,
                                                 jnp.zeros(n), cfg.pressure.stabilization)
        smin = operators.regularized_inverse(pd.G)[1]
        return pressure.increment_gradient(with_cut, q), pressure.increment_gradient(no_cut, q), with_cut.cut, smin

    slope = 1.0e4  # Pa/m along the axis (the wall images keep an axial field linear)
    q = jnp.where(jnp.asarray(act), slope * jnp.asarray(x[:, 0]), 0.0)
    g_cut, g_plain, cut, smin = (np.asarray(a) for a in grads(jnp.asarray(x), jnp.asarray(act), q))
    # exact where Gamma is inverted exactly (sigma_min >= 0.25; thinner supports are
    # regularised, operators.regularized_inverse): 10 of the 26 surface particles
    exact = cut & (smin >= 0.25)
    assert exact.sum() >= 8, exact.sum()
    np.testing.assert_allclose(g_cut[exact], np.tile([slope, 0.0], (int(exact.sum()), 1)), atol=1e-8 * slope)
    # the sum form on the same one-sided supports is off by more than a percent
    assert np.max(np.abs(g_plain[exact, 0] - slope)) > 1e-2 * slope
    # off the cut both are the same operator
    np.testing.assert_allclose(g_cut[~cut & act], g_plain[~cut & act], atol=1e-12 * slope)


def test_projection_cannot_amplify_on_the_ragged_tail(ragged):
    """Largest eigenvalue <= 1 + 1e-10 where the paper's scheme has 1.16 (tests/test_stability.py
    checks that on this state); the map is symmetric. (With eps = 0 it is an orthogonal
    projection, eigenvalues 0 and 1: benchmarks/results/projection_spectrum_compatible.md.)"""
    cfg, prm, x, act = ragged
    Pi, _ = stability.projection_matrix(cfg, prm, x, act)
    np.testing.assert_allclose(Pi, Pi.T, atol=1e-10)
    ev = np.linalg.eigvalsh(0.5 * (Pi + Pi.T))
    assert ev.max() <= 1 + 1e-10, ev.max()
    # the stabilisation leaves no eigenvalue at 0 (measured smallest 5.8e-3) and the
    # divergence-free fields at 1
    assert 1e-3 < ev.min() < 1e-2, ev.min()
    assert ev.max() > 1 - 1e-10


@pytest.mark.xdist_group("hydrostatic")  # tests/test_hydrostatic.py's tank: its compiled step
def test_hydrostatic_tank_is_held_to_round_off():
    """The lift holds the hydrostatic field exactly: measured 3.2e-9 rho g H and 4.0e-11 m/s over
    500 steps (the paper's scheme: 5.0e-6 and 2.3e-6, tests/test_hydrostatic.py)."""
    sc = jslug.scenes.hydrostatic_tank(width=0.05, depth=0.05, d=0.005)
    sc = sc.replace(solver=dataclasses.replace(sc.solver, scheme="compatible", projection_guard=False))
    r = jslug.simulate(sc, t_end=0.1)
    assert r.status == "completed", r.fault
    x0 = r.snapshots["x"][0]
    y_top = x0[:, 1].max()
    H = y_top - x0[:, 1].min()
    err = max(np.max(np.abs(r.snapshots["p"][k] - 1000 * 9.81 * (y_top - r.snapshots["x"][k][:, 1])))
              for k in range(1, len(r.times)))
    assert err < 1e-8 * 1000 * 9.81 * H
    assert np.max(np.linalg.norm(r.snapshots["v"], axis=-1)) < 1e-9
    # measured 0.34 CG iterations a step over its four solves (most start converged)
    assert np.mean(r.steps["cg_iters"]) < 3


# ---------------------------------------------------------------- inviscid driven slug, two CFL numbers

L0_SLUG, D_SLUG, P_SLUG, F_SLUG, DD = 0.05, 0.01, 1e4, 0.02, 12.0


def _slug(cfl):
    d = D_SLUG / DD
    h = 1.5 * d
    U = math.sqrt(2 * P_SLUG / 1000.0)
    # outputs every 0.0025 s at CFL 0.4 and every 0.00125 s at CFL 0.2: the same number of steps
    # a chunk, so the two runs share one compiled chunk
    dt_out = 0.0025 * cfl / 0.4
    dt = dt_out / math.ceil(dt_out / (cfl * h / U))
    return jslug.scenes.horizontal_slug(
        "coarse", L0=L0_SLUG, D=D_SLUG, d=d, P=P_SLUG, f=F_SLUG, dt=dt, t_end=0.03, output_interval=dt_out, nu=0.0,
        effects=("gravity", "free_surface", "drive", "friction", "shifting"),
        solver=jslug.Solver(scheme="compatible", projection_guard=False, cfl_max=1.5))


def test_inviscid_slug_at_two_cfl_numbers():
    slug_pair = {cfl: jslug.simulate(_slug(cfl), throw=False) for cfl in (0.4, 0.2)}
    _follows_b1(slug_pair)
    _conserves_particles_volume_and_energy(slug_pair)


def _follows_b1(slug_pair):
    """No viscosity, no projection guard: both runs complete (the CFL numbers are nominal, at
    sqrt(2 P / rho); the slug outruns that speed, hence cfl_max = 1.5) and its mean velocity stays
    within 2 % of (B1) through 1.8 slug lengths of travel."""
    u = {}
    for cfl, r in slug_pair.items():
        assert r.status == "completed", (cfl, r.fault)
        dg = r.diagnostics
        t = np.asarray(dg["time"])
        ub1 = np.asarray(tanh_velocity(t, P=P_SLUG, L0=L0_SLUG, f=F_SLUG, D=D_SLUG, rho=1000.0))
        um = np.asarray(dg["mean_axial_velocity"])
        travel = np.asarray(dg["front_position"]) - dg["front_position"][0]
        assert travel[-1] > 1.5 * L0_SLUG
        err = np.max(np.abs(um[t >= 0.005] / ub1[t >= 0.005] - 1))
        # measured 0.53 % (CFL 0.4) and 0.57 % (CFL 0.2); the bound 2 %
        assert err < 0.02, (cfl, err)
        # no particle faster than 3 times the 1D slug speed (measured 1.11 times at both)
        vmax = np.max(r.steps["cfl"] / r.steps["dt"]) * r.scene.h
        assert vmax < 3 * np.max(ub1), (cfl, vmax / np.max(ub1))
        u[cfl] = um
    # the two time steps agree (at the common outputs): measured RMS difference 4.6e-4 of the
    # largest velocity
    u02 = u[0.2][::2]
    assert len(u02) == len(u[0.4])
    assert np.sqrt(np.mean((u[0.4] - u02) ** 2)) < 1.5e-3 * np.max(np.abs(u02))


def _conserves_particles_volume_and_energy(slug_pair):
    for cfl, r in slug_pair.items():
        act = r.snapshots["active"]
        assert all(int(a.sum()) == int(act[0].sum()) for a in act)
        # no density relaxation here, so the kernel-sum volume is not driven by the solver (the
        # raster liquid_area of tests/test_hard_cases.py counts the one-particle film the slug
        # leaves along the wall as wider than it is: +5.7 %). The kernel sum reads a free surface
        # as less dense, so the volume rises while the tail face slumps and lengthens: measured
        # +1.1 % (CFL 0.4) and +1.2 % (CFL 0.2) at t = 10 ms, 0.4 % and 0.1 % at the end; asserted 2 %
        assert r.scene.solver.density_relaxation == 0.0
        vol = np.asarray(r.diagnostics["fluid_volume"])
        assert np.max(np.abs(vol / vol[0] - 1)) < 0.02, (cfl, vol / vol[0] - 1)
        # kinetic energy below the drive's work: the gas behind the slug expands by the volume the
        # front face sweeps (the liquid, film included, keeps its volume), so the work is
        # P D (front travel); friction only takes energy out. From a travel of 2 d on (at the
        # first output, 0.7 d, the front particle's position is no measure of the face's travel);
        # measured ratio KE / work at most 0.965 (CFL 0.4) and 0.961 (CFL 0.2)
        dg = r.diagnostics
        travel = np.asarray(dg["front_position"]) - dg["front_position"][0]
        work = P_SLUG * D_SLUG * travel
        ke = np.asarray(dg["kinetic_energy"])
        far = travel > 2 * r.scene.d
        assert far.sum() >= len(far) - 4
        assert np.all(ke[far] <= work[far]), (cfl, (ke[far] / work[far]).max())


# ---------------------------------------------------------------- dam break

def test_dam_break_to_T2_keeps_particles_volume_and_energy():
    a, aod = 0.1, 16
    sc = jslug.scenes.dam_break(a=a, a_over_d=aod, T_end=2.0, T_out=0.5)
    assert sc.solver.scheme == "compatible" and "viscosity" not in sc.effects
    r = jslug.simulate(sc, throw=False)
    assert r.status == "completed", r.fault
    g = 9.81
    m = sc.rho * sc.particle_volume
    T = np.asarray(r.times) * math.sqrt(2 * g / a)
    np.testing.assert_allclose(T[-1], 2.0, rtol=1e-9)
    xs, vs = r.snapshots["x"], r.snapshots["v"]
    assert all(len(x) == aod * 2 * aod for x in xs)
    pe0 = m * g * np.sum(xs[0][:, 1])
    # the kernel-sum volume (no density relaxation drives it here): measured -2.2 % at T = 2. The
    # particles cluster in the surge (mean nearest-neighbour distance 0.79 d at T = 2, the paper's
    # scheme alike), so a raster area of discs around the particles loses 17 % and is no measure.
    vol = np.asarray(r.diagnostics["fluid_volume"])
    assert np.max(np.abs(vol / vol[0] - 1)) < 0.03, vol / vol[0] - 1
    for x, v, Tk in zip(xs[1:], vs[1:], T[1:]):
        # no particle faster than 3 sqrt(2 g 2a) (measured at most 0.94 times it)
        assert np.max(np.linalg.norm(v, axis=1)) < 3 * math.sqrt(2 * g * 2 * a)
        # kinetic energy against the potential energy released: the discrete scheme makes
        # 2.1 % too much at a/d = 20 and 1.1 % at a/d = 40 (first order in d; the paper's
        # scheme 3-4 % at a/d = 20); measured 2.6 % at a/d = 16, asserted 3 %
        ke = 0.5 * m * np.sum(v * v)
        released = pe0 - m * g * np.sum(x[:, 1])
        assert ke <= 1.03 * released, (Tk, ke / released)
    # the surge front at T = 2: measured 2.55 a here (2.58 a at a/d = 20, 2.63 a at a/d = 40)
    front = xs[-1][:, 0].max() / a
    assert 2.45 < front < 2.65, front


def test_scheme_and_stabilization_are_validated():
    with pytest.raises(jslug.SceneError, match="solver.scheme"):
        jslug.scenes.hydrostatic_tank(solver=jslug.Solver(scheme="exact")).validate()
    for eps in (-1.0, 0.0):
        with pytest.raises(jslug.SceneError, match="solver.stabilization"):
            jslug.scenes.hydrostatic_tank(solver=jslug.Solver(scheme="compatible", stabilization=eps)).validate()
    with pytest.raises(ValueError, match="a_over_d"):
        jslug.scenes.dam_break(a_over_d=2.5)
