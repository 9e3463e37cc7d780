"""Hard cases stay numerically stable (issue 6).

Each run must finish with no NaN or Inf, no particle outside the walls, CG converged
at every step (under 10 cg_tol, below the iteration cap), the volume kept within a
stated bound (on runs with density relaxation also by liquid_area, a geometric measure
independent of the kernel sum), and, where theory exists, agree with it:
- droplets and isolated particles in free flight: Gamma is singular or nearly so
  (one particle, pairs, a three-particle chain); its regularised inverse must give
  zero or bounded pressure forces, and free fall is exact;
- a slug with interior particles under a drive pressure, in free flight along the pipe:
  the linear pressure and the acceleration P / (rho L) of a block;
- two nearly collinear chains meeting head on (a nearly singular Gamma, particles
  passing through one another): momentum changes by gravity alone;
- a one-row film on a floor: Gamma is rank one inside the film; it stays on the
  floor, and its ends spread no faster than a dam-break front;
- a slug shorter than the hybrid model's margin: the model never engages, and the
  run equals the full model's;
- a short slug that travels 20 times its length: it sheds a holdup film at the rate
  the holdup coefficient of Sec. 4.3 says, and what is left behind breaks up into
  droplets;
- a slug at 46 m/s (the paper's Sec. 5 impact speed) entering the elbow;
- a time step at the pre-run stability limit (CFL 0.5);
- float32 at P = 1e5 Pa.
P = 1e6 Pa (Sec. 4.1, case 2) is in tests/test_slug.py.
"""
import math

import jax.numpy as jnp
import numpy as np
import pytest

import jslug
from jslug.geometry import gravity_vector
from jslug.oned import tanh_velocity


def _healthy(r, walls=(), volume_tol=None):
    assert r.status == "completed", r.fault
    for key in ("x", "v", "p"):
        a = r.snapshots[key][r.snapshots["active"]]
        assert np.all(np.isfinite(a)), key
    s = r.scene.solver
    res = r.steps["cg_residual"] if r.steps and len(r.steps.get("cg_residual", [])) else r.chunks["cg_residual_max"]
    its = r.steps["cg_iters"] if r.steps and len(r.steps.get("cg_iters", [])) else r.chunks["cg_iters_max"]
    assert np.all(res <= 10 * s.cg_tol), np.max(res)
    assert np.all(its < s.max_cg_iter), np.max(its)
    x = r.snapshots["x"][r.snapshots["active"]]
    for wall in walls:
        assert np.all(np.asarray(wall.signed_distance(jnp.asarray(x))) >= 0)
    if volume_tol is not None:
        vol = r.diagnostics["fluid_volume"]
        assert np.max(np.abs(vol / vol[0] - 1)) < volume_tol, np.max(np.abs(vol / vol[0] - 1))


def liquid_area(x, d, D, r=0.7, e=0.25, cell=0.1):
    """Area (m^2) of the liquid in a straight pipe 0 < y < D, from particle positions x (n, 2).

    A volume measure independent of the kernel sum (which density relaxation drives and
    the 'fluid_volume' diagnostic reads): on a raster of cell d, the cells within r d of a
    particle (r = 0.7: the discs cover the hexagonal lattice, which needs d / sqrt(3), and
    the gap of dy / 2 to the walls), eroded by e d where they border no wall, so that a free
    surface lies (r - e) d = 0.45 d beyond its outer particles: half a row spacing, where a
    lattice's own area ends (the initial slug's area is N V plus 0.5 %). A lone particle
    keeps 0.64 d^2 of its V = 0.87 d^2: the measure does not hold for droplets.
    """
    c = cell * d
    m = r + e + 2 * cell
    x0, y0 = x[:, 0].min() - m * d, 0.5 * (D - np.ceil(D / c) * c)
    nx, ny = int(np.ceil((np.ptp(x[:, 0]) + 2 * m * d) / c)) + 1, int(np.ceil(D / c))
    k, ke = int(np.ceil(r / cell)) + 1, int(np.ceil(e / cell))
    off = np.stack(np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1)), -1).reshape(-1, 2)
    cells = (np.floor((x - [x0, y0]) / c).astype(np.int64)[:, None, :] + off).reshape(-1, 2)
    near = np.sum(((cells + 0.5) * c + [x0, y0] - np.repeat(x, len(off), axis=0)) ** 2, axis=1) <= (r * d) ** 2
    near &= (cells[:, 1] >= 0) & (cells[:, 1] < ny)
    # the cells beyond the walls count as covered (the erosion stops at the walls)
    grid = np.ones((nx + 2 * ke, ny + 2 * ke), bool)
    grid[:ke] = grid[nx + ke:] = False
    inside = np.zeros((nx, ny), bool)
    inside[cells[near, 0], cells[near, 1]] = True
    grid[ke:nx + ke, ke:ny + ke] = inside
    for i in range(-ke, ke + 1):
        for j in range(-ke, ke + 1):
            if (i * i + j * j) * cell * cell <= e * e:
                inside &= grid[ke + i:nx + ke + i, ke + j:ny + ke + j]
    return inside.sum() * c * c


def liquid_area_change(r, outputs=slice(None)):
    """liquid_area / its initial value - 1 at the outputs of a straight-pipe run."""
    x, act = r.snapshots["x"], r.snapshots["active"]
    a = np.array([liquid_area(np.asarray(x[k][act[k]], float), r.scene.d, r.scene.D) for k in range(len(x))])
    return (a / a[0] - 1)[outputs]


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
    # zero to round-off: the compatible scheme's increment solve leaves 4.7e-16 Pa at the
    # droplet's one interior particle (measured; the paper's scheme gives exactly 0), where
    # rho g d is 9.8 Pa
    assert np.max(np.abs(r.snapshots["p"][-1])) <= 1e-12 * sc.rho * sc.g * d


def test_driven_slug_accelerates_as_a_block_with_a_linear_pressure():
    """Free flight with interior particles and a nonzero pressure: a 0.1 m slug at rest in a
    horizontal pipe, P = 2 kPa on its tail and no gravity, friction, shifting or viscosity.

    For short times the flow is a uniform acceleration, so the pressure is harmonic
    between the faces: linear from P at the tail to 0 at the front, and the slug
    accelerates at a = P / (rho L) (Eq. B1 at u = 0, f = 0). L is the distance between
    the outermost tail and front particles: (round(L0 / d) + 1/2) d = 1.0145 L0 here (a
    block row holds round(L0 / d) + 1 particles, the odd rows d/2 further out); against
    L0 itself a is 1.3 % low.
    """
    L0, P = 0.1, 2e3
    sc = jslug.scenes.horizontal_slug("coarse", L0=L0, P=P, f=0.0, theta=0.0, dt=2.5e-4, t_end=0.0025,
                                      output_interval=0.00125, effects=("free_surface", "drive"))
    r = jslug.simulate(sc)
    _healthy(r, sc.get_conduit().walls)
    for k in range(1, len(r.times)):
        x, v, p, surf = (r.snapshots[q][k] for q in ("x", "v", "p", "surface"))
        s = x[:, 0]
        L = s.max() - s.min()
        assert L == pytest.approx((round(L0 / sc.d) + 0.5) * sc.d, rel=1e-3)
        # measured 4.0e-3 P (3.8e-3 farther than 3 d from both faces); asserted 1.2e-2 P
        interior = ~surf
        assert interior.sum() == 420  # all but the two face columns
        p_lin = P * (1 - (s - s.min()) / L)
        err = np.max(np.abs(p - p_lin)[interior]) / P
        assert err < 1.2e-2, err
        # measured a / (P / (rho L)) - 1 = 1.5e-3; asserted 5e-3
        a = np.mean(v[:, 0]) / r.times[k]
        assert a == pytest.approx(P / (sc.rho * L), rel=5e-3)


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
    kw = dict(L0=0.08, P=2e3, dt=2.5e-4, t_end=0.005, output_interval=0.0025)
    full = jslug.simulate(jslug.scenes.horizontal_slug("coarse", **kw))
    hyb = jslug.simulate(jslug.scenes.horizontal_slug("coarse", hybrid=True, **kw))
    _healthy(full, full.scene.get_conduit().walls)
    _healthy(hyb, hyb.scene.get_conduit().walls)
    assert np.all(hyb.diagnostics["hybrid_engaged"] == 0)
    for key in ("front_position", "front_velocity", "kinetic_energy"):
        np.testing.assert_allclose(hyb.diagnostics[key], full.diagnostics[key], rtol=1e-9, err_msg=key)


def test_nearly_collinear_chains_meet_head_on():
    """Two chains on nearly one line (y jitter 1e-6 d: Gamma nearly singular) fly into each
    other and their particles pass through one another, one pair exactly coinciding at
    step 15. Every particle is a surface particle, so p = 0 and free fall holds but for
    shifting (declared): it moves particles and interpolates their velocity over the
    move with the Gamma-corrected gradient of v, which a nearly singular Gamma could blow
    up. Where the streams interpenetrate, that gradient sees the 2 m/s jump between them
    over a particle spacing and a shift of up to 0.1 d; the velocities must stay within
    0.25 m/s of free fall (measured 0.13 m/s) and finite, also where two particles
    coincide (r = 0)."""
    d = 1e-3
    rng = np.random.default_rng(3)
    xa = np.stack([np.arange(5) * d, 1e-6 * d * rng.standard_normal(5)], 1)
    xb = np.stack([(10 + np.arange(5)) * d, 1e-6 * d * rng.standard_normal(5)], 1)
    xb[0, 1] = xa[4, 1]  # these two meet exactly at x = 7 d, t = 1.5 ms
    pos = np.concatenate([xa, xb])
    v0 = np.concatenate([np.tile([1.0, 0.0], (5, 1)), np.tile([-1.0, 0.0], (5, 1))])
    sc = jslug.Scene(name="head on", d=d, D=None, positions=pos, velocities=v0, particle_volume=d * d,
                     dt=1e-4, t_end=0.006, output_interval=0.0015,
                     effects=("gravity", "free_surface", "shifting"))
    r = jslug.simulate(sc)
    _healthy(r)
    g = np.asarray(gravity_vector(sc.g, 0.0))
    for k, t in enumerate(r.times):
        v = r.snapshots["v"][k]
        np.testing.assert_allclose(v, v0 + g * t, rtol=0, atol=0.25)
        assert np.max(np.abs(r.snapshots["p"][k])) < 1e-6
    # the chains went through each other: A's lead particle is well past the meeting point 7 d
    assert r.snapshots["x"][-1][4, 0] > 8.5 * d


def _moving_length(r):
    """Axial extent of the liquid that still moves with the slug (front minus the rear of
    the particles within 20 % of the front's speed), per output, m."""
    out = []
    for k in range(len(r.times)):
        x, v, act = (r.snapshots[q][k] for q in ("x", "v", "active"))
        uf = r.diagnostics["front_velocity"][k]
        moving = act & (v[:, 0] > 0.8 * uf)
        out.append((x[moving, 0].max() - x[moving, 0].min()) if moving.any() else 0.0)
    return np.asarray(out)


def _largest_piece_extent(x, link):
    """Axial extent (m) of the largest connected piece of the points x (M, 2), two points
    connected when closer than ``link``."""
    if len(x) == 0:
        return 0.0
    near = np.linalg.norm(x[:, None] - x[None], axis=-1) < link
    label = np.arange(len(x))
    while True:
        new = np.array([label[row].min() for row in near])
        if np.array_equal(new, label):
            break
        label = new
    big = np.bincount(label).argmax()
    return float(np.ptp(x[label == big, 0]))


def test_slug_travelling_twenty_lengths_sheds_holdup_and_breaks_up():
    """A 3 cm slug (7 rows) pushed by 2 kPa with wall friction travels 20 times its length.

    It leaves a holdup film behind it; by Sec. 4.3 the slug shortens by beta/(1-beta) per
    unit travel, with beta about 0.04 in the paper. Here the loss rate over the first 15
    lengths is checked against the measured 0.054 (below); the liquid left behind breaks up
    into droplets (detached particles) without blowing up; the step adapts to the
    accelerating slug (it gets faster as it gets shorter). The particle count is exact (no
    particle is dropped or made) and no particle leaves the pipe.

    At that rate the slug is mostly used up after about 20 lengths (measured with the compatible
    scheme: 77 % of the particles detached and 16 % still moving with the front at 25.1
    lengths; with the paper's scheme 78 % and 14-19 % at 21.2-21.6 lengths, varying between
    code versions). Before the projection guard (jslug/free_surface.py)
    this run stopped at about 16 lengths: the worn-down slug's ragged tail carried a mode the projection amplified
    every step, and a particle ran away.
    """
    L0 = 0.03
    sc = jslug.scenes.horizontal_slug("coarse", L0=L0, P=2e3, dt=1e-4, t_end=0.12, output_interval=0.005,
                                      solver=jslug.Solver(cg_tol=1e-6, density_relaxation=0.05, adaptive_dt=True))
    r = jslug.simulate(sc)
    # fluid_volume: measured 6.0e-4 (7.4e-4 with the paper's scheme); asserted 2.5e-3
    _healthy(r, sc.get_conduit().walls, volume_tol=2.5e-3)
    dg = r.diagnostics
    travel = dg["front_position"] - dg["front_position"][0]
    assert travel[-1] > 20 * L0, travel[-1] / L0
    n0 = int(r.snapshots["active"][0].sum())
    assert np.all(r.snapshots["active"].sum(axis=1) == n0)
    # the liquid area, independent of the kernel sum that density relaxation drives, while at
    # most 2 % of the particles are detached (the first 7 outputs, 1 L0 of travel): measured
    # 4.0e-2 (2.5e-2 with the paper's scheme; a 19-column slug, its faces roughen), asserted 7.5e-2. Later the droplets dominate
    # it (30 % less area at 78 % detached: a lone particle counts 0.64 d^2 of its 0.87 d^2); the
    # exact particle count stands there.
    whole = dg["n_detached"] <= 0.02 * n0
    assert whole[:7].all()
    area = liquid_area_change(r, whole)
    assert np.max(np.abs(area)) < 7.5e-2, np.max(np.abs(area))
    length = _moving_length(r)
    fit = (travel > 0) & (travel <= 15 * L0)
    slope = -np.polyfit(travel[fit], length[fit], 1)[0]
    # the rate is path-sensitive: a change of round-off, the CFL number (0.24, 0.25, 0.26) or the
    # output interval (4, 5, 6 ms) moves the ragged shedding. Over those five variants, with the
    # output-landing step clipped (before 2026-12-25) and split evenly (now): 0.0508-0.0585 and
    # 0.0498-0.0555 fitted to 15 lengths, mean 0.054; fitted to 20 lengths, where the slug is
    # mostly used up, 0.033-0.053 and 0.034-0.054, too scattered to check. Asserted within 15 %
    # of 0.054
    assert slope == pytest.approx(0.054, rel=0.15), slope
    # at that rate the slug is mostly used up after about 1 / slope lengths. The particles that
    # still move with the front (faster than 0.8 of its speed), counted: measured 21 of 133
    # (18 and 25 with the paper's scheme), asserted below a quarter; and the largest connected
    # piece of them (particles within 2 d of each other) shorter than 0.75 L0: measured 0.25 L0
    # (0.29 and 0.24).
    # The extent of all of them is no measure at the end: a piece shed at the slug's speed sets
    # it (0.52 L0; 1.8 L0 with a piece of 12 particles 1.5 L0 behind the front)
    fx, fv, fa = (r.snapshots[q][-1] for q in ("x", "v", "active"))
    with_front = fa & (fv[:, 0] > 0.8 * dg["front_velocity"][-1])
    assert with_front.sum() < 0.25 * n0, with_front.sum() / n0
    assert _largest_piece_extent(fx[with_front], 2 * sc.d) < 0.75 * L0
    assert dg["n_detached"][-1] > 0.5 * n0, dg["n_detached"][-1] / n0


def test_slug_at_46_m_per_s_enters_the_elbow():
    """A 0.3 m slug at the paper's impact speed, 46 m/s (Sec. 5), driven by 1 bar, runs into
    the long-radius elbow of the Bozkus layout (D = 0.1 m, 7 rows, D/d = 6) and out of it;
    the step adapts to the splash (dt at most 1e-4 s).

    Theory for bounds: the kinetic energy cannot grow by more than the drive's work P D dx
    (over at most the front's travel) plus the fall through the elbow; the impact pressure at the monitor (Eq. 15 average)
    is of the order rho u^2 (the paper's estimate, which it finds conservative); measured
    0.22 rho u^2 for a 0.4 m slug: the 5 ms average spans half its 9 ms passage.

    Before the projection guard (jslug/free_surface.py) a particle of the splash ran away
    at t = 17 ms at 7 rows, and 9 rows were the coarsest that passed; measured now at 7
    rows: monitor peak 0.23 rho u^2.
    """
    D, U0, L0 = 0.1, 46.0, 0.3
    d = D / (7 * math.sqrt(3) / 2)
    conduit, marks = jslug.scenes.bozkus_layout(D=D, L_main=1.2, L_up=0.3)
    s1 = marks["s_main0"] + 0.55
    pos = jslug.scenes.pipe_lattice(conduit.centreline, D, s1 - L0, s1, d)
    _, _, tang, _ = conduit.centreline.locate(jnp.asarray(pos))
    mon = (1.2 - 0.035, -0.09)
    sc = jslug.Scene(name="46 m/s into the elbow", d=d, D=D, conduit=conduit, positions=pos,
                     velocities=U0 * np.asarray(tang), P=1e5, f=0.02, theta=0.08, nu=0.02 * 1.5 * d * U0,
                     dt=1e-4, t_end=0.02, output_interval=0.001, monitors=[list(mon)],
                     effects=("gravity", "free_surface", "shifting", "drive", "bends", "friction", "viscosity",
                              "monitors"), solver=jslug.Solver(wall_gap=0.5, adaptive_dt=True))
    r = jslug.simulate(sc)
    _healthy(r, conduit.walls)
    dg = r.diagnostics
    assert dg["front_position"][-1] > marks["s_elbow1"], "the front did not get through the elbow"
    n = len(pos)
    V = sc.volume_per_particle
    ke0 = 0.5 * sc.rho * V * n * U0**2
    work = sc.P * D * (dg["front_position"] - dg["front_position"][0])  # the tail moves no further
    fall = sc.rho * V * n * sc.g * 1.0  # the elbow and outlet drop it by under a metre
    assert np.all(dg["kinetic_energy"] <= ke0 + work + fall), "kinetic energy grew past the work done on it"
    m = r.monitor()
    peak = np.nanmax(m["p_avg"])
    # measured 0.228 rho u^2 (one deterministic run); asserted within 15 %: a 5 ms average
    # of a splash sampled by the few particles near the point (the 0.4 m slug gave 0.22)
    assert peak / (sc.rho * U0**2) == pytest.approx(0.228, rel=0.15), peak / (sc.rho * U0**2)


def test_time_step_at_the_stability_limit():
    """dt at the pre-run CFL limit (0.5) runs stable and follows (B1) as a step four times
    smaller does (to 3 % from t = 5 ms: the first-order time error); 1 % past the limit is refused, naming dt and the fix."""
    kw = dict(L0=0.2, P=1e4, t_end=0.03)
    base = jslug.scenes.horizontal_slug("coarse", **kw)
    dt = base.max_stable_dt() * (1 - 1e-6)
    sc = base.replace(dt=dt, output_interval=10 * dt, t_end=100 * dt)
    r = jslug.simulate(sc)
    # density relaxation is on (the preset's rows fit the pipe): fluid_volume measured 7.1e-5,
    # asserted 2.5e-4; the liquid area (independent of the kernel sum) measured 3.6e-3, asserted 1.1e-2
    _healthy(r, sc.get_conduit().walls, volume_tol=2.5e-4)
    assert r.scene.solver.density_relaxation > 0
    area = liquid_area_change(r)
    assert np.max(np.abs(area)) < 1.1e-2, np.max(np.abs(area))
    fine = jslug.simulate(sc.replace(dt=dt / 4))
    t, u = r.diagnostics["time"], r.diagnostics["front_velocity"]
    sel = t >= 0.005  # the start-up (first outputs) differs by up to 4 %
    np.testing.assert_allclose(u[sel], fine.diagnostics["front_velocity"][sel], rtol=0.03)  # measured 1.8 %
    ub1 = np.asarray(tanh_velocity(t, P=sc.P, L0=0.2, f=sc.f, D=sc.D))
    assert np.max(np.abs(u[sel] / ub1[sel] - 1)) < 0.05
    with pytest.raises(jslug.SceneError, match=r"dt = .* past the stability estimate.*use dt <="):
        base.replace(dt=1.01 * base.max_stable_dt(), output_interval=1.01 * base.max_stable_dt()).validate()


def test_float32_slug_at_p1e5_stays_stable():
    """float32 (cg_tol 1e-5) at P = 1e5 Pa over 400 steps: stable, volume kept, and the
    front on (B1) within 3 % as in float64 (Sec. 4.1)."""
    sc = jslug.scenes.horizontal_slug("coarse", L0=0.2, t_end=0.02, output_interval=0.0025,
                                      solver="fast").replace(solver=dict(dtype="float32", cg_tol=1e-5))
    r = jslug.simulate(sc)
    # density relaxation is on (the fast preset keeps the scene's): fluid_volume measured 1.1e-4,
    # asserted 3.5e-4; the liquid area (independent of the kernel sum) measured 3.4e-3, asserted 1e-2
    _healthy(r, sc.get_conduit().walls, volume_tol=3.5e-4)
    assert r.scene.solver.density_relaxation > 0
    area = liquid_area_change(r)
    assert np.max(np.abs(area)) < 1e-2, np.max(np.abs(area))
    assert r.snapshots["x"].dtype == np.float32
    t, u = r.diagnostics["time"], r.diagnostics["front_velocity"]
    ub1 = np.asarray(tanh_velocity(t, P=sc.P, L0=0.2, f=sc.f, D=sc.D))
    sel = t >= 0.005
    assert np.max(np.abs(u[sel] / ub1[sel] - 1)) < 0.03
