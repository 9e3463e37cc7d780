"""Shared test setup: float64 (via ``import jslug``), a fixed numpy seed, permissive rank promotion.

A fresh persistent XLA compilation cache for the session (also handed to the
notebook kernels through the environment), so that a notebook does not compile
again what the tests already compiled: it saves minutes of the suite, and
changes no result.
"""
import os
import tempfile

import jax
import numpy as np
import pytest

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jslug-test-xla-cache-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1.0")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))

import jslug  # noqa: F401  (enables jax_enable_x64)

jax.config.update("jax_numpy_rank_promotion", "allow")


@pytest.fixture
def rng():
    """A numpy Generator with a fixed seed (and the legacy global seed fixed too)."""
    np.random.seed(12345)
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True)
def _fixed_seed():
    np.random.seed(2024)
    yield


# cg_tol = 1e-6 (default 1e-8) in the long runs: 32 % less wall time, front velocity unchanged
# to 1e-7 relative over the first 0.01 s (measured); the default is exercised everywhere else
LONG_RUN_SOLVER = dict(cg_tol=1e-6)
def long_run(scene):
    """The scene with the long-run solver settings (LONG_RUN_SOLVER)."""
    return scene.replace(solver=dict(LONG_RUN_SOLVER))


# The paper ran its Sec. 4 slugs with the hybrid model (4,270 particles here, 476 in the 2D
# solve at the start); the active buffer is sized for the holdup film of the whole run
P1E6_SCENE = dict(variant="coarse", P=1e6, dt=2.5e-5, t_end=0.07, output_interval=0.0025, hybrid=True)
P1E6_SOLVER = dict(LONG_RUN_SOLVER, hybrid_capacity=900)


@pytest.fixture(scope="session")
def p1e6_run(tmp_path_factory):
    """The coarse 1 m slug at P = 1e6 Pa to t = 0.07 s (about 1.6 m of front travel), run once,
    with the hybrid model (Appendix A), as the paper ran it.

    Shared by tests/test_slug.py (front velocity against B1), tests/test_holdup.py
    (beta from a real run), tests/test_cli.py (fit-beta) and notebooks/02_holdup.ipynb
    (through JSLUG_HOLDUP_RESULT). Returns (Result, path of its HDF5 file).
    """
    kw = dict(P1E6_SCENE)
    sc = jslug.scenes.horizontal_slug(kw.pop("variant"), **kw).replace(solver=dict(P1E6_SOLVER))
    path = tmp_path_factory.mktemp("p1e6") / "result.h5"
    return jslug.simulate(sc, out=path), path


def sec32_scene(hybrid: bool, d=0.0125, **kw):
    """Coarse Sec. 3.2 slug (L0 = 2 m, D = 0.1 m, P = 5e5 Pa, no friction), d = 12.5 mm, to 0.04 s."""
    kw.setdefault("dt", 2.5e-4)
    kw.setdefault("t_end", 0.04)
    kw.setdefault("output_interval", 0.02)
    sc = jslug.scenes.horizontal_slug("sec3.2", d=d, hybrid=hybrid, **kw)
    return sc.replace(solver=dict(LONG_RUN_SOLVER))


@pytest.fixture(scope="session")
def sec32_pair(tmp_path_factory):
    """Full and hybrid runs of the coarse Sec. 3.2 slug, run once.

    Shared by tests/test_hybrid.py and notebooks/03_hybrid.ipynb (through
    JSLUG_HYBRID_RESULTS). Returns (full Result, hybrid Result, full path, hybrid path).
    """
    out = tmp_path_factory.mktemp("sec32")
    pf, ph = out / "full.h5", out / "hybrid.h5"
    return jslug.simulate(sec32_scene(False), out=pf), jslug.simulate(sec32_scene(True), out=ph), pf, ph


def bozkus_coarse_scene(**kw):
    """The Sec. 5 layout at coarse settings: L0 = 1.5 m, a 3 m main pipe, P = 1e5 Pa, 9 rows
    (d = D / (9 sqrt(3)/2), the rows fit the pipe), adaptive dt, monitor 35 mm from the
    elbow's outer wall, 0.09 m below the main pipe."""
    import math
    d = 0.1 / (9 * math.sqrt(3) / 2)
    kw.setdefault("t_end", 0.33)
    return jslug.scenes.bozkus_pipe(
        L0=1.5, d=d, dt=2.5e-4, P=1e5, output_interval=0.005, layout=dict(L_main=3.0),
        monitor=(3.0 - 0.035, -0.09), solver=jslug.scene.Solver(adaptive_dt=True, **LONG_RUN_SOLVER), **kw)


@pytest.fixture(scope="session")
def bozkus_coarse(tmp_path_factory):
    """The coarse Sec. 5 run (:func:`bozkus_coarse_scene`) through both bends, run once.

    Shared by tests/test_bends.py and notebooks/04_inclined_pipe.ipynb (through
    JSLUG_BOZKUS_RESULT). Returns (Result, path of its HDF5 file).
    """
    path = tmp_path_factory.mktemp("bozkus") / "result.h5"
    return jslug.simulate(bozkus_coarse_scene(), out=path, throw=False), path


# ---------------------------------------------------------------- opt-in compile accounting
# JSLUG_TEST_COMPILE_LOG=DIR: each worker writes DIR/<worker>.jsonl, one line a test (setup,
# call and teardown together) with its JAX tracing, lowering and XLA compile seconds and its
# number of XLA compiles of a second or more. Measures where the suite's time goes; off by
# default (listeners cost nothing then).
_COMPILE_LOG = os.environ.get("JSLUG_TEST_COMPILE_LOG")
if _COMPILE_LOG:
    import json
    import time

    import jax.monitoring

    _acc = {}
    _cur = ["(collection)"]

    def _on_duration(name, secs, **_):
        if name.startswith("/jax/core/compile/"):
            a = _acc.setdefault(_cur[0], {"trace": 0.0, "lower": 0.0, "compile": 0.0, "big": 0, "hits": 0})
            key = {"jaxpr_trace_duration": "trace", "jaxpr_to_mlir_module_duration": "lower",
                   "backend_compile_duration": "compile"}.get(name.rsplit("/", 1)[-1])
            if key:
                a[key] += secs
                a["big"] += key == "compile" and secs >= 1.0
    jax.monitoring.register_event_duration_secs_listener(_on_duration)

    def _on_event(name, **_):
        if name == "/jax/compilation_cache/cache_hits":
            _acc.setdefault(_cur[0], {"trace": 0.0, "lower": 0.0, "compile": 0.0, "big": 0, "hits": 0})["hits"] += 1
    jax.monitoring.register_event_listener(_on_event)

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        _cur[0] = item.nodeid
        t0 = time.perf_counter()
        yield
        rec = dict(_acc.pop(item.nodeid, {}), test=item.nodeid, wall=time.perf_counter() - t0)
        os.makedirs(_COMPILE_LOG, exist_ok=True)
        with open(os.path.join(_COMPILE_LOG, f"{os.environ.get('PYTEST_XDIST_WORKER', 'main')}.jsonl"), "a") as fh:
            fh.write(json.dumps(rec) + "\n")


# ---------------------------------------------------------------- longest work first
# xdist hands the three workers their work unit by unit: the groups first (those with more
# tests first), then the single tests in collection order. A long single test taken near the
# end keeps one worker busy after the others are done (in CI a 93 s test started last), so
# the longest go first: the groups that carry a session fixture and the tests that took more
# than about 50 s in CI (measured with JSLUG_TEST_COMPILE_LOG, tenth session), longest first.
# Everything else keeps its order. It changes no test, only when each one runs.
LONG_FIRST = ("p1e6", "run_gradients", "slug03", "bozkus", "sweep", "sec32",
              "tests/test_slug.py::test_slug_p1e5_follows_b1_over_one_length",
              "tests/test_hard_cases.py::test_slug_shorter_than_the_hybrid_margin_runs_as_the_full_model",
              "precision", "tests/test_compatible.py::test_inviscid_slug_at_two_cfl_numbers",
              "tests/test_hard_cases.py::test_time_step_at_the_stability_limit",
              "tests/test_hard_cases.py::test_slug_at_46_m_per_s_enters_the_elbow")


def pytest_collection_modifyitems(config, items):
    def rank(item):
        mark = item.get_closest_marker("xdist_group")
        group = (mark.args[0] if mark.args else mark.kwargs.get("name")) if mark else None
        for key in (group, item.nodeid.split("@")[0]):
            if key in LONG_FIRST:
                return LONG_FIRST.index(key)
        return len(LONG_FIRST)
    items.sort(key=rank)  # stable: the order within a rank is the collection's
