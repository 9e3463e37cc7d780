"""Batch sweeps (jslug.sweep): members equal single runs, capacities grow for the batch,
failed members are marked while the others finish, bad input is named, HDF5 round trip,
and the batch axis shards over two host devices. The hybrid model in a sweep is tested in
tests/test_hybrid.py (against its frictional slug's single run)."""
import json
import os
import subprocess
import sys
import textwrap
from dataclasses import replace

import numpy as np
import pytest

import jslug

P_AXIS = [2e3, 3e3, 4e3]


def _scene(**kw):
    kw.setdefault("solver", jslug.Solver(max_neighbors=24))  # too small: the batch must grow it
    kw.setdefault("output_interval", 0.0025)
    return jslug.scenes.horizontal_slug("coarse", L0=0.1, P=2e3, f=0.02, dt=2.5e-4, t_end=0.01, **kw)


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    sc = _scene()
    res = jslug.sweep(sc, P=P_AXIS, travel=0.001)
    path = tmp_path_factory.mktemp("sweep") / "sweep.h5"
    res.save(path)
    return sc, res, path


@pytest.mark.xdist_group("sweep")
def test_members_equal_single_runs(swept):
    sc, res, _ = swept
    assert res.status == ["completed"] * 3
    for b in (0, 2):
        single = jslug.simulate(sc.replace(P=P_AXIS[b]))
        for key in ("front_position", "front_velocity", "kinetic_energy", "fluid_volume"):
            np.testing.assert_allclose(res.diagnostics[key][:, b], single.diagnostics[key], rtol=1e-9, atol=1e-12,
                                       err_msg=key)
    # physics: more drive, faster front, at every output after the start
    u = res.diagnostics["front_velocity"][1:]
    assert np.all(np.diff(u, axis=1) > 0)


@pytest.mark.xdist_group("sweep")
def test_capacities_grew_for_the_batch(swept):
    _, res, _ = swept
    assert res.reallocations and res.reallocations[0]["max_neighbors"] > 24


@pytest.mark.xdist_group("sweep")
def test_summary_table_and_hdf5_round_trip(swept):
    _, res, path = swept
    assert "front_velocity_at_0.001m" in res.summary
    np.testing.assert_array_equal(res.summary["steps"], 40)  # 0.01 s at dt = 2.5e-4 s
    assert np.all(np.isfinite(res.summary["front_velocity_at_0.001m"]))
    tab = res.table()
    assert tab.count("\n") == 2 + 3 - 1 and "completed" in tab
    back = jslug.load_sweep(path)
    assert back.status == res.status
    np.testing.assert_array_equal(back.axes["P"], np.asarray(P_AXIS))
    np.testing.assert_array_equal(back.diagnostics["front_position"], res.diagnostics["front_position"])


def test_failed_member_is_marked_and_the_others_finish():
    sc = _scene(solver=jslug.Solver())
    res = jslug.sweep(sc, P=[2e3, 5e7], validate_members=False)
    assert res.status == ["completed", "failed"]
    assert "CFL" in res.faults[1] and res.faults[0] == ""
    assert res.diagnostics["time"][-1, 0] == pytest.approx(sc.t_end)
    assert res.diagnostics["time"][-1, 1] < sc.t_end


def test_slug_length_axis_and_fitted_beta():
    """L0 is swept with each member's particles in the longest member's slots (the rest
    inactive): members equal their own single runs, and the fitted beta is the one the
    holdup module gives for the member's history."""
    sc = _scene(solver=jslug.Solver(), output_interval=0.001)
    L0s, Ps = [0.06, 0.1], [3e3, 2e3]
    res = jslug.sweep(sc, L0=L0s, P=Ps, fit_beta=True)
    assert res.status == ["completed", "completed"]
    np.testing.assert_array_equal(res.summary["L0"], L0s)
    # the padded member (the shorter slug) against its own run; the longer one has the base's shapes
    for b, (L0, P) in list(enumerate(zip(L0s, Ps)))[:1]:
        member = sc.replace(blocks=[replace(sc.blocks[0], length=L0)], P=P)
        single = jslug.simulate(member, snapshots=False)
        for key in ("front_position", "front_velocity", "kinetic_energy"):
            np.testing.assert_allclose(res.diagnostics[key][:, b], single.diagnostics[key], rtol=1e-8, err_msg=key)
        fp, u, t = (single.diagnostics[k] for k in ("front_position", "front_velocity", "time"))
        fit = jslug.holdup.fit_beta(fp[1:] - fp[0], u[1:], t=t[1:], **jslug.holdup.model_parameters(single))
        assert np.isfinite(fit.beta)
        # the short run sheds next to nothing (beta 3.9e-8 measured), so its beta is compared
        # absolutely: the histories agree to 1e-8 and the fits to 1e-9 (measured 9.7e-10)
        assert res.summary["beta"][b] == pytest.approx(fit.beta, rel=1e-6, abs=1e-8)
    assert np.all(np.isfinite(res.summary["beta"]))


def test_bad_sweeps_are_named():
    sc = _scene(solver=jslug.Solver())
    with pytest.raises(ValueError, match="cannot sweep 'd'"):
        jslug.sweep(sc, d=[1e-3])
    with pytest.raises(ValueError, match="equal lengths"):
        jslug.sweep(sc, P=[1e3, 2e3], f=[0.02])
    with pytest.raises(jslug.SceneError, match="member 1"):
        jslug.sweep(sc, f=[0.02, -1.0])
    two = sc.replace(blocks=[sc.blocks[0], replace(sc.blocks[0], x0=0.2)])
    with pytest.raises(jslug.SceneError, match="sweeping L0 needs a scene with exactly one block.* 2 blocks"):
        jslug.sweep(two, L0=[0.05, 0.1])
    with pytest.raises(jslug.SceneError, match="L0 .* must be positive"):
        jslug.sweep(sc, L0=[0.05, -0.1])
    with pytest.raises(jslug.SceneError, match="fit_beta needs a slug scene"):
        jslug.sweep(jslug.scenes.hydrostatic_tank(t_end=0.01), nu=[0.0], fit_beta=True)


@pytest.mark.xdist_group("sweep")
def test_batch_shards_over_two_host_devices(swept):
    sc, res, _ = swept
    code = textwrap.dedent(f"""
        import json, numpy as np, jax, jslug
        assert len(jax.local_devices()) == 2
        sc = jslug.scenes.horizontal_slug("coarse", L0=0.1, P=2e3, f=0.02, dt=2.5e-4, t_end=0.01,
                                          output_interval=0.0025, solver=jslug.Solver(max_neighbors=24))
        r = jslug.sweep(sc, P={P_AXIS!r})
        print(json.dumps({{"devices": r.timing["devices"], "fp": r.diagnostics["front_position"].tolist()}}))
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["devices"] == 2
    np.testing.assert_allclose(np.asarray(got["fp"]), res.diagnostics["front_position"], rtol=1e-9)
