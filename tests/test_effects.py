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
    # the monitors read the separation points, which belong to no effect (not to 'drive')
    "monitors without drive": lambda: _straight(P=0.0, f=0.0, nu=0.0, monitors=[(0.05, 0.005)],
                                                effects=("free_surface", "monitors")),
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


def _nested_ops(jaxpr, outer: str, inner: str) -> int:
    """Operations traced under both effect scopes (``outer`` enclosing ``inner``)."""
    from jslug.effects import PREFIX, sub_jaxprs
    count = 0

    def walk(j):
        nonlocal count
        for eqn in j.eqns:
            parts = str(eqn.source_info.name_stack).split("/")
            if PREFIX + outer in parts and PREFIX + inner in parts:
                count += 1
            for sub in sub_jaxprs(eqn.params):
                walk(sub)
    walk(jaxpr.jaxpr)
    return count


def test_hybrid_friction_is_seen_under_both_scopes():
    """Eqs. (10)-(11) are the hybrid model's friction hook: traced under 'friction' and 'hybrid'
    with both declared, and absent when friction is not declared."""
    def jaxpr(scene):
        cfg, prm, x, v, act = scene.build()
        init, step = make_step(cfg)
        return jax.make_jaxpr(lambda s, p: step(s, p))(jax.eval_shape(init, x, v, act, prm), prm)

    with_f = _straight(L0=0.5, hybrid=True)
    assert "friction" in with_f.effects
    assert _nested_ops(jaxpr(with_f), "friction", "hybrid") > 10
    no_f = with_f.replace(f=0.0, effects=tuple(e for e in with_f.effects if e != "friction"))
    j = jaxpr(no_f)
    assert _nested_ops(j, "friction", "hybrid") == 0 and "friction" not in traced_effects(j)


def test_registry_is_the_one_list_of_effects_and_each_checks_its_scene():
    """The registry names every effect once, in the order Eq. (4) sums the body forces, and each
    effect's own check names its parameter (an effect moved into its module kept its check)."""
    from jslug.effects import registry
    assert registry.KNOWN_EFFECTS == KNOWN_EFFECTS
    assert [n for n, _ in registry.describe()] == list(KNOWN_EFFECTS)
    assert [n for n, e in registry.REGISTRY.items() if e.body_force] == ["gravity", "friction", "viscosity"]
    base = _straight()
    cases = [(dict(P=1e3, effects=("gravity", "free_surface")), "'drive'"),
             (dict(nu=1e-4, effects=("gravity", "free_surface", "drive")), "'viscosity'"),
             (dict(effects=("gravity", "drive")), "'free_surface'"),
             (dict(effects=tuple(base.effects) + ("bends",)), "'bends'"),
             (dict(monitors=[(0.05, 0.005)]), "'monitors'"),
             (dict(effects=tuple(base.effects) + ("monitors",), monitors=[(0.05, 1.0)]), "outside wall"),
             (dict(effects=tuple(base.effects) + ("warp",)), "unknown effect 'warp'")]
    for kw, msg in cases:
        with pytest.raises(jslug.SceneError, match=msg):
            base.replace(**kw).validate()
