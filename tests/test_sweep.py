"""Batch sweeps (jslug.sweep): members equal single runs, capacities grow for the batch,
failed members are marked while the others finish, bad input is named, HDF5 round trip,
the batch axis shards over two host devices, and a sweep farmed out to a Dask cluster of
two worker processes equals the local one (a lost task fails only its own members). The hybrid model in a sweep is tested in
tests/test_hybrid.py (against its frictional slug's single run)."""
import json
import os
import subprocess
import sys
import textwrap
from concurrent.futures import Future, ThreadPoolExecutor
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


@pytest.mark.xdist_group("farm")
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


# the farm-out tests run the failed-member test's scene in batches of two members: the same
# compiled program (this worker's jit cache; the Dask workers read it from the session's
# persistent compilation cache, which they inherit through the environment)
FARM_P = [2e3, 3e3, 4e3, 5e7]


@pytest.fixture(scope="module")
def farm_local():
    sc = _scene(solver=jslug.Solver())
    return sc, jslug.sweep(sc, P=FARM_P, batch_size=2, validate_members=False)


def _assert_same_members(got, ref, members):
    for key in ref.diagnostics:
        np.testing.assert_array_equal(got.diagnostics[key][:, members], ref.diagnostics[key][:, members], err_msg=key)
    for key in ref.summary:
        np.testing.assert_array_equal(got.summary[key][members], ref.summary[key][members], err_msg=key)


@pytest.mark.xdist_group("farm")
def test_sweep_farmed_out_to_a_dask_cluster_equals_the_local_sweep(farm_local):
    from dask.distributed import Client, LocalCluster
    sc, ref = farm_local
    assert ref.status == ["completed"] * 3 + ["failed"]
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        # batch_size from the cluster: 4 members over 2 workers, one task each
        res = jslug.sweep(sc, P=FARM_P, executor=client, validate_members=False)
    assert res.timing["tasks"] == 2 and res.timing["batches"] == 2
    # the member that fails on the second worker is marked with its diagnosis; its
    # batch mate on that worker and the first worker's members finish
    assert res.status == ref.status and res.faults == ref.faults
    assert "CFL" in res.faults[3]
    assert res.diagnostics["time"][-1, 2] == pytest.approx(sc.t_end)
    _assert_same_members(res, ref, [0, 1, 2, 3])


class _LosesATask:
    """A concurrent.futures executor whose task for the members from P = 4e3 Pa on is lost."""

    def __init__(self, pool, lose_all=False):
        self.pool, self.lose_all = pool, lose_all

    def submit(self, fn, *args):
        if self.lose_all or args[1]["P"][0] == 4e3:
            f = Future()
            f.set_exception(ConnectionError("worker tcp://10.0.0.7:4011 lost"))
            return f
        return self.pool.submit(fn, *args)


@pytest.mark.xdist_group("farm")
def test_a_lost_task_fails_its_own_members_and_bad_executors_are_named(farm_local):
    sc, ref = farm_local
    with ThreadPoolExecutor(2) as pool:
        res = jslug.sweep(sc, P=FARM_P, batch_size=2, executor=_LosesATask(pool), validate_members=False)
        assert res.status == ["completed", "completed", "failed", "failed"]
        assert res.faults[:2] == ["", ""]
        assert all("ConnectionError: worker tcp://10.0.0.7:4011 lost" in f for f in res.faults[2:])
        _assert_same_members(res, ref, [0, 1])
        assert np.all(np.isnan(res.diagnostics["front_position"][:, 2:]))
        assert np.all(np.isnan(res.summary["front_velocity"][2:]))
        with pytest.raises(RuntimeError, match="every task of the sweep failed.*ConnectionError"):
            jslug.sweep(sc, P=FARM_P, batch_size=2, executor=_LosesATask(pool, lose_all=True), validate_members=False)
        # a thread pool: batch_size defaults to the members split over its two workers
        res = jslug.sweep(sc, P=FARM_P, executor=pool, validate_members=False)
    assert res.timing["tasks"] == 2
    _assert_same_members(res, ref, [0, 1, 2, 3])
    with pytest.raises(TypeError, match="executor must have a concurrent.futures-style submit"):
        jslug.sweep(sc, P=FARM_P, executor=object())


def test_a_farmed_out_slug_length_sweep_keeps_the_longest_members_slots():
    """Each task of an L0 sweep gets the whole sweep's particle slots (the longest member's),
    as a local batch does, so the merged result equals the local sweep in batches of one bit
    for bit. With its own longest member's slots, the short slug's task differed by up to
    2.3e-9 relative in the front velocity (measured). The volume alone differs by round-off
    (4.2e-16 measured): each task takes its volume reference (the median interior kernel sum)
    from its own first member, a local sweep from the sweep's first."""
    sc = _scene(solver=jslug.Solver(), output_interval=0.001)
    L0s, Ps = [0.06, 0.1], [3e3, 2e3]
    ref = jslug.sweep(sc, L0=L0s, P=Ps, batch_size=1)
    with ThreadPoolExecutor(2) as pool:
        res = jslug.sweep(sc, L0=L0s, P=Ps, executor=pool)
    assert res.timing["tasks"] == 2 and res.status == ref.status == ["completed", "completed"]
    for key in ref.diagnostics:
        if key == "fluid_volume":
            np.testing.assert_allclose(res.diagnostics[key], ref.diagnostics[key], rtol=1e-14, atol=0)
        else:
            np.testing.assert_array_equal(res.diagnostics[key], ref.diagnostics[key], err_msg=key)


def test_a_choice_shared_by_the_members_stays_a_cond_under_vmap():
    """Inside a sweep's vmap (``members_axis``), ``shared_across_members`` makes a per-member flag
    the members' common one, so a ``lax.cond`` on it runs one branch (the preconditioner's
    refresh); a batched flag alone turns the cond into a select, which runs both."""
    import jax
    import jax.numpy as jnp
    from jslug.step import stages

    def chunk(flag, x):
        with stages.members_axis("m"):
            pred = stages.shared_across_members(flag)
        return jax.lax.cond(pred, lambda: x * 2.0, lambda: x + 1.0)

    def plain(flag, x):
        return jax.lax.cond(flag, lambda: x * 2.0, lambda: x + 1.0)

    flags, x = jnp.array([False, True, False]), jnp.arange(3.0)
    prims = lambda f: {e.primitive.name for e in jax.make_jaxpr(jax.vmap(f, axis_name="m"))(flags, x).jaxpr.eqns}
    assert "cond" in prims(chunk) and "select_n" not in prims(chunk)
    assert "cond" not in prims(plain)
    np.testing.assert_array_equal(jax.vmap(chunk, axis_name="m")(flags, x), 2.0 * x)   # any member: all
    np.testing.assert_array_equal(jax.vmap(chunk, axis_name="m")(~jnp.ones(3, bool), x), x + 1.0)
    assert stages.shared_across_members(flags) is flags   # outside the context: unchanged
