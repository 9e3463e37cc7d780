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
