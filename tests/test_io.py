"""HDF5 round trip, streamed files readable up to the last output, failure keeps the last good state."""
import h5py
import numpy as np
import pytest

import jslug

# the module's tests share module-scoped runs (fixtures) and compiled steps: one worker runs
# them all, so a fixture is not computed twice in two workers
pytestmark = pytest.mark.xdist_group("io")


def small():
    return jslug.scenes.horizontal_slug("coarse", L0=0.1, t_end=0.002, output_interval=0.0005)


def test_hdf5_round_trip(tmp_path):
    r = jslug.simulate(small())
    path = r.save(tmp_path / "r.h5")
    back = jslug.load(path)
    assert back.status == "completed"
    for k, v in r.diagnostics.items():
        np.testing.assert_array_equal(back.diagnostics[k], v)
    for k, v in r.snapshots.items():
        np.testing.assert_array_equal(back.snapshots[k], v)
    assert back.units["front_velocity"] == "m/s"
    assert back.scene.to_dict() == r.scene.to_dict()


def test_streamed_file_matches_and_truncated_file_stays_readable(tmp_path):
    path = tmp_path / "s.h5"
    r = jslug.simulate(small(), out=path)
    back = jslug.load(path)
    np.testing.assert_array_equal(back.diagnostics["front_position"], r.diagnostics["front_position"])
    # simulate an interruption: drop the last output of one dataset, as a killed run would leave it
    with h5py.File(path, "a") as f:
        ds = f["diagnostics"]["time"]
        ds.resize(ds.shape[0] - 1, axis=0)
        f.attrs["status"] = "running"
    cut = jslug.load(path)
    assert len(cut.diagnostics["front_position"]) == len(r.diagnostics["time"]) - 1
    assert cut.snapshots["x"].shape[0] == len(r.diagnostics["time"]) - 1
    # keeping the first two outputs (to run again from the second): every group is cut there
    t2 = jslug.io.truncate(path, 2)
    assert t2 == float(r.diagnostics["time"][1])
    two = jslug.load(path)
    assert len(two.diagnostics["time"]) == 2 and two.snapshots["x"].shape[0] == 2
    assert np.all(two.steps["t"] <= t2 * (1 + 1e-12)) and np.any(r.steps["t"] > t2)
    with pytest.raises(ValueError, match="n_out must be >= 1"):
        jslug.io.truncate(path, 0)


def test_fixed_dt_past_cfl_stops_with_diagnosis_and_keeps_last_good_state(tmp_path):
    # valid before the run (U estimated from P), but the drive accelerates the slug past cfl_max
    sc = small().replace(P=1e6, dt=2e-5, t_end=0.004, output_interval=2e-4, solver={"cfl_max": 0.45})
    sc.blocks[0].velocity = (40.0, 0.0)
    sc.validate()
    with pytest.raises(jslug.SimulationError) as e:
        jslug.simulate(sc, out=tmp_path / "f.h5")
    r = e.value.result
    assert "CFL" in str(e.value) and "step" in str(e.value)
    assert r.status == "failed"
    assert np.all(np.isfinite(r.snapshots["x"][-1]))
    # the kept state is the last good one: its CFL number is within the limit
    assert r.steps["cfl"].max() <= 0.45
    assert jslug.load(tmp_path / "f.h5").status == "failed"
