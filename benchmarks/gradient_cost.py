"""What a gradient through a whole SPH run costs (issue 6).

For a short driven slug (L0 = 0.1 m, D = 0.01 m, 7 rows, 420 particles, P = 2 kPa,
f = 0.05, theta = 0.05 rad, dt = 2.5e-4 s) run for --steps steps in chunks of
--chunk: wall time of the forward run and of the gradient of the final kinetic
energy with respect to (P, f, theta) in one reverse pass, with and without
checkpointed chunks (median of --repeats, compile separate), and the temporary
memory XLA allocates for each compiled program (``memory_analysis``). Writes
benchmarks/results/gradient_cost.{json,md}.

    python benchmarks/gradient_cost.py [--steps 160 640] [--chunk 20] [--repeats 3]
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

import jslug
from jslug import gradients

OUT = Path(__file__).parent / "results"


def timed(fn, arg, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(arg))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(arg))
        ts.append(time.perf_counter() - t0)
    return first, statistics.median(ts)


def temp_bytes(fn, arg):
    try:
        m = jax.jit(fn).lower(arg).compile().memory_analysis()
        return int(m.temp_size_in_bytes) if m is not None else None
    except Exception:  # not every backend reports it
        return None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, nargs="+", default=[160, 640])
    ap.add_argument("--chunk", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    rows = []
    for n in a.steps:
        sc = jslug.scenes.horizontal_slug("coarse", L0=0.1, P=2e3, f=0.05, theta=0.05, dt=2.5e-4,
                                          t_end=n * 2.5e-4, output_interval=2.5e-4 * a.chunk)
        for ckpt in (True, False):
            fn, q0 = gradients.run_function(sc, chunk=a.chunk, checkpoint=ckpt)
            fwd = lambda q: fn(q).kinetic_energy[-1]
            grad = jax.grad(fwd)
            c_f, t_f = timed(jax.jit(fwd), q0, a.repeats)
            c_g, t_g = timed(jax.jit(grad), q0, a.repeats)
            rows.append({"steps": n, "chunk": a.chunk, "checkpoint": ckpt, "particles": int(sc.build()[4].sum()),
                         "forward_s": t_f, "gradient_s": t_g, "ratio": t_g / t_f,
                         "forward_compile_s": c_f - t_f, "gradient_compile_s": c_g - t_g,
                         "forward_temp_MB": (temp_bytes(fwd, q0) or 0) / 1e6,
                         "gradient_temp_MB": (temp_bytes(grad, q0) or 0) / 1e6})
            print(rows[-1], flush=True)
    dev = jax.devices()[0]
    meta = {"device": f"{dev.platform}: {getattr(dev, 'device_kind', '')}", "jax": jax.__version__,
            "machine": platform.machine(), "cpus": os.cpu_count(), "dtype": "float64", "repeats": a.repeats}
    OUT.mkdir(exist_ok=True)
    (OUT / "gradient_cost.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    lines = [f"Gradient of a whole run ({meta['device']}, {meta['cpus']} cores, jax {meta['jax']}, float64; "
             f"median of {a.repeats}, compile separate)", "",
             "| steps | chunk | checkpointed | particles | forward s | gradient s | gradient / forward | "
             "compile forward s | compile gradient s | temp memory forward MB | temp memory gradient MB |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['steps']} | {r['chunk']} | {'yes' if r['checkpoint'] else 'no'} | {r['particles']} | "
                     f"{r['forward_s']:.3f} | {r['gradient_s']:.3f} | {r['ratio']:.2f} | {r['forward_compile_s']:.1f} | "
                     f"{r['gradient_compile_s']:.1f} | {r['forward_temp_MB']:.1f} | {r['gradient_temp_MB']:.1f} |")
    (OUT / "gradient_cost.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
