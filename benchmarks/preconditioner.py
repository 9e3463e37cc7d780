"""The compatible increment's preconditioner, before and after, in one run (issue 19's CG work).

The compatible scheme solves two kinds of system a step: the lift (the compact Laplacian
L_c, three passes) and the increment (D D^T + eps L_c). Its increment used to be
preconditioned on L_c (Jacobi on L_c's diagonal plus L_c's axial coarse space); it is now
preconditioned on its own operator (:func:`jslug.pressure.compatible_preconditioners`: the
diagonal of D D^T + eps L_c and the Galerkin product Z^T (D D^T + eps L_c) Z). This script
runs the same compiled-once chunk of steps with both (``jslug.step.stages.PCG(matched=...)``)
on the same states and reports CG iterations per step and wall time per step (median of
repeats, compile excluded), and the largest difference between the two runs' velocities.

Cases: the step-cost slugs (d = D / 8, about 1k, 4k and 10k particles, no rebuilds) and the
accuracy study's slug at D/d = 8, 12, 16 (1 m, from rest, with rebuilds), 20 steps a chunk.

    python benchmarks/preconditioner.py [--repeats 3] [--steps 20]

Writes benchmarks/results/preconditioner.{json,md}.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))

import jslug  # noqa: E402
from jslug.step import make_step  # noqa: E402
from jslug.step.stages import PCG  # noqa: E402

OUT = HERE / "results"


def cases():
    from accuracy_cost import scene as study_scene
    from step_cost import scene_for
    for n in (1000, 4000, 10000):
        yield f"step-cost slug, {n} target", scene_for(n)
    for q in (8, 12, 16):
        yield f"study slug D/d = {q}", study_scene(D_over_d=float(q), cfl=0.25, scheme="compatible")[0]


def measure(sc, matched, steps, repeats, warm_steps):
    cfg, prm, x, v, act = sc.build()
    init, step = make_step(cfg, linear_solver=PCG(matched=matched))
    chunk = jax.jit(lambda s, p: jax.lax.scan(lambda c, _: step(c, p), s, None, length=steps))
    st = jax.jit(init)(x, v, act, prm)
    t0 = time.perf_counter()
    st, info = chunk(st, prm)
    jax.block_until_ready(st)
    compile_s = time.perf_counter() - t0
    for _ in range(warm_steps // steps):
        st, info = chunk(st, prm)
    times, iters = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        st, info = chunk(st, prm)
        jax.block_until_ready(st)
        times.append(time.perf_counter() - t0)
        iters.append(float(np.mean(np.asarray(info.cg_iters))))
    assert int(st.status) == 0, jslug.step.describe_fault(st.fault)
    return {"particles": int(act.sum()), "compile_s": compile_s, "ms_per_step": 1e3 * statistics.median(times) / steps,
            "cg_iters_per_step": statistics.mean(iters), "v": np.asarray(st.v), "rebuilt": float(np.mean(np.asarray(info.rebuilt)))}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warm-steps", type=int, default=40, help="steps run before timing (a moving state)")
    a = ap.parse_args()
    rows = []
    for label, sc in cases():
        r = {}
        for matched in (False, True):
            r[matched] = measure(sc, matched, a.steps, a.repeats, a.warm_steps)
            print(label, "matched" if matched else "compact", {k: v for k, v in r[matched].items() if k != "v"}, flush=True)
        dv = float(np.max(np.abs(r[True]["v"] - r[False]["v"])))
        vmax = float(np.max(np.abs(r[False]["v"])))
        rows.append({"case": label, "particles": r[True]["particles"], "rebuild_fraction": r[True]["rebuilt"],
                     **{f"{k}_{'matched' if m else 'compact'}": r[m][k]
                        for m in (False, True) for k in ("compile_s", "ms_per_step", "cg_iters_per_step")},
                     "max_velocity_difference": dv, "max_velocity": vmax})
    dev = jax.devices()[0]
    meta = {"device": f"{dev.platform}", "cpus": os.cpu_count(), "jax": jax.__version__, "machine": platform.machine(),
            "steps_per_chunk": a.steps, "repeats": a.repeats, "warm_steps": a.warm_steps, "dtype": "float64"}
    OUT.mkdir(exist_ok=True)
    (OUT / "preconditioner.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    lines = [f"# The compatible increment's preconditioner: compact (before) and matched (after)", "",
             f"{meta['device']}, {meta['cpus']} cores, jax {meta['jax']}, float64; `python benchmarks/preconditioner.py`. "
             f"Each case runs {a.warm_steps} steps from its start, then the median of {a.repeats} chunks of "
             f"{a.steps} steps (compile excluded); both preconditioners in the same run, from the same start.", "",
             "| case | particles | rebuild fraction | CG it/step before | after | ms/step before | after | speed-up | "
             "max velocity difference / max velocity |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['particles']} | {r['rebuild_fraction']:.2f} | "
                     f"{r['cg_iters_per_step_compact']:.1f} | {r['cg_iters_per_step_matched']:.1f} | "
                     f"{r['ms_per_step_compact']:.1f} | {r['ms_per_step_matched']:.1f} | "
                     f"{r['ms_per_step_compact'] / r['ms_per_step_matched']:.2f} | "
                     f"{r['max_velocity_difference'] / r['max_velocity']:.1e} |")
    lines += ["", "CG it/step: all solves of a step (the lift's three passes on L_c, which both share, and the "
              "increment's one). The velocities differ by what the CG tolerance (1e-8) leaves."]
    (OUT / "preconditioner.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
