"""Only the effects a scene declares are in its step: inspection of the traced program.

Every effect's code runs under the name scope ``jslug.effect.<name>``
(:mod:`jslug.effects`); the operations of the traced step (with all its
sub-programs: scans, loops, conds, the custom linear solves) must carry
exactly the declared effects' scopes, no more and none missing.
"""
import jax
import pytest

import jslug
from jslug.effects import traced_effects
from jslug.step import KNOWN_EFFECTS, make_step


def _traced(scene):
    cfg, prm, x, v, act = scene.build()
    init, step = make_step(cfg)
    state = jax.eval_shape(init, x, v, act, prm)
    return traced_effects(jax.make_jaxpr(lambda s, p: step(s, p))(state, prm))


def _straight(**kw):
    kw.setdefault("L0", 0.1)
    return jslug.scenes.horizontal_slug("coarse", t_end=0.01, output_interval=0.005, **kw)


SCENES = {
    "slug with monitors": lambda: _straight(monitors=[(0.05, 0.005)],
                                            effects=("gravity", "free_surface", "shifting", "drive", "friction",
                                                     "viscosity", "monitors")),
    "free surface only": lambda: _straight(P=0.0, f=0.0, nu=0.0, effects=("free_surface",)),
    "no gravity, driven": lambda: _straight(nu=0.0, effects=("free_surface", "drive", "friction")),
    "hybrid slug": lambda: _straight(L0=0.5, hybrid=True),
    "bent pipe": lambda: __import__("conftest").bozkus_coarse_scene(),
}


@pytest.mark.parametrize("name", list(SCENES))
def test_step_traces_exactly_the_declared_effects(name):
    scene = SCENES[name]()
    traced = _traced(scene)
    assert set(traced) <= set(KNOWN_EFFECTS)
    assert set(traced) == set(scene.effects), (sorted(traced), sorted(scene.effects))
    assert all(n > 0 for n in traced.values())


def test_every_known_effect_is_covered():
    declared = set()
    for make in SCENES.values():
        declared |= set(make().effects)
    assert declared == set(KNOWN_EFFECTS)
