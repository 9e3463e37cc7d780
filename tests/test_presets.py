"""Named solver presets (jslug.SOLVER_PRESETS): scenes, TOML files and the CLI accept them."""
import numpy as np
import pytest

import jslug
import jslug.cli
from jslug import SOLVER_PRESETS, Solver
from jslug.oned import tanh_velocity
from test_hard_cases import liquid_area_change  # tests/ is on sys.path (pytest prepend import mode)


def test_presets_set_their_fields_and_keep_the_others():
    assert set(SOLVER_PRESETS) == {"fast", "balanced", "accurate"}
    for name, spec in SOLVER_PRESETS.items():
        s = Solver.from_preset(name)
        for k, v in spec["fields"].items():
            assert getattr(s, k) == v, (name, k)
    # the tolerances order the presets
    tol = [Solver.from_preset(n).cg_tol for n in ("fast", "balanced", "accurate")]
    assert tol == sorted(tol, reverse=True)
    base = Solver(density_relaxation=0.05, wall_gap=0.5)
    s = base.with_preset("fast", skin=0.3)
    assert (s.density_relaxation, s.wall_gap, s.skin, s.cg_tol) == (0.05, 0.5, 0.3, 1e-4)


def test_scene_accepts_a_preset_name():
    hs = jslug.scenes.horizontal_slug("coarse", solver="fast")
    # the preset goes over the scene's own defaults (density relaxation where the rows fit)
    assert hs.solver.cg_tol == 1e-4 and hs.solver.density_relaxation == 0.05
    assert hs.replace(solver="accurate").solver.density_relaxation == 0.05
    assert jslug.scenes.bozkus_pipe(L0=1.0, d=0.02, solver="fast").solver.wall_gap == 0.5
    sc = jslug.Scene(name="s", d=1e-3, D=0.01, solver="balanced")
    assert isinstance(sc.solver, Solver) and sc.solver.cg_tol == 1e-6


def test_toml_preset_forms_round_trip(tmp_path):
    d = jslug.scenes.horizontal_slug("coarse", L0=0.1).to_dict()
    d["solver"] = "fast"
    assert jslug.Scene.from_dict(d).solver == Solver.from_preset("fast")
    d["solver"] = {"preset": "fast", "cg_tol": 1e-5, "density_relaxation": 0.05}
    sc = jslug.Scene.from_dict(d)
    assert (sc.solver.cg_tol, sc.solver.pressure_corrections, sc.solver.density_relaxation) == (1e-5, 1, 0.05)
    path = tmp_path / "s.toml"
    sc.save(path)
    assert jslug.load_scene(path).solver == sc.solver


def test_unknown_preset_and_keys_are_named():
    with pytest.raises(jslug.SceneError, match="unknown solver preset 'fastest'.*fast, balanced, accurate"):
        Solver.from_preset("fastest")
    with pytest.raises(jslug.SceneError, match="unknown solver key 'cg_tl'"):
        Solver.from_preset("fast", cg_tl=1e-3)
    d = jslug.scenes.horizontal_slug("coarse", L0=0.1).to_dict()
    d["solver"] = {"preset": "quick"}
    with pytest.raises(jslug.SceneError, match="unknown solver preset 'quick'"):
        jslug.Scene.from_dict(d)


def test_cli_solver_option_and_the_fast_preset(tmp_path, capsys):
    """`jslug run --solver fast` runs with the preset over the scene's settings, and its
    front follows (B1) within 3 % from t = 4 ms (Sec. 4.1) with few CG iterations and
    the volume kept."""
    sc = jslug.scenes.horizontal_slug("coarse", L0=0.15, P=1e4, dt=1e-4, t_end=0.006, output_interval=0.002)
    path = tmp_path / "tiny.toml"
    path.write_text(sc.to_toml())
    out = tmp_path / "run"
    assert jslug.cli.main(["run", str(path), "--out", str(out), "--no-progress", "--solver", "fast"]) == 0
    assert "solver preset 'fast'" in capsys.readouterr().out
    fast = jslug.load(out / "result.h5")
    assert fast.scene.solver.cg_tol == 1e-4 and fast.scene.solver.density_relaxation == 0.05
    # with density relaxation the kernel sum is driven, so the volume is checked by a geometric
    # measure independent of it (tests/test_hard_cases.py): measured 2.7e-4, asserted 8e-4;
    # fluid_volume (the kernel estimate) measured 3.9e-5, asserted 1.2e-4
    area = liquid_area_change(fast)
    vol = fast.diagnostics["fluid_volume"]
    assert np.max(np.abs(area)) < 8e-4, np.max(np.abs(area))
    assert np.max(np.abs(vol / vol[0] - 1)) < 1.2e-4, np.max(np.abs(vol / vol[0] - 1))
    t, u = fast.diagnostics["time"], fast.diagnostics["front_velocity"]
    ub1 = np.asarray(tanh_velocity(t, P=sc.P, L0=0.15, f=sc.f, D=sc.D))
    sel = t >= 0.004  # after the 2D start-up (5 % off B1 at 2 ms, 2.2 % at 4 ms)
    assert np.max(np.abs(u[sel] / ub1[sel] - 1)) < 0.03
    # the study measured 5 CG iterations per step with fast against 94 with the defaults
    assert np.mean(fast.steps["cg_iters"]) < 30
    assert np.all(fast.steps["cg_residual"] <= 10 * 1e-4)
    assert jslug.cli.main(["run", str(path), "--out", str(out), "--no-progress", "--solver", "quick"]) == 2
    assert "unknown solver preset 'quick'" in capsys.readouterr().err
    # a resumed run takes changed solver settings (tests/test_resume.py); bad ones fail before it runs
    assert jslug.cli.main(["run", "--resume", str(out / "result.h5"), "--solver", "quick", "--no-progress"]) == 2
    assert "unknown solver preset 'quick'" in capsys.readouterr().err
    assert jslug.cli.main(["run", "--resume", str(out / "result.h5"), "--solver-option", "max_cg_iters=10",
                           "--no-progress"]) == 2
    assert "did you mean 'max_cg_iter'" in capsys.readouterr().err
    assert jslug.cli.main(["run", str(path), "--solver-option", "max_cg_iter", "--no-progress"]) == 2
    assert "give KEY=VALUE" in capsys.readouterr().err
    assert jslug.cli.main(["run", str(path), "--solver-option", "cg_tol=-1", "--no-progress"]) == 2
    assert "solver.cg_tol must be a positive finite number" in capsys.readouterr().err
    assert jslug.cli.main(["scenes"]) == 0
    text = capsys.readouterr().out
    for name in SOLVER_PRESETS:
        assert name in text
