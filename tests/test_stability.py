"""Stability of the discrete projection (jslug/stability.py) and the projection guard.

The state in tests/data/ragged_tail_dd8.npz is the ragged tail of the accuracy study's
D/d = 8 slug at CFL 0.1 with one PPE pass and Marrone's classification alone, a few
milliseconds before it ran away (written by ``python benchmarks/projection_spectrum.py
--save-state``). Measured there: spectral radius 1.17 to 1.32 without the guard, 1.001
to 1.018 with it. The guard belongs to the paper's scheme, so these tests run it
(``solver.scheme = 'paper'``; the compatible scheme's bound is tested in test_compatible.py).
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jslug
from jslug import free_surface, neighbors, operators, stability
from jslug import step as S

# the module's tests share module-scoped runs (fixtures) and compiled steps: one worker runs
# them all, so a fixture is not computed twice in two workers
pytestmark = pytest.mark.xdist_group("stability")

DATA = Path(__file__).parent / "data" / "ragged_tail_dd8.npz"
sys.path.insert(0, str(Path(__file__).parent.parent / "benchmarks"))


def _scene(**solver):
    from accuracy_cost import scene
    sc, _ = scene(D_over_d=8.0, cfl=0.1)
    solver = {"scheme": "paper", "projection_guard": True, **solver}
    return sc.replace(solver=dataclasses.replace(sc.solver, max_neighbors=64, pressure_corrections=0, **solver))


def _padded(cfg, x, act, v=None):
    n = cfg.neighbors.capacity
    xa, aa, va = np.zeros((n, 2)), np.zeros(n, bool), np.zeros((n, 2))
    xa[: len(x)], aa[: len(x)] = x, act
    if v is not None:
        va[: len(x)] = v
    return xa, aa, va


@pytest.fixture(scope="module")
def ragged():
    sc = _scene()
    cfg, prm, x0, _, act0 = sc.build(validate=False)
    d = np.load(DATA)
    x, act, v = _padded(cfg, d["x"], d["active"], d["v"])
    return sc, cfg, prm, x, act, v, (np.asarray(x0), np.asarray(act0))


_SPECTRA: dict = {}


def _spectrum(cfg, prm, x, act, guard):
    """(spectral radius, slot of its eigenvector's peak, Dirichlet rows), computed once per case."""
    key = (x.tobytes(), guard)
    if key not in _SPECTRA:
        Pi, dirichlet = stability.projection_matrix(cfg, prm, x, act, projection_guard=guard)
        _SPECTRA[key] = stability.radius_of(Pi, act) + (dirichlet,)
    return _SPECTRA[key]


def test_lattice_projection_is_stable_and_unguarded(ragged):
    """An undisturbed slug: no eigenvalue above 1 + 2e-3 and no guarded row."""
    _, cfg, prm, _, _, _, (x0, act0) = ragged
    # the spectrum on a short slug of the same lattice (the dense matrix grows as N^2)
    short = jslug.scenes.horizontal_slug("coarse", L0=0.03, D=0.01, d=0.01 / 8, P=1e4, f=0.02, dt=2.8e-5,
                                         t_end=0.01, output_interval=0.005, nu=1e-4,
                                         effects=("gravity", "free_surface", "drive", "friction", "viscosity",
                                                  "shifting"), solver=jslug.Solver(scheme="paper"))
    cfg_s, prm_s, xs, _, acts = short.build(validate=False)
    r, _, _ = _spectrum(cfg_s, prm_s, np.asarray(xs), np.asarray(acts), True)
    assert r < 1.002
    x, act = jnp.asarray(x0), jnp.asarray(act0)
    nl = neighbors.build(cfg.neighbors, x, act)
    geo = S.pair_data(cfg, nl, x)
    guarded = S.classify(cfg, geo, x, act, prm.P, nl=nl)[0]
    plain = S.classify(cfg.replace(projection_guard=False), geo, x, act, prm.P, nl=nl)[0]
    assert np.array_equal(np.asarray(guarded), np.asarray(plain))


def test_ragged_tail_is_unstable_without_the_guard_and_stable_with_it(ragged):
    _, cfg, prm, x, act, _, _ = ragged
    r_off, where, d_off = _spectrum(cfg, prm, x, act, False)
    r_on, _, d_on = _spectrum(cfg, prm, x, act, True)
    # this state: measured 1.160 without the guard and 1.027 with it
    assert r_off > 1.1, "the stored state should carry the amplified mode"
    assert r_on < 1.03
    # the mode lives at the tail (the slug's upstream end), not in the bulk
    s = np.asarray(x)[np.asarray(act), 0]
    assert x[where, 0] < s.min() + 0.25 * (s.max() - s.min())
    extra = d_on & ~d_off
    # measured 6 rows the guard adds; asserted 5 to 7 (a borderline row may flip with round-off;
    # the old range 1 to 20 spanned a factor 20)
    assert np.all(d_on >= d_off) and abs(int(extra.sum()) - 6) <= 1, extra.sum()


def test_self_coupling_matches_the_dense_operator(ragged):
    """projection_self_coupling against the diagonal of D G built by forward differentiation."""
    _, cfg, prm, x, act, _, _ = ragged
    x, act = jnp.asarray(x), jnp.asarray(act)
    n = x.shape[0]
    nl = neighbors.build(cfg.neighbors, x, act)
    geo = S.pair_data(cfg, nl, x)
    coef = operators.laplacian_coefficients(geo.pairs, cfg.V, cfg.h)
    ratio = np.asarray(free_surface.projection_self_coupling(geo.pairs, geo.nb_src, geo.Ginv, cfg.V, coef,
                                                             S.mirror_table(cfg, nl, x), x, cfg.H))

    def DG(q):
        g = operators.corrected_gradient(geo.pairs, q, S.with_ghosts(q, nl, n), geo.Ginv, cfg.V, jnp.zeros_like(coef))
        _, vg = neighbors.ghost_positions(cfg.neighbors, nl, x, g)
        return operators.divergence(geo.pairs, g, jnp.concatenate([g, vg]), geo.Ginv, cfg.V)

    M = np.asarray(jax.jacfwd(DG)(jnp.zeros(n, x.dtype)))
    self_img = np.asarray(geo.nb_src) == np.arange(n)[:, None]
    a_ii = np.sum(np.where(self_img, 0.0, np.asarray(coef)), axis=1)
    a = np.asarray(act) & (a_ii > 0)
    exact = -np.diag(M)[a] / a_ii[a]
    # straight walls: with the images' reflections and cross terms the local formula is exact
    np.testing.assert_allclose(ratio[a], exact, rtol=1e-9, atol=1e-12)
    # the bulk value is positive (about 0.075 on the lattice) and some tail rows are wrong-signed
    assert np.median(exact) > 0.05 and exact.min() < 0.0


def test_guarded_state_runs_on(ragged):
    """From the ragged state, 100 steps with the guard stay healthy and bounded."""
    sc, cfg, prm, x, act, v, _ = ragged
    init, step = S.make_step(cfg)
    st = jax.jit(init)(jnp.asarray(x), jnp.asarray(v), jnp.asarray(act), prm)
    run = jax.jit(lambda s: jax.lax.scan(lambda c, _: step(c, prm), s, None, length=100))
    st, info = run(st)
    assert int(st.status) == 0, S.describe_fault(np.asarray(st.fault))
    assert np.all(np.isfinite(np.asarray(st.x)))
    assert float(np.max(np.asarray(info.cfl))) < 0.2  # CFL 0.1 at sqrt(2 P / rho): no particle above twice that
    assert float(np.max(np.abs(np.asarray(st.p)[np.asarray(st.active)]))) < 3 * sc.P


def test_projection_guard_must_be_a_bool_or_auto():
    with pytest.raises(jslug.SceneError, match="projection_guard"):
        _scene(projection_guard=0.5).validate()
    with pytest.raises(jslug.SceneError, match="'auto'"):
        _scene(projection_guard="on").validate()
    # 'auto' (the default): on with the paper's scheme only
    assert jslug.Solver().projection_guard == "auto" and jslug.Solver().scheme == "compatible"
    assert [jslug.Solver(scheme=k).guard_on for k in ("paper", "compatible")] == [True, False]
    assert jslug.Solver(scheme="compatible", projection_guard=True).guard_on
    for scheme, on in (("paper", True), ("compatible", False)):
        cfg = _scene(scheme=scheme, projection_guard="auto").build(validate=False)[0]
        assert cfg.pressure.projection_guard is on and cfg.pressure.scheme == scheme
    cfg, prm, x, _, act = _scene().build(validate=False)
    with pytest.raises(ValueError, match="hybrid"):
        stability.projection_matrix(dataclasses.replace(cfg, hybrid=object()), prm, x, act)
