"""Horizontal slug (D = 0.01 m, L0 = 1 m, f = 0.02): front velocity against (B1).

Only the early phase is asserted: beyond about 10 ms at P = 1e5 Pa the
contact lines (free surface meeting a wall at the tail and front corners)
drift into the walls and the tail goes unstable at this coarse resolution (an
open problem recorded in the README and issue 2's note). The long test is an
xfail(strict) so it reports when that is fixed.
"""
import numpy as np
import pytest

import jslug
from jslug.oned import tanh_velocity


def _check_run(r, sc, t_min, tol):
    d = r.diagnostics
    t = d["time"]
    ub1 = np.asarray(tanh_velocity(t, P=sc.P, L0=1.0, f=sc.f, D=sc.D, rho=sc.rho))
    sel = t >= t_min
    assert sel.sum() >= 3
    rel = np.abs(d["front_velocity"][sel] - ub1[sel]) / ub1[sel]
    assert rel.max() < tol, rel
    vol = d["fluid_volume"]
    assert np.max(np.abs(vol / vol[0] - 1)) < 1e-2
    x = r.snapshots["x"]
    assert np.all(x[..., 1] > 0) and np.all(x[..., 1] < sc.D)  # no particle crossed a wall
    assert np.all(np.isfinite(x))
    assert r.status == "completed"


def test_front_velocity_follows_b1_early_phase_p1e5():
    sc = jslug.scenes.horizontal_slug("coarse", t_end=0.008, output_interval=0.001)
    r = jslug.simulate(sc)
    _check_run(r, sc, t_min=0.002, tol=0.03)
    # particle count conserved: volume N V is exact, the kernel-based volume drifts little
    assert r.snapshots["active"].sum(axis=1).min() == r.snapshots["active"].sum(axis=1).max()


def test_front_velocity_follows_b1_early_phase_p1e6():
    sc = jslug.scenes.horizontal_slug("coarse", P=1e6, dt=2e-5, t_end=0.003, output_interval=0.0005)
    r = jslug.simulate(sc)
    _check_run(r, sc, t_min=0.001, tol=0.03)


@pytest.mark.xfail(strict=True, reason="contact-line drift at the tail/front corners destabilises "
                   "the coarse slug after ~13 ms (open, see README 'Known limitations')")
def test_front_velocity_follows_b1_over_one_slug_length():
    sc = jslug.scenes.horizontal_slug("coarse", t_end=0.12, output_interval=0.005)
    r = jslug.simulate(sc, throw=False)
    assert r.status == "completed", r.fault
    d = r.diagnostics
    sel = (d["front_position"] - d["front_position"][0] < 1.0) & (d["time"] > 0.005)
    ub1 = np.asarray(tanh_velocity(d["time"], P=sc.P, L0=1.0, f=sc.f, D=sc.D))
    assert np.max(np.abs(d["front_velocity"][sel] / ub1[sel] - 1)) < 0.03
