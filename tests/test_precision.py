"""float32 and adaptive time stepping give the same slug as the float64 fixed-dt run."""
import numpy as np
import pytest

import jslug

# the module's tests share module-scoped runs (fixtures) and compiled steps: one worker runs
# them all, so a fixture is not computed twice in two workers
pytestmark = pytest.mark.xdist_group("precision")


def _scene(**solver):
    sc = jslug.scenes.horizontal_slug("coarse", L0=0.2, t_end=0.004, output_interval=0.001)
    return sc.replace(solver=solver) if solver else sc


@pytest.fixture(scope="module")
def reference():
    return jslug.simulate(_scene())


def test_float32_matches_float64(reference):
    r = jslug.simulate(_scene(dtype="float32", cg_tol=1e-5))
    assert r.status == "completed"
    assert r.snapshots["x"].dtype == np.float32
    u32, u64 = r.diagnostics["front_velocity"][1:], reference.diagnostics["front_velocity"][1:]
    np.testing.assert_allclose(u32, u64, rtol=1e-2)


def test_adaptive_dt_matches_fixed_dt(reference):
    sc = _scene(adaptive_dt=True, cfl_target=0.25)
    r = jslug.simulate(sc)
    assert r.status == "completed"
    np.testing.assert_allclose(r.diagnostics["time"], reference.diagnostics["time"], atol=1e-12)
    assert np.all(r.chunks["dt_min"] <= sc.dt + 1e-15)
    assert np.all(r.chunks["cfl_max"] <= 0.25 + 1e-9)
    np.testing.assert_allclose(r.diagnostics["front_velocity"][1:], reference.diagnostics["front_velocity"][1:],
                               rtol=1e-2)
