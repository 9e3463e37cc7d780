"""Gradients of whole SPH runs (jslug.gradients) against central finite differences.

A short slug (L0 = 0.1 m, D = 0.01 m, 7 rows, 420 particles) under P = 2 kPa, with
friction and gravity on a slight incline and a monitor point inside it, runs 160
steps in checkpointed chunks. The derivatives in P, f and theta of four outcomes must
match central differences, and checkpointing must not change them. The outcomes are
the front velocity after 8 mm of travel, the final inner length, the final monitor
pressure (Eq. 14) and the final kinetic energy.

The run has discrete events (free-surface flags, the particles that are the front).
A difference step must stay below the perturbation that flips one. In P (measured):
the final inner length jumps between P - 0.28 Pa and P - 0.375 Pa (at steps of
0.375 to 1.5 Pa its central difference is off by 3 % to 0.7 %, as 1/step), and the
front velocity between P + 3 Pa and P + 4 Pa (at 4 Pa its difference is 9 times the
derivative). Below 0.28 Pa the differences are smooth: the step in P is 0.125 Pa, and
the test checks that it crosses no event (the step 0.0625 Pa gives the same
difference). f agrees to 5.7e-8 at steps of 2e-5 to 8e-5; theta's inner length, whose
derivative is small, scatters from 1.1e-7 to 6.6e-7 with the step (the run's round-off).

The pressure solves run to cg_tol = 1e-11. At the presets' 1e-8 the solver's own error
varies smoothly with the parameters and the differences see it where the implicit
derivative does not: the monitor pressure's derivative in f then differed from the central
difference by 6.5e-8 to 7.4e-8 at every step from 8e-5 down to 2e-5 (it converges to that
offset, so it is not the difference's truncation); at 1e-11, 1e-8 or less.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jslug
from jslug import gradients

# the module's tests share module-scoped runs (fixtures) and compiled steps: one worker runs
# them all, so a fixture is not computed twice in two workers
pytestmark = pytest.mark.xdist_group("run_gradients")


EFFECTS = ("gravity", "free_surface", "shifting", "drive", "friction", "viscosity", "monitors")


def _scene(**kw):
    kw.setdefault("f", 0.05)
    kw.setdefault("t_end", 0.04)
    sc = jslug.scenes.horizontal_slug("coarse", L0=0.1, P=2e3, theta=0.05, dt=2.5e-4,
                                      output_interval=0.005, monitors=[(0.05, 0.002)], effects=EFFECTS, **kw)
    return sc.replace(solver=dataclasses.replace(sc.solver, cg_tol=1e-11))


@pytest.fixture(scope="module")
def run():
    sc = _scene()
    fn, q0 = gradients.run_function(sc, chunk=20)

    def both(q):
        h = fn(q)
        return h, _outcomes(h)
    return sc, jax.jit(both), fn, q0


def _outcomes(h):
    return jnp.stack([gradients.front_velocity_at_travel(h, 0.008), h.inner_length[-1], h.monitor_p[-1, 0],
                      h.kinetic_energy[-1]])


def test_run_is_real_and_healthy(run):
    sc, fn, _, q0 = run
    h, out = fn(q0)
    gradients.check(h)
    travel = float(h.front_position[-1] - h.front_position[0])
    assert travel > 0.01  # the crossing at 8 mm lies inside the run
    assert np.all(np.diff(np.asarray(h.t)) > 0)
    assert np.all(np.isfinite(np.asarray(out)))
    assert float(h.monitor_p[-1, 0]) > 0.5 * sc.P  # the monitor sits in the driven slug


@pytest.fixture(scope="module")
def jacobian(run):
    _, _, raw, q0 = run
    return jax.jit(jax.jacrev(lambda q: _outcomes(raw(q))))(q0)


def test_jacobian_matches_central_differences(run, jacobian):
    sc, fn, raw, q0 = run
    jac = jacobian
    # measured |AD / FD - 1| at these steps with the compatible scheme, per outcome (front
    # velocity, inner length, monitor pressure, kinetic energy): P 8e-10, 1.1e-8, 1.5e-8, 3e-10
    # (the old step of 1.5 Pa crossed the inner-length event: 7e-3); f 3.4e-8, 3.1e-8, 3e-9,
    # 1e-9 (at 8e-5 and 2e-5 up to 8e-9 and 5.7e-8: the difference's noise); theta 4.4e-8,
    # 6.6e-7, 1.2e-8, 1.5e-9. The inner length's derivative in theta is small (1.6e-4 m/rad):
    # its difference over 2 h is 1.2e-8 m, and the run's round-off scatters it by 8e-15 m
    # (1.1e-7, 6.6e-7 and 4.4e-7 at steps of 8e-5, 4e-5 and 2e-5). Asserted per outcome
    steps = {"P": 0.125, "f": 4e-5, "theta": 4e-5}
    rtol = {"P": [5e-8] * 4, "f": [1e-7] * 4, "theta": [1.5e-7, 1.5e-6, 1.5e-7, 1.5e-7]}

    def central(nm, h):
        qp, qm = dict(q0), dict(q0)
        qp[nm] += h
        qm[nm] -= h
        return (np.asarray(fn(qp)[1]) - np.asarray(fn(qm)[1])) / (2 * h)

    out0 = np.asarray(fn(q0)[1])
    for nm in ("P", "f", "theta"):
        fd = central(nm, steps[nm])
        ad = np.asarray(jac[nm])
        assert np.all(np.isfinite(ad)), nm
        half = central(nm, steps[nm] / 2)
        if nm == "P":
            # no event lies within the step: half the step gives the same difference (a jump J
            # crossed by one of them would shift it by J / (2 h); the 0.375 Pa step's was 3e-2);
            # measured 2.3e-7 (the inner length: the half step's difference carries twice the
            # round-off), asserted 5e-7
            np.testing.assert_allclose(half, fd, rtol=5e-7, err_msg="P: event in the step")
        # the difference's own round-off e (about |FD(h/2) - FD(h)|, as FD(h/2) carries about
        # 2e) is added to the bound: a change of round-off alone took the inner length's
        # |AD / FD - 1| in P from 1.1e-8 to 5.2e-8 (against 5e-8) while FD(h/2) moved from
        # FD(h) by 1.5e-7
        # and the outcomes' own round-off r, which moves the difference by up to 2 r / (2 h):
        # the inner length moved by 1.9e-15 m (2.1e-14 of it) with a round-off change (the
        # regularised inverse's new eigenvalue-gap formula), its difference in P by 1.3e-7 of itself at
        # h = 0.0625 Pa, while FD(h/2) and FD(h) moved together (|FD(h/2) - FD(h)| fell
        # from 1.5e-7 to 1.3e-9 of FD): r is taken as 5e-14 of each outcome
        roundoff = 2 * 5e-14 * np.abs(out0) / (2 * steps[nm]) / np.abs(fd)
        allowed = np.asarray(rtol[nm]) + 2 * np.abs(half - fd) / np.abs(fd) + roundoff
        err = np.abs(ad - fd) / np.abs(fd)
        print(nm, "|AD/FD - 1|:", err, "allowed:", allowed)
        assert np.all(err <= allowed), (nm, err, allowed)
    # signs that physics fixes: more drive is faster and raises the pressure in the slug;
    # friction and a steeper rise slow the slug
    assert float(jac["P"][0]) > 0 and float(jac["P"][2]) > 0
    assert float(jac["f"][0]) < 0 and float(jac["theta"][0]) < 0


def test_forward_mode_matches_reverse_mode(run, jacobian):
    # one jvp along a direction in (P, f, theta), against the reverse-mode Jacobian's columns
    # combined the same way. The run starts on a lattice, where Gamma is isotropic: the square
    # roots there once had infinite derivatives, and a forward-mode derivative of an 18-row slug's
    # run was NaN from its first step
    _, _, raw, q0 = run
    dq = {"P": 1.0, "f": 1e-2, "theta": 1e-2}
    t = jax.jit(lambda q: jax.jvp(lambda u: _outcomes(raw(u)), (q,), (dq,))[1])(q0)
    t = np.asarray(t)
    combined = sum(dq[nm] * np.asarray(jacobian[nm]) for nm in dq)
    assert np.all(np.isfinite(t))
    # measured 3.8e-14 to 4.8e-12 relative per outcome; asserted 1.5e-11
    np.testing.assert_allclose(t, combined, rtol=1.5e-11, atol=0)


def test_checkpointing_does_not_change_the_gradient(run, jacobian):
    # one reverse pass of a weighted sum of the outcomes (each scaled by its value), against
    # the same combination of the checkpointed Jacobian's rows
    sc, fn, _, q0 = run
    _, out = fn(q0)
    w = 1.0 / np.abs(np.asarray(out))
    raw_nc, _ = gradients.run_function(sc, chunk=20, checkpoint=False)
    g_nc = jax.jit(jax.grad(lambda q: jnp.sum(jnp.asarray(w) * _outcomes(raw_nc(q)))))(q0)
    for nm in q0:
        g_ck = float(np.sum(w * np.asarray(jacobian[nm])))
        # measured 8.1e-11 (P), 1.7e-11 (f), 6.8e-12 (theta); asserted 3e-10
        np.testing.assert_allclose(float(g_nc[nm]), g_ck, rtol=3e-10, atol=0, err_msg=nm)


def test_run_function_rejects_bad_settings():
    sc = _scene()
    with pytest.raises(ValueError, match="chunk"):
        gradients.run_function(sc, chunk=7)
    with pytest.raises(ValueError, match="adaptive_dt"):
        gradients.run_function(sc.replace(solver=dict(adaptive_dt=True)))
    fn, q0 = gradients.run_function(sc, t_end=0.005, chunk=20)
    with pytest.raises(ValueError, match="unknown parameter"):
        fn({"rho": 1000.0})
