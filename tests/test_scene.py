"""Scene validation: every bad input gets a SceneError naming the parameter; TOML round trip."""
import numpy as np
import pytest

import jslug
from jslug.scene import Block, Scene, SceneError, load_scene


def base(**kw):
    return jslug.scenes.horizontal_slug("coarse", L0=0.1, t_end=0.001, **kw)


@pytest.mark.parametrize("kw, words", [
    (dict(D=0.0), ["D (conduit diameter"]),
    (dict(D=-0.01), ["D (conduit diameter"]),
    (dict(d=0.004), ["too coarse", "choose d <="]),
    (dict(rho=-1.0), ["rho"]),
    (dict(dt=0.0), ["dt"]),
    (dict(dt=2.5e-4, output_interval=1e-3), ["past the stability estimate", "cfl_max", "use dt <="]),
    (dict(f=-0.1), ["f (friction"]),
    (dict(P=float("nan")), ["P (driving pressure"]),
    (dict(output_interval=7.7e-5), ["not a whole number of time steps"]),
    (dict(effects=("gravity", "free_surface", "wind")), ["unknown effect 'wind'"]),
    (dict(effects=("gravity", "free_surface", "drive", "bends")), ["'bends' needs a conduit with arcs"]),
    (dict(effects=("gravity", "free_surface", "drive", "monitors")), ["'monitors' needs monitor points"]),
    (dict(effects=("gravity", "drive")), ["free_surface"]),
    (dict(effects=("gravity", "free_surface")), ["'drive' is not in effects"]),
    (dict(solver=jslug.Solver(dtype="float32")), ["solver.cg_tol = 1e-08 cannot be met in float32", "1e-5"]),
    (dict(solver=jslug.Solver(neighbor_list="verlet")), ["solver.neighbor_list", "'two_level'", "'one_level'"]),
    (dict(solver=jslug.Solver(neighbor_list="one_level", candidate_capacity=60)),
     ["solver.candidate_capacity = 60", "neighbor_list = 'two_level'"]),
    (dict(solver=jslug.Solver(max_neighbors=-4)), ["solver.max_neighbors", ">= 0"]),
    (dict(solver=jslug.Solver(ghost_capacity=2.5)), ["solver.ghost_capacity", "whole number"]),
    (dict(solver=jslug.Solver(coarse_nodes="many")), ["solver.coarse_nodes", "'auto'", "got 'many'"]),
    (dict(solver=jslug.Solver(coarse_nodes=1)), ["solver.coarse_nodes", "integer >= 2"]),
    (dict(solver=jslug.Solver(coarse_nodes=64.0)), ["solver.coarse_nodes", "got 64.0"]),
    (dict(solver=jslug.Solver(coarse_nodes=False)), ["solver.coarse_nodes", "got False"]),
])
def test_invalid_parameters_raise_named_errors(kw, words):
    with pytest.raises(SceneError) as e:
        base(**kw).validate()
    for w in words:
        assert w in str(e.value)


def test_particles_outside_walls_are_rejected():
    sc = base()
    sc.blocks = [Block(0.0, -0.002, 0.1, 0.01)]
    with pytest.raises(SceneError, match="outside wall"):
        sc.validate()


def test_overlapping_particles_are_rejected():
    sc = base()
    sc.blocks = [Block(0.0, 0.0, 0.1, 0.01), Block(0.05, 0.0, 0.1, 0.01)]
    with pytest.raises(SceneError, match="overlap"):
        sc.validate()


def test_unknown_keys_in_toml_are_rejected(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("bogus = 3\n" + base().to_toml())
    with pytest.raises(SceneError, match="unknown scene key 'bogus'"):
        load_scene(p)
    p.write_text(base().to_toml().replace("[solver]", "[solver]\ncg_tolerance = 1e-3"))
    with pytest.raises(SceneError, match="unknown solver key 'cg_tolerance'"):
        load_scene(p)


def test_scene_without_walls_and_gravity_is_valid():
    pos = np.stack(np.meshgrid(np.arange(6) * 1e-3, np.arange(6) * 1e-3), -1).reshape(-1, 2)
    sc = Scene(name="drop", d=1e-3, D=None, positions=pos, velocities=np.tile([1.0, 0.0], (36, 1)),
               dt=1e-4, t_end=1e-3, output_interval=1e-4, effects=("free_surface",))
    sc.validate()
    r = jslug.simulate(sc)
    # a free droplet with no forces translates at its initial velocity
    np.testing.assert_allclose(r.snapshots["v"][-1][:, 0], 1.0, atol=1e-6)
    np.testing.assert_allclose(r.snapshots["x"][-1] - r.snapshots["x"][0], np.tile([1e-3, 0.0], (36, 1)),
                               atol=1e-8)


def test_toml_round_trip(tmp_path):
    sc = jslug.scenes.horizontal_slug("sec4-p1e6")
    p = tmp_path / "scene.toml"
    sc.save(p)
    back = load_scene(p)
    assert back.to_dict() == sc.to_dict()
    x1, _ = sc.particles()
    x2, _ = back.particles()
    np.testing.assert_array_equal(x1, x2)


def test_paper_particle_counts():
    # Sec. 3.2: 9223 particles; Sec. 4: 46,023
    assert len(jslug.scenes.horizontal_slug("sec3.2").particles()[0]) == 9223
    assert len(jslug.scenes.horizontal_slug("sec4-p1e5").particles()[0]) == 46023


# ---------------------------------------------------------------- the edits users make (issue 20)

def _edited(tmp_path, text, **lines):
    """The scene file ``text`` with top-level ``key = value`` lines replaced (or dropped: None), loaded."""
    out = []
    for ln in text.splitlines():
        key = ln.split("=")[0].strip()
        if "=" in ln and key in lines and not ln.startswith((" ", "[")):
            if lines[key] is not None:
                out.append(f"{key} = {lines[key]}")
            continue
        out.append(ln)
    p = tmp_path / "edited.toml"
    p.write_text("\n".join(out) + "\n")
    return load_scene(p)


def test_refined_d_in_a_written_preset_names_the_lattice_misfit(tmp_path):
    """The coarse preset fits 7 rows to D with density relaxation on; a file edited to another d
    is refused before the run (it used to stop at step 1 on the CFL check) with both fixes and
    the nearest fitting spacings."""
    text = base().to_toml()
    with pytest.raises(SceneError) as e:
        _edited(tmp_path, text, d=0.0012).validate()
    msg = str(e.value)
    for w in ("solver.density_relaxation = 0.05", "fits the walls", "Set solver.density_relaxation = 0",
              "d = D / (n sqrt(3)/2)", "0.001283000598 m (9 rows)", "0.001154700538 m (10 rows)"):
        assert w in msg, (w, msg)
    # either fix validates: relaxation off, or a spacing from the message
    _edited(tmp_path, text.replace("density_relaxation = 0.05", "density_relaxation = 0.0"), d=0.0012).validate()
    _edited(tmp_path, text, d=0.001283000598).validate()
    # the preset itself keeps relaxation only where the rows fit
    assert jslug.scenes.horizontal_slug("coarse", L0=0.1, d=0.0012).solver.density_relaxation == 0.0
    assert jslug.scenes.horizontal_slug("coarse", L0=0.1, d=0.01 / (9 * np.sqrt(3) / 2)).solver.density_relaxation == 0.05


def test_preset_viscosity_is_a_rule_that_follows_d_and_p(tmp_path):
    sc = jslug.scenes.horizontal_slug("coarse")
    assert sc.nu == "auto" and "viscosity" in sc.effects
    # the old stored number, to the bit: NU_ALPHA h sqrt(2 P / rho), h = 1.5 d
    assert sc.resolved_nu == 0.02 * (1.5 * sc.d) * np.sqrt(2.0 * 1e5 / 1000.0)
    assert float(sc.params().nu) == sc.resolved_nu
    assert 'nu = "auto"' in sc.to_toml()
    back = _edited(tmp_path, base().to_toml(), P=4e5, d=0.01 / (9 * np.sqrt(3) / 2), dt=2e-5,
                   output_interval=2e-4)
    assert back.nu == "auto"
    assert back.resolved_nu == pytest.approx(0.02 * 1.5 * back.d * np.sqrt(2 * 4e5 / 1000.0), rel=1e-15)
    back.validate()
    assert base().replace(P=4e5).resolved_nu == pytest.approx(2 * base().resolved_nu, rel=1e-15)
    # a file of an older version, with the number, still loads and keeps it
    old = _edited(tmp_path, base().to_toml(), nu=0.0007)
    assert old.nu == 0.0007 and old.validate().resolved_nu == 0.0007
    # P = 0: nothing to damp, the inviscid scheme as before
    assert jslug.scenes.horizontal_slug("coarse", P=0.0, dt=5e-5).nu == 0.0
    with pytest.raises(SceneError, match="'auto'|\"auto\""):
        base(nu="automatic").validate()
    with pytest.raises(SceneError, match="'viscosity' is not in effects"):
        base(nu="auto", effects=("gravity", "free_surface", "drive")).validate()


def test_preset_with_new_d_or_p_derives_its_dt():
    """horizontal_slug('coarse', d=0.001, P=1e6) used to keep dt = 5e-5 s and be refused; it now
    gets the variant's own CFL number (0.29), on a whole number of steps per output."""
    ref = jslug.scenes.horizontal_slug("coarse")
    assert ref.dt == 5e-5  # the defaults keep their dt
    c0 = 5e-5 * np.sqrt(2 * 1e5 / 1000.0) / ref.h
    sc = jslug.scenes.horizontal_slug("coarse", L0=0.1, d=0.001, P=1e6)
    sc.validate()
    n = sc.output_interval / sc.dt
    assert abs(n - round(n)) < 1e-9 and round(n) == 209
    cfl = sc.dt * np.sqrt(2 * 1e6 / 1000.0) / sc.h
    assert c0 * (1 - 1 / n) < cfl <= c0
    assert jslug.scenes.horizontal_slug("coarse", d=0.001, P=1e6).dt == sc.dt  # the call of the issue
    assert jslug.scenes.horizontal_slug("coarse", d=0.001, P=1e6, dt=1e-6).dt == 1e-6  # a given dt wins
    assert jslug.scenes.horizontal_slug("coarse", L0=0.1, P=5e4).dt > ref.dt  # a weaker drive: a longer step
    boz = jslug.scenes.bozkus_pipe(L0=1.0, d=0.0125, t_end=0.1)  # the paper's CFL number at a coarser d
    assert boz.dt == pytest.approx(1e-5 * 0.0125 / 0.006, rel=0.01) and boz.dt <= 1e-5 * 0.0125 / 0.006
    with pytest.raises(SceneError, match="rho"):  # a bad value is named, not hidden in dt
        base(rho=-1.0).validate()


def test_missing_d_in_a_scene_file_is_named(tmp_path):
    with pytest.raises(SceneError) as e:
        _edited(tmp_path, base().to_toml(), d=None)
    assert "no d (initial particle spacing, m)" in str(e.value) and "d = 0.001 (D / 10" in str(e.value)


def test_effects_given_as_one_string(tmp_path):
    sc = _edited(tmp_path, base().to_toml(), effects='"free_surface"')
    assert sc.effects == ("free_surface",)
    assert Scene(d=1e-3, effects="gravity").effects == ("gravity",)
    assert base().replace(effects="drive").effects == ("drive",)
    assert jslug.scenes.horizontal_slug("coarse", effects="free_surface").effects == ("free_surface",)


@pytest.mark.parametrize("block, words", [
    (Block(0.0, 0.0, 0.0, 0.01), ["blocks[0].length", "positive"]),
    (Block(0.0, 0.0, -0.1, 0.01), ["blocks[0].length"]),
    (Block(0.0, 0.0, float("inf"), 0.01), ["blocks[0].length"]),
    (Block(0.0, 0.0, 0.1, 0.0), ["blocks[0].height", "height = 0.01"]),
    (Block(0.0, 0.0, 0.1, float("nan")), ["blocks[0].height"]),
    (Block(float("nan"), 0.0, 0.1, 0.01), ["blocks[0].x0"]),
    (Block(0.0, 0.0, 0.1, 0.01, (1.0, float("inf"))), ["blocks[0].velocity"]),
])
def test_degenerate_blocks_are_refused(block, words):
    with pytest.raises(SceneError) as e:
        base().replace(blocks=[block]).validate()
    for w in words:
        assert w in str(e.value)


def test_unknown_keys_get_the_nearest_valid_ones(tmp_path):
    text = base().to_toml()
    cases = [
        (text.replace("rho = ", "rhoo = "), "unknown scene key 'rhoo' (did you mean 'rho'?)"),
        (text.replace("cg_tol = ", "cg_tolerance = "), "unknown solver key 'cg_tolerance' (did you mean 'cg_tol'?)"),
        (text.replace("height = ", "hieght = "), "unknown block key 'hieght' (did you mean 'height'?)"),
        (jslug.scenes.hydrostatic_tank().to_toml().replace("normal = ", "normals = ", 1),
         "unknown wall key 'normals' (did you mean 'normal'?)"),
        (jslug.scenes.hydrostatic_tank().to_toml().replace("axis = ", "axes = "),
         "unknown conduit key 'axes' (did you mean 'axis'?)"),
    ]
    for body, words in cases:
        p = tmp_path / "k.toml"
        p.write_text(("d = 0.005\n" if "d = " not in body else "") + body)
        with pytest.raises(SceneError) as e:
            load_scene(p)
        assert words in str(e.value) and "known keys:" in str(e.value)
    for call, words in [
        (lambda: base().replace(nuu=1e-4), "unknown scene key 'nuu' (did you mean 'nu'?)"),
        (lambda: base().replace(solver={"max_cg_iters": 5}), "unknown solver key 'max_cg_iters' (did you mean 'max_cg_iter'?)"),
        (lambda: Scene(d=1e-3, solver={"skinn": 0.3}), "(did you mean 'skin'?)"),
        (lambda: jslug.scenes.horizontal_slug("coarse", l0=0.1), "(did you mean 'L0'?)"),
        (lambda: jslug.scenes.bozkus_pipe(layout={"R_elbw": 0.3}), "unknown layout key 'R_elbw' (did you mean 'R_elbow'"),
        (lambda: jslug.scenes.dam_break(tend=1.0), "(did you mean 't_end'?)"),
    ]:
        with pytest.raises(SceneError) as e:
            call()
        assert words in str(e.value)


def test_run_time_faults_name_their_fix():
    from jslug.status import Status, describe_fault
    sc = base()
    fault = lambda bit: np.array([5, 3, int(bit)])
    # without the scene, the plain diagnosis (as stored in results)
    assert describe_fault(fault(Status.CFL_EXCEEDED)) == "step 5: time step past the CFL limit, particle 3"
    # a CFL fault at a speed the flow can have: the dt that passes
    cfl = 0.8  # dt v / h at v = 0.8 h / dt, 1.3 times the scene's speed scale
    text = describe_fault(fault(Status.CFL_EXCEEDED), sc, cfl=np.array([0.2, cfl]))
    assert f"lower dt to {0.8 * sc.dt * 0.5 / cfl:.2g} s" in text and "solver.adaptive_dt = true" in text
    assert "CFL 0.8 > solver.cfl_max = 0.5" in text
    # far above it: a run-away, which a smaller dt does not cure
    text = describe_fault(fault(Status.CFL_EXCEEDED), sc, cfl=50.0)
    assert "runs away" in text and "lower dt to" not in text and "larger viscosity" in text
    assert "solver.scheme" not in text  # the default is already the compatible scheme
    paper = sc.replace(solver=jslug.Solver(scheme="paper"))
    text = describe_fault(fault(Status.CFL_EXCEEDED), paper, cfl=50.0)
    assert "runs away" in text and "solver.scheme = 'compatible'" in text and "projection_guard" not in text
    text = describe_fault(fault(Status.DT_COLLAPSED), paper.replace(solver=jslug.Solver(scheme="paper",
                                                                                         projection_guard=False)))
    assert "time step collapsed" in text and "solver.scheme = 'compatible'" in text and "larger viscosity" in text
    assert "solver.projection_guard = true" in text
    inviscid = sc.replace(nu=0.0, effects=("gravity", "free_surface", "drive", "friction"))
    assert "'shifting' in effects" in describe_fault(fault(Status.DT_COLLAPSED), inviscid)
    assert "nu = \"auto\"" in describe_fault(fault(Status.DT_COLLAPSED), inviscid)
    text = describe_fault(fault(Status.CG_NOT_CONVERGED), sc)
    assert "raise solver.max_cg_iter (now 1000)" in text and "loosen solver.cg_tol (now 1e-08)" in text
    assert "lower dt (now 5e-05 s)" in describe_fault(fault(Status.NAN), sc)
    assert "solver.wall_gap" in describe_fault(fault(Status.WALL_CROSSED), sc)


def test_coarse_grid_across_the_conduit():
    """coarse_nodes_across = 'auto' (the default) resolves at build to ceil(extent / (4 H)) + 1
    nodes across the initial particles, at most COARSE_NODES_MAX // the axial count, or 1 where
    that is under 3 (the axial nodes keep their count); Jacobi only (coarse_nodes = 0) has no
    grid; an explicit grid past COARSE_NODES_MAX and bad values are refused by name."""
    import dataclasses
    import math
    from jslug.scene import COARSE_NODES_MAX
    narrow = jslug.scenes.horizontal_slug("coarse", L0=2.0, t_end=0.001)  # D/d = 10: under 4 H across
    assert narrow.solver.coarse_nodes_across == "auto"
    assert narrow.coarse_grid() == (narrow.coarse_node_count(), 1)
    sc = narrow.replace(d=narrow.D / (28 * math.sqrt(3) / 2), dt=narrow.dt / 3)  # 28 rows, D/d = 24
    x, _ = sc.particles()
    q = np.asarray(sc.get_conduit().across(x))
    want = math.ceil((q.max() - q.min()) / (4 * sc.H)) + 1
    # a 2 m slug: 429 axial nodes leave room for one across, so it keeps the axial hats alone
    assert want >= 3 and sc.coarse_node_count() * want > COARSE_NODES_MAX
    assert sc.coarse_grid() == (sc.coarse_node_count(), 1)
    np.testing.assert_allclose(q, x[:, 1])  # across a horizontal pipe: the height above its bottom wall
    assert 0 < q.min() and q.max() < sc.D and q.max() - q.min() > sc.D - 2 * sc.d
    pr = sc.build()[0].pressure
    assert (pr.coarse_nodes, pr.coarse_across) == sc.coarse_grid()
    tank = jslug.scenes.dam_break(a_over_d=40)
    xt, _ = tank.particles()
    qt = np.asarray(tank.get_conduit().across(xt))
    assert tank.coarse_grid()[1] == math.ceil((qt.max() - qt.min()) / (4 * tank.H)) + 1 >= 6  # a 2a column
    short = sc.replace(blocks=[dataclasses.replace(sc.blocks[0], length=0.5)])
    assert short.coarse_grid() == (short.coarse_node_count(), want)  # 109 x 4 = 436 nodes
    mid = sc.replace(blocks=[dataclasses.replace(sc.blocks[0], length=0.75)])
    m_mid = mid.coarse_node_count()  # 162: room for 3 across, not 4
    assert COARSE_NODES_MAX // m_mid == 3 < want and mid.coarse_grid() == (m_mid, 3)

    def with_(**kw):
        return sc.replace(solver=dataclasses.replace(sc.solver, **kw))
    assert with_(coarse_nodes_across=1).coarse_grid() == (sc.coarse_node_count(), 1)
    assert with_(coarse_nodes=64, coarse_nodes_across=5).coarse_grid() == (64, 5)
    assert with_(coarse_nodes=0).coarse_grid() == (0, 1)
    with pytest.raises(SceneError, match=r"coarse_nodes_across = 9 with 64 axial.*576 nodes.*at most 8"):
        with_(coarse_nodes=64, coarse_nodes_across=9).coarse_grid()
    for bad in (0, 33, 2.0, True, "grid"):
        with pytest.raises(SceneError, match="coarse_nodes_across.*'auto' or an integer from 1"):
            with_(coarse_nodes_across=bad).validate()


def test_auto_coarse_nodes_follow_the_slug_length():
    """coarse_nodes = 'auto' (the default) resolves at build to one node per 4 kernel supports
    of the initial particles' axial extent, plus 2, within [16, 512]; an integer is kept."""
    from jslug.scene import COARSE_NODES_MAX, COARSE_NODES_MIN
    import math
    counts = {}
    for L0 in (0.1, 2.0, 12.0):
        sc = jslug.scenes.horizontal_slug("coarse", L0=L0, t_end=0.001)
        assert sc.solver.coarse_nodes == "auto"
        x, _ = sc.particles()
        s = np.asarray(sc.get_conduit().axial(x))
        want = min(COARSE_NODES_MAX, max(COARSE_NODES_MIN, math.ceil((s.max() - s.min()) / (4 * sc.H)) + 2))
        counts[L0] = sc.coarse_node_count()
        assert counts[L0] == want
    assert counts[0.1] == COARSE_NODES_MIN and COARSE_NODES_MIN < counts[2.0] < COARSE_NODES_MAX
    assert counts[12.0] == COARSE_NODES_MAX
    sc = jslug.scenes.horizontal_slug("coarse", L0=2.0, t_end=0.001)
    assert sc.build()[0].pressure.coarse_nodes == counts[2.0]
    fixed = sc.replace(solver=jslug.Solver(coarse_nodes=64))
    assert fixed.coarse_node_count() == 64 and fixed.build()[0].pressure.coarse_nodes == 64
