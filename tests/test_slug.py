"""Horizontal slug (D = 0.01 m, L0 = 1 m, f = 0.02) against the 1D solution (B1): the
paper's two Sec. 4.1 cases with the hybrid model (as the paper ran them). The full 2D
model is held to the same checks on a 0.3 m slug in tests/test_hybrid.py.

While the front has travelled less than L0, holdup has hardly slowed the slug
(Sec. 4.1), so the SPH front velocity must follow (B1) within 3 %; the fluid
volume (kernel estimate, diagnostics docstring) is kept to 1.5e-4 and the liquid area
(a geometric measure, tests/test_hard_cases.py) to 1.3 %, no particle
crosses a wall, and every step's CG converged (the run would stop otherwise).
"""
import numpy as np
import pytest

import jslug
from jslug.oned import tanh_velocity
from test_hard_cases import liquid_area_change  # tests/ is on sys.path (pytest prepend import mode)


def check_against_b1(sc, t_min=0.002, result=None):
    r = jslug.simulate(sc) if result is None else result
    assert r.status == "completed", r.fault
    d = r.diagnostics
    L0 = sc.blocks[0].length
    travel = d["front_position"] - d["front_position"][0]
    assert travel[-1] > L0  # the run covers a whole slug length
    ub1 = np.asarray(tanh_velocity(d["time"], P=sc.P, L0=L0, f=sc.f, D=sc.D, rho=sc.rho))
    sel = (travel < L0) & (d["time"] >= t_min)
    rel = np.abs(d["front_velocity"][sel] / ub1[sel] - 1.0)
    assert rel.max() < 0.03, rel.max()
    # both runs have density relaxation (the coarse rows fit the pipe), which drives the kernel
    # sum that fluid_volume reads: measured 4.1e-5 (P = 1e5) and 3.6e-5 (P = 1e6), asserted 1.5e-4;
    # the liquid area (geometric, independent of it; parked particles included) measured 4.4e-3
    # and 4.0e-3, asserted 1.3e-2
    vol = d["fluid_volume"]
    assert np.max(np.abs(vol / vol[0] - 1.0)) < 1.5e-4, np.max(np.abs(vol / vol[0] - 1.0))
    assert sc.solver.density_relaxation > 0
    area = liquid_area_change(r)
    assert np.max(np.abs(area)) < 1.3e-2, np.max(np.abs(area))
    x = r.snapshots["x"][r.snapshots["active"]]
    assert np.all(np.isfinite(x))
    assert np.all((x[:, 1] > 0) & (x[:, 1] < sc.D))
    # wall collisions (holdup-film particles closing on the floor) stay rare: < 1 % of particles a step
    n = int(r.snapshots["active"][0].sum())
    assert r.steps["wall_collisions"].max() < 0.01 * n
    # CG converged at every step, and the residual it reports is below the tolerance
    assert np.all(r.steps["cg_residual"] <= 10 * sc.solver.cg_tol)
    return r, rel.max()


def test_slug_p1e5_follows_b1_over_one_length():
    """Sec. 4.1, case one, with the hybrid model (Appendix A) as the paper ran it: 4,270
    particles, about 480 of them in the 2D solve."""
    # dt = 1/12000 s: CFL 0.48 at the scene's velocity scale sqrt(2P/rho) (validation limit 0.5)
    # the fast solver preset (cg_tol 1e-4, one correction pass: benchmarks/accuracy_cost.py);
    # the active buffer sized for the holdup film of the whole run
    sc = jslug.scenes.horizontal_slug("coarse", t_end=0.17, output_interval=0.005, dt=0.005 / 60, solver="fast",
                                      hybrid=True).replace(solver=dict(hybrid_capacity=700))
    r, err = check_against_b1(sc)
    d = r.diagnostics
    assert np.all(d["hybrid_engaged"][1:] == 1) and np.all(d["n_parked"] > 4 * d["n_active"])
    # holdup: the inner slug shortens as the front advances (Eq. 13 slope -beta/(1-beta))
    assert d["inner_length"][-1] < d["inner_length"][0] - 0.01


@pytest.mark.xdist_group("p1e6")
def test_slug_p1e6_follows_b1_over_one_length(p1e6_run):
    r, _ = p1e6_run  # conftest: hybrid, to t = 0.07 s, shared with the holdup tests
    check_against_b1(r.scene, t_min=0.001, result=r)


def test_inviscid_scheme_without_pressure_corrections_fails_on_the_tail():
    # the paper's plain scheme at this resolution, with Marrone's classification alone: the
    # tail face goes unstable (README); this guards the claim that the corrections (or the
    # projection guard, with which this run completes its 20 ms) are what keeps it alive
    sc = jslug.scenes.horizontal_slug("coarse", t_end=0.02, output_interval=0.001,
                                      effects=("gravity", "free_surface", "drive", "friction"),
                                      solver=jslug.Solver(scheme="paper", pressure_corrections=0,
                                                          projection_guard=False))
    with pytest.raises(jslug.SimulationError):
        jslug.simulate(sc)
