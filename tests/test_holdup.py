"""beta from SPH-like data: Eq. (13), the tail depth (Sec. 4.3), and fit_beta on synthetic (B2) data."""
import numpy as np
import pytest

from jslug import holdup, oned
from jslug.holdup import HoldupError

KW = dict(P=1e5, L0=1.0, D=0.01, f=0.02)
BETA = 0.0415


def _synthetic(rng, beta=BETA, noise=0.01, n=60, t_end=1.4, P=1e5):
    """A (B2) front history u(x) sampled in time (the ODE's x(t)), with relative noise.

    60 samples: the fits pad them to 64, the length of the SPH run's history, so all
    u(x) fits in this module share one compilation.
    """
    s = oned.integrate(**dict(KW, P=P), beta=beta, t_end=t_end, n_steps=20 * n)
    t, x, u = (np.asarray(a)[::20] for a in (s.t, s.x, s.u))
    return t, x, u * (1.0 + noise * rng.standard_normal(u.shape))


@pytest.mark.parametrize("beta0", [0.005, 0.02, 0.1, 0.2])
def test_fit_recovers_beta_from_noisy_b2_data(rng, beta0):
    t, x, u = _synthetic(rng)
    r = holdup.fit_beta(x, u, **KW, beta0=beta0)
    assert r.converged and r.free == ("beta",) and r.against == "x"
    assert abs(r.beta - BETA) < 5e-4
    # the fit leaves the noise: residual about the noise level, noise estimate about 1 % of u
    assert 0.8 < r.residual_rms / r.noise_rms < 1.25
    assert r.P == KW["P"] and r.f == KW["f"] and r.P_stderr == 0.0


def test_fit_against_time_through_the_ode(rng):
    t, x, u = _synthetic(rng)
    r = holdup.fit_beta(x, u, t=t, against="t", **KW, beta0=0.2)
    assert r.converged and r.against == "t"
    assert abs(r.beta - BETA) < 5e-4


@pytest.mark.parametrize("second", ["P", "f"])
def test_fit_two_free_parameters_recovers_both(rng, second):
    t, x, u = _synthetic(rng)
    truth = KW[second]
    nominal = dict(KW)
    nominal[second] = 1.3 * truth  # start 30 % off
    r = holdup.fit_beta(x, u, **nominal, free=("beta", second), beta0=0.1)
    assert r.converged and r.free == ("beta", second)
    assert abs(r.beta - BETA) < 1e-3
    got, err = getattr(r, second), getattr(r, second + "_stderr")
    assert abs(got / truth - 1.0) < 0.02
    assert 0 < err < 0.02 * truth
    assert abs(got - truth) < 4 * err  # the standard error is honest


def test_batch_fit_is_one_compilation_and_its_stderr_matches_the_scatter(rng, monkeypatch):
    B = 16
    rows = [_synthetic(rng) for _ in range(B)]
    X = np.stack([r[1] for r in rows])
    U = np.stack([r[2] for r in rows])
    before = holdup.compiled_fits()
    calls, fit_jit = [], holdup._fit_jit
    monkeypatch.setattr(holdup, "_fit_jit", lambda *a, **kw: calls.append((a, kw)) or fit_jit(*a, **kw))
    res = holdup.fit_beta_batch(X, U, **KW, beta0=np.linspace(0.005, 0.2, B))
    # the batched program calls no LAPACK kernel (the fit's solves and the standard errors'
    # inverse are unrolled Cholesky factorisations; batched LAPACK can deadlock on two cores)
    monkeypatch.undo()
    (a, kw), = calls
    assert kw["batched"] and "lapack" not in fit_jit.lower(*a, **kw).as_text().lower()
    assert holdup.compiled_fits() == before + 1
    res2 = holdup.fit_beta_batch(X[::-1].copy(), U[::-1].copy(), **KW, beta0=0.05)
    assert holdup.compiled_fits() == before + 1  # same shapes: no recompilation
    assert res.beta.shape == (B,) and np.all(res.converged)
    np.testing.assert_allclose(res2.beta[::-1], res.beta, rtol=1e-6)
    assert np.all(np.abs(res.beta - BETA) < 5e-4)
    # scatter over the noise draws against the curvature-based standard error
    ratio = np.std(res.beta, ddof=1) / np.mean(res.beta_stderr)
    # measured 1.54 with these draws (the old range 0.5 to 2 was about 3 sigma of a 16-draw
    # std, which scatters by 18 % from one set of draws to the next); the data are fixed by the
    # seed and the fit is deterministic, so asserted within 10 % of the measured value
    assert ratio == pytest.approx(1.54, rel=0.1), ratio
    # one row agrees with the single fit
    one = holdup.fit_beta(X[3], U[3], **KW, beta0=0.05)
    assert one.beta == pytest.approx(float(res.beta[3]), rel=1e-6)


def test_window_selects_the_travel_range(rng):
    t, x, u = _synthetic(rng)
    r = holdup.fit_beta(x, u, **KW, window=(2.0, 12.0))
    assert r.n_points == int(np.sum((x >= 2.0) & (x <= 12.0)))
    assert abs(r.beta - BETA) < 1e-3
    # the early phase alone hardly constrains beta: its standard error is much larger
    early = holdup.fit_beta(x, u, **KW, window=(0.0, 1.0))
    assert early.beta_stderr > 5 * r.beta_stderr


def test_beta_from_length_recovers_the_slope(rng):
    x = np.linspace(0.0, 20.0, 300)
    L = 0.9 - BETA / (1 - BETA) * x + 0.002 * rng.standard_normal(x.size)
    est = holdup.beta_from_length(x, L)
    assert abs(est.beta - BETA) < 3 * est.stderr + 1e-4
    assert est.stderr < 2e-4 and est.n_points == 300
    assert est.slope == pytest.approx(-BETA / (1 - BETA), rel=0.01)
    assert est.beta_series.shape == (299,) and est.x_mid.shape == (299,)
    # the finite-difference series scatters about beta (Fig. 6b is peaky too)
    assert abs(np.median(est.beta_series) - BETA) < 0.01
    w = holdup.beta_from_length(x, L, window=(5.0, 10.0))
    assert w.n_points == int(np.sum((x >= 5) & (x <= 10)))
    # exact data: exact beta, Eq. (13)
    exact = holdup.beta_from_length(x, 0.9 - 0.25 * x)
    assert exact.beta == pytest.approx(0.25 / 1.25, rel=1e-12)


def test_beta_from_tail_measures_a_layer_depth():
    # a film of depth H = 0.3 D on a square lattice behind x_t, then the slug body
    d, D = 0.001, 0.01
    xs = np.arange(0.0, 0.2, d) + d / 2
    film = np.array([(xx, yy) for xx in xs for yy in (np.arange(3) + 0.5) * d])
    body = np.array([(0.2 + xx, yy) for xx in np.arange(0.0, 0.1, d) + d / 2 for yy in (np.arange(10) + 0.5) * d])
    pos = np.concatenate([film, body])[None]
    x_t = np.array([0.2])
    est = holdup.beta_from_tail(pos, x_t, V=d * d, D=D)
    assert est.n_behind[0] == len(film)
    # the film spans [0, 0.2]; its first particle sits d/2 in: a bias of d/2 over the tail length
    assert est.beta[0] == pytest.approx(0.3 * 0.2 / (0.2 - d / 2), rel=1e-9)
    # no tail yet: NaN, not a number from nothing
    est = holdup.beta_from_tail(pos, np.array([np.nan]), V=d * d, D=D)
    assert np.isnan(est.beta[0])


def test_bad_input_gets_clear_errors(rng):
    t, x, u = _synthetic(rng, n=40)
    with pytest.raises(HoldupError, match="empty"):
        holdup.fit_beta(np.array([]), np.array([]), **KW)
    with pytest.raises(HoldupError, match="must not decrease"):
        holdup.fit_beta(x[::-1].copy(), u, **KW)
    bad = u.copy()
    bad[7] = np.nan
    with pytest.raises(HoldupError, match="NaN"):
        holdup.fit_beta(x, bad, **KW)
    with pytest.raises(HoldupError, match="must match"):
        holdup.fit_beta(x, u[:-1], **KW)
    with pytest.raises(HoldupError, match="window"):
        holdup.fit_beta(x, u, **KW, window=(5.0, 1.0))
    with pytest.raises(HoldupError, match="holds 0 samples"):
        holdup.fit_beta(x, u, **KW, window=(100.0, 200.0))
    with pytest.raises(HoldupError, match="free"):
        holdup.fit_beta(x, u, **KW, free=("P",))
    with pytest.raises(HoldupError, match="beta0"):
        holdup.fit_beta(x, u, **KW, beta0=1.5)
    with pytest.raises(HoldupError, match="P .driving pressure"):
        holdup.fit_beta(x, u, **dict(KW, P=-1.0))
    with pytest.raises(HoldupError, match="required"):
        holdup.fit_beta(x, u, P=1e5, L0=1.0)
    with pytest.raises(HoldupError, match="inclined"):
        holdup.fit_beta(x, u, **KW, theta=0.1, against="x")
    with pytest.raises(HoldupError, match="times"):
        holdup.fit_beta(x, u, **KW, against="t")
    with pytest.raises(HoldupError, match="inner_length"):
        holdup.beta_from_length(x, x[:-1])
    with pytest.raises(HoldupError, match="at least 3"):
        holdup.beta_from_length(x[:2], x[:2])


@pytest.mark.xdist_group("p1e6")
def test_beta_from_a_real_sph_run(p1e6_run):
    """The coarse P = 1e6 Pa run (conftest): about 1.6 m of travel, holdup forming behind the tail."""
    r, _ = p1e6_run
    assert r.status == "completed"
    h = holdup.front_history(r)
    window = (0.5, float(h["x"].max()))
    assert window[1] > 1.5
    # beta alone, and beta with an effective P (the run's slug is slightly faster than B1 early on)
    one = holdup.fit_beta(r, window=window)
    two = holdup.fit_beta(r, window=window, free=("beta", "P"))
    # beta of this coarse run depends on the path its few-particle holdup film takes, and
    # round-off picks the path. Over 9 runs that differ only by round-off (7 of a Cholesky-loop
    # coarse factor at cg_tol 0.7-1.3e-6, one of LAPACK's factor, and this code's sweep
    # inverse; the golden outputs moved by up to 3e-8 between them) beta alone ran
    # 0.0336-0.0406 (median 0.0390, stderr 0.0016) and beta with P 0.0225-0.0298 (median
    # 0.0288); seven cluster within 4 %, two (LAPACK's 0.0336 / 0.0225, this code's sweep
    # inverse 0.0346 / 0.0241) took another path for the film. With the pair sums written out
    # (jslug.operators.dot2, a round-off change) this code gives 0.0346 / 0.0268, and over 5 runs
    # at cg_tol 0.8-1.2e-6 0.0329-0.0410 / 0.0247-0.0301 (two clusters again). Asserted within
    # 20 % and 25 % of the medians, which holds all 14 (the old range 0.005 to 0.2 spanned a
    # factor 40; the paper's scheme gave 0.0320 and 0.0204)
    for fit, median, rel in ((one, 0.0390, 0.20), (two, 0.0288, 0.25)):
        assert fit.converged
        assert fit.beta == pytest.approx(median, rel=rel), fit.beta
    assert abs(two.P / 1e6 - 1.0) < 0.03
    sel = (h["x"] >= window[0]) & (h["x"] <= window[1])
    # the 1D model with the fitted parameters explains the SPH front velocity to 0.2 %
    assert two.residual_rms < 2e-3 * np.mean(h["u"][sel])
    assert two.residual_rms <= one.residual_rms
    # the Result route and the array route are the same fit
    prm = holdup.model_parameters(r)
    arr = holdup.fit_beta(h["x"], h["u"], P=prm["P"], L0=prm["L0"], f=prm["f"], D=prm["D"], rho=prm["rho"],
                          window=window)
    assert arr.beta == pytest.approx(one.beta, rel=1e-9)
    # Eq. (13): the inner length shrinks at a slope of the same order
    length = holdup.beta_from_length(r, window=window)
    # over the same 9 runs 0.0296-0.0356 (median 0.0352, stderr 3e-4; this code 0.0353, over its
    # 5 cg_tol runs 0.0335-0.0360, 0.0314 before dot2; the paper's scheme 0.0243)
    assert length.beta == pytest.approx(0.0352, rel=0.2), length.beta
    assert abs(length.beta - one.beta) < 0.01
    # Sec. 4.3: the tail-depth estimate settles once a tail has formed
    tail = holdup.beta_from_tail(r)
    late = tail.beta[tail.x > 1.2]
    assert late.size >= 3 and np.all(np.isfinite(late))
    # 5 outputs, falling; over the same 9 runs 0.0434 to 0.0547 (this code 0.0477-0.0517, over its
    # 5 cg_tol runs 0.0461-0.0579, 0.0448-0.0476 before dot2; the paper's scheme 0.0389 to
    # 0.0439); asserted within 20 % of 0.050
    assert np.all(np.abs(late / 0.050 - 1) < 0.2), late
    assert np.ptp(late) < 0.01
    assert np.all(np.diff(tail.tail_length[tail.x > 0.5]) > 0)  # the tail lengthens as holdup is laid down


def test_levenberg_marquardt_solves_rosenbrock_batched_without_lapack():
    """The fits' least-squares solver (jslug._optim.least_squares): Rosenbrock's function as
    residuals r = (10 (x1 - x0^2), 1 - x0) has its zero at (1, 1) from any start; the solver
    reaches it to 2e-12 under vmap, reports the gradient norm it stopped at, stops on a step
    below xtol, and its batched program calls no LAPACK kernel (batched LAPACK can deadlock
    XLA's intra-op pool on two cores)."""
    import jax
    import jax.numpy as jnp
    from jslug._optim import least_squares

    def residual(x):
        return jnp.stack([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])

    def solve(x0):
        s = least_squares(residual, x0, maxiter=200, tol=1e-12, gtol=1e-12, xtol=1e-14)
        return s.x, s.iterations, s.error, s.value

    starts = jnp.array([[-1.2, 1.0], [2.0, -3.0], [0.0, 0.0], [5.0, 25.0]])
    fn = jax.jit(jax.vmap(solve))
    x, k, err, val = fn(starts)
    # measured: |x - 1| <= 6.1e-13, 5-24 iterations, loss <= 4.6e-26 (bounds about 3x those)
    assert np.allclose(np.asarray(x), 1.0, rtol=0, atol=2e-12), x
    assert np.all(np.asarray(k) <= 72) and np.all(np.asarray(err) <= 1e-12) and np.all(np.asarray(val) < 1.5e-25)
    assert "lapack" not in fn.lower(starts).as_text().lower()
    # a loose xtol stops on the step size, before the gradient tolerance
    s = least_squares(residual, jnp.array([-1.2, 1.0]), maxiter=200, tol=1e-30, gtol=1e-30, xtol=1e-2)
    # measured: 18 iterations, gradient norm 0.070 left
    assert 0 < int(s.iterations) <= 54 and float(s.error) > 0.02


def _convergence_study():
    """The module benchmarks/holdup_convergence.py (not a package: imported from its folder)."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    try:
        import holdup_convergence
    finally:
        sys.path.pop(0)
    return holdup_convergence


def test_convergence_study_measures_the_order_with_unequal_refinement_ratios():
    """benchmarks/holdup_convergence.py's order and extrapolation, on b = b* + C h^p at the
    study's spacings D/d = 7, 10, 14 (ratios 1.43 and 1.4): the order and b* come back; a
    non-monotone sequence claims no order and is not extrapolated."""
    hc = _convergence_study()
    hs = 0.01 / np.array([7.0, 10.0, 14.0])
    for p in (0.6, 1.0, 2.3):  # equal ratios assumed (the old formula) read 2.3 as 2.41
        b = 0.04 + 3.0 * hs ** p
        order, ext, band = hc.extrapolate(hs, b, [1e-4, 1e-4, 1e-6])
        assert order == pytest.approx(p, rel=1e-9) and ext == pytest.approx(0.04, abs=1e-12)
        # the band: the finest run's distance to b*, or its standard error where that is larger
        assert band == pytest.approx(max(b[-1] - 0.04, 1e-6), rel=1e-9)
    # differences that change sign: no order, no extrapolation; the finest run with the
    # three's spread as its band
    order, ext, band = hc.extrapolate(hs, [0.05, 0.04, 0.045], [1e-4, 1e-4, 2e-4])
    assert np.isnan(order) and ext == 0.045 and band == pytest.approx(0.01)
    # two resolutions: no order can be observed, so no extrapolation either (order 1 would
    # take 0.046 and 0.023 at D/d = 7 and 10 to -0.03): the finer run, the difference as band
    order, ext, band = hc.extrapolate(hs[1:], [0.04, 0.045], [1e-4, 2e-4])
    assert np.isnan(order) and ext == 0.045 and band == pytest.approx(0.005)
    order, ext, band = hc.extrapolate(hs[:2], [0.0457, 0.0231], [2e-4, 2e-4])
    assert np.isnan(order) and ext == 0.0231 and band == pytest.approx(0.0226) and ext > 0


def test_film_rows_measures_the_holdup_film_in_particle_rows():
    """benchmarks/holdup_convergence.py's film structure: mean thickness n V / L in d and the
    share of the film's particles in the first row, on synthetic films behind a tail."""
    hc = _convergence_study()
    d, D = 0.001, 0.01
    V, dy = d * d * np.sqrt(3) / 2, d * np.sqrt(3) / 2
    x_end, x_t = 0.0, 1.0 + D                     # the film spans 1 m behind the tail
    xs = np.arange(0.0, 1.0, d)
    slug = np.stack([np.full(50, x_t + 0.01), np.linspace(0.0, D, 50)], 1)   # ahead of the cut: not film
    two = np.concatenate([np.stack([xs, np.full_like(xs, 0.25 * d)], 1),
                          np.stack([xs + d / 2, np.full_like(xs, 0.25 * d + dy)], 1), slug])
    th, share = hc.film_rows(two, np.ones(len(two), bool), x_t, x_end, d, V)
    assert th == pytest.approx(2 * V / d / d, rel=1e-9) and share == pytest.approx(0.5)   # 1.73 d, half in row 1
    sparse = np.concatenate([np.stack([xs[::2], np.full_like(xs[::2], 0.25 * d)], 1), slug])
    th, share = hc.film_rows(sparse, np.ones(len(sparse), bool), x_t, x_end, d, V)
    assert th == pytest.approx(V / (2 * d) / d, rel=1e-9) and share == 1.0                 # 0.43 d, one chain
    # a film on the top wall counts as in its first row too; inactive slots are not film
    top = sparse.copy()
    top[:-50, 1] = D - 0.25 * d
    act = np.ones(len(top), bool)
    act[::2] = False
    th, share = hc.film_rows(top, act, x_t, x_end, d, V)
    assert share == 1.0 and th == pytest.approx(np.sum(act[:-50]) * V / 1.0 / d, rel=1e-9)
    assert all(np.isnan(hc.film_rows(slug, np.ones(50, bool), x_t, x_end, d, V)))         # no film
