"""Pressure Poisson equation (jslug.pressure) inside one step of a small hydrostatic tank."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jslug
from jslug import boundaries, free_surface, neighbors, operators, pressure
from jslug import step as step_mod

# the module's tests share module-scoped runs (fixtures) and compiled steps: one worker runs
# them all, so a fixture is not computed twice in two workers
pytestmark = pytest.mark.xdist_group("pressure")

# the plain scheme (one PPE solve per step), so that the system rebuilt below is the step's own
# the paper's scheme: these tests rebuild its PPE (Eq. 5) and divergence independently
# (the compatible scheme's are tested in test_compatible.py)
PLAIN = jslug.Solver(scheme="paper", pressure_corrections=0, density_relaxation=0.0)


@pytest.fixture(scope="module")
def tank():
    scene = jslug.scenes.hydrostatic_tank(width=0.05, depth=0.05, d=0.005, solver=PLAIN)
    cfg, prm, x, v, act = scene.build()
    init, step = step_mod.make_step(cfg)
    init, step = jax.jit(init), jax.jit(step)
    s0 = init(x, v, act, prm)
    s1, info = step(s0, prm)
    return dict(scene=scene, cfg=cfg, prm=prm, x=x, v=v, act=act, init=init, step=step, s0=s0, s1=s1,
                info=info)


def _system(cfg, prm, state, v):
    return _system_jit(cfg, prm, state, v)


def _system_impl(cfg, prm, state, v):
    """The PPE of one step at ``state`` with velocity ``v``, rebuilt from the public operators."""
    spec = cfg.neighbors
    n = spec.capacity
    x, act = state.x, state.active
    nl = state.nbr
    dt, g, rho = prm.dt, prm.g, prm.rho
    xg, _ = neighbors.ghost_positions(spec, nl, x)
    x_all = jnp.concatenate([x, xg])
    pairs = operators.pair_geometry(x, x_all, nl.idx, spec.n_all, cfg.H)
    G = operators.gamma_matrix(pairs, cfg.V)
    Ginv, _ = operators.regularized_inverse(G)
    surface, _, _ = free_surface.detect(pairs, G, Ginv, cfg.V, 0.5 * cfg.H)
    surface = surface & act
    v_star = jnp.where(act[:, None], v + g * dt, 0.0)
    _, vg = neighbors.ghost_positions(spec, nl, x, v_star - g * dt)
    vg = vg + g * dt
    div = operators.divergence(pairs, v_star, jnp.concatenate([v_star, vg]), Ginv, cfg.V)
    coef = operators.laplacian_coefficients(pairs, cfg.V, cfg.h)
    src_all = jnp.concatenate([jnp.arange(n, dtype=jnp.int32), nl.ghost_src, jnp.array([n], jnp.int32)])
    nb_src = src_all[nl.idx]
    off_g = boundaries.ghost_pressure_offset(xg, x[jnp.minimum(nl.ghost_src, n - 1)], rho, g)
    nb_off = operators.gather(jnp.concatenate([jnp.zeros(n, x.dtype), off_g]), nl.idx)
    unknown = act & ~surface
    p_known = jnp.zeros(n, x.dtype)  # no 'drive': the surface is at p = 0
    source = -(rho / dt) * div
    sys_, rhs = pressure.assemble(coef, nb_src, nb_off, unknown, p_known, source)
    return dict(sys=sys_, rhs=rhs, coef=coef, nb_src=nb_src, nb_off=nb_off, unknown=unknown,
                surface=surface, source=source, pairs=pairs, Ginv=Ginv, div=div, v_star=v_star)


_system_jit = jax.jit(_system_impl, static_argnums=0)


def test_one_step_ok(tank):
    s1, info, cfg = tank["s1"], tank["info"], tank["cfg"]
    assert int(s1.status) == 0, step_mod.describe_fault(s1.fault)
    assert int(s1.step) == 1
    assert 0 < int(info.cg_iters) < cfg.pressure.max_cg_iter
    assert float(info.cg_residual) <= float(tank["prm"].cg_tol)
    p = np.asarray(s1.p)
    assert np.all(np.isfinite(p)) and p.max() > 0


def test_reported_residual_is_true_residual(tank):
    cfg, prm, s0, s1, info = tank["cfg"], tank["prm"], tank["s0"], tank["s1"], tank["info"]
    # the list was not rebuilt in the first step (nothing moved), so s0.nbr is the step's list
    assert not bool(info.rebuilt)
    S = _system(cfg, prm, s0, s0.v)
    assert np.array_equal(np.asarray(S["surface"]), np.asarray(s1.surface))
    p = s1.p
    res = S["rhs"] - pressure.matvec(S["sys"], p)
    true_rel = float(jnp.linalg.norm(res) / jnp.linalg.norm(S["rhs"]))
    reported = float(info.cg_residual)
    tol = float(prm.cg_tol)
    assert (abs(true_rel - reported) <= 1e-6 * max(true_rel, reported)) or (true_rel < tol and reported < tol)
    assert true_rel < tol

    # independently of assemble/matvec: sum_j c_ij (p_i - p_j) = source_i on the unknown rows,
    # with p_ghost = p_src + offset (self images included) and surface neighbours at p = 0
    n = cfg.neighbors.capacity
    c = np.asarray(S["coef"])
    src = np.asarray(S["nb_src"])
    off = np.asarray(S["nb_off"])
    unk = np.asarray(S["unknown"])
    pn = np.asarray(p)
    pj = np.where(src < n, np.concatenate([pn, [0.0]])[src] + off, 0.0)
    lhs = np.sum(c * (pn[:, None] - pj), axis=1)
    srcv = np.asarray(S["source"])
    scale = np.max(np.abs(np.sum(c * off, axis=1)))
    assert scale > 0
    np.testing.assert_allclose(lhs[unk], srcv[unk], rtol=0, atol=1e-6 * scale)
    # Dirichlet rows: the surface particles hold p = 0
    assert np.all(pn[~unk & np.asarray(s1.active)] == 0.0)


def test_solve_derivatives_forward_and_reverse_match_differences_from_a_warm_start(tank):
    """d p / d theta of the PPE solve, the operator and the source both depending on theta,
    with a warm start and a reference norm (as in a step): jax.jvp, jax.grad and a central
    difference agree. The tangent is 1e-4 of the solution's scale, as the derivative of a
    run in P is; the tangent and adjoint solves start from zero at their own tolerance."""
    cfg, prm, s0, s1 = tank["cfg"], tank["prm"], tank["s0"], tank["s1"]
    S = _system(cfg, prm, s0, s0.v)
    unknown = S["unknown"]
    w = jnp.linspace(0.5, 1.5, unknown.shape[0])
    w_pad = jnp.concatenate([w, jnp.zeros(1)])

    def outcome(th, tol):
        # pair coefficients scaled by 1 + 1e-4 theta (w_i + w_j) (kept symmetric), the source
        # by 1 + 2e-4 theta
        coef = S["coef"] * (1.0 + 1e-4 * th * (w[:, None] + w_pad[jnp.minimum(S["nb_src"], w.shape[0])]))
        sys_, rhs = pressure.assemble(coef, S["nb_src"], S["nb_off"], unknown, jnp.zeros_like(w),
                                      S["source"] * (1.0 + 2e-4 * th))
        guess = jax.lax.stop_gradient(s1.p * 0.999)
        p, _, res = pressure.solve(sys_, rhs, guess, tol, 4000, rhs_norm=10.0 * jnp.linalg.norm(rhs))
        return jnp.sum(w * p)

    th0 = 1.0
    fwd = float(jax.jit(lambda t: jax.jvp(lambda u: outcome(u, 1e-10), (t,), (1.0,))[1])(th0))
    rev = float(jax.jit(jax.grad(lambda t: outcome(t, 1e-10)))(th0))
    f_tight = jax.jit(lambda t: outcome(t, 1e-13))
    central = lambda h: (float(f_tight(th0 + h)) - float(f_tight(th0 - h))) / (2 * h)
    # central differences converge to the derivatives as h^2 (measured 6.3e-8, 1.6e-8, 3.9e-9
    # off at h = 1, 0.5, 0.25): Richardson's extrapolation of h = 1 and 0.5 (measured: both
    # derivatives 1.8e-11 off it; asserted 6e-11)
    fd = (4.0 * central(0.5) - central(1.0)) / 3.0
    print("|fwd/fd - 1|", abs(fwd / fd - 1), "|rev/fd - 1|", abs(rev / fd - 1))
    assert abs(fwd / fd - 1) < 6e-11, (fwd, fd)
    assert abs(rev / fd - 1) < 6e-11, (rev, fd)


def test_coarse_preconditioner_same_pressure(tank):
    cfg, prm, s0, s1, info = tank["cfg"], tank["prm"], tank["s0"], tank["s1"], tank["info"]
    # the scene default 'auto', resolved at build from the tank's extent, used by the fixture's step
    assert cfg.pressure.coarse_nodes == tank["scene"].coarse_node_count() >= 16
    c0 = cfg.replace(coarse_nodes=0)
    _, step0 = step_mod.make_step(c0)
    s0 = s0._replace(coarse=None)   # Jacobi alone (the paper's scheme): nothing to keep between steps
    out0, info0 = jax.jit(step0)(s0, prm)
    assert int(out0.status) == 0
    assert int(info0.cg_iters) < c0.pressure.max_cg_iter and int(info.cg_iters) < cfg.pressure.max_cg_iter
    p0, p64 = np.asarray(out0.p), np.asarray(s1.p)
    scale = np.max(np.abs(p0))
    assert scale > 0
    assert np.max(np.abs(p0 - p64)) <= 1e-6 * scale


@pytest.fixture(scope="module")
def short_slug():
    """A slug with fewer axial particle positions (38) than the 64 coarse nodes the tests below give it."""
    scene = jslug.scenes.horizontal_slug("coarse", L0=0.03, P=2e4, f=0.02, dt=5e-5, t_end=0.001,
                                         output_interval=0.001)
    cfg, prm, x, v, act = scene.build()
    init, _ = step_mod.make_step(cfg)
    s0 = jax.jit(init)(x, v, act, prm)
    return cfg, prm, s0


@pytest.mark.parametrize("which", ["tank", "short_slug"])
def test_coarse_preconditioner_spd_with_more_nodes_than_particle_columns(which, tank, short_slug):
    """More coarse nodes than distinct axial positions must not break the preconditioner."""
    if which == "tank":
        cfg, prm, s0 = tank["cfg"], tank["prm"], tank["s0"]
    else:
        cfg, prm, s0 = short_slug
    S = _system(cfg, prm, s0, s0.v)
    s = cfg.conduit.axial(s0.x)
    unk = np.asarray(S["sys"].unknown)
    assert len(np.unique(np.round(np.asarray(s)[unk], 9))) < 64
    M = jax.jit(lambda sy, s_, r: jax.vmap(pressure.make_preconditioner(sy, s_, 64))(r))
    rng = np.random.default_rng(1)
    r = jnp.asarray(rng.normal(size=(8, s.shape[0])))
    Mr = np.asarray(M(S["sys"], s, r))
    assert np.all(np.isfinite(Mr))
    assert np.all(np.sum(np.asarray(r) * Mr, axis=1) > 0)
    rhs = S["rhs"] + jnp.where(S["sys"].unknown, 1e3, 0.0)  # make sure the system is not trivial
    solve = jax.jit(lambda sy, b, s_, m: pressure.solve(sy, b, jnp.zeros_like(b), 1e-10, 500, s=s_,
                                                        coarse_nodes=m)[:2], static_argnums=3)
    p64, it64 = solve(S["sys"], rhs, s, 64)
    p0, it0 = solve(S["sys"], rhs, s, 0)
    assert np.all(np.isfinite(np.asarray(p64)))
    assert int(it64) < 500 and int(it0) < 500
    np.testing.assert_allclose(np.asarray(p64), np.asarray(p0), rtol=0,
                               atol=1e-7 * float(jnp.max(jnp.abs(p0))))


def test_coarse_matrix_is_the_galerkin_product(short_slug):
    """coarse_space's matrix (reduced per row, then scattered) equals Z^T A Z built densely."""
    cfg, prm, s0 = short_slug
    S = _system(cfg, prm, s0, s0.v)
    sys_ = S["sys"]
    s = cfg.conduit.axial(s0.x)
    m = 8
    # min_width 0: the width is then set by the widest coupling, two nodes per coupling at most
    a, w, z0, Einv = jax.jit(lambda sy, s_: pressure.coarse_space(sy, s_, m, 0.0))(sys_, s)
    n = s.shape[0]
    a, w, z0 = np.asarray(a), np.asarray(w), np.asarray(z0)
    Z = np.zeros((n, m))
    Z[np.arange(n), a] += z0
    Z[np.arange(n), a + 1] += w
    assert len(np.unique(a[np.asarray(sys_.unknown)])) >= 3  # couplings span several nodes
    A = jax.jit(jax.vmap(lambda col: pressure.matvec(sys_, col), in_axes=1, out_axes=1))
    unk = np.asarray(sys_.unknown)
    AZ = np.array(A(jnp.asarray(Z)))
    AZ[~unk] = 0.0  # identity rows do not belong to the Poisson block (Z is zero there)
    E = Z.T @ AZ
    # coarse_space returns the inverse of the symmetrised E with a 1e-12 relative diagonal
    # shift: measured |Einv E - I| 4.9e-12, asserted 1.5e-11
    np.testing.assert_allclose(np.asarray(Einv) @ E, np.eye(m), rtol=0, atol=1.5e-11)


def test_plane_coarse_space_keeps_cg_short_on_a_square_tank():
    """Axial hats cannot carry a tank's pressure, which varies with depth: on a 40 x 40 tank
    the bilinear coarse space (the scene's 'auto' grid) needs under half the CG iterations of
    the axial one with the same axial nodes, and both reach Jacobi's solution."""
    scene = jslug.scenes.hydrostatic_tank(width=0.05, depth=0.05, d=0.05 / 40, solver=PLAIN)
    cfg, prm, x, v, act = scene.build()
    m_s, m_q = scene.coarse_grid()
    assert (cfg.pressure.coarse_nodes, cfg.pressure.coarse_across) == (m_s, m_q) and m_q >= 3
    init, _ = step_mod.make_step(cfg)
    s0 = jax.jit(init)(x, v, act, prm)
    S = _system(cfg, prm, s0, s0.v)
    st = jnp.stack([cfg.conduit.axial(s0.x), cfg.conduit.across(s0.x)], axis=1)
    rhs = S["rhs"] + jnp.where(S["sys"].unknown, 1e3, 0.0)

    @jax.jit
    def runs(sys_, b, st):
        pcs = [pressure.preconditioner(sys_, st, m_s, 4.0 * cfg.H, coarse_across=m_q),
               pressure.preconditioner(sys_, st[:, 0], m_s, 4.0 * cfg.H), pressure.preconditioner(sys_)]
        return [pressure.solve(sys_, b, jnp.zeros_like(b), 1e-10, 3000, precond=pc) for pc in pcs]

    (p_pl, it_pl, _), (p_ax, it_ax, _), (p_j, it_j, res_j) = jax.tree_util.tree_map(np.asarray, runs(S["sys"], rhs, st))
    print("CG iterations, plane / axial / Jacobi:", it_pl, it_ax, it_j)
    assert res_j < 1e-9
    for p_ in (p_pl, p_ax):
        np.testing.assert_allclose(p_, p_j, rtol=0, atol=1e-7 * np.max(np.abs(p_j)))
    assert it_pl < 0.5 * it_ax, (it_pl, it_ax, it_j)


def _divergent_field(x, W, depth, rng, K=2, M=1, amp=0.05):
    """A smooth random field with v.n = 0 on the walls (x = 0, x = W, y = 0) and nonzero divergence."""
    X, Y = x[:, 0] / W, x[:, 1] / depth
    vx = np.zeros(len(x))
    vy = np.zeros(len(x))
    for k in range(1, K + 1):
        for m in range(M):
            a, b = rng.normal(size=2)
            vx += a * np.sin(k * np.pi * X) * np.cos(m * np.pi * Y)
            vy += b * np.cos((k - 1) * np.pi * X) * np.sin((m + 0.5) * np.pi * Y)
    v = np.stack([vx, vy], axis=1)
    return amp * v / np.max(np.abs(v))


PROJ_D = 0.0025
PROJ_W = 0.05


@pytest.fixture(scope="module")
def proj_tank():
    """A 20 x 20 tank without gravity (so v* = v): the step is a pure projection."""
    scene = jslug.scenes.hydrostatic_tank(width=PROJ_W, depth=PROJ_W, d=PROJ_D, g=0.0,
                                          solver=jslug.Solver(scheme="paper"))
    return scene.build()


_COMPILED = {}


def _project(cfg, prm, x, v, act):
    if cfg not in _COMPILED:
        init, step = step_mod.make_step(cfg)
        _COMPILED[cfg] = (jax.jit(init), jax.jit(step))
    init, step = _COMPILED[cfg]
    s0 = init(x, v, act, prm)
    s1, info = step(s0, prm)
    assert int(s1.status) == 0, step_mod.describe_fault(s1.fault)
    S = _system(cfg, prm, s0, v)

    def div(vel):
        _, vg = neighbors.ghost_positions(cfg.neighbors, s0.nbr, s0.x, vel)
        return np.asarray(operators.divergence(S["pairs"], vel, jnp.concatenate([vel, vg]), S["Ginv"], cfg.V))

    # the step's divergence of v* is the input's
    np.testing.assert_allclose(np.asarray(S["div"]), div(v), rtol=1e-12, atol=1e-9)
    return np.asarray(S["unknown"]), np.abs(div(v)), np.abs(div(s1.v))


@pytest.mark.parametrize("volume", [
    "lattice",
    # the scene's own particle volume: hydrostatic_tank fills a square lattice and passes
    # particle_volume = d^2, its area, so this case gives the lattice case's numbers. With the
    # hexagonal-lattice area sqrt(3)/2 d^2 of Scene.volume_per_particle (the preset's volume
    # before that fix) the PPE Laplacian is 13 % too weak and the projection overshoots:
    # max residual divergence below the surface rows 0.17 of the input (measured), not 0.022.
    "scene",
])
def test_projection_removes_divergence(proj_tank, volume):
    cfg, prm, x, v, act = proj_tank
    if volume == "lattice":
        cfg = cfg.replace(V=PROJ_D**2)
    xn = np.asarray(x)
    rng = np.random.default_rng(7)
    worst_deep, worst_rms = 0.0, 0.0
    for _ in range(3):
        vin = jnp.asarray(_divergent_field(xn, PROJ_W, PROJ_W, rng))
        interior, d_in, d_out = _project(cfg, prm, x, vin, act)
        assert interior.sum() > 300
        ref = np.max(d_in[interior])
        assert ref > 0.5  # 1/s: the input really is divergent
        # the rows next to the Dirichlet (surface) row see a one-sided Laplacian; measure
        # the maximum below them (3.5 d under the top particle row: 16 of 20 rows)
        deep = interior & (xn[:, 1] < xn[:, 1].max() - 3.5 * PROJ_D)
        assert deep.sum() >= 300
        worst_deep = max(worst_deep, np.max(d_out[deep]) / ref)
        worst_rms = max(worst_rms, np.sqrt(np.mean(d_out[interior] ** 2) / np.mean(d_in[interior] ** 2)))
    # below the surface rows: measured 0.022 (a factor 45) in both cases; asserted 0.067
    assert worst_deep < 0.067, f"max |div v| below the surface rows only dropped by {1 / worst_deep:.1f}x"
    # everywhere in the interior, surface rows included: measured rms ratio 0.059 (a factor 17);
    # asserted 0.18
    assert worst_rms < 0.18, worst_rms


def test_tank_particle_volume_is_lattice_area(tank):
    """The particle volume V = m / rho is the area per particle of the lattice filled.

    hydrostatic_tank fills a square lattice (area d^2 per particle) and passes
    particle_volume = d^2, so the step's V is d^2: Gamma is the identity and the Shepard
    sum 1 in the bulk. With Scene.volume_per_particle's hexagonal sqrt(3)/2 d^2 (the
    preset's volume before that fix) both were 0.86 there.
    """
    cfg, prm, s0 = tank["cfg"], tank["prm"], tank["s0"]
    d = tank["scene"].d
    xn = np.asarray(s0.x)
    S = _system(cfg, prm, s0, s0.v)
    G = np.asarray(operators.gamma_matrix(S["pairs"], cfg.V))
    shepard = np.asarray(operators.kernel_sum(S["pairs"], cfg.V, cfg.H))
    # bulk and wall rows: everything farther than H below the free surface
    deep = xn[:, 1] < xn[:, 1].max() - cfg.H
    assert deep.sum() > 20
    # on the square lattice with mirror walls every deep particle sees the same full stencil
    assert np.ptp(G[deep][:, 0, 0]) < 1e-9
    # measured max |G - I| 6.8e-3 and |Shepard sum - 1| 6.2e-3 (70 particles); asserted 0.02
    np.testing.assert_allclose(G[deep], np.broadcast_to(np.eye(2), G[deep].shape), atol=0.02)
    np.testing.assert_allclose(shepard[deep], 1.0, atol=0.02)
    assert cfg.V == pytest.approx(d * d, rel=1e-12)


def test_step_calls_no_lapack_kernel_and_the_coarse_inverse_is_exact(short_slug):
    """The coarse matrices are inverted by plain jnp operations (the sweep operator,
    jslug.pressure._sweep_inverse, by halves above 64 rows), not by jaxlib's LAPACK kernels: vmapped, those split their
    batch over XLA's intra-op thread pool and wait for it, and the compatible step's two
    factorisations running at once held both threads of a 2-core machine waiting for each
    other (the test suite hung in CI). The batched step, as a sweep runs it, must carry no
    LAPACK call; the inverse agrees with numpy's to round-off and is exactly symmetric, and a
    pivot that round-off left negative is raised to the floor."""
    cfg, prm, s0 = short_slug
    _, step = step_mod.make_step(cfg)
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), (s0, prm))
    text = jax.jit(jax.vmap(lambda s, p: step(s, p)[0])).lower(*batch).as_text()
    assert "lapack" not in text.lower(), [ln.strip()[:120] for ln in text.splitlines() if "lapack" in ln.lower()][:3]
    # with 128 nodes the two preconditioners invert by halves (batched matrix products): the
    # vmapped step runs to the end (it hung with LAPACK) and completes for both members
    init128, step128 = step_mod.make_step(cfg.replace(coarse_nodes=128))
    s128 = s0._replace(coarse=jax.jit(init128)(s0.x, s0.v, s0.active, prm).coarse)   # its own cache's shapes
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), (s128, prm))
    out = jax.jit(jax.vmap(lambda s, p: step128(s, p)[0]))(*batch)
    assert np.all(np.asarray(out.status) == 0) and np.all(np.isfinite(np.asarray(out.x)))
    rng = np.random.default_rng(3)
    B = rng.normal(size=(64, 64))
    E = B @ B.T + 1e-3 * np.eye(64)  # condition number about 1e7
    Einv = np.asarray(pressure._coarse_inverse(jnp.asarray(E), jnp.float64))
    ref = np.linalg.inv(E + 1e-12 * np.max(np.diag(E)) * np.eye(64))
    # measured 9.5e-14 of the largest entry, and |Einv E - I| 3.9e-10 (the condition number
    # times the round-off); asserted about 3 times those
    np.testing.assert_allclose(Einv, ref, rtol=0, atol=3e-13 * np.abs(ref).max())
    np.testing.assert_array_equal(Einv, Einv.T)
    np.testing.assert_allclose(Einv @ E, np.eye(64), rtol=0, atol=1.2e-9)
    semi = np.diag([1.0, 1.0, -1e-15])  # indefinite by round-off
    Si = np.asarray(pressure._sweep_inverse(jnp.asarray(semi), 1e-12))
    assert np.all(np.isfinite(Si)) and Si[2, 2] == pytest.approx(1e12)


def test_coarse_inverse_by_halves_is_exact_symmetric_and_lapack_free():
    """Above SWEEP_MAX rows the coarse matrix is inverted by halves (Schur complements, matrix
    products; an odd size splits unevenly): the inverse agrees with numpy's to round-off, is
    exactly symmetric, and the vmapped program carries no LAPACK call."""
    m = 150  # 75 + 75, each 37 + 38: two levels of halves above the sweep
    assert m > 2 * pressure.SWEEP_MAX
    rng = np.random.default_rng(5)
    B = rng.normal(size=(m, m))
    E = B @ B.T + 1e-3 * np.eye(m)  # condition number 3.5e5
    Einv = np.asarray(pressure._coarse_inverse(jnp.asarray(E), jnp.float64))
    E_reg = E + 1e-12 * np.max(np.diag(E)) * np.eye(m)  # _coarse_inverse's regularisation
    ref = np.linalg.inv(E_reg)
    # measured 8.0e-12 of the largest entry and |Einv E - I| 4.5e-12 (the sweep over all 150
    # rows: 3.9e-13 and 5.3e-12; on other shifts of this matrix the two trade places); asserted 3x
    np.testing.assert_allclose(Einv, ref, rtol=0, atol=2.4e-11 * np.abs(ref).max())
    np.testing.assert_allclose(Einv @ E_reg, np.eye(m), rtol=0, atol=1.4e-11)
    np.testing.assert_array_equal(Einv, Einv.T)
    assert np.linalg.eigvalsh(Einv).min() > 0
    batch = jnp.stack([jnp.asarray(E), jnp.asarray(E) + jnp.eye(m)])
    text = jax.jit(jax.vmap(lambda e: pressure._coarse_inverse(e, jnp.float64))).lower(batch).as_text()
    assert "lapack" not in text.lower()


def test_bicgstab_restarts_after_a_lanczos_breakdown():
    # b = e1 and A12 A21 + A13 A31 = 0 make the second residual orthogonal to the shadow
    # residual r0: rho = (r0, r1) is exactly 0 and BiCGStab breaks down after one iteration
    # (the hybrid model's coupled PPE broke down this way in an inviscid holdup run)
    A = jnp.array([[2.0, 1.0, 1.0], [1.0, 3.0, 0.0], [-1.0, 0.0, 4.0]])
    b = jnp.array([1.0, 0.0, 0.0])
    op, ident = (lambda q: A @ q), (lambda r: r)
    x0, k0 = pressure.bicgstab(op, b, jnp.zeros(3), ident, 1e-12, 50, restarts=0)
    assert float(jnp.linalg.norm(b - A @ x0)) > 1e-2 and int(k0) == 2  # the breakdown, unrestarted
    x, k = pressure.bicgstab(op, b, jnp.zeros(3), ident, 1e-12, 50)
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(np.asarray(A), np.asarray(b)), rtol=0, atol=1e-12)
    assert int(k) <= 6
    # the restarts stay within max_iter: a cap of 3 iterations in all is not exceeded
    _, k3 = pressure.bicgstab(op, b, jnp.zeros(3), ident, 1e-30, 3)
    assert int(k3) == 3


def _rotation_dominated(n, seed, eps=1e-2):
    """A normal matrix with eigenvalues eps +- i w (w in [0.5, 2]) in a random basis: the field
    of values hugs the imaginary axis, where BiCGStab's omega step makes almost no progress."""
    rng = np.random.default_rng(seed)
    blocks = np.zeros((n, n))
    for i in range(0, n, 2):
        w = rng.uniform(0.5, 2.0)
        blocks[i:i + 2, i:i + 2] = [[eps, w], [-w, eps]]
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return jnp.asarray(q @ blocks @ q.T), jnp.asarray(rng.normal(size=n))


def test_gmres_converges_where_bicgstab_stagnates():
    # measured: BiCGStab (4 restarts) ends at a relative residual of 3e-6 after 482 of its
    # 1000 iterations; GMRES with a full basis reaches round-off in n = 40 iterations, as
    # its minimal-residual property says it must (at most n in exact arithmetic)
    A, b = _rotation_dominated(40, 0)
    op, ident = (lambda q: A @ q), (lambda r: r)
    res = lambda x: float(jnp.linalg.norm(b - A @ x) / jnp.linalg.norm(b))
    xb, _ = pressure.bicgstab(op, b, jnp.zeros(40), ident, 1e-10, 1000)
    assert res(xb) > 1e-8
    x, k = pressure.gmres(op, b, jnp.zeros(40), ident, 1e-10, 1000, restart=40)
    assert res(x) <= 1e-10 and int(k) <= 40
    # restarted (a basis of 10): it still converges, monotonically, within the cap
    xr, kr = pressure.gmres(op, b, jnp.zeros(40), ident, 1e-10, 4000, restart=10)
    assert res(xr) <= 1e-10 and 40 < int(kr) < 4000
    # the cap holds across restarts
    _, k7 = pressure.gmres(op, b, jnp.zeros(40), ident, 1e-30, 7, restart=3)
    assert int(k7) == 7


def test_gmres_right_preconditioning_lucky_breakdown_and_bad_restart():
    rng = np.random.default_rng(1)
    n = 30
    A = jnp.asarray(np.diag(np.linspace(1.0, 1e4, n)) + 0.3 * rng.normal(size=(n, n)))
    b = jnp.asarray(rng.normal(size=n))
    op = lambda q: A @ q
    jac = lambda r: r / jnp.diagonal(A)
    x, k = pressure.gmres(op, b, jnp.zeros(n), jac, 1e-11, 200, restart=32)
    # right preconditioning: the stopping test is on the residual of A x = b itself
    assert float(jnp.linalg.norm(b - A @ x) / jnp.linalg.norm(b)) <= 1e-11
    _, k_plain = pressure.gmres(op, b, jnp.zeros(n), lambda r: r, 1e-11, 200, restart=32)
    assert int(k) < int(k_plain)
    # b an eigenvector: the basis is exhausted after one vector (a lucky breakdown, no 0/0)
    D = jnp.diag(jnp.arange(1.0, n + 1.0))
    e = jnp.zeros(n).at[3].set(2.0)
    xe, ke = pressure.gmres(lambda q: D @ q, e, jnp.zeros(n), lambda r: r, 1e-12, 50)
    assert int(ke) == 1 and np.allclose(np.asarray(xe), np.asarray(e) / 4.0, rtol=0, atol=1e-14)
    # an exact initial guess: no iteration
    _, k0 = pressure.gmres(op, b, jnp.linalg.solve(A, b), jac, 1e-8, 50)
    assert int(k0) == 0
    with pytest.raises(ValueError, match="restart = 0"):
        pressure.gmres(op, b, jnp.zeros(n), jac, 1e-8, 50, restart=0)
    with pytest.raises(ValueError, match="method = 'cg'"):
        pressure.solve_coupled(None, None, b, b, 1e-8, 50, method="cg")


def test_hat_range_leaves_out_a_trailing_film_and_nothing_else():
    """The axial coarse nodes span the unknown rows less a thousandth at each end: interior
    particles of a film trailing metres behind the slug do not stretch the nodes over it."""
    from jslug.pressure import HAT_RANGE_BINS, HAT_TRIM, hat_range

    rng = np.random.default_rng(3)
    slug = rng.uniform(13.5, 16.3, 8000)
    film = rng.uniform(8.3, 13.4, 7)          # fewer than a thousandth of the rows
    far = np.array([30.0, -5.0])              # not unknown rows: ignored
    c = jnp.asarray(np.concatenate([slug, film, far]))
    unknown = jnp.asarray(np.r_[np.ones(8007, bool), False, False])
    lo, hi = hat_range(c, unknown, HAT_TRIM)
    span = 16.3 - 8.3
    assert float(slug.min()) - span / HAT_RANGE_BINS <= float(lo) <= float(slug.min()) + 1e-12
    assert float(hi) == pytest.approx(float(slug.max()), abs=span / HAT_RANGE_BINS)
    # without the trim, and below 1 / trim rows: the full range, exactly
    lo0, hi0 = hat_range(c, unknown, 0.0)
    assert float(lo0) == float(film.min()) and float(hi0) == float(slug.max())
    few = jnp.asarray(np.concatenate([slug[:900], film]))
    lo1, hi1 = hat_range(few, jnp.ones(907, bool), HAT_TRIM)
    assert float(lo1) == float(film.min()) and float(hi1) == float(slug[:900].max())
    # a film of more than a thousandth stays in the range (the trim is a share, not a gap rule)
    thick = jnp.asarray(np.concatenate([slug, rng.uniform(8.3, 13.4, 100)]))
    lo2, _ = hat_range(thick, jnp.ones(8100, bool), HAT_TRIM)
    assert float(lo2) < 13.4


@pytest.fixture(scope="module")
def dam_pair():
    """A small dam break (a / d = 12, adaptive dt), 48 steps from the same start with the
    preconditioner's coarse part built every step and every 4 steps (``coarse_refresh``)."""
    scene = jslug.scenes.dam_break(a=0.1, a_over_d=12, T_end=1.0, T_out=0.5)
    cfg, prm, x, v, act = scene.build()
    assert cfg.pressure.coarse_nodes > 1 and cfg.pressure.coarse_refresh == scene.solver.coarse_refresh
    out = {}
    for k in (1, 4):
        init, step = step_mod.make_step(cfg.replace(coarse_refresh=k))

        def run(x, v, act, prm, init=init, step=step):
            def one(st, _):
                st, info = step(st, prm)
                if st.coarse is None:
                    return st, (info, -1, 0.0)
                # a fingerprint of the kept coarse inverse: equal while reused, new at a build
                inv = st.coarse.part[0].inverses[0]
                return st, (info, st.coarse.age, jnp.sum(inv * jnp.arange(1.0, inv.size + 1).reshape(inv.shape)))
            return jax.lax.scan(one, init(x, v, act, prm), None, length=48)
        out[k] = jax.tree_util.tree_map(np.asarray, jax.jit(run)(x, v, act, prm))
    return cfg, out


def test_coarse_refresh_reuses_the_coarse_part_and_reaches_the_same_flow(dam_pair):
    """With ``coarse_refresh = 4`` the coarse part is built on the first step and then every
    4th step (its age runs 0, 1, 2, 3 between builds, across neighbour rebuilds, which do not
    move particles between slots), and the flow is the one built every step to the solver's
    tolerance: the stale coarse part only steers CG, which stops at the same relative residual."""
    cfg, out = dam_pair
    (s1, (i1, age1, _)), (s4, (i4, age4, mark)) = out[1], out[4]
    assert int(s1.status) == 0 and int(s4.status) == 0
    assert np.all(age1 == -1)                                   # no cache: built every step
    np.testing.assert_array_equal(age4, np.arange(48) % 4)
    assert i4.rebuilt[age4 > 0].sum() >= 5                      # reused across neighbour rebuilds
    same = mark[1:] == mark[:-1]
    assert np.all(same[age4[1:] > 0]) and not np.any(same[age4[1:] == 0])   # kept, then built anew
    # CG stops at 1e-8 of the residual's reference: positions and pressures agree to the
    # solve's tolerance (measured 1.4e-10 d and 1.0e-9 of the largest pressure; asserted 3x)
    assert np.max(np.abs(s4.x - s1.x)) < 4.5e-10 * cfg.d, np.max(np.abs(s4.x - s1.x)) / cfg.d
    np.testing.assert_allclose(s4.p, s1.p, rtol=0, atol=3e-9 * np.max(np.abs(s1.p)))
    # a stale coarse part costs no more iterations (measured 4,550 against 4,555 over the 48
    # steps; asserted: at most 0.3 % more)
    assert i4.cg_iters.sum() <= 1.003 * i1.cg_iters.sum(), (i4.cg_iters.sum(), i1.cg_iters.sum())


@pytest.mark.parametrize("bad", [0, -1, 2.5, "8", True, 65])
def test_coarse_refresh_refuses_a_bad_value(bad):
    with pytest.raises(jslug.SceneError, match="coarse_refresh"):
        jslug.scenes.dam_break(a=0.1, a_over_d=12, solver=jslug.Solver(coarse_refresh=bad)).build()


def test_a_preconditioner_cache_of_another_scheme_is_refused(tank):
    """A state whose cache was made by the paper scheme's init (no increment parts) cannot be
    stepped by the compatible scheme: the error names the cache and the way out (traced only)."""
    cfg, prm, s0 = tank["cfg"], tank["prm"], tank["s0"]
    assert cfg.pressure.scheme == "paper" and s0.coarse is not None and s0.coarse.part[1] is None
    _, step_c = step_mod.make_step(cfg.replace(scheme="compatible"))
    with pytest.raises(ValueError, match="coarse_refresh = 1"):
        jax.eval_shape(step_c, s0, prm)
    assert cfg.pressure.coarse_nodes != 64
    _, step_64 = step_mod.make_step(cfg.replace(coarse_nodes=64))   # another coarse space: refused too
    with pytest.raises(ValueError, match="made for another scheme or coarse space"):
        jax.eval_shape(step_64, s0, prm)
