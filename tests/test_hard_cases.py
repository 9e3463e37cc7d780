"""Hard cases stay numerically stable (issue 6, first part).

Each run must finish with no NaN or Inf, no particle outside the walls, CG converged
at every step, and, where theory exists, agree with it:
- droplets and isolated particles in free flight: Gamma is singular or nearly so
  (one particle, pairs, a three-particle chain); its regularised inverse must give
  zero or bounded pressure forces, and free fall is exact;
- a one-row film on a floor: Gamma is rank one inside the film; it stays on the
  floor, and its ends spread no faster than a dam-break front;
- a slug shorter than the hybrid model's margin: the model never engages, and the
  run equals the full model's.
"""
import numpy as np
import pytest

import jslug
from jslug.geometry import gravity_vector


def _healthy(r, walls=()):
    assert r.status == "completed", r.fault
    for key in ("x", "v", "p"):
        a = r.snapshots[key][r.snapshots["active"]]
        assert np.all(np.isfinite(a)), key
    assert np.all(r.steps["cg_residual"] <= 10 * r.scene.solver.cg_tol)
    x = r.snapshots["x"][r.snapshots["active"]]
    for wall in walls:
        assert np.all(np.asarray(wall.signed_distance(x)) >= 0)


def test_isolated_particles_and_droplets_fall_freely():
    d = 1e-3
    blob = np.stack(np.meshgrid(np.arange(3) * d, np.arange(3) * d), -1).reshape(-1, 2)
    pos = np.concatenate([
        blob,                                          # a 3 x 3 droplet
        [[0.02, 0.0]],                                 # an isolated particle: Gamma = 0
        [[0.04, 0.0], [0.04 + d, 0.0]],                # a pair: Gamma of rank one
        [[0.06, 0.0], [0.06 + d, 0.0], [0.06 + 2 * d, 0.0]],  # a chain
    ])
    v0 = np.tile([0.5, 0.2], (len(pos), 1))
    sc = jslug.Scene(name="free flight", d=d, D=None, positions=pos, velocities=v0, particle_volume=d * d,
                     dt=1e-4, t_end=0.02, output_interval=0.005, effects=("gravity", "free_surface"))
    r = jslug.simulate(sc)
    _healthy(r)
    g = np.asarray(gravity_vector(sc.g, 0.0))
    t = r.times[-1]
    # surface particles hold p = 0 and the velocity field is uniform (no divergence), so the
    # pressure is zero everywhere: exact free fall (Eq. 8 is exact for constant g)
    expect = pos + v0 * t + 0.5 * g * t * t
    np.testing.assert_allclose(r.snapshots["x"][-1], expect, rtol=0, atol=1e-10)
    assert np.max(np.abs(r.snapshots["p"][-1])) == 0.0


def test_one_row_film_on_a_floor_stays_on_it():
    d = 1e-3
    n = 40
    pos = np.stack([np.arange(n) * d, np.full(n, 0.5 * d)], axis=1)
    sc = jslug.Scene(name="film", d=d, D=0.01, positions=pos, particle_volume=d * d, dt=1e-4, t_end=0.05,
                     output_interval=0.01, effects=("gravity", "free_surface", "shifting"))
    r = jslug.simulate(sc)
    _healthy(r, sc.get_conduit().walls)
    v = r.snapshots["v"][-1]
    # the floor holds the film: vertical speeds stay a tenth of free fall over the run
    # (g t = 0.49 m/s); the open ends spread no faster than a dam-break front, 2 sqrt(g d)
    assert np.max(np.abs(v[:, 1])) < 0.1 * sc.g * sc.t_end, np.max(np.abs(v[:, 1]))
    assert np.max(np.abs(v[:, 0])) < 2 * np.sqrt(sc.g * d), np.max(np.abs(v[:, 0]))
    y = r.snapshots["x"][-1][:, 1]
    assert np.all((y > 0) & (y < 2 * d))


def test_slug_shorter_than_the_hybrid_margin_runs_as_the_full_model():
    kw = dict(L0=0.08, P=2e3, dt=2.5e-4, t_end=0.01, output_interval=0.0025)
    full = jslug.simulate(jslug.scenes.horizontal_slug("coarse", **kw))
    hyb = jslug.simulate(jslug.scenes.horizontal_slug("coarse", hybrid=True, **kw))
    _healthy(full, full.scene.get_conduit().walls)
    _healthy(hyb, hyb.scene.get_conduit().walls)
    assert np.all(hyb.diagnostics["hybrid_engaged"] == 0)
    for key in ("front_position", "front_velocity", "kinetic_energy"):
        np.testing.assert_allclose(hyb.diagnostics[key], full.diagnostics[key], rtol=1e-9, err_msg=key)
