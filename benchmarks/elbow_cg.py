"""CG iterations and step time of a slug in the Bozkus elbow: the axial coarse nodes over all
unknown rows against the default, which leaves the outer thousandth at each end beyond the end
nodes (``jslug.pressure.HAT_TRIM``), in one run.

A stored run is resumed from one of its outputs on a copy, once per variant and repeat,
alternating, for a few outputs; the first output's chunk holds the compilation, so the step
time is the later chunks' wall time over their steps (median over the repeats). Needs the 6 mm
L0 = 3 m run (``jslug run benchmarks/paper/bozkus_L3.toml --out benchmarks/paper/out/bozkus_L3``)
or any run's file and an output where its slug is in the elbow with the hybrid model
disengaged.

    python benchmarks/elbow_cg.py [--file F] [--output 451] [--outputs 3] [--repeats 3]

Writes benchmarks/results/elbow_cg.{json,md}.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
from pathlib import Path

import h5py
import jax
import numpy as np

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))

import jslug  # noqa: E402
from jslug import driver, pressure  # noqa: E402
from replay_window import window_copy  # noqa: E402

OUT = HERE / "results"
DEFAULT_FILE = HERE / "paper" / "out" / "bozkus_L3" / "result.h5"


def replay(path, index, outputs, trim):
    """CG iterations a step, ms a step after the first chunk, steps and start time of one
    resumed window with ``HAT_TRIM = trim`` (read while the step is traced)."""
    saved = pressure.HAT_TRIM
    pressure.HAT_TRIM = trim
    try:
        with window_copy(path, index) as (copy, t0, interval):
            # the variants differ in a constant read while tracing: trace and compile each afresh
            driver.clear_runners()
            jax.clear_caches()
            r = jslug.resume(copy, t_end=round(t0 + outputs * interval, 9), throw=False)
            if r.status != "completed":
                raise SystemExit(f"the replay from output {index} ended {r.status}: {r.fault}")
            with h5py.File(copy, "r") as f:
                c = f["chunks"]
                k = slice(index, index + outputs)
                steps, wall, cg = c["steps"][k], c["wall_s"][k], c["cg_iters_mean"][k]
    finally:
        pressure.HAT_TRIM = saved
    later = slice(1, None)
    return {"cg_per_step": float(np.sum(cg * steps) / np.sum(steps)),
            "ms_per_step": float(1e3 * np.sum(wall[later]) / np.sum(steps[later])),
            "steps": int(np.sum(steps)), "t0": t0}


def _shown(path):
    """The path relative to the repository where it lies inside it."""
    p = Path(path).resolve()
    try:
        return p.relative_to(HERE.parent.resolve()).as_posix()
    except ValueError:
        return p.as_posix()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--file", default=str(DEFAULT_FILE))
    ap.add_argument("--output", type=int, default=451)
    ap.add_argument("--outputs", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    if a.outputs < 2:
        raise SystemExit("--outputs must be at least 2 (the first output's chunk holds the compilation)")
    variants = {"all unknown rows (trim 0)": 0.0, f"default (trim {pressure.HAT_TRIM:g})": pressure.HAT_TRIM}
    runs = {name: [] for name in variants}
    for rep in range(a.repeats):
        for name, trim in variants.items():
            r = replay(a.file, a.output, a.outputs, trim)
            runs[name].append(r)
            print(f"repeat {rep + 1}, {name}: {r['cg_per_step']:.0f} CG iterations a step, "
                  f"{r['ms_per_step']:.0f} ms a step", flush=True)
    rows = {name: {"cg_per_step": statistics.median(r["cg_per_step"] for r in rs),
                   "ms_per_step": statistics.median(r["ms_per_step"] for r in rs),
                   "steps": rs[0]["steps"], "t0": rs[0]["t0"]} for name, rs in runs.items()}
    res = {"machine": platform.machine(), "backend": jax.default_backend(), "jax": jax.__version__,
           "file": str(a.file), "output": a.output, "outputs": a.outputs, "repeats": a.repeats,
           "rows": rows, "runs": runs}
    OUT.mkdir(exist_ok=True)
    (OUT / "elbow_cg.json").write_text(json.dumps(res, indent=1))
    (base, b), (new, n) = rows.items()
    lines = [
        "# CG in the Bozkus elbow: coarse nodes over all unknown rows against the default",
        "",
        f"{res['machine']}, jax {res['jax']} on {res['backend']}, float64; one invocation: "
        f"`python benchmarks/elbow_cg.py --output {a.output} --outputs {a.outputs} --repeats {a.repeats}` "
        f"on `{_shown(a.file)}`, resumed from t = {b['t0']:.3f} s for {a.outputs} outputs; "
        "medians of the repeats, alternating; ms a step over the outputs after the first (compiled in it).",
        "",
        "| axial coarse nodes span | CG iterations a step | ms a step | steps |",
        "|---|---|---|---|",
        f"| {base} | {b['cg_per_step']:.0f} | {b['ms_per_step']:.0f} | {b['steps']} |",
        f"| {new} | {n['cg_per_step']:.0f} | {n['ms_per_step']:.0f} | {n['steps']} |",
        "",
        f"Ratio: {b['cg_per_step'] / n['cg_per_step']:.2f}x fewer iterations, "
        f"{b['ms_per_step'] / n['ms_per_step']:.2f}x faster a step.",
    ]
    (OUT / "elbow_cg.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
