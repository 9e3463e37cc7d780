"""The step's swappable parts, the typed status, the nested configuration and the driver.

A scheme and a linear solver passed to ``make_step`` are the ones the step uses (a
wrapper that counts its calls gives the default's numbers to the bit); every status bit
has a message; ``StepConfig.replace`` reaches nested fields; the driver regrows an
initial overflow; no module of the project imports another's private name.
"""
import ast
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jslug
from jslug import driver, status
from jslug.step import COMPATIBLE_ISPH, PCG, Scheme, make_step

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _scene(**kw):
    return jslug.scenes.horizontal_slug("coarse", L0=0.05, P=2e3, dt=2.5e-4, t_end=0.0025, output_interval=0.0025,
                                        **kw)


def _two_steps(cfg, prm, x, v, act, **parts):
    init, step = make_step(cfg, **parts)
    s = jax.jit(init)(x, v, act, prm)
    two = jax.jit(lambda s: step(step(s, prm)[0], prm)[0])
    return two(s)


def test_scheme_and_linear_solver_are_parts_the_step_uses():
    cfg, prm, x, v, act = _scene().build()
    calls = {"gradient": 0, "divergence": 0, "system": 0, "pressure_gradient": 0}

    def counted(name, fn):
        def wrapped(*a):
            calls[name] += 1
            return fn(*a)
        return wrapped

    # the default scheme (solver.scheme = 'compatible'), wrapped
    assert cfg.pressure.scheme == "compatible"
    base = COMPATIBLE_ISPH
    scheme = base._replace(divergence=counted("divergence", base.divergence),
                           gradient=counted("gradient", base.gradient),
                           pressure_gradient=counted("pressure_gradient", base.pressure_gradient))
    assert isinstance(scheme, Scheme)

    class CountingPCG(PCG):
        def system(self, *a, **kw):
            calls["system"] += 1
            return super().system(*a, **kw)

    ref = _two_steps(cfg, prm, x, v, act)
    new = _two_steps(cfg, prm, x, v, act, scheme=scheme, linear_solver=CountingPCG())
    assert int(ref.status) == 0 and int(new.status) == 0
    # two steps traced, each with one divergence (Eq. 5), the passes' gradient, Eq. (6), one PPE
    # system; the C correction passes are one lax.scan, so their gradient is traced once a step
    assert calls["divergence"] == 2 and calls["system"] == 2 and calls["pressure_gradient"] == 2
    assert cfg.pressure.pressure_corrections >= 2 and calls["gradient"] == 2
    for k in ("x", "v", "p"):
        np.testing.assert_array_equal(np.asarray(getattr(new, k)), np.asarray(getattr(ref, k)), err_msg=k)


def test_every_status_bit_has_a_message_and_faults_read_as_text():
    for bit in status.Status:
        assert bit.message and not bit.message.startswith("status bit")
    assert status.OVERFLOW == 15 | int(status.Status.HYBRID_OVERFLOW) | int(status.Status.CANDIDATES)
    assert status.is_overflow(int(status.Status.GHOSTS)) and not status.is_overflow(int(status.Status.NAN))
    assert status.names(int(status.Status.NAN | status.Status.CFL_EXCEEDED)) == ["NAN", "CFL_EXCEEDED"]
    text = status.describe_fault(np.array([12, 7, int(status.Status.NAN) | (2 << 16)]))
    assert text == "step 12: non-finite value in velocity, particle 7"
    assert status.describe_fault(np.array([-1, -1, 0])) == "no fault"


def test_step_config_is_nested_and_replace_reaches_the_groups():
    cfg = _scene().build()[0]
    c2 = cfg.replace(projection_guard=True, cfl_max=0.3, wall_gap=0.4, V=2 * cfg.V)
    assert (c2.pressure.projection_guard, c2.time.cfl_max, c2.particles.wall_gap) == (True, 0.3, 0.4)
    assert c2.V == 2 * cfg.V and c2.h == cfg.h and c2.neighbors == cfg.neighbors
    assert cfg.pressure.projection_guard is False  # the original is unchanged (frozen)
    with pytest.raises(TypeError):
        cfg.replace(no_such_setting=1)


def test_driver_regrows_an_initial_overflow_and_advances_to_the_output_time():
    sc = _scene(solver=jslug.Solver(max_neighbors=8))
    drv = driver.Driver(sc)
    assert drv.reallocations and drv.reallocations[0]["max_neighbors"] > 8
    assert drv.cfg.neighbors.max_neighbors == drv.reallocations[-1]["max_neighbors"]
    before, after, out, wall = drv.advance(0.0025)
    assert float(before.t) == 0.0 and float(after.t) == pytest.approx(0.0025, rel=1e-12)
    assert int(after.status) == 0 and out.t.shape == (10,) and wall > 0
    assert drv.state is after and drv.timing["first_chunk_s"] > 0


def _private_imports(path):
    """(line, text) of every import of a private name from another module."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            out += [(node.lineno, f"from {node.module} import {a.name}") for a in node.names
                    if a.name.startswith("_") and not a.name.startswith("__")]
    return out


def test_no_module_imports_a_private_name_of_another():
    bad = [f"{p.relative_to(ROOT)}:{ln} {txt}" for d in ("jslug", "tests", "benchmarks")
           for p in sorted((ROOT / d).rglob("*.py")) for ln, txt in _private_imports(p)]
    assert not bad, "\n".join(bad)


def test_plain_calls_compile_once_and_traced_calls_are_inlined():
    """jslug._eager.compiled_when_eager: a call from plain Python runs the jitted function (traced
    once per shape, then served from jit's cache); inside a trace the function is inlined as
    written, so a step's program holds no nested jit of it."""
    from jslug._eager import compiled_when_eager
    traces = []

    @compiled_when_eager(0)
    def scaled(k, x):
        traces.append(k)
        return k * jnp.sin(x)

    x = jnp.linspace(0.0, 1.0, 5)
    a, b = scaled(2.0, x), scaled(2.0, x + 1.0)
    assert len(traces) == 1                                    # the second call reused the program
    np.testing.assert_allclose(np.asarray(a), 2.0 * np.sin(np.asarray(x)), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(b), 2.0 * np.sin(np.asarray(x) + 1.0), rtol=1e-15)
    scaled(3.0, x)                                             # another static value: another program
    assert len(traces) == 2
    jaxpr = jax.make_jaxpr(lambda y: scaled(2.0, y))(x)
    assert [e.primitive.name for e in jaxpr.eqns] == ["sin", "mul"]  # inlined: no nested jit
