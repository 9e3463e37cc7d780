"""Fluid at rest in an open tank stays at rest with the hydrostatic pressure."""
import numpy as np
import pytest

import jslug

# the module's tests share module-scoped runs (fixtures) and compiled steps: one worker runs
# them all, so a fixture is not computed twice in two workers
pytestmark = pytest.mark.xdist_group("hydrostatic")

RHO, G, D = 1000.0, 9.81, 0.005


@pytest.fixture(scope="module")
def run():
    scene = jslug.scenes.hydrostatic_tank(width=0.05, depth=0.05, d=D)
    return scene, jslug.simulate(scene, t_end=0.1)


def test_completes(run):
    scene, res = run
    assert res.status == "completed", res.fault
    assert int(res.timing["steps"]) == 500
    assert not res.reallocations
    np.testing.assert_allclose(res.times[-1], 0.1, rtol=1e-12)
    assert np.all(res.steps["cg_residual"] <= scene.solver.cg_tol * 10)
    assert np.all(res.steps["cg_iters"] < scene.solver.max_cg_iter)


def test_hydrostatic_pressure(run):
    scene, res = run
    x0 = res.snapshots["x"][0]
    y_top = x0[:, 1].max()          # surface particles carry p = 0: the top row is depth 0
    depth_max = y_top - x0[:, 1].min()
    # the error grows about linearly with time (1.1e-6 at the first output, 5.0e-6 at the last)
    # measured 5.0e-6 rho g H; asserted 1.5e-5
    tol = 1.5e-5 * RHO * G * depth_max
    for k in range(1, len(res.times)):
        x = res.snapshots["x"][k]
        p = res.snapshots["p"][k]
        ref = RHO * G * (y_top - x[:, 1])
        assert np.max(np.abs(p - ref)) < tol, (res.times[k], np.max(np.abs(p - ref)) / (RHO * G * depth_max))
    # the free surface is the top row, at p = 0
    surf = res.snapshots["surface"][-1]
    top = np.isclose(x0[:, 1], y_top)
    assert np.array_equal(surf, top)
    assert np.all(res.snapshots["p"][-1][top] == 0.0)


def test_at_rest_and_contained(run):
    scene, res = run
    v = res.snapshots["v"]
    # measured 2.3e-6 m/s; asserted 7e-6 m/s
    assert np.max(np.linalg.norm(v, axis=-1)) < 7e-6
    x = res.snapshots["x"]
    W = 0.05
    assert np.all(res.snapshots["active"])
    assert np.all(x[..., 1] > 0) and np.all(x[..., 0] > 0) and np.all(x[..., 0] < W)
    # nothing drifted by more than a small fraction of d: measured 4.5e-5 d; asserted 1.5e-4 d
    assert np.max(np.abs(x[-1] - x[0])) < 1.5e-4 * D
