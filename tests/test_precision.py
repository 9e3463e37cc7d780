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


def test_adaptive_steps_land_on_output_times_without_a_sliver():
    """Within eight CFL steps of an output its remaining time is split evenly: clipping the last
    step would leave a sliver, and the divergence the step before left behind then spikes the
    pressure as 1/dt."""
    from types import SimpleNamespace

    from jslug.step import stages

    cfg = SimpleNamespace(time=SimpleNamespace(adaptive_dt=True, cfl_target=0.25, dt_floor=1e-3), h=0.01)
    prm = SimpleNamespace(dt=1e-3)
    v = np.array([[10.0, 0.0], [0.0, -100.0]])  # fastest 100 m/s: CFL step 0.25 h / 100 = 2.5e-5 s
    cfl = 0.25 * 0.01 / 100.0
    dt, status = stages.time_step(cfg, prm, v, 0.0, None)
    assert float(dt) == pytest.approx(cfl, rel=1e-14) and int(status) == 0
    n_land = stages.LANDING_STEPS
    for left, steps in ((7.3 * cfl, 8), (1.3 * cfl, 2), (0.4 * cfl, 1), (n_land * cfl, n_land),
                        (3 * cfl * (1 + 1e-15), 3)):
        dt, _ = stages.time_step(cfg, prm, v, 0.5, 0.5 + left)
        assert float(dt) == pytest.approx(left / steps, rel=1e-12), (left / cfl, float(dt) / cfl)
    # far from the output: the CFL step
    assert float(stages.time_step(cfg, prm, v, 0.5, 0.5 + 8.5 * cfl)[0]) == pytest.approx(cfl, rel=1e-14)
    # a chunk at a steady CFL step: as many steps as clipping would take, none below 7/8 of the
    # CFL step, and the output time is hit
    for extra in (0.1, 0.5, 0.99):
        t, t_stop, taken = 0.0, (40 + extra) * cfl, []
        while t < t_stop * (1 - 1e-12):
            dt, _ = stages.time_step(cfg, prm, v, t, t_stop)
            taken.append(float(dt))
            t += float(dt)
        assert len(taken) == 41 and t == pytest.approx(t_stop, rel=1e-12)
        assert min(taken) >= (1 - 1 / n_land) * cfl * (1 - 1e-12) and max(taken) <= cfl * (1 + 1e-12)
    # float32: the same split
    t32, stop32 = np.float32(0.5), np.float32(0.5 + 1.3 * cfl)
    dt32, _ = stages.time_step(cfg, prm, v.astype(np.float32), t32, stop32)
    assert float(dt32) == pytest.approx(float(stop32 - t32) / 2, rel=1e-6)
    # a fixed-dt run takes its dt whatever t_stop says
    fixed = SimpleNamespace(time=SimpleNamespace(adaptive_dt=False), h=0.01)
    assert float(stages.time_step(fixed, prm, v, 0.0, 1e-9)[0]) == 1e-3
