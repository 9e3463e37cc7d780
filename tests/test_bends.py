"""Bent pipes (Sec. 5): centreline geometry, curved-wall mirrors, monitor points, the Bozkus layout.

Physics checks: a fluid at rest in a U-bend keeps the hydrostatic pressure; a slug
coasting round a 90-degree bend keeps its volume and energy, stays in the pipe and
carries the free-vortex pressure difference across the bend (the centripetal term
of the curved-wall Neumann condition); the coarse Sec. 5 layout runs through both
bends with the hybrid model on in the main pipe only.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jslug
from jslug import diagnostics, neighbors, scenes
from jslug.geometry import Centreline, PipeConduit
from jslug.scene import Scene, SceneError, load_scene

D = 0.1


def _layout():
    cl = Centreline(start=(-1.0, 0.0), heading=0.0,
                    pieces=(("line", 1.0), ("arc", 0.3, math.pi / 2), ("line", 0.5), ("arc", 0.2, -math.pi / 3),
                            ("line", 1.0)))
    return cl, PipeConduit(cl, D)


# ------------------------------------------------------------------ geometry
def test_centreline_coordinates_round_trip(rng):
    cl, _ = _layout()
    s = rng.uniform(-0.5, cl.length + 0.5, 4000)
    q = rng.uniform(-0.49 * D, 0.49 * D, 4000)
    S, Q, T, K = (np.asarray(a) for a in cl.locate(jnp.asarray(cl.point(s, q))))
    np.testing.assert_allclose(S, s, atol=1e-12)
    np.testing.assert_allclose(Q, q, atol=1e-12)
    np.testing.assert_allclose(np.hypot(T[:, 0], T[:, 1]), 1.0, atol=1e-12)
    # the last point of the chain: heading pi/2 - pi/3 after both turns
    e = cl.point(np.array([cl.length + 0.1]))[0] - cl.point(np.array([cl.length]))[0]
    np.testing.assert_allclose(e / np.hypot(*e), [math.cos(math.pi / 6), math.sin(math.pi / 6)], atol=1e-12)
    assert set(np.round(K, 9)) == {0.0, round(1 / 0.3, 9), round(-1 / 0.2, 9)}


def test_pipe_wall_mirror_is_radial_in_arcs(rng):
    cl, pc = _layout()
    s = rng.uniform(0.0, cl.length, 3000)
    q = rng.uniform(-0.49 * D, 0.49 * D, 3000)
    x = jnp.asarray(cl.point(s, q))
    for w in pc.walls:
        d = np.asarray(w.signed_distance(x))
        np.testing.assert_allclose(d, 0.5 * D - w.side * q, atol=1e-12)
        xm = w.mirror(x)
        np.testing.assert_allclose(np.asarray(w.signed_distance(xm)), -d, atol=1e-12)
        np.testing.assert_allclose(np.asarray(w.mirror(xm)), np.asarray(x), atol=1e-12)  # an involution
    # in the first arc (centre (0, 0.3)): r_m = 2 R_wall - r on the outer (right) wall
    sel = (s > 1.05) & (s < 1.0 + 0.3 * math.pi / 2 - 0.05) & (q < -0.5 * D + 0.02)
    c = np.array([0.0, 0.3])
    right = pc.walls[1]
    r = np.hypot(*(np.asarray(x)[sel] - c).T)
    rm = np.hypot(*(np.asarray(right.mirror(x))[sel] - c).T)
    np.testing.assert_allclose(rm, 2 * (0.3 + 0.5 * D) - r, atol=1e-12)
    k = np.asarray(right.curvature_at(x))[sel]
    np.testing.assert_allclose(k, 1.0 / (0.3 + 0.5 * D), rtol=1e-12)  # concave: positive
    k_in = np.asarray(pc.walls[0].curvature_at(x))[sel]
    np.testing.assert_allclose(k_in, -1.0 / (0.3 - 0.5 * D), rtol=1e-12)  # convex: negative


def test_geometry_errors_name_the_fix():
    with pytest.raises(ValueError, match="arc turn"):
        Centreline(pieces=(("arc", 1.0, 4.0),))
    with pytest.raises(ValueError, match="line length"):
        Centreline(pieces=(("line", -1.0),))
    with pytest.raises(ValueError, match="must exceed D/2"):
        PipeConduit(Centreline(pieces=(("line", 1.0), ("arc", 0.04, 1.0), ("line", 1.0))), D)
    with pytest.raises(ValueError, match="not a straight piece"):
        PipeConduit(Centreline(pieces=(("line", 1.0), ("arc", 0.4, 1.0), ("line", 1.0))), D, hybrid_piece=1)


def test_straight_between_is_the_hybrid_piece():
    pc, marks = scenes.bozkus_layout()
    s0, s1 = marks["s_main0"], marks["s_elbow0"]
    sb = lambda a, b: bool(pc.straight_between(jnp.asarray(a), jnp.asarray(b)))
    assert sb(s0 + 0.1, s1 - 0.1)
    assert not sb(s0 - 0.05, s1 - 0.1)  # tail still in the lower bend
    assert not sb(s0 + 0.1, s1 + 0.01)  # front in the elbow
    assert pc.axis == pytest.approx((1.0, 0.0)) and pc.origin == pytest.approx((0.0, 0.0), abs=1e-12)


def test_bozkus_layout_places_the_monitor_in_the_elbow():
    pc, marks = scenes.bozkus_layout()
    m = jnp.asarray([11.965, -0.09])
    d = [float(w.signed_distance(m)) for w in pc.walls]
    assert min(d) > 0, "monitor point outside the pipe"
    # elbow centre (11.75, -0.15), outer wall radius 0.25: the outer wall of the downward
    # leg is x = 12 (the main pipe with its elbow spans 12 m)
    r = math.hypot(11.965 - 11.75, -0.09 + 0.15)
    assert float(pc.walls[0].signed_distance(m)) == pytest.approx(0.25 - r, abs=1e-9)
    assert marks["s_elbow0"] < float(pc.axial(m)) < marks["s_elbow1"]
    out = pc.centreline.point(np.array([marks["s_elbow1"] + 0.5]), 0.5 * D)[0]
    assert out[0] == pytest.approx(12.0, abs=1e-9)
    # main pipe walls on y = 0 and y = D in the paper's frame
    x = jnp.asarray([[5.0, 0.02], [5.0, 0.08]])
    np.testing.assert_allclose(np.asarray(pc.walls[1].signed_distance(x)), [0.02, 0.08], atol=1e-12)


def _brute(x, walls, radius, rows):
    """Rounded positions of every particle and wall image within ``radius`` of x[i], i in rows."""
    imgs = [x] + [np.asarray(w.mirror(jnp.asarray(x))) for w in walls]
    near = [np.ones(len(x), bool)] + [np.asarray(w.signed_distance(jnp.asarray(x))) < radius for w in walls]
    # a particle near both walls also has the image mirrored in the first, then the second
    imgs.append(np.asarray(walls[1].mirror(jnp.asarray(imgs[1]))))
    near.append(near[1] & near[2])
    out = {}
    for i in rows:
        s = set()
        for k, (im, ok) in enumerate(zip(imgs, near)):
            dd = np.hypot(*(im - x[i]).T)
            for j in np.nonzero((dd < radius) & ok)[0]:
                if not (k == 0 and j == i):
                    s.add((round(im[j, 0], 9), round(im[j, 1], 9)))
        out[i] = s
    return out


@pytest.mark.parametrize("width", [0.06], ids=["D/d=6 (images in one and in both walls)"])
def test_neighbour_lists_with_curved_walls_match_brute_force(rng, width):
    cl, _ = _layout()
    pc = PipeConduit(cl, width)
    d = 0.01
    x = scenes.pipe_lattice(cl, width, 0.8, 2.0, d)  # the first arc, with straight and bent neighbours
    x = x + rng.uniform(-0.2 * d, 0.2 * d, x.shape)
    keep = np.ones(len(x), bool)
    for w in pc.walls:
        keep &= np.asarray(w.signed_distance(jnp.asarray(x))) > 0.1 * d
    x = x[keep]
    n = len(x)
    H = jslug.kernels.support_radius(jslug.kernels.smoothing_length(d))
    radius, skin = H + 0.4 * d, 0.4 * d
    spec = neighbors.NeighborSpec(capacity=n, max_neighbors=80, column_capacity=200, ghost_capacity=3 * n,
                                  radius=radius, skin=skin, walls=pc.walls)
    act = jnp.ones(n, bool)
    build = jax.jit(neighbors.build, static_argnums=0)
    nl = build(spec, jnp.asarray(x), act)
    assert int(nl.overflow) == 0
    assert np.any(np.asarray(nl.ghost_w2) >= 0) == (width < 2 * radius)
    xg = jax.jit(lambda xx: neighbors.ghost_positions(spec, nl, xx)[0])(jnp.asarray(x))
    pts = np.concatenate([x, np.asarray(xg), np.zeros((1, 2))])
    idx = np.asarray(nl.idx)
    rows = range(0, n, 11)
    ref = _brute(x, pc.walls, radius, rows)
    for i in rows:
        got = {(round(pts[j, 0], 9), round(pts[j, 1], 9)) for j in idx[i] if j < len(pts) - 1}
        assert got == ref[i], f"particle {i}: neighbours differ from brute force"

    # the skin criterion on curved walls: rotate the particles in the first arc about its
    # centre until a rebuild is requested; the list must hold every pair within H until then
    c = np.array([0.0, 0.3])
    sel = np.asarray(cl.locate(jnp.asarray(x))[0])
    x = x[(sel > 1.0) & (sel < 1.0 + 0.3 * math.pi / 2)]
    n = len(x)
    spec = neighbors.NeighborSpec(capacity=n, max_neighbors=80, column_capacity=200, ghost_capacity=3 * n,
                                  radius=radius, skin=skin, walls=pc.walls)
    act = jnp.ones(n, bool)
    nl = build(spec, jnp.asarray(x), act)
    idx = np.asarray(nl.idx)
    rebuild = jax.jit(lambda xk: neighbors.needs_rebuild(spec, nl, xk, act))
    ghosts = jax.jit(lambda xk: neighbors.ghost_positions(spec, nl, xk)[0])
    for k in range(1, 60):
        ang = -k * 0.05 * d / 0.3
        rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
        xk = (x - c) @ rot.T + c
        if bool(rebuild(jnp.asarray(xk))):
            break
        xg = ghosts(jnp.asarray(xk))
        pts = np.concatenate([xk, np.asarray(xg), np.zeros((1, 2))])
        rows = range(0, n, 9)
        ref = _brute(xk, pc.walls, H, rows)
        for i in rows:
            got = {(round(pts[j, 0], 9), round(pts[j, 1], 9)) for j in idx[i] if j < len(pts) - 1
                   and np.hypot(*(pts[j] - xk[i])) < H}
            assert ref[i] <= got, f"rotation step {k}, particle {i}: a neighbour within H is missing"
    else:
        pytest.fail("needs_rebuild never asked for a rebuild")
    assert k > 2, "the criterion asks for rebuilds far too early"


def test_moving_average_eq15():
    # constant signal: the average is the constant; a ramp: the value at the window's middle
    t = np.arange(1, 1001) * 1e-4
    dt = np.full_like(t, 1e-4)
    ts, avg = diagnostics.moving_average(t, dt, np.full_like(t, 3.0), 5e-3)
    np.testing.assert_allclose(avg, 3.0, rtol=1e-12)
    assert ts[-1] == pytest.approx(t[-1] - 5e-3, abs=1e-12)
    ts, avg = diagnostics.moving_average(t, dt, 2.0 * (t - 0.5e-4), 5e-3)
    np.testing.assert_allclose(avg, 2.0 * (ts + 2.5e-3), rtol=1e-9)
    # uneven samples (adaptive dt): the window is in time, not in samples
    dt2 = np.where(np.arange(1000) % 2, 0.5e-4, 1.5e-4)
    t2 = np.cumsum(dt2)
    ts2, avg2 = diagnostics.moving_average(t2, dt2, np.full_like(t2, -1.0), 5e-3)
    np.testing.assert_allclose(avg2, -1.0, rtol=1e-12)
    with pytest.raises(ValueError, match="window"):
        diagnostics.moving_average(t, dt, t, 0.0)


# ------------------------------------------------------------------ scenes
def test_bend_scene_validation_names_the_fix():
    sc = scenes.bozkus_pipe(L0=1.0, d=0.0125, dt=1e-4, hybrid=False, t_end=0.1)
    sc.validate()
    with pytest.raises(SceneError, match="'bends' is not in effects"):
        sc.replace(effects=tuple(e for e in sc.effects if e != "bends")).validate()
    with pytest.raises(SceneError, match="needs a conduit with arcs"):
        scenes.horizontal_slug("coarse", effects=("gravity", "free_surface", "drive", "bends")).validate()
    with pytest.raises(SceneError, match="outside wall"):
        sc.replace(monitors=[[11.965, 0.2]]).validate()
    with pytest.raises(SceneError, match="'monitors' is not in effects"):
        sc.replace(effects=tuple(e for e in sc.effects if e != "monitors")).validate()
    with pytest.raises(SceneError, match="needs monitor points"):
        sc.replace(monitors=[]).validate()
    with pytest.raises(SceneError, match="inner wall radius"):
        scenes.bozkus_pipe(L0=1.0, d=0.0125, dt=1e-4, layout=dict(R_elbow=0.07), t_end=0.1).validate()
    with pytest.raises(SceneError, match="differs from the pipe's diameter"):
        sc.replace(D=0.12).validate()
    with pytest.raises(SceneError, match="monitor_window"):
        sc.replace(solver={"monitor_window": -1.0}).validate()
    with pytest.raises(SceneError, match="wall_gap"):
        sc.replace(solver={"wall_gap": 1.5}).validate()
    with pytest.raises(SceneError, match="dt_floor"):
        sc.replace(solver={"dt_floor": -0.1}).validate()


def test_bozkus_scene_toml_round_trip(tmp_path):
    sc = scenes.bozkus_pipe(L0=1.0, d=0.0125, dt=1e-4, t_end=0.1)
    path = tmp_path / "bozkus.toml"
    sc.save(path)
    back = load_scene(path)
    assert back.conduit == sc.conduit
    assert back.monitors == [[11.965, -0.09]]
    assert tuple(back.effects) == tuple(sc.effects)
    np.testing.assert_allclose(back.particles()[0], sc.particles()[0])


# ------------------------------------------------------------------ physics
def test_u_bend_stays_hydrostatic():
    """Fluid at rest in a U-bend: pressure within 2 % of hydrostatic, no motion to speak of.

    The level y_s is the one the particles settle at (the mean of p / (rho g) + y); the
    comparison is away from the free surface (3 d below it), where the Dirichlet layer
    does not decide the value. Eq. (14) at a monitor point in the bend reads the same.
    """
    mon = [0.0, -0.15]  # the bottom of the bend, on the centreline
    sc = scenes.u_bend(d=0.01, t_end=0.05, output_interval=0.025)
    sc = sc.replace(monitors=[mon], effects=tuple(sc.effects) + ("monitors",))
    r = jslug.simulate(sc)
    assert r.status == "completed"
    x, p, v = (r.snapshots[k][-1] for k in ("x", "p", "v"))
    act, surf = r.snapshots["active"][-1], r.snapshots["surface"][-1]
    g = 9.81 * 1000.0
    interior = act & ~surf
    y_s = float(np.mean(p[interior] / g + x[interior, 1]))
    assert abs(y_s - 0.1) < sc.d, "the free surface moved"
    deep = interior & (x[:, 1] < y_s - 3 * sc.d)
    p_h = g * (y_s - x[:, 1])
    scale = g * (y_s - x[:, 1].min())
    err = np.abs(p - p_h) / scale
    in_bend = deep & (x[:, 1] < 0)  # the half circle (measured: max 1.3 %, rms 0.24 %)
    assert in_bend.sum() > 400
    assert err[in_bend].max() < 0.02, f"max pressure error in the bend {err[in_bend].max():.3%}"
    assert np.sqrt(np.mean(err[in_bend] ** 2)) < 0.005
    # the straight legs' wall rows near the ragged free surface move a little (3 % measured)
    assert err[deep].max() < 0.04 and np.sqrt(np.mean(err[deep] ** 2)) < 0.01
    assert np.hypot(*v[act].T).max() < 0.05 * math.sqrt(2 * 9.81 * (y_s - x[:, 1].min()))
    vol = r.diagnostics["fluid_volume"]
    assert abs(vol[-1] / vol[0] - 1) < 0.005
    m = r.monitor(0, window=0.01)
    assert m["p"][-1] == pytest.approx(g * (y_s - mon[1]), rel=0.03)


@pytest.mark.parametrize("scheme, at", [("paper", "start"), ("compatible", "end")])
def test_slug_coasts_round_a_bend_with_free_vortex_pressure(scheme, at):
    """A slug at 2 m/s coasting through a 90-degree bend (no gravity, no drive).

    Inviscid potential flow round the bend is a free vortex u = Gamma / r, so the
    pressure rises across the bend by rho Gamma^2 / 2 (1/r_in^2 - 1/r_out^2); the
    wall images carry it through the centripetal term 2 d rho k u_t^2 (without it this
    run stops with a CFL failure as particles pile onto the outer wall). Checked with
    the circulation Gamma measured from the particles' velocities, as the mean of the
    fits at the six outputs from 0.2 s to 0.25 s.

    The paper's scheme: measured 0.974 of the vortex's rise, asserted within 5 %. The
    compatible scheme with ``divergence_at = 'end'`` (the constraint on the end
    configuration): measured 0.949, asserted above 0.935; with the default 'start' it is
    0.923 (the increment undoes the wall's centripetal turn, docs/theory.md section 5).
    """
    R, U, Ls, d = 0.3, 2.0, 0.8, 0.0125
    cl = Centreline(start=(-1.0, 0.0), heading=0.0, pieces=(("line", 1.0), ("arc", R, math.pi / 2), ("line", 1.5)))
    pc = PipeConduit(cl, D)
    pos = scenes.pipe_lattice(cl, D, 1.0 - Ls - 0.05, 1.0 - 0.05, d)
    _, _, tang, _ = cl.locate(jnp.asarray(pos))
    sc = Scene(name="coasting_bend", d=d, D=D, conduit=pc, positions=pos, velocities=U * np.asarray(tang),
               dt=1e-3, t_end=0.25, output_interval=0.01, nu=0.002,
               effects=("free_surface", "bends", "shifting", "viscosity"),
               solver=jslug.Solver(scheme=scheme, divergence_at=at))
    r = jslug.simulate(sc)
    assert r.status == "completed"
    dg = r.diagnostics
    assert abs(dg["fluid_volume"][-1] / dg["fluid_volume"][0] - 1) < 0.01
    assert abs(dg["kinetic_energy"][-1] / dg["kinetic_energy"][0] - 1) < 0.02
    c = np.array([0.0, R])
    rin, rout = R - D / 2, R + D / 2
    ratios = []
    for k in np.nonzero(np.asarray(r.times) > 0.2 - 1e-9)[0]:
        x, p, v = (r.snapshots[q][k] for q in ("x", "p", "v"))
        act, surf = r.snapshots["active"][k], r.snapshots["surface"][k]
        for w in pc.walls:
            assert np.all(np.asarray(w.signed_distance(jnp.asarray(x[act]))) > 0)
        rel = x - c
        rr = np.hypot(*rel.T)
        ang = np.degrees(np.arctan2(rel[:, 0], -rel[:, 1]))
        m = act & ~surf & (np.abs(ang - 45) < 10)
        assert m.sum() > 50, "the bend is not full"
        ut = np.abs(rel[m, 0] * v[m, 1] - rel[m, 1] * v[m, 0]) / rr[m]
        gamma = np.sum(ut / rr[m]) / np.sum(1 / rr[m] ** 2)
        A = np.stack([np.ones(m.sum()), -0.5 * 1000.0 / rr[m] ** 2], 1)
        _, g2 = np.linalg.lstsq(A, p[m], rcond=None)[0]
        ratios.append(g2 / gamma**2)   # fitted rise over the vortex's
        assert gamma == pytest.approx(U * D / math.log(rout / rin), rel=0.1)
    assert len(ratios) == 6
    if scheme == "paper":
        assert np.mean(ratios) == pytest.approx(1.0, abs=0.05)
    else:
        assert 0.935 < np.mean(ratios) < 1.05, ratios


@pytest.mark.xdist_group("bozkus")
def test_bozkus_layout_runs_through_both_bends(bozkus_coarse, tmp_path):
    """The coarse Sec. 5 run: dip, lower bend, main pipe with the hybrid model, elbow.

    No NaN, no wall crossing, the pressure solve converged at every step (all are
    fatal status bits: the run completes only without them), volume within 1 %, the
    hybrid model on in the main pipe only and off before the front enters the elbow,
    and a monitor history with the impact in it.
    """
    r, path = bozkus_coarse
    assert r.status == "completed", r.fault
    dg = r.diagnostics
    marks = scenes.bozkus_marks(r.scene.conduit)
    assert dg["tail_position"][0] < marks["s_bend0"] < marks["s_main0"]  # starts in the dip
    assert dg["front_position"][-1] > marks["s_elbow1"], "the front did not get through the elbow"
    assert np.all(r.chunks["cg_residual_max"] <= 10 * r.scene.solver.cg_tol)
    vol = dg["fluid_volume"]
    assert np.max(np.abs(vol / vol[0] - 1)) < 0.01
    on = dg["hybrid_engaged"] > 0
    assert on.any() and not on[0] and not on[-1]
    assert np.all(dg["x_t"][on] >= marks["s_main0"]) and np.all(dg["x_f"][on] <= marks["s_elbow0"])
    assert np.all(dg["n_parked"][on] > 0) and np.all(dg["n_parked"][~on] == 0)
    # the model releases before the inner slug reaches the elbow: the first output with the
    # front separation point in the elbow is a full 2D one
    k_in = int(np.argmax(dg["x_f"] > marks["s_elbow0"]))
    assert dg["x_f"][k_in] > marks["s_elbow0"] and not on[k_in]
    m = r.monitor()
    assert len(m["p"]) == len(r.chunks["time"]) and np.all(np.isfinite(m["p"]))
    assert np.nanmax(m["p_avg"]) > 0.1 * np.nanmax(m["rho_u2"][np.isfinite(m["rho_u2"])])
    t_peak = m["t"][int(np.argmax(m["p"]))]
    t_front_at_monitor = dg["time"][int(np.argmax(dg["front_position"] > float(r.scene.get_conduit().axial(
        jnp.asarray(r.scene.monitors[0])))))]
    assert t_peak >= t_front_at_monitor - 0.01  # no pressure before the water arrives
    back = jslug.load(path)
    np.testing.assert_allclose(back.monitor()["p"], m["p"])
    # long-pipe rendering: a GIF of a few frames (Pillow ships with matplotlib)
    from jslug import plot
    gif = plot.animate_pipe(back, tmp_path / "front.gif", every=30)
    from PIL import Image
    with Image.open(gif) as im:
        assert im.n_frames == len(range(0, len(dg["time"]), 30))


def test_adaptive_run_that_runs_away_stops_with_a_diagnosis():
    """An adaptive run whose CFL step collapses (a run-away particle) stops at once with the
    diagnosis and keeps its last good state; it used to stall on ever smaller steps."""
    sc = jslug.scenes.horizontal_slug("coarse", L0=0.05, t_end=0.001, output_interval=0.0005,
                                      solver=jslug.Solver(adaptive_dt=True, dt_floor=1e-3))
    x, v = sc.particles()
    v = v.copy()
    v[7] = (3e4, 0.0)  # CFL step 0.25 h / |v| is 1e-4 of the scene's dt
    sc = sc.replace(blocks=[], positions=x, velocities=v)
    r = jslug.simulate(sc, throw=False)
    assert r.status == "failed"
    assert "time step collapsed" in r.fault and "step 1" in r.fault
    assert "larger viscosity nu" in r.fault  # the diagnosis names the likely fix
    last = r.last_state
    assert float(last.t) == 0.0  # frozen at the last good state: the initial one
    np.testing.assert_array_equal(np.asarray(last.x)[: len(x)], x)
    with pytest.raises(jslug.SimulationError, match="time step collapsed"):
        jslug.simulate(sc)


def test_compatible_mirror_turns_with_the_wall_and_keeps_the_projection_bound():
    """``solver.divergence_at = 'end'`` (compatible scheme): the images' velocities are
    mirrored in the curved wall's normal where each source ends the step.

    On both walls of an arc that normal is the wall's exact inward normal at the source's
    wall point advanced by u_t dt (to second order in k u_t dt); mirrored in it, D keeps its
    linear form, so the projection v* -> v still has no eigenvalue above 1. The step is made
    long (k u_t dt up to 0.12) so that the turn changes the projection visibly.
    """
    from jslug import stability
    from jslug.effects import bends
    from jslug.step import pair_data

    R, U, d = 0.3, 2.0, 0.0125
    cl = Centreline(start=(-1.0, 0.0), heading=0.0, pieces=(("line", 1.0), ("arc", R, math.pi / 2), ("line", 1.0)))
    pc = PipeConduit(cl, D)
    pos = scenes.pipe_lattice(cl, D, 1.15, 1.3, d)
    _, _, tang, _ = cl.locate(jnp.asarray(pos))
    v = U * np.asarray(tang)
    sc = Scene(name="bend_cell", d=d, D=D, conduit=pc, positions=pos, velocities=v, dt=1e-3, t_end=1e-3,
               effects=("free_surface", "bends"), solver=jslug.Solver(divergence_at="end"))
    cfg, prm, x, v0, act = sc.build()
    nl = neighbors.build(cfg.neighbors, x, act)
    pd = pair_data(cfg, nl, x)
    dt = 0.015                                   # k u_t dt = 2 * 0.015 / 0.25 = 0.12 on the inner wall
    n_end = np.asarray(bends.mirror_turn(cfg, nl, pd.ghosts, v0, dt))
    ok = np.asarray(nl.ghost_w1 >= 0) & np.asarray(nl.ghost_w2 < 0)
    src = np.asarray(nl.ghost_src)[ok]
    xs, vs = np.asarray(x)[src], np.asarray(v0)[src]
    # the exact normal at the wall point advanced by u_t dt: the polar angle turns by u_t dt / r_wall
    c = np.array([0.0, R])
    rel = xs - c
    phi = np.arctan2(rel[:, 1], rel[:, 0])
    n0 = np.asarray(pd.ghosts.n1)[ok]
    outer = np.sum(n0 * rel, axis=1) < 0            # the inward normal points to the centre
    r_w = np.where(outer, R + D / 2, R - D / 2)
    ut = np.abs(rel[:, 0] * vs[:, 1] - rel[:, 1] * vs[:, 0]) / np.hypot(*rel.T)
    phi_end = phi + ut * dt / r_w                # the slug turns anticlockwise round c
    radial = np.stack([np.cos(phi_end), np.sin(phi_end)], 1)
    n_exact = np.where(outer[:, None], -radial, radial)
    turn = ut * dt / r_w
    assert outer.any() and (~outer).any() and turn.max() > 0.1
    err = np.linalg.norm(n_end[ok] - n_exact, axis=1)
    assert np.all(err < 0.1 * turn ** 2)        # second order: the first-order turn is right (measured 0.04)
    assert np.all(np.linalg.norm(n0 - n_exact, axis=1) > 0.9 * turn)   # the start normal is off by the turn
    # the projection with the turned mirror: no eigenvalue above 1, and it is not the start's
    Pi_end, _ = stability.projection_matrix(cfg, prm, x, act, v=v0, dt=dt)
    Pi_start, _ = stability.projection_matrix(cfg, prm, x, act)
    assert stability.radius_of(Pi_end, act)[0] <= 1 + 1e-10
    assert np.max(np.abs(Pi_end - Pi_start)) > 1e-3
    with pytest.raises(SceneError, match="divergence_at"):
        sc.replace(solver=dict(divergence_at="middle")).build()
    with pytest.raises(SceneError, match="divergence_at = 'end'.*scheme = 'compatible'"):
        sc.replace(solver=dict(divergence_at="end", scheme="paper")).build()
