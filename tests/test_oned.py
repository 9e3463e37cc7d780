"""The 1D models of Appendix B: corrected (B2)/(B4), the ODE, (B1), check values (docs/theory.md, section 1)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.special import gammaincc, gammaln

from jslug import oned

SEC4 = dict(L0=1.0, D=0.01, f=0.02)


def test_check_values_of_physics_notes():
    # docs/theory.md section 1: P = 1e6 Pa, beta = 0.043
    s = oned.integrate(P=1e6, **SEC4, beta=0.043, t_end=0.4, n_steps=4000)
    for t, x, u in ((0.1, 2.512, 33.11), (0.2, 5.994, 36.69), (0.4, 14.659, 54.53)):
        k = int(round(t / 0.4 * 4000))
        assert float(s.t[k]) == pytest.approx(t, rel=1e-12)
        assert float(s.x[k]) == pytest.approx(x, abs=6e-4)
        assert float(s.u[k]) == pytest.approx(u, abs=6e-3)
        # the closed form (B2) gives the same velocity at the same travel
        assert float(oned.holdup_velocity(s.x[k], P=1e6, **SEC4, beta=0.043)) == pytest.approx(u, abs=6e-3)
    assert float(oned.tanh_velocity(0.1, P=1e6, **SEC4)) == pytest.approx(31.5097, abs=1e-4)


@pytest.mark.parametrize("P,beta,t_end", [(1e5, 0.0415, 2.5), (1e6, 0.043, 1.0), (1e5, 0.01, 12.0),
                                          (5e5, 0.2, 1.0)])
def test_b2_equals_the_ode_over_the_whole_travel(P, beta, t_end):
    x_end = float(oned.used_up_distance(L0=1.0, beta=beta))
    # run the ODE until the slug has 5 % of its length left (u grows without bound at the end)
    x_stop = 0.95 * x_end
    s = oned.integrate(P=P, **SEC4, beta=beta, t_end=t_end, n_steps=40000)
    x, u = np.asarray(s.x), np.asarray(s.u)
    ok = np.isfinite(x) & (x > 0) & (x < x_stop)
    assert x[ok].max() > 0.9 * x_stop  # the comparison spans the whole travel
    ub2 = np.asarray(oned.holdup_velocity(x[ok], P=P, **SEC4, beta=beta))
    assert np.max(np.abs(ub2 / u[ok] - 1.0)) < 1e-6


def test_b1_equals_the_ode_without_holdup():
    s = oned.integrate(P=1e5, **SEC4, beta=0.0, t_end=0.5, n_steps=2000)
    t = np.asarray(s.t)
    np.testing.assert_allclose(np.asarray(s.u), np.asarray(oned.tanh_velocity(t, P=1e5, **SEC4)), rtol=1e-9,
                               atol=1e-12)
    np.testing.assert_allclose(np.asarray(s.x), np.asarray(oned.tanh_position(t, P=1e5, **SEC4)), rtol=1e-9,
                               atol=1e-12)
    # B1 in x, and (B2) at tiny beta, tend to the same curve
    x = np.asarray(s.x)[1:]
    np.testing.assert_allclose(np.asarray(oned.tanh_velocity_at(x, P=1e5, **SEC4)), np.asarray(s.u)[1:], rtol=1e-9)
    np.testing.assert_allclose(np.asarray(oned.holdup_velocity(x, P=1e5, **SEC4, beta=1e-7)),
                               np.asarray(s.u)[1:], rtol=1e-5)
    # beta = 0 exactly falls back to (B1)
    np.testing.assert_allclose(np.asarray(oned.holdup_velocity(x, P=1e5, **SEC4, beta=0.0)),
                               np.asarray(s.u)[1:], rtol=1e-9)


def test_b4_approaches_b2_where_the_gamma_terms_are_small():
    beta, x = 0.0415, 5.0
    prev = None
    for D in (0.1, 0.01, 0.001, 1e-4):
        b2 = float(oned.holdup_velocity(x, P=1e5, L0=1.0, f=0.02, D=D, beta=beta))
        b4 = float(oned.holdup_velocity_asymptotic(x, P=1e5, L0=1.0, f=0.02, D=D, beta=beta))
        alpha, fstar = oned.holdup_parameters(beta, f=0.02, D=D)
        L = float(oned.slug_length(x, L0=1.0, beta=beta))
        z = 2.0 * L * float(fstar)
        err = abs(b4 / b2 - 1.0)
        # leading correction of the asymptotic series: (alpha - 1) / (2 L f*)
        assert err < 1.5 * (float(alpha) - 1.0) / z
        if prev is not None:
            assert err < prev / 5.0
        prev = err
    assert prev < 2e-4


def test_incomplete_gamma_in_log_space_matches_the_library_and_never_underflows():
    a = jnp.array([0.4, 1.0, 1.5, 1.93, 2.0])[:, None]
    z = jnp.array([1e-3, 0.3, 1.0, 1.99, 2.0, 3.0, 10.0, 45.0, 300.0])[None, :]
    ref = jnp.log(gammaincc(a, z)) + gammaln(a)
    np.testing.assert_allclose(np.asarray(oned.log_upper_gamma(a, z)), np.asarray(ref), rtol=1e-13, atol=1e-13)
    # beyond the library's underflow (z of about 745): log Gamma(a, z) ~ (a-1) log z - z
    big = oned.log_upper_gamma(1.9, 2000.0)
    assert np.isfinite(float(big))
    assert float(big) == pytest.approx(0.9 * np.log(2000.0) - 2000.0 + np.log1p(0.9 / 2000.0), rel=1e-9)
    g = jax.grad(oned.log_upper_gamma, argnums=(0, 1))(1.9, 2000.0)
    assert all(np.isfinite(float(v)) for v in g)


def test_b2_finite_with_finite_gradients_where_the_gamma_functions_underflow():
    # 2 L f* of about 4500: jax's gammaincc is 0 there
    kw = dict(P=1e5, L0=1.0, f=0.02, D=1e-4)
    for beta in (0.01, 0.0415, 0.3, 0.49):
        x = 0.5 * float(oned.used_up_distance(L0=1.0, beta=beta))
        u = oned.holdup_velocity(x, **kw, beta=beta)
        gb, gP, gf = jax.grad(lambda b, P, f: oned.holdup_velocity(x, P=P, L0=1.0, f=f, D=1e-4, beta=b),
                              argnums=(0, 1, 2))(beta, 1e5, 0.02)
        assert np.isfinite(float(u)) and float(u) > 0
        assert all(np.isfinite(float(g)) for g in (gb, gP, gf))
        # and close to (B4), its asymptotic form
        alpha, fstar = oned.holdup_parameters(beta, f=0.02, D=1e-4)
        z = 2.0 * float(oned.slug_length(x, L0=1.0, beta=beta)) * float(fstar)
        b4 = float(oned.holdup_velocity_asymptotic(x, **kw, beta=beta))
        assert abs(float(u) / b4 - 1.0) < 1.5 * (float(alpha) - 1.0) / z


@pytest.mark.parametrize("x", [0.3, 4.0, 15.0])
def test_b2_gradients_match_central_differences(x):
    def u(b, P, f):
        return oned.holdup_velocity(x, P=P, L0=1.0, f=f, D=0.01, beta=b)

    p0 = (0.0415, 1e5, 0.02)
    grads = jax.grad(u, argnums=(0, 1, 2))(*p0)
    for k, g in enumerate(grads):
        h = 1e-6 * p0[k]
        up = list(p0)
        dn = list(p0)
        up[k] += h
        dn[k] -= h
        fd = (float(u(*up)) - float(u(*dn))) / (2 * h)
        assert float(g) == pytest.approx(fd, rel=1e-6)


def test_ode_gradients_match_central_differences():
    def u_end(b, P, f, th):
        return oned.integrate(P=P, L0=1.0, f=f, D=0.01, beta=b, theta=th, t_end=0.3, n_steps=600).u[-1]

    p0 = (0.043, 1e6, 0.02, 0.05)
    grads = jax.grad(u_end, argnums=(0, 1, 2, 3))(*p0)
    for k, g in enumerate(grads):
        h = 1e-6 * p0[k]
        up, dn = list(p0), list(p0)
        up[k] += h
        dn[k] -= h
        fd = (float(u_end(*up)) - float(u_end(*dn))) / (2 * h)
        assert float(g) == pytest.approx(fd, rel=1e-6)


def test_frictionless_holdup_solution():
    s = oned.integrate(P=1e5, L0=1.0, f=0.0, D=0.01, beta=0.05, t_end=0.3, n_steps=4000)
    assert np.all(np.isfinite(np.asarray(s.u)))
    x, u = np.asarray(s.x)[1:], np.asarray(s.u)[1:]
    ub2 = np.asarray(oned.holdup_velocity(x, P=1e5, L0=1.0, f=0.0, D=0.01, beta=0.05))
    np.testing.assert_allclose(ub2, u, rtol=1e-8)


def test_used_up_slug_is_nan_with_the_time_reported():
    beta = 0.3
    x_end = float(oned.used_up_distance(L0=1.0, beta=beta))
    kw = dict(P=1e5, **SEC4, beta=beta)
    assert np.isfinite(float(oned.holdup_velocity(0.999 * x_end, **kw)))
    for x in (x_end, 1.01 * x_end, -0.1):
        assert np.isnan(float(oned.holdup_velocity(x, **kw)))
        assert np.isnan(float(oned.holdup_velocity_asymptotic(x, **kw)))
    s = oned.integrate(**kw, t_end=2.0, n_steps=4000)
    t_gone = float(s.t_used_up)
    # measured 0.2405 s, a step of the dt = 5e-4 s grid it is found on (200,000 steps: 0.24036 s);
    # asserted within dt of the converged value (the old check, 0 < t < 2 s, spanned the run)
    assert t_gone == pytest.approx(0.24036, abs=5e-4), t_gone
    after = np.asarray(s.t) >= t_gone
    assert np.all(np.isnan(np.asarray(s.u)[after])) and np.all(np.isnan(np.asarray(s.x)[after]))
    before = np.asarray(s.t) < t_gone
    assert np.all(np.isfinite(np.asarray(s.u)[before]))
    # the last finite travel lies just short of the used-up distance
    assert 0.9 * x_end < np.asarray(s.x)[before].max() < x_end
    # a slug not used up reports NaN
    assert np.isnan(float(oned.integrate(**kw, t_end=0.01, n_steps=10).t_used_up))


def test_inclination_gives_minus_g_sin_theta():
    th = 0.1
    g = 9.81
    # no drive, no friction, no holdup: u = -g sin(theta) t exactly
    s = oned.integrate(P=0.0, L0=1.0, f=0.0, D=0.01, beta=0.0, theta=th, t_end=0.2, n_steps=100)
    np.testing.assert_allclose(np.asarray(s.u), -g * np.sin(th) * np.asarray(s.t), atol=1e-12)
    # with holdup the slug at rest still starts at -g sin(theta) (our choice of the gravity term)
    s = oned.integrate(P=0.0, L0=1.0, f=0.0, D=0.01, beta=0.04, theta=th, t_end=1e-4, n_steps=10)
    assert float(s.u[-1] / s.t[-1]) == pytest.approx(-g * np.sin(th), rel=1e-6)
    # and with a drive: du/dt(0) = (1 - beta) P / ((1 - beta/2) rho L0) - g sin(theta)
    beta, P = 0.04, 1e5
    s = oned.integrate(P=P, L0=1.0, f=0.02, D=0.01, beta=beta, theta=th, t_end=1e-5, n_steps=10)
    a0 = (1 - beta) * P / ((1 - beta / 2) * 1000.0 * 1.0) - g * np.sin(th)
    assert float(s.u[-1] / s.t[-1]) == pytest.approx(a0, rel=1e-5)


def test_time_varying_pressure_callable_and_table():
    kw = dict(L0=1.0, f=0.0, D=0.01, beta=0.0, t_end=0.2, n_steps=50)
    tau, P0 = 0.2, 2e5
    # a linear ramp: u = P0 t^2 / (2 tau rho L0); RK4 integrates it exactly
    ramp = oned.integrate(P=lambda t: P0 * t / tau, **kw)
    t = np.asarray(ramp.t)
    np.testing.assert_allclose(np.asarray(ramp.u), P0 * t**2 / (2 * tau * 1000.0), rtol=1e-12, atol=1e-12)
    table = oned.integrate(P=([0.0, tau], [0.0, P0]), **kw)
    np.testing.assert_allclose(np.asarray(table.u), np.asarray(ramp.u), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(table.P), P0 * t / tau, rtol=1e-12)
    const = oned.integrate(P=([0.0, 1.0], [P0, P0]), **kw)
    np.testing.assert_allclose(np.asarray(const.u), np.asarray(oned.integrate(P=P0, **kw).u), rtol=1e-13)
    with pytest.raises(ValueError, match="table"):
        oned.integrate(P=([0.0, 1.0, 2.0], [1.0, 2.0]), **kw)


def test_rk4_converges_at_fourth_order():
    kw = dict(P=1e6, **SEC4, beta=0.043, t_end=0.3)
    ref = float(oned.integrate(**kw, n_steps=6400).u[-1])
    errs = [abs(float(oned.integrate(**kw, n_steps=n).u[-1]) - ref) for n in (25, 50, 100)]
    slopes = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(slopes > 3.6), slopes


def test_models_jit_and_vmap_over_parameters():
    betas = jnp.array([0.02, 0.03, 0.0415, 0.05])
    f = jax.jit(jax.vmap(lambda b: oned.holdup_velocity(3.0, P=1e5, **SEC4, beta=b)))
    out = np.asarray(f(betas))
    one = np.array([float(oned.holdup_velocity(3.0, P=1e5, **SEC4, beta=float(b))) for b in betas])
    np.testing.assert_allclose(out, one, rtol=1e-12)
    sols = jax.jit(jax.vmap(lambda P: oned.integrate(P=P, **SEC4, beta=0.04, t_end=0.1, n_steps=200).u[-1]))(
        jnp.array([1e5, 1e6]))
    assert sols.shape == (2,) and float(sols[1]) > float(sols[0])


def test_b2_finite_with_finite_gradients_over_the_contract_range():
    # 0 < beta < 0.5 and 0 <= x < the used-up distance, Sec. 4 parameters
    grad = jax.jit(jax.grad(lambda x, b, P, f: oned.holdup_velocity(x, P=P, L0=1.0, f=f, D=0.01, beta=b),
                            argnums=(1, 2, 3)))
    for beta in (1e-3, 0.0415, 0.25, 0.499):
        x_end = float(oned.used_up_distance(L0=1.0, beta=beta))
        for frac in (0.0, 1e-6, 0.3, 0.99, 0.999999):
            x = frac * x_end
            u = float(oned.holdup_velocity(x, P=1e6, L0=1.0, f=0.02, D=0.01, beta=beta))
            g = grad(x, beta, 1e6, 0.02)
            assert np.isfinite(u) and u >= 0.0, (beta, frac, u)
            assert all(np.isfinite(float(v)) for v in g), (beta, frac, g)
