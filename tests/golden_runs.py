"""Golden outputs: five short runs whose diagnostics and final states are stored.

They pin the numbers of the solver so that a change of structure (moving code
between modules, renaming, splitting the step into stages) is seen to change no
result. ``tests/test_golden.py`` runs them again and compares with
``tests/data/golden.npz``; ``python tests/golden_runs.py`` writes that file anew
(only after a change that is meant to change numbers, and say so in the commit).

The runs: a plain slug (its neighbour capacity too small, so it also regrows), a
hybrid slug that engages at the start, the bent Sec. 5 pipe with a monitor point
(adaptive dt, hybrid), a two-member sweep, and one whole-run gradient.
The scenes are those of other tests at shorter end times, so that the suite's
compilation cache serves both.
"""
from __future__ import annotations

import math
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

import jslug
from jslug import gradients

HERE = os.path.dirname(os.path.abspath(__file__))
GOLDEN_PATH = os.path.join(HERE, "data", "golden.npz")


def plain_scene():
    """tests/test_sweep.py's slug: L0 = 0.1 m, P = 2 kPa, friction, max_neighbors 24 (it grows).

    nu is pinned at the value of the preset's ``nu = "auto"`` at P = 2 kPa: the stored sweep
    ran both its members with that one nu (a sweep now resolves "auto" per member)."""
    sc = jslug.scenes.horizontal_slug("coarse", L0=0.1, P=2e3, f=0.02, dt=2.5e-4, t_end=0.01,
                                      output_interval=0.0025, solver=jslug.Solver(max_neighbors=24))
    return sc.replace(nu=sc.resolved_nu)


def hybrid_scene():
    """Sec. 3.2 parameters at d = 10 mm, L0 = 1 m, with the hybrid model (engaged from the start)."""
    sc = jslug.scenes.horizontal_slug("sec3.2", L0=1.0, d=0.01, dt=1e-4, t_end=0.003, output_interval=0.001)
    return sc.replace(effects=tuple(sc.effects) + ("hybrid",))


def bent_scene():
    """The coarse Sec. 5 layout of tests/conftest.py (bends, monitor, hybrid, adaptive dt), first 10 ms."""
    d = 0.1 / (9 * math.sqrt(3) / 2)
    return jslug.scenes.bozkus_pipe(L0=1.5, d=d, dt=2.5e-4, P=1e5, output_interval=0.005, layout=dict(L_main=3.0),
                                    monitor=(3.0 - 0.035, -0.09), t_end=0.01,
                                    solver=jslug.Solver(adaptive_dt=True, cg_tol=1e-6))


GRADIENT_EFFECTS = ("gravity", "free_surface", "shifting", "drive", "friction", "viscosity", "monitors")


def gradient_scene():
    """tests/test_run_gradients.py's slug (friction, incline, monitor), 40 steps."""
    return jslug.scenes.horizontal_slug("coarse", L0=0.1, P=2e3, theta=0.05, f=0.05, dt=2.5e-4, t_end=0.01,
                                        output_interval=0.005, monitors=[(0.05, 0.002)], effects=GRADIENT_EFFECTS)


def _result_arrays(prefix, r):
    out = {}
    for group in ("diagnostics", "steps", "monitors"):
        for k, v in getattr(r, group).items():
            out[f"{prefix}/{group}/{k}"] = np.asarray(v)
    for k, v in r.snapshots.items():
        out[f"{prefix}/final/{k}"] = np.asarray(v[-1])
    out[f"{prefix}/n_outputs"] = np.asarray(len(r.times))
    return out


def run_plain():
    r = jslug.simulate(plain_scene())
    assert r.status == "completed" and r.reallocations, "the plain run must complete after a regrowth"
    return _result_arrays("plain", r)


def run_hybrid():
    r = jslug.simulate(hybrid_scene())
    assert r.status == "completed" and r.snapshots["parked"][-1].any(), "the hybrid model must engage"
    return _result_arrays("hybrid", r)


def run_bent():
    r = jslug.simulate(bent_scene())
    assert r.status == "completed" and len(r.monitors["p"]) > 0
    return _result_arrays("bent", r)


def run_sweep():
    res = jslug.sweep(plain_scene(), P=[2e3, 3e3], travel=0.001)
    assert res.status == ["completed", "completed"]
    out = {f"sweep/diagnostics/{k}": np.asarray(v) for k, v in res.diagnostics.items()}
    out.update({f"sweep/summary/{k}": np.asarray(v) for k, v in res.summary.items()})
    return out


def run_gradient():
    fn, q0 = gradients.run_function(gradient_scene(), chunk=20)

    def outcome(q):
        h = fn(q)
        return h.front_velocity[-1] + h.kinetic_energy[-1] + 1e-5 * h.monitor_p[-1, 0], h

    (val, h), g = jax.jit(jax.value_and_grad(outcome, has_aux=True))({k: jnp.asarray(v) for k, v in q0.items()})
    gradients.check(h)
    out = {f"gradient/history/{k}": np.asarray(getattr(h, k)) for k in h._fields}
    out["gradient/value"] = np.asarray(val)
    out.update({f"gradient/d_{k}": np.asarray(g[k]) for k in sorted(g)})
    return out


RUNS = {"plain": run_plain, "hybrid": run_hybrid, "bent": run_bent, "sweep": run_sweep, "gradient": run_gradient}


def versions() -> dict:
    import jaxlib
    return {"meta/jax": np.asarray(jax.__version__), "meta/jaxlib": np.asarray(jaxlib.__version__)}


def main():
    data = versions()
    for name, fn in RUNS.items():
        print(f"golden run {name} ...", flush=True)
        data.update(fn())
    np.savez_compressed(GOLDEN_PATH, **data)
    print(f"wrote {GOLDEN_PATH}: {len(data)} arrays")


if __name__ == "__main__":
    sys.exit(main())
