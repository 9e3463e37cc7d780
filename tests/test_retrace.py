"""Another P or f (traced Params) reuses the compiled step: no retrace."""
import jax
import numpy as np
import pytest

import jslug
from jslug import step as step_mod
from jslug.scene import Solver


# both tests in one worker: the second's first run reuses the first's compiled step
pytestmark = pytest.mark.xdist_group("retrace")


def _scene(P, f):
    # the same scene as the end-to-end test in test_neighbors.py (so the compiled code may be shared)
    return jslug.scenes.horizontal_slug("coarse", L0=0.03, P=P, f=f, dt=5e-5, t_end=0.002,
                                        output_interval=0.001, solver=Solver(),
                                        effects=("gravity", "free_surface", "shifting", "drive", "friction"))


def test_no_retrace_for_new_params():
    first = jslug.simulate(_scene(2e4, 0.02))
    n = step_mod.TRACES["step"]
    assert n >= 1  # the counter does count traces (at least once in this session)
    second = jslug.simulate(_scene(1e4, 0.05))
    assert step_mod.TRACES["step"] == n
    third = jslug.simulate(_scene(3e4, 0.0))  # f = 0 but friction declared: still the same structure
    assert step_mod.TRACES["step"] == n
    for r in (first, second, third):
        assert r.status == "completed", r.fault
    # the parameters did reach the traced step: different P, different motion
    x1, x2, x3 = (r.snapshots["x"][-1] for r in (first, second, third))
    x0 = first.snapshots["x"][0]
    d1 = np.mean(x1[:, 0] - x0[:, 0])
    d2 = np.mean(x2[:, 0] - x0[:, 0])
    d3 = np.mean(x3[:, 0] - x0[:, 0])
    assert d2 < d1 < d3
    assert d1 > 0


def test_structure_change_does_retrace():
    """The counter is live: a change of static structure (here the declared effects) traces again."""
    sc = _scene(2e4, 0.02)
    jslug.simulate(sc)
    n = step_mod.TRACES["step"]
    sc2 = sc.replace(effects=("gravity", "free_surface", "drive", "friction"))  # no shifting
    # traced, not compiled (what the counter counts is the trace)
    cfg2, prm2, x2, v2, act2 = sc2.build()
    init, step = step_mod.make_step(cfg2)
    jax.eval_shape(step, jax.eval_shape(init, x2, v2, act2, prm2), prm2)
    assert step_mod.TRACES["step"] > n


def test_end_off_the_output_grid_reuses_the_compiled_chunk():
    """t_end between two output times: the last, shorter chunk takes the first steps of the
    full chunks' program (no new trace, no new compile) and stops exactly at t_end."""
    full = jslug.simulate(_scene(2e4, 0.02))           # to 0.002 s: two chunks of 20 steps
    n = step_mod.TRACES["step"]
    part = jslug.simulate(_scene(2e4, 0.02).replace(t_end=0.0015))  # 20 steps, then 10
    assert step_mod.TRACES["step"] == n
    assert part.status == "completed", part.fault
    assert part.diagnostics["time"][-1] == pytest.approx(0.0015, abs=1e-12)
    # the 30 steps taken, and only those (the untaken rows of the last chunk are dropped),
    # are the full run's first 30, step for step
    assert len(part.steps["t"]) == 30
    for k in ("t", "dt", "cg_iters", "cg_residual"):
        np.testing.assert_array_equal(part.steps[k], full.steps[k][:30])
    np.testing.assert_array_equal(part.snapshots["x"][1], full.snapshots["x"][1])
    assert not np.array_equal(part.snapshots["x"][2], full.snapshots["x"][1])  # it moved on
