"""Cost of a step with each effect on and off (issue 6: simulate only what a scene declares).

A horizontal slug of about 4k particles (D = 0.01 m, d = D / 8, float64) with every
effect a straight pipe can take (gravity, friction, shifting, viscosity, drive, free
surface, one monitor point) is the base; each variant leaves one effect out (its code
is then not traced, tests/test_effects.py). The hybrid model is measured on a longer
slug (2 m, about 13k particles in the scene), on against off. The free surface and the
drive cannot be left out of a slug (the PPE takes its Dirichlet values from them): the
table gives the detection's own cost, jitted alone on the same state. The projection
guard (a solver setting, on by default, not an effect) gets a row of its own: the base
with the guard off.

For each variant: compile time of a chunk of steps, median wall time per step over
repeated chunks from the same warmed-up state (compile excluded), CG iterations per
step, and the ratio to the base. Writes benchmarks/results/effects_cost.{json,md}.

    python benchmarks/effects_cost.py [--repeats 5] [--steps 20]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import numpy as np

import jslug
from jslug import free_surface
from jslug.step import make_step, pair_data

OUT = Path(__file__).parent / "results"
BASE = ("gravity", "free_surface", "shifting", "drive", "friction", "viscosity", "monitors")


def scene(L0, effects, **kw):
    D, d = 0.01, 0.01 / 8
    return jslug.scenes.horizontal_slug("coarse", L0=L0, D=D, d=d, dt=2e-5, t_end=1.0,
                                        monitors=[(0.5 * L0, 0.5 * D)] if "monitors" in effects else None,
                                        effects=tuple(effects), **kw)


def run_chunks(sc, steps, repeats):
    cfg, prm, x, v, act = sc.build()
    init, step = make_step(cfg)
    chunk = jax.jit(lambda s, p: jax.lax.scan(lambda c, _: step(c, p), s, None, length=steps))
    st = jax.jit(init)(x, v, act, prm)
    t0 = time.perf_counter()
    st1, _ = chunk(st, prm)
    jax.block_until_ready(st1)
    compile_s = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        st2, info = chunk(st1, prm)
        jax.block_until_ready(st2)
        ts.append(time.perf_counter() - t0)
    assert int(st2.status) == 0, jslug.step.describe_fault(st2.fault)
    return cfg, prm, st1, {"particles": int(act.sum()), "compile_s": compile_s,
                           "step_ms": 1e3 * statistics.median(ts) / steps,
                           "cg_iters_per_step": float(np.mean(np.asarray(info.cg_iters)))}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", type=int, default=20)
    a = ap.parse_args()
    rows = []
    L0 = 0.62  # about 4k particles
    cfg, prm, st, base = run_chunks(scene(L0, BASE), a.steps, a.repeats)
    rows.append({"variant": "all of " + ", ".join(BASE), **base})
    for eff in ("gravity", "friction", "shifting", "viscosity", "monitors"):
        kw = {"nu": 0.0} if eff == "viscosity" else {}
        if eff == "friction":
            kw["f"] = 0.0
        _, _, _, r = run_chunks(scene(L0, [e for e in BASE if e != eff], **kw), a.steps, a.repeats)
        rows.append({"variant": f"without {eff}", **r})
    # the projection guard is a solver setting, not an effect: its share of the base step
    _, _, _, r = run_chunks(scene(L0, BASE, solver=jslug.Solver(projection_guard=False)), a.steps, a.repeats)
    rows.append({"variant": "all, projection guard off", **r})

    # the free-surface detection alone, on the base state
    def detect(state):
        geo = pair_data(cfg, state.nbr, state.x)
        return free_surface.detect(geo.pairs, geo.G, geo.Ginv, cfg.V, 0.5 * cfg.H)
    geo_only = jax.jit(lambda state: pair_data(cfg, state.nbr, state.x))
    det = jax.jit(detect)
    jax.block_until_ready(det(st))
    jax.block_until_ready(geo_only(st))
    t_det = statistics.median([_time(det, st) for _ in range(a.repeats)])
    t_geo = statistics.median([_time(geo_only, st) for _ in range(a.repeats)])
    fs_ms = 1e3 * (t_det - t_geo)

    eff_h = ("gravity", "free_surface", "shifting", "drive", "friction", "viscosity")
    _, _, _, off = run_chunks(scene(2.0, eff_h), a.steps, a.repeats)
    _, _, _, on = run_chunks(scene(2.0, eff_h + ("hybrid",)), a.steps, a.repeats)
    hyb = [{"variant": "2 m slug, full model", **off}, {"variant": "2 m slug, hybrid model", **on}]

    dev = jax.devices()[0]
    meta = {"device": f"{dev.platform}: {getattr(dev, 'device_kind', '')}", "jax": jax.__version__,
            "machine": platform.machine(), "cpus": os.cpu_count(), "dtype": "float64",
            "steps_per_chunk": a.steps, "repeats": a.repeats}
    OUT.mkdir(exist_ok=True)
    (OUT / "effects_cost.json").write_text(json.dumps({"meta": meta, "rows": rows, "hybrid": hyb,
                                                       "free_surface_detect_ms": fs_ms}, indent=1))
    b = rows[0]["step_ms"]
    lines = [f"Step cost by effect ({meta['device']}, {meta['cpus']} cores, jax {meta['jax']}, float64; "
             f"median of {a.repeats} chunks of {a.steps} steps, compile excluded)", "",
             "| variant | particles | compile s | ms/step | relative to all | CG it/step |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['variant']} | {r['particles']} | {r['compile_s']:.1f} | {r['step_ms']:.2f} | "
                     f"{r['step_ms'] / b:.3f} | {r['cg_iters_per_step']:.1f} |")
    lines += ["", f"Free-surface detection (Marrone), jitted alone on the base state: {fs_ms:.2f} ms "
              f"({fs_ms / b:.1%} of the base step); a slug cannot run without it.", "",
              "| hybrid | particles in the scene | compile s | ms/step | relative to the full model | CG it/step |",
              "|---|---|---|---|---|---|"]
    for r in hyb:
        lines.append(f"| {r['variant']} | {r['particles']} | {r['compile_s']:.1f} | {r['step_ms']:.2f} | "
                     f"{r['step_ms'] / hyb[0]['step_ms']:.3f} | {r['cg_iters_per_step']:.1f} |")
    (OUT / "effects_cost.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def _time(fn, *args):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
