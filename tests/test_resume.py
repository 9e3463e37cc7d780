"""Resuming a stopped run (jslug.resume, `jslug run --resume`) reproduces the uninterrupted run,
and a run that goes unstable keeps its last good state in its file."""
import numpy as np
import pytest

import jslug
import jslug.cli


def _scene(**kw):
    kw.setdefault("t_end", 0.02)
    return jslug.scenes.horizontal_slug("coarse", L0=0.1, P=2e3, f=0.02, dt=2.5e-4,
                                        output_interval=0.0025, **kw)


def test_resumed_run_reproduces_the_uninterrupted_one(tmp_path):
    sc = _scene()
    whole = jslug.simulate(sc)
    path = tmp_path / "r.h5"
    first = jslug.simulate(sc, t_end=0.01, out=path)  # stops half way, as an interrupted run would
    assert first.diagnostics["time"][-1] == pytest.approx(0.01)
    res = jslug.resume(path)
    assert res.status == "completed"
    d, w = res.diagnostics, whole.diagnostics
    assert len(d["time"]) == len(w["time"]) == 9
    np.testing.assert_allclose(d["time"], w["time"], rtol=0, atol=1e-12)
    for key in ("front_position", "front_velocity", "kinetic_energy", "fluid_volume", "inner_length"):
        np.testing.assert_allclose(d[key], w[key], rtol=1e-6, err_msg=key)
    assert res.snapshots["x"].shape == whole.snapshots["x"].shape
    np.testing.assert_allclose(res.snapshots["x"][-1], whole.snapshots["x"][-1], rtol=0, atol=1e-9)
    assert len(res.steps["t"]) == len(whole.steps["t"]) == 80
    # the file now holds the whole run
    again = jslug.load(path)
    assert again.status == "completed" and len(again.diagnostics["time"]) == 9


def test_cli_resume_and_a_failed_run_keeps_its_last_good_state(tmp_path, capsys):
    path = tmp_path / "r.h5"
    jslug.simulate(_scene(), t_end=0.005, out=path)
    assert jslug.cli.main(["run", "--resume", str(path), "--no-progress"]) == 0
    assert "resumed" in capsys.readouterr().out
    r = jslug.load(path)
    assert r.diagnostics["time"][-1] == pytest.approx(0.02)
    assert (tmp_path / "slug.png").is_file()
    with pytest.raises(FileNotFoundError):
        jslug.resume(tmp_path / "missing.h5")
    # an unstable run: one particle at 3e4 m/s makes the adaptive step collapse at once
    sc = _scene(t_end=0.005)
    x, v = sc.particles()
    v = v.copy()
    v[0] = (3e4, 0.0)
    bad = sc.replace(positions=x, velocities=v, blocks=[], solver=dict(adaptive_dt=True))
    bad_path = tmp_path / "bad.h5"
    with pytest.raises(jslug.SimulationError, match="collapsed"):
        jslug.simulate(bad, out=bad_path)
    kept = jslug.load(bad_path)
    assert kept.status == "failed" and "collapsed" in kept.fault
    last = kept.snapshots["x"][-1]
    assert np.all(np.isfinite(last))
    np.testing.assert_array_equal(last, x)  # the last good state is the initial one
    # resumed unchanged, it fails again where it failed
    with pytest.raises(jslug.SimulationError, match="collapsed"):
        jslug.resume(bad_path)


def test_a_run_failed_at_its_iteration_cap_resumes_with_a_raised_cap(tmp_path, capsys):
    """A run whose pressure solve hits max_cg_iter fails with its last good state kept; resumed
    with the cap raised (from Python or the command line) it completes, the change is recorded in
    the file and kept by the file's scene, and the run equals one made with the raised cap."""
    import json

    import h5py
    sc = _scene(t_end=0.005)
    path = tmp_path / "cap.h5"
    with pytest.raises(jslug.SimulationError, match="raise solver.max_cg_iter") as err:
        jslug.simulate(sc.replace(solver=dict(max_cg_iter=4)), out=path)
    assert "continues with changed solver settings: jslug run --resume FILE --solver-option" in str(err.value)
    assert "coarse_nodes_across = 1" not in str(err.value)  # this narrow pipe has axial hats already
    kept = jslug.load(path)
    assert kept.status == "failed" and list(kept.diagnostics["time"]) == [0.0]  # stored once, not twice
    # the chunk stops at the failed step: the steps after it are idle, they do not solve it again
    import jax.numpy as jnp
    from jslug.driver import runner_for
    cfg, prm, x, v, act = sc.replace(solver=dict(max_cg_iter=4)).build()
    runner = runner_for(cfg)
    n = int(round(sc.output_interval / sc.dt))  # simulate's chunk: its compiled program again
    new, info = runner.fixed(n, masked=True)(runner.init(x, v, act, prm), prm, jnp.int32(n))
    iters = np.asarray(info.cg_iters)
    assert int(new.status) != 0 and iters[0] >= 4 and np.all(iters[1:] == 0), iters
    with pytest.raises(jslug.SceneError, match="max_cg_iter must be a positive integer"):
        jslug.resume(path, solver={"max_cg_iter": 0})
    res = jslug.resume(path, solver={"max_cg_iter": 1000})
    assert res.status == "completed"
    whole = jslug.simulate(sc)  # max_cg_iter = 1000 from the start
    np.testing.assert_allclose(res.diagnostics["time"], whole.diagnostics["time"], rtol=0, atol=1e-12)
    for key in ("front_position", "front_velocity", "kinetic_energy"):  # measured identical: both start at t = 0
        np.testing.assert_allclose(res.diagnostics[key], whole.diagnostics[key], rtol=1e-12, err_msg=key)
    assert jslug.load(path).scene.solver.max_cg_iter == 1000
    with h5py.File(path, "r") as f:
        rec = json.loads(f.attrs["resumed_with"])
    assert rec[0]["solver_changes"] == {"max_cg_iter": [4, 1000]} and rec[0]["time"] == 0.0
    # the command line: a preset and a field it does not set, both recorded; a capacity set on a
    # resume is kept by the next resume (it is the run's last reallocation record)
    assert jslug.cli.main(["run", "--resume", str(path), "--t-end", "0.0075", "--solver", "fast",
                           "--solver-option", "solver.max_neighbors=40", "--no-progress"]) == 0
    assert "solver preset 'fast', solver max_neighbors = 40" in capsys.readouterr().out
    with h5py.File(path, "r") as f:
        rec = json.loads(f.attrs["resumed_with"])
        reallocs = json.loads(f.attrs["reallocations"])
    assert rec[1]["solver_changes"] == {"cg_tol": [1e-8, 1e-4], "pressure_corrections": [2, 1],
                                        "max_neighbors": [0, 40]} and rec[1]["t_end"] == 0.0075
    assert reallocs[-1]["max_neighbors"] == 40 and reallocs[-1]["time"] == pytest.approx(0.005)
    again = jslug.load(path)
    assert again.scene.solver.cg_tol == 1e-4 and again.scene.t_end == 0.0075
    assert again.diagnostics["time"][-1] == pytest.approx(0.0075)
    # a complete run refuses settings it would not use
    with pytest.raises(ValueError, match="complete to t = 0.0075 s, so the changed solver settings"):
        jslug.resume(path, solver={"max_cg_iter": 50})


def test_resumed_hybrid_run_reproduces_the_uninterrupted_one(tmp_path):
    """A hybrid run stopped while the model is engaged resumes with its inner part parked
    again and follows the uninterrupted run."""
    sc = jslug.scenes.horizontal_slug("coarse", L0=0.3, P=2e3, f=0.02, dt=2.5e-4, output_interval=0.0025,
                                      t_end=0.015, hybrid=True)
    whole = jslug.simulate(sc)
    path = tmp_path / "h.h5"
    first = jslug.simulate(sc, t_end=0.0075, out=path)
    assert first.diagnostics["hybrid_engaged"][-1] == 1  # stopped with the model on
    res = jslug.resume(path)
    assert res.status == "completed"
    d, w = res.diagnostics, whole.diagnostics
    assert np.all(d["hybrid_engaged"][3:] == 1)
    np.testing.assert_allclose(d["time"], w["time"], rtol=0, atol=1e-12)
    for key in ("front_position", "tail_position", "front_velocity", "kinetic_energy", "fluid_volume", "n_parked"):
        np.testing.assert_allclose(d[key], w[key], rtol=1e-6, err_msg=key)


def test_a_stalled_solve_on_a_grid_of_hats_is_told_about_axial_hats():
    """A pressure solve that stalls with the coarse grid across the conduit (a D/d = 20 Sec. 4 run
    at t = 0.1065 s: more iterations and a looser tolerance did not help, axial hats did) gets that
    advice, and where the coarse space already has axial hats only it does not."""
    from jslug.status import Status, describe_fault
    wide = jslug.scenes.horizontal_slug("sec4-p1e5", L0=0.05, d=0.0005)
    assert wide.coarse_grid()[1] == 3
    fault = np.array([25435, 0, int(Status.CG_NOT_CONVERGED)])
    assert "solver.coarse_nodes_across = 1" in describe_fault(fault, wide)
    assert "--solver-option KEY=VALUE" in describe_fault(fault, wide)
    axial = wide.replace(solver={"coarse_nodes_across": 1})
    assert "coarse_nodes_across" not in describe_fault(fault, axial)


def test_a_file_holding_its_last_good_state_twice_resumes_from_the_first(tmp_path):
    """An older jslug stored a failed run's last good state a second time when the failure came in
    the first step after an output (two outputs at one time); a resume drops the copy and its
    outputs' times rise strictly."""
    import h5py
    path = tmp_path / "dup.h5"
    jslug.simulate(_scene(), t_end=0.005, out=path)
    with h5py.File(path, "a") as f:  # the older file: its last output once more
        for group in ("snapshots", "diagnostics"):
            for ds in f[group].values():
                ds.resize(ds.shape[0] + 1, axis=0)
                ds[-1] = ds[-2]
    last = jslug.load(path).diagnostics["time"][-2:]
    assert last[0] == last[1] == pytest.approx(0.005)
    res = jslug.resume(path, t_end=0.0075)
    t = res.diagnostics["time"]
    assert res.status == "completed" and np.all(np.diff(t) > 0) and t[-1] == pytest.approx(0.0075)
    assert len(t) == 4 and len(res.snapshots["x"]) == 4
