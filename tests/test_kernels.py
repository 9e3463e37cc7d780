"""Wendland C2 kernel, Eq. (12)."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jslug import kernels


def _gauss_legendre_radial(f, a, b, n=64):
    xs, ws = np.polynomial.legendre.leggauss(n)
    r = 0.5 * (b - a) * xs + 0.5 * (b + a)
    return 0.5 * (b - a) * np.sum(ws * f(r))


@pytest.mark.parametrize("d", [1e-3, 5e-3, 0.1])
def test_normalisation(d):
    H = kernels.support_radius(kernels.smoothing_length(d))
    f = lambda r: 2 * np.pi * r * np.asarray(kernels.wendland(jnp.asarray(r), H))
    integral = _gauss_legendre_radial(f, 0.0, H)
    assert abs(integral - 1.0) < 1e-6
    # nothing beyond the support
    assert float(kernels.wendland(jnp.asarray(1.0001 * H), H)) == 0.0
    assert float(kernels.wendland(jnp.asarray(3.0 * H), H)) == 0.0


def test_support_radius():
    d = 2e-3
    h = kernels.smoothing_length(d)
    assert h == pytest.approx(1.5 * d, rel=1e-15)
    assert kernels.support_radius(h) == pytest.approx(math.sqrt(18 / 5) * 1.5 * d, rel=1e-15)
    # kernel positive just inside, zero at H
    H = kernels.support_radius(h)
    assert float(kernels.wendland(jnp.asarray(0.999 * H), H)) > 0
    assert float(kernels.wendland(jnp.asarray(H), H)) == 0.0


def test_gradient_is_odd(rng):
    H = 0.01
    dx = jnp.asarray(rng.uniform(-1.2 * H, 1.2 * H, size=(200, 2)))
    r = jnp.linalg.norm(dx, axis=-1)
    g_plus = kernels.wendland_grad(dx, r, H)
    g_minus = kernels.wendland_grad(-dx, r, H)
    np.testing.assert_allclose(np.asarray(g_plus), -np.asarray(g_minus), rtol=0, atol=1e-12 * 140 / H**3)
    assert np.any(np.abs(np.asarray(g_plus)) > 0)


def test_gradient_matches_autodiff(rng):
    H = 0.01
    # points strictly inside the support and away from r = 0
    rr = rng.uniform(0.05 * H, 0.98 * H, size=100)
    th = rng.uniform(0, 2 * np.pi, size=100)
    dx = np.stack([rr * np.cos(th), rr * np.sin(th)], axis=1)

    def K(p):
        return kernels.wendland(jnp.sqrt(jnp.sum(p * p)), H)

    auto = np.asarray(jax.vmap(jax.grad(K))(jnp.asarray(dx)))
    ana = np.asarray(kernels.wendland_grad(jnp.asarray(dx), jnp.asarray(rr), H))
    scale = np.max(np.abs(auto))
    np.testing.assert_allclose(ana, auto, rtol=0, atol=1e-12 * scale)

    # central finite differences as an independent check
    eps = 1e-7 * H
    fd = np.zeros_like(dx)
    for a in range(2):
        e = np.zeros(2); e[a] = eps
        kp = np.asarray(kernels.wendland(jnp.asarray(np.linalg.norm(dx + e, axis=1)), H))
        km = np.asarray(kernels.wendland(jnp.asarray(np.linalg.norm(dx - e, axis=1)), H))
        fd[:, a] = (kp - km) / (2 * eps)
    np.testing.assert_allclose(ana, fd, rtol=0, atol=1e-6 * scale)


def test_gradient_finite_at_origin_and_zero_outside():
    H = 0.01
    g0 = kernels.wendland_grad(jnp.zeros((1, 2)), jnp.zeros((1,)), H)
    assert np.all(np.asarray(g0) == 0.0)
    dx = jnp.asarray([[1.5 * H, 0.0], [0.0, -H]])
    g = kernels.wendland_grad(dx, jnp.linalg.norm(dx, axis=-1), H)
    assert np.all(np.asarray(g) == 0.0)
    # jax.grad through the kernel value at r = 0 via safe_norm is finite
    from jslug.operators import safe_norm
    gr = jax.grad(lambda p: kernels.wendland(safe_norm(p), H))(jnp.zeros(2))
    assert np.all(np.isfinite(np.asarray(gr)))
