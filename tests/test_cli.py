"""The command line (jslug.cli) and the summary picture (jslug.plot)."""
import numpy as np
import pytest

import jslug
import jslug.cli
import jslug.plot



@pytest.fixture(scope="module")
def tiny_toml(tmp_path_factory):
    """The embedded default scene (the coarse 1 m slug, 7 rows) for 80 steps (two outputs).

    notebooks/01_quickstart.ipynb runs the same scene: it runs in this group's worker, after
    these tests, and its kernel finds their programs in the session's compilation cache."""
    path = tmp_path_factory.mktemp("scene") / "tiny.toml"
    path.write_text(jslug.scenes.horizontal_slug("coarse", t_end=0.004).to_toml())
    return path


@pytest.fixture(scope="module")
def tiny_run(tiny_toml, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    code = jslug.cli.main(["run", str(tiny_toml), "--out", str(out), "--no-progress"])
    return code, out


# the two tests below run the same scene: one worker, one compilation
@pytest.mark.xdist_group("cli")
def test_run_writes_result_and_picture(tiny_run, capsys):
    code, out = tiny_run
    assert code == 0
    assert (out / "result.h5").is_file()
    png = out / "slug.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    r = jslug.load(out / "result.h5")
    assert r.status == "completed"
    assert r.snapshots["x"].shape[0] == len(r.diagnostics["time"]) >= 2
    assert r.diagnostics["time"][-1] == pytest.approx(0.004)
    assert r.scene.blocks[0].length == pytest.approx(1.0)


@pytest.mark.xdist_group("cli")
def test_run_summary(tiny_toml, tmp_path, capsys):
    # t-end shorter than the scene's (one output interval): a second run of the same scene
    # reuses the compiled step
    code = jslug.cli.main(["run", str(tiny_toml), "--out", str(tmp_path), "--t-end", "0.002", "--no-progress"])
    assert code == 0
    text = capsys.readouterr().out
    n = len(jslug.load_scene(tiny_toml).particles()[0])
    for word in ("status:", "completed", "particles:", str(n), "steps:", "wall time:",
                 "front position:", "front velocity:"):
        assert word in text
    assert jslug.load(tmp_path / "result.h5").diagnostics["time"][-1] == pytest.approx(0.002)


def test_scenes_lists_presets(capsys):
    assert jslug.cli.main(["scenes"]) == 0
    text = capsys.readouterr().out
    assert "horizontal_slug" in text
    for name in jslug.scenes.PRESETS:
        assert name in text
    for v in jslug.scenes.HORIZONTAL_VARIANTS:
        assert v in text


def test_scene_writes_loadable_toml(tmp_path, capsys):
    path = tmp_path / "sec4.toml"
    assert jslug.cli.main(["scene", "horizontal_slug", "--variant", "sec4-p1e5", "-o", str(path)]) == 0
    scene = jslug.load_scene(path)
    ref = jslug.scenes.horizontal_slug("sec4-p1e5")
    assert scene.to_dict() == ref.to_dict()


def test_scene_bad_name_and_variant(capsys):
    assert jslug.cli.main(["scene", "no_such_preset"]) == 2
    assert "no_such_preset" in capsys.readouterr().err
    assert jslug.cli.main(["scene", "horizontal_slug", "--variant", "nope"]) == 2
    assert "nope" in capsys.readouterr().err


def test_unknown_key_exit_2(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(jslug.scenes.horizontal_slug("coarse", t_end=0.002, L0=0.2).to_toml()
                    .replace("rho = ", "viscosity_typo = 1.0\nrho = ", 1))
    assert jslug.cli.main(["run", str(path), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "viscosity_typo" in err and str(path) in err
    assert not (tmp_path / "o" / "result.h5").exists()


def test_written_preset_with_a_new_d_is_refused_before_the_run(tmp_path, capsys):
    """`jslug scene` then an edit of d: the run is refused (exit 2, nothing compiled) with the
    lattice misfit named, where it used to fail at step 1 on the CFL check."""
    path = tmp_path / "f.toml"
    assert jslug.cli.main(["scene", "horizontal_slug", "-o", str(path)]) == 0
    text = path.read_text()
    assert 'nu = "auto"' in text
    lines = [("d = 0.0012" if ln.startswith("d = ") else ln) for ln in text.splitlines()]
    path.write_text("\n".join(lines) + "\n")
    capsys.readouterr()
    assert jslug.cli.main(["run", str(path), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "solver.density_relaxation = 0" in err and "(9 rows)" in err
    assert not (tmp_path / "o" / "result.h5").exists()


def test_missing_file_exit_2(tmp_path, capsys):
    path = tmp_path / "missing.toml"
    assert jslug.cli.main(["run", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "missing.toml" in err and "not found" in err


def test_invalid_toml_exit_2(tmp_path, capsys):
    path = tmp_path / "broken.toml"
    path.write_text("d = = 1\n")
    assert jslug.cli.main(["run", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "broken.toml" in capsys.readouterr().err


def test_invalid_value_exit_2(tmp_path, capsys):
    path = tmp_path / "neg.toml"
    path.write_text(jslug.scenes.horizontal_slug("coarse", t_end=0.002, L0=0.2).to_toml()
                    .replace("rho = 1000.0", "rho = -1.0"))
    assert jslug.cli.main(["run", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "rho" in capsys.readouterr().err


def test_no_command_and_bad_option():
    assert jslug.cli.main([]) == 2
    assert jslug.cli.main(["run", "--no-such-option"]) == 2


def _fake_result(status="failed"):
    """A hand-made result: 3 outputs, the last one with a NaN front velocity, no block."""
    scene = jslug.scenes.horizontal_slug("coarse", L0=0.05)
    x0, _ = scene.particles()
    xs = np.stack([x0, x0 + [0.001, 0.0], x0 + [0.003, 0.0]])
    n = len(x0)
    p = np.linspace(1e5, 0.0, n)[None].repeat(3, axis=0)
    active = np.ones((3, n), bool)
    active[2, :5] = False
    time = np.array([0.0, 0.002, 0.004])
    diags = {"time": time, "front_velocity": np.array([0.0, 0.9, np.nan]),
             "front_position": xs[:, :, 0].max(axis=1), "tail_position": xs[:, :, 0].min(axis=1)}
    scene.blocks = []
    scene.positions = x0
    return jslug.Result(scene=scene, snapshots={"x": xs, "p": p, "active": active}, diagnostics=diags,
                        status=status, fault="step 81: particle crossed a wall, particle 3")


def test_slug_figure_on_failed_result(tmp_path):
    r = _fake_result()
    prm = jslug.plot.b1_parameters(r)
    assert prm["L0"] == pytest.approx(r.diagnostics["front_position"][0] - r.diagnostics["tail_position"][0])
    path = jslug.plot.slug_figure(r, str(tmp_path / "f.png"))
    assert (tmp_path / "f.png").stat().st_size > 10_000 and path == str(tmp_path / "f.png")


def test_slug_figure_without_snapshots(tmp_path):
    r = _fake_result("completed")
    r.snapshots = {}
    jslug.plot.slug_figure(r, str(tmp_path / "g.png"))
    assert (tmp_path / "g.png").is_file()


@pytest.mark.xdist_group("p1e6")
def test_fit_beta_prints_beta_and_draws_figs_4_and_6(p1e6_run, tmp_path, capsys):
    _, h5 = p1e6_run
    png = tmp_path / "holdup.png"
    code = jslug.cli.main(["fit-beta", str(h5), "--window", "0.5", "2.0", "--free", "beta,P", "--plot", str(png)])
    out = capsys.readouterr().out
    assert code == 0, out
    line = next(ln for ln in out.splitlines() if ln.startswith("beta = "))
    beta, err = float(line.split()[2]), float(line.split()[4])
    # beta with P free over 9 runs that differ only by round-off: 0.0225-0.0298 (median 0.0288,
    # this code 0.0268 (0.0247-0.0301 over 5 runs at cg_tol 0.8-1.2e-6), 0.0241 before the
    # round-off change of jslug.operators.dot2, stderr 6e-4;
    # tests/test_holdup.py says why it scatters; the paper's scheme gave 0.0204);
    # asserted within 25 % of the median (as there) and 0 < err < 1e-3
    assert beta == pytest.approx(0.0288, rel=0.25) and 0 < err < 1e-3, (beta, err)
    assert "Eq. 13" in out and "tail depth" in out and "P    =" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_fit_beta_bad_input(tmp_path, capsys):
    """fit-beta says what a file is not (missing, a folder, not HDF5, HDF5 but no jslug result)
    and that a history is too short, without h5py's or numpy's wording."""
    import h5py
    assert jslug.cli.main(["fit-beta", str(tmp_path / "missing.h5")]) == 2
    assert "missing.h5' does not exist" in capsys.readouterr().err
    assert jslug.cli.main(["fit-beta", str(tmp_path)]) == 2
    assert "is a folder, not a result file" in capsys.readouterr().err
    junk = tmp_path / "f.txt"
    junk.write_text("not hdf5")
    assert jslug.cli.main(["fit-beta", str(junk)]) == 2
    err = capsys.readouterr().err
    assert "f.txt is not an HDF5 file (jslug result files are written by `jslug run`" in err
    assert "signature" not in err  # h5py's "file signature not found"
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["a"] = 1
    assert jslug.cli.main(["fit-beta", str(tmp_path / "other.h5")]) == 2
    assert "other.h5 is an HDF5 file but not a jslug result" in capsys.readouterr().err
    # two outputs: too short a history to fit beta and its error
    r = _fake_result("completed")
    r.snapshots = {k: v[:2] for k, v in r.snapshots.items()}
    r.diagnostics = {k: v[:2] for k, v in r.diagnostics.items()}
    short = r.save(tmp_path / "short.h5")
    assert jslug.cli.main(["fit-beta", str(short)]) == 2
    err = capsys.readouterr().err
    assert "holds 2 outputs" in err and "at least 3 outputs" in err and "--t-end" in err


def test_pipe_picture_colour_range_follows_the_typical_output():
    """One output of a pressure surge saturates in the pipe picture instead of leaving every
    other output in one colour; non-finite values are ignored."""
    from jslug.plot import colour_range
    calm = [np.linspace(0.0, 5e5, 1001) for _ in range(3)]
    surge = np.linspace(0.0, 3e7, 1001)
    lo, hi = colour_range(calm + [surge, np.array([np.nan, np.inf])])
    assert lo == pytest.approx(np.percentile(calm[0], 0.5)) and hi == pytest.approx(np.percentile(calm[0], 99.5))
    assert colour_range([np.array([np.nan])]) == (None, None)
