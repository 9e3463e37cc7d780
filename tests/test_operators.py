"""Corrected SPH operators (jslug.operators) and Marrone free-surface detection."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jslug import free_surface, neighbors, operators, step
from jslug.geometry import Conduit, LineWall
from jslug.kernels import smoothing_length, support_radius
from jslug.scene import Block, hex_block

D = 1e-3
h = smoothing_length(D)
H = support_radius(h)
V_HEX = D * D * math.sqrt(3) / 2
GRAD = np.array([0.7, -1.3])  # gradient of the linear test field
F0 = 0.25


def linear(x):
    return F0 + np.asarray(x) @ GRAD


def _setup(x, walls=(), V=V_HEX):
    n = len(x)
    spec = neighbors.NeighborSpec(capacity=n, max_neighbors=64, column_capacity=n,
                                  ghost_capacity=max(4 * n, 1), radius=H + 0.4 * D, skin=0.4 * D,
                                  walls=tuple(walls))
    nl, x_all, pairs, G, Ginv, smin = _setup_jit(spec, jnp.asarray(x), V)
    assert int(nl.overflow) == 0
    return spec, nl, x_all, pairs, G, Ginv, smin


def _setup_impl(spec, xj, V):
    nl = neighbors.build(spec, xj, jnp.ones(xj.shape[0], bool))
    xg, _ = neighbors.ghost_positions(spec, nl, xj)
    x_all = jnp.concatenate([xj, xg])
    pairs = operators.pair_geometry(xj, x_all, nl.idx, spec.n_all, H)
    G = operators.gamma_matrix(pairs, V)
    Ginv, smin = operators.regularized_inverse(G)
    return nl, x_all, pairs, G, Ginv, smin


_setup_jit = jax.jit(_setup_impl, static_argnums=(0, 2))


def _grad_of_linear(x, x_all, pairs, Ginv, V=V_HEX):
    f_all = jnp.asarray(linear(np.asarray(x_all)))
    f_i = f_all[: len(x)]
    return np.asarray(operators.corrected_gradient(pairs, f_i, f_all, Ginv, V))


def test_corrected_gradient_exact_in_bulk():
    x = hex_block(Block(0.0, 0.0, 0.03, 0.02), D)
    spec, nl, x_all, pairs, G, Ginv, smin = _setup(x)
    g = _grad_of_linear(x, x_all, pairs, Ginv)
    # bulk: farther than the support from the block's edges
    lo, hi = x.min(0), x.max(0)
    bulk = np.all((x - lo > H) & (hi - x > H), axis=1)
    assert bulk.sum() > 50
    np.testing.assert_allclose(g[bulk], np.broadcast_to(GRAD, g[bulk].shape), rtol=0, atol=1e-10)
    # Gamma is close to the identity in the bulk of the lattice the volume belongs to
    np.testing.assert_allclose(np.asarray(G)[bulk], np.broadcast_to(np.eye(2), (bulk.sum(), 2, 2)),
                               atol=0.05)
    # and exact wherever the regularisation is inactive, edges included
    ok = np.asarray(smin) >= 0.25
    assert ok.sum() > bulk.sum()
    np.testing.assert_allclose(g[ok], np.broadcast_to(GRAD, g[ok].shape), rtol=0, atol=1e-9)


def test_corrected_gradient_exact_next_to_walls():
    height = 0.01
    walls = (LineWall((0.0, 0.0), (0.0, 1.0)), LineWall((0.0, height), (0.0, -1.0)))
    x = hex_block(Block(0.0, 0.0, 0.03, height), D)
    spec, nl, x_all, pairs, G, Ginv, smin = _setup(x, walls)
    assert int(np.sum(np.asarray(nl.ghost_valid))) > 0
    g = _grad_of_linear(x, x_all, pairs, Ginv)
    # away from the open ends (left, right) every particle, wall rows included, is exact
    near_wall = (x[:, 1] < H) | (x[:, 1] > height - H)
    inner = (x[:, 0] > H) & (x[:, 0] < x[:, 0].max() - H)
    sel = inner & near_wall
    assert sel.sum() > 20
    assert np.all(np.asarray(smin)[sel] >= 0.25)
    np.testing.assert_allclose(g[sel], np.broadcast_to(GRAD, g[sel].shape), rtol=0, atol=1e-10)
    # the wall rows really did use ghost values
    idx = np.asarray(nl.idx)
    mask = np.asarray(pairs.mask)
    wall_rows = sel & (np.isclose(x[:, 1], x[:, 1].min()) | np.isclose(x[:, 1], x[:, 1].max()))
    assert wall_rows.sum() > 0
    assert np.all(np.any(mask & (idx >= len(x)), axis=1)[wall_rows])
    # a wrong ghost value (the field not mirrored with the position) spoils it
    spec_, nl_, x_all_ = spec, nl, np.asarray(x_all)
    f_all = linear(x_all_)
    f_all[len(x):] = linear(x[np.minimum(np.asarray(nl.ghost_src), len(x) - 1)])
    g_bad = np.asarray(operators.corrected_gradient(pairs, jnp.asarray(f_all[: len(x)]),
                                                    jnp.asarray(f_all), Ginv, V_HEX))
    assert np.max(np.abs(g_bad[wall_rows] - GRAD)) > 1e-3


def test_corrected_gradient_at_free_surface():
    x = hex_block(Block(0.0, 0.0, 0.03, 0.01), D)
    spec, nl, x_all, pairs, G, Ginv, smin = _setup(x)
    g = _grad_of_linear(x, x_all, pairs, Ginv)
    smin = np.asarray(smin)
    top = np.isclose(x[:, 1], x[:, 1].max())
    inner = (x[:, 0] > H) & (x[:, 0] < x[:, 0].max() - H)
    sel = top & inner
    assert sel.sum() > 10
    exact = sel & (smin >= 0.25)
    assert exact.sum() > 0
    err = np.linalg.norm(g - GRAD, axis=1)
    assert np.max(err[exact]) < 1e-8
    # where regularised the gradient stays finite and bounded
    assert np.all(np.isfinite(g))
    assert np.max(np.linalg.norm(g, axis=1)) < 5 * np.linalg.norm(GRAD)


def _gain(M):
    return np.linalg.svd(np.asarray(M), compute_uv=False)[..., 0]


def test_regularized_inverse_singular_cases():
    Z = jnp.zeros((3, 2, 2))
    inv, smin = operators.regularized_inverse(Z)
    assert np.all(np.asarray(inv) == 0.0)
    assert np.all(np.asarray(smin) == 0.0)

    eps = 1e-12
    G = jnp.asarray([[[1.0, 0.0], [0.0, eps]],
                     [[0.5, 0.5], [0.5, 0.5 + eps]],
                     [[0.25, 0.0], [0.0, 0.0]],
                     [[1e-3, 0.0], [0.0, 1e-3]]])
    inv, smin = operators.regularized_inverse(G)
    inv = np.asarray(inv)
    assert np.all(np.isfinite(inv))
    assert np.all(np.asarray(smin) < 2e-3)
    assert np.all(_gain(inv) <= 2.0 + 1e-12)
    # a zero gradient for a zero Gamma, and continuity: tiny Gamma -> tiny inverse
    assert _gain(inv)[3] < 0.02

    # exact inverse where sigma_min >= s0 = 0.25
    A = jnp.asarray([[[1.2, 0.3], [-0.1, 0.8]], [[0.3, 0.0], [0.0, 2.0]]])
    inv, smin = operators.regularized_inverse(A)
    assert np.all(np.asarray(smin) >= 0.25)
    np.testing.assert_allclose(np.asarray(inv), np.linalg.inv(np.asarray(A)), rtol=1e-12, atol=1e-12)


def test_regularized_inverse_is_exact_and_differentiable_where_gamma_is_isotropic():
    """Gamma = c I (the bulk of a lattice) and Gamma = 0: finite derivatives both ways (the
    square roots of the eigenvalue gap and of the smallest eigenvalue have an infinite
    derivative at zero: a run's jvp was NaN from its first step), and a smallest singular
    value without cancellation (sqrt(tr^2 / 4 - det) lost half the digits: 1e-8 where Gamma
    is 1e-16 off isotropic)."""
    G = jnp.asarray([np.eye(2), 0.7 * np.eye(2), np.zeros((2, 2)), np.eye(2) + 1e-16 * np.ones((2, 2))])
    f = lambda G: jnp.sum(operators.regularized_inverse(G)[0] * jnp.arange(4.0).reshape(2, 2)) \
        + jnp.sum(operators.regularized_inverse(G)[1] ** 2)
    g = jax.jit(jax.grad(f))(G)
    _, t = jax.jit(lambda G: jax.jvp(f, (G,), (jnp.ones_like(G),)))(G)
    assert np.all(np.isfinite(np.asarray(g))) and np.isfinite(float(t))
    np.testing.assert_allclose(float(t), float(jnp.sum(g)), rtol=1e-12)  # measured 0 (equal)
    # Gamma = c I + eps E, E symmetric: singular values c + eps (1 -+ 1) for E = [[1, 1], [1, 1]]
    for eps in (1e-9, 1e-12):
        Ge = jnp.asarray(np.eye(2) + eps * np.ones((2, 2)))[None]
        smin = float(jax.jit(operators.regularized_inverse)(Ge)[1][0])
        assert abs(smin - 1.0) <= 4e-16, (eps, smin - 1.0)


def test_regularized_inverse_gain_bounded_and_continuous(rng):
    """Over the whole transition band the gain stays bounded (about 1/s0) and varies continuously."""
    s = np.linspace(0.0, 0.5, 2001)
    G = jnp.asarray(s[:, None, None] * np.eye(2))
    inv, smin = operators.regularized_inverse(G)
    gain = _gain(inv)
    np.testing.assert_allclose(np.asarray(smin), s, atol=1e-7)
    assert np.all(np.isfinite(gain))
    assert gain.max() < 4.5          # (the supremum is about 4.34 near sigma_min = 0.21)
    assert np.max(np.abs(np.diff(gain))) < 0.05   # no jump at s0
    # random rotations / anisotropy: still finite, and exact above s0
    R = rng.normal(size=(500, 2, 2))
    inv, smin = operators.regularized_inverse(jnp.asarray(R))
    inv, smin = np.asarray(inv), np.asarray(smin)
    np.testing.assert_allclose(smin, np.linalg.svd(R, compute_uv=False)[:, -1], rtol=1e-6, atol=1e-7)
    ok = smin >= 0.25
    np.testing.assert_allclose(inv[ok], np.linalg.inv(R[ok]), rtol=1e-9, atol=1e-9)


def test_laplacian_coefficients_symmetric(rng):
    x = hex_block(Block(0.0, 0.0, 0.02, 0.012), D)
    x = x + rng.uniform(-0.15, 0.15, x.shape) * D  # disordered, so symmetry is not by lattice symmetry
    spec, nl, x_all, pairs, G, Ginv, smin = _setup(x)
    c = np.asarray(operators.laplacian_coefficients(pairs, V_HEX, h))
    idx = np.asarray(nl.idx)
    mask = np.asarray(pairs.mask)
    n = len(x)
    assert np.all(c >= 0)
    assert np.all(c[~mask] == 0)
    C = np.zeros((n, n))
    for i in range(n):
        for k in range(idx.shape[1]):
            if mask[i, k]:
                C[i, idx[i, k]] = c[i, k]
    assert np.count_nonzero(C) > 10 * n
    np.testing.assert_allclose(C, C.T, rtol=1e-12, atol=0)


def test_laplacian_consistent_on_lattice():
    """On the regular lattice, -sum_j c_ij (q_i - q_j) ~ lap q = 4 for q = x^2 + y^2."""
    x = hex_block(Block(0.0, 0.0, 0.02, 0.012), D)
    spec, nl, x_all, pairs, G, Ginv, smin = _setup(x)
    c = np.asarray(operators.laplacian_coefficients(pairs, V_HEX, h))
    idx = np.asarray(nl.idx)
    mask = np.asarray(pairs.mask)
    n = len(x)
    q = np.sum(x**2, axis=1)
    lap = -np.sum(c * np.where(mask, q[:, None] - q[np.minimum(idx, n - 1)], 0.0), axis=1)
    lo, hi = x.min(0), x.max(0)
    bulk = np.all((x - lo > 1.2 * H) & (hi - x > 1.2 * H), axis=1)
    assert bulk.sum() > 5
    np.testing.assert_allclose(lap[bulk], 4.0, rtol=0.1)
    # a linear field has zero Laplacian in the bulk
    lin = linear(x)
    lap1 = -np.sum(c * np.where(mask, lin[:, None] - lin[np.minimum(idx, n - 1)], 0.0), axis=1)
    assert np.max(np.abs(lap1[bulk])) < 1e-8 * np.max(np.abs(c)) * D


def _classify(x, V, walls=()):
    n = len(x)
    spec = neighbors.NeighborSpec(capacity=n, max_neighbors=64, column_capacity=n,
                                  ghost_capacity=max(4 * n, 1), radius=H + 0.4 * D, skin=0.4 * D,
                                  walls=tuple(walls))
    cfg = step.StepConfig(neighbors=spec, conduit=Conduit(walls=tuple(walls)), d=D, h=h, H=H, V=V,
                          effects=frozenset({"free_surface"}), pressure=step.PressureSettings(projection_guard=False))
    surface, lam, normal, s2 = _classify_jit(cfg, jnp.asarray(x))
    # the same as calling the detector directly
    assert np.array_equal(np.asarray(surface), np.asarray(s2))
    return np.asarray(surface), np.asarray(lam), np.asarray(normal)


def _classify_impl(cfg, xj):
    act = jnp.ones(xj.shape[0], bool)
    nl = neighbors.build(cfg.neighbors, xj, act)
    geo = step.pair_data(cfg, nl, xj)
    surface, upstream, p_known, lam, normal = step.classify(cfg, geo, xj, act, jnp.asarray(0.0))
    s2, lam2, n2 = free_surface.detect(geo.pairs, geo.G, geo.Ginv, cfg.V, 0.5 * cfg.H)
    return surface, lam, normal, s2


_classify_jit = jax.jit(_classify_impl, static_argnums=0)


def test_free_surface_square_block():
    m = 14
    gx, gy = np.meshgrid(np.arange(m) * D, np.arange(m) * D)
    x = np.stack([gx.ravel(), gy.ravel()], axis=1)
    ii, jj = (np.rint(x / D)).astype(int).T
    outer = (ii == 0) | (jj == 0) | (ii == m - 1) | (jj == m - 1)
    surface, lam, normal = _classify(x, D * D)
    assert np.array_equal(surface, outer), (
        f"missed {np.nonzero(outer & ~surface)[0]}, extra {np.nonzero(surface & ~outer)[0]}")
    # outward normals on the edges (corners: diagonal)
    c = x.mean(0)
    out = np.zeros_like(x)
    out[ii == 0, 0] -= 1; out[ii == m - 1, 0] += 1
    out[jj == 0, 1] -= 1; out[jj == m - 1, 1] += 1
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)
    cosang = np.sum(normal * out, axis=1)
    edge_mid = outer & (np.abs(out).max(1) > 0.99)  # not corners
    assert np.all(cosang[edge_mid] > 0.98)
    assert np.all(cosang[outer] > 0.9)
    assert np.all(np.sum(normal[outer] * (x[outer] - c), axis=1) > 0)
    # interior far from the edges: lambda near 1
    deep = (ii > 2) & (ii < m - 3) & (jj > 2) & (jj < m - 3)
    assert np.all(lam[deep] > 0.9)


def test_free_surface_disc():
    # concentric rings of spacing D: the outer ring is the rim
    R_rings = 8
    pts = [np.zeros((1, 2))]
    ring_id = [0]
    for k in range(1, R_rings + 1):
        nk = int(round(2 * np.pi * k))
        th = 2 * np.pi * (np.arange(nk) + 0.5 * (k % 2)) / nk
        pts.append(k * D * np.stack([np.cos(th), np.sin(th)], axis=1))
        ring_id += [k] * nk
    x = np.concatenate(pts) + np.array([0.05, 0.02])
    ring_id = np.asarray(ring_id)
    rim = ring_id == R_rings
    surface, lam, normal = _classify(x, D * D)
    assert np.array_equal(surface, rim), (
        f"missed {np.nonzero(rim & ~surface)[0]}, extra rings {np.unique(ring_id[surface & ~rim])}")
    radial = (x - np.array([0.05, 0.02]))
    radial = radial / np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-300)
    assert np.all(np.sum(normal[rim] * radial[rim], axis=1) > 0.95)


def test_wall_particles_are_not_surface():
    """A block resting on a floor: mirror particles cover the bottom row."""
    m = 12
    gx, gy = np.meshgrid((np.arange(m) + 0.5) * D, (np.arange(m) + 0.5) * D)
    x = np.stack([gx.ravel(), gy.ravel()], axis=1)
    floor = LineWall((0.0, 0.0), (0.0, 1.0))
    surface, lam, normal = _classify(x, D * D, walls=(floor,))
    ii, jj = (np.rint(x / D - 0.5)).astype(int).T
    expected = (ii == 0) | (ii == m - 1) | (jj == m - 1)
    assert np.array_equal(surface, expected)


def test_shifting_carry_is_whole_inside_absent_at_a_lone_particle_and_smooth():
    """jslug.shifting.carried_velocity, the velocity shifting moves to the shifted position:
    the whole first-order carry in the interior (a linear field carried exactly), none at a
    particle with a nearly empty support (where the Taylor step extrapolated from its own
    outlier value: the film particle that ran away in an inviscid Sec. 4 slug); its weight is
    continuous in lambda with its derivative, and its derivative in Gamma is finite where
    lambda's two eigenvalues coincide (an empty slot, Gamma = 0; a symmetric support)."""
    from jslug.shifting import carried_velocity, carry_weight
    block = hex_block(Block(0.0, 0.0, 0.03, 0.02), D)
    lone = np.array([[0.015, 0.02 + 0.6 * H]])          # above the top face, few particles in reach
    x = np.concatenate([block, lone])
    spec, nl, x_all, pairs, G, Ginv, smin = _setup(x)
    lam = free_surface.smallest_eigenvalue(G)
    lo, hi = block.min(0), block.max(0)
    bulk = np.concatenate([np.all((block - lo > H) & (hi - block > H), axis=1), [False]])
    n_lone = int(np.sum(np.asarray(pairs.mask)[-1]))
    assert 0 < n_lone <= 8, n_lone
    assert float(lam[-1]) < free_surface.LAMBDA_SURFACE, float(lam[-1])
    # a linear velocity field, the lone particle an outlier at 17 m/s above it
    xa = np.asarray(x_all)
    v_np = np.stack([linear(xa), -0.5 * linear(xa)], axis=1)
    n = len(x)
    v_np[n - 1] = [17.0, 0.0]
    v_all = jnp.asarray(v_np)
    gv = operators.corrected_vector_gradient(pairs, v_all[:n], v_all, Ginv, V_HEX)
    assert float(jnp.max(jnp.abs(gv[-1]))) > 100.0   # its gradient points away from its neighbours
    dr = jnp.asarray(0.1 * h * np.random.default_rng(3).uniform(-1.0, 1.0, size=(n, 2)))
    carried = np.asarray(carried_velocity(v_all[:n], gv, dr, lam))
    exact = np.stack([linear(x + dr), -0.5 * linear(x + dr)], axis=1)
    np.testing.assert_allclose(carried[bulk], exact[bulk], rtol=0, atol=1e-10)
    np.testing.assert_array_equal(carried[-1], [17.0, 0.0])
    w = np.asarray(carry_weight(lam))
    assert 0.0 <= w.min() and w.max() <= 1.0
    # continuity with the derivative at both ends of the ramp, and the ramp's middle
    grad = jax.grad(lambda s: carry_weight(s))
    for edge in (free_surface.LAMBDA_SURFACE, free_surface.LAMBDA_INTERIOR):
        assert float(grad(edge - 1e-9)) == pytest.approx(0.0, abs=1e-7)
        assert float(grad(edge + 1e-9)) == pytest.approx(0.0, abs=1e-7)
    mid = 0.5 * (free_surface.LAMBDA_SURFACE + free_surface.LAMBDA_INTERIOR)
    assert float(carry_weight(jnp.asarray(mid))) == pytest.approx(0.5, abs=1e-12)
    # finite derivatives in Gamma where the eigenvalues coincide
    weight_of = jax.grad(lambda g: jnp.sum(carry_weight(free_surface.smallest_eigenvalue(g))))
    for g in (jnp.zeros((1, 2, 2)), 0.5 * jnp.eye(2)[None], G):
        assert bool(jnp.all(jnp.isfinite(weight_of(g))))


def test_written_out_2d_products_match_einsum(rng):
    """dot2, matvec2 and rmatvec2 (the pair sums written out for XLA's CPU backend) are the
    products they name, on the shapes the step uses: (N, K, 2) pairs and (N, 1, 2, 2) matrices."""
    a, b = rng.standard_normal((2, 7, 5, 2))
    M = rng.standard_normal((7, 5, 2, 2))
    np.testing.assert_allclose(operators.dot2(a, b), np.einsum("nka,nka->nk", a, b), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(operators.matvec2(M, b), np.einsum("nkab,nkb->nka", M, b), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(operators.rmatvec2(M, b), np.einsum("nkba,nkb->nka", M, b), rtol=1e-14, atol=1e-15)
    G = rng.standard_normal((7, 2, 2))   # a per-particle matrix broadcast over the entries
    np.testing.assert_allclose(operators.matvec2(G[:, None], b), np.einsum("nab,nkb->nka", G, b), rtol=1e-14,
                               atol=1e-15)
    with pytest.raises(IndexError):
        operators.dot2(a[..., :1], b[..., :1])   # a last axis of length 1 is not a 2-vector
