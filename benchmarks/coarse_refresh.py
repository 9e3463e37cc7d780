"""The preconditioner's coarse part built every step against every K steps
(``solver.coarse_refresh``), in one run (issue 19).

The PPE preconditioner is Jacobi plus a Galerkin coarse correction; building its coarse part
(the hats, two coarse matrices and their inverses, and the compatible increment's diagonal)
cost about a fifth of a 10k-particle step. With ``coarse_refresh = K`` it is built every K
steps and carried in the state between; the steps between cut it to their own unknown rows
and take their own compact diagonal. CG stops at the same tolerance, so only the iterations
and the time can differ.

Cases (those of benchmarks/coarse_grid.py): the step-cost benchmark's 10k slug, the Sec. 3.2
slug at d = 5 mm (full and hybrid model), the dam break preset (a/d = 40) and the 5k
free-surface patch. Each variant compiles a 20-step chunk from the case's start (which also
moves the particles off their lattice); then ``--repeats`` round-robin chunks of every
variant from that state (median ms/step, compilation excluded; mean CG iterations a step
over all solves; the largest position difference to K = 1 after one chunk).

Writes ``benchmarks/results/coarse_refresh.{json,md}``.

    python benchmarks/coarse_refresh.py [--repeats 3] [--refresh 1 8 16] [--only NAME ...]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import sys
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
from coarse_grid import STEPS, round_robin  # noqa: E402 (benchmarks/coarse_grid.py)
from coarse_grid import cases as grid_cases  # noqa: E402

jax.config.update("jax_enable_x64", True)

OUT = HERE / "results"
CASES = ("step-cost slug, 10k", "Sec. 3.2 slug, d = 5 mm, full", "Sec. 3.2 slug, d = 5 mm, hybrid",
         "dam break, a/d = 40", "free-surface patch, 5k")


def cases():
    for name, sc in grid_cases():
        if name in CASES:
            yield name, sc


def measure(base, refresh, repeats):
    runs = round_robin({k: base.replace(solver=dataclasses.replace(base.solver, coarse_refresh=k)) for k in refresh},
                       repeats)
    ref = runs[refresh[0]]
    return dict(particles=ref["particles"], grid=list(ref["grid"]),
                variants=[dict(refresh=k, cg=statistics.mean(r["cg"]), ms=1e3 * statistics.median(r["times"]) / STEPS,
                               compile_s=r["compile_s"], dx_max=float(np.max(np.abs(r["x"] - ref["x"]))))
                          for k, r in runs.items()])


def write(rows, refresh, repeats, argv):
    OUT.mkdir(exist_ok=True)
    dev = jax.devices()[0]
    head = (f"# The preconditioner's coarse part every step against every K steps (`solver.coarse_refresh`)\n\n"
            f"{dev.platform}, {jax.device_count()} device(s), {platform.processor() or platform.machine()}, "
            f"jax {jax.__version__}, float64; one run: `python benchmarks/coarse_refresh.py{argv}`. "
            f"{STEPS}-step chunks from each case's start (the first compiles), then the median of "
            f"{repeats} round-robin chunks of every variant.")
    (OUT / "coarse_refresh.json").write_text(json.dumps({"header": head, "rows": rows}, indent=1))
    cols = " | ".join(f"K = {k}: ms/step; CG it/step" for k in refresh)
    lines = [head, "", f"| case | particles | coarse grid | {cols} | speed-up of K = {refresh[1]} | "
             f"largest position difference to K = {refresh[0]}, m |",
             "|---|---|---|" + "---|" * len(refresh) + "---|---|"]
    for r in rows:
        vs = {v["refresh"]: v for v in r["variants"]}
        cells = " | ".join(f"{vs[k]['ms']:.1f}; {vs[k]['cg']:.1f}" for k in refresh)
        dx = max(v["dx_max"] for v in r["variants"])
        lines.append(f"| {r['case']} | {r['particles']} | {r['grid'][0]} x {r['grid'][1]} | {cells} | "
                     f"{vs[refresh[0]]['ms'] / vs[refresh[1]]['ms']:.2f}x | {dx:.1e} |")
    lines += ["", "CG it/step: all solves of a step (the compatible scheme's lift passes and its increment). "
              "The position difference is after one 20-step chunk from the same state; CG stops at "
              "cg_tol = 1e-8 in every variant.", ""]
    (OUT / "coarse_refresh.md").write_text("\n".join(lines))
    print("\n".join(lines))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--refresh", type=int, nargs="+", default=[1, 8, 16],
                    help="coarse_refresh values, the first the reference")
    ap.add_argument("--only", nargs="+", default=None, help="cases whose name contains one of these")
    a = ap.parse_args(argv)
    if len(a.refresh) < 2:
        ap.error("--refresh needs a reference and at least one more value")
    rows = []
    for name, sc in cases():
        if a.only and not any(o in name for o in a.only):
            continue
        row = dict(case=name, **measure(sc, a.refresh, a.repeats))
        print(json.dumps(row), flush=True)
        rows.append(row)
    extra = "" if argv is None and len(sys.argv) == 1 else " " + " ".join(argv if argv is not None else sys.argv[1:])
    write(rows, a.refresh, a.repeats, extra)


if __name__ == "__main__":
    main()
