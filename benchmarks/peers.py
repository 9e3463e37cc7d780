"""Time to solution on the dam break, jslug against PySPH (issue 19's race), on this machine.

The case: a column a wide and 2a high collapses in a tank 4a wide (free-slip walls), a/d = 40
(3,200 fluid particles), to T = t sqrt(2 g / a) = 3, just past the surge's impact on the far
wall (T of about 2.4). jslug runs its preset (:func:`jslug.scenes.dam_break`: compatible
scheme, inviscid, shifting, adaptive dt at CFL 0.25) with a = 1 m; the time to solution is the
whole call (set-up and compilation included) and, apart, the stepping alone. The front is the
largest x of the particles within 0.05 a of the floor, at T = 1, 2 and 3.

PySPH is not a dependency of jslug: its figures come from ``--pysph FILE``, a JSON file of
records (scheme, command, particles, wall_s, steps, front at T = 1, 2, 3 in units of a)
measured with PySPH's own 2D dam-break example on the same machine (how: the file's
``how`` field, printed in the report).

    python benchmarks/peers.py [--pysph benchmarks/results/peers_pysph.json] [--a-over-d 40]

Writes benchmarks/results/peers.{json,md}.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

import jslug

HERE = Path(__file__).parent
OUT = HERE / "results"
T_MARKS = (1.0, 2.0, 3.0)


def front(x, a):
    """The surge front, x / a: the largest x of the particles within 0.05 a of the floor."""
    low = x[:, 1] < 0.05 * a
    return float(np.max(x[low, 0]) / a) if low.any() else math.nan


def run_jslug(a_over_d, T_end=3.0, a=1.0, across="auto"):
    sc = jslug.scenes.dam_break(a=a, a_over_d=a_over_d, T_end=T_end, T_out=0.25)
    sc = sc.replace(solver=dataclasses.replace(sc.solver, coarse_nodes_across=across))
    t0 = time.perf_counter()
    r = jslug.simulate(sc)
    wall = time.perf_counter() - t0
    unit = jslug.scenes.dam_break_time(a, 1.0)
    fronts = {}
    for T in T_MARKS:
        k = int(np.argmin(np.abs(np.asarray(r.times) - T * unit)))
        live = np.asarray(r.snapshots["active"][k])
        fronts[f"T={T:g}"] = front(np.asarray(r.snapshots["x"][k])[live], a)
    tm = r.timing
    grid = "coarse grid across" if across == "auto" else f"coarse_nodes_across = {across}"
    return {"code": "jslug", "scheme": f"{sc.solver.scheme} (ISPH, inviscid, shifting; {grid})",
            "particles": len(sc.positions),
            "wall_s": wall, "stepping_s": float(tm["run_s"]), "stepping_steps": int(tm["run_steps"]),
            "compile_s": float(tm["setup_and_compile_s"]), "first_chunk_s": float(tm["first_chunk_s"]),
            "steps": int(tm["steps"]),
            "threads": f"XLA CPU, {os.cpu_count()} cores", "front": fronts, "status": r.status,
            "command": f"python benchmarks/peers.py --a-over-d {a_over_d}"}


def write(rows, how, argv):
    OUT.mkdir(exist_ok=True)
    dev = jax.devices()[0]
    head = (f"# Time to solution on the dam break: jslug against PySPH\n\n"
            f"{platform.processor() or platform.machine()}, jslug on {dev.platform} (jax {jax.__version__}, "
            f"float64); one invocation: `python benchmarks/peers.py{argv}`. The column a x 2a in a 4a tank, to "
            f"T = t sqrt(2 g / a) = 3; front: the largest x / a within 0.05 a of the floor.")
    (OUT / "peers.json").write_text(json.dumps({"header": head, "rows": rows, "pysph_how": how}, indent=1))
    lines = [head, "", "| code | scheme | fluid particles | steps | time to solution, s | stepping after the first output, s (steps) | "
             "front x/a at T = 1 | T = 2 | T = 3 |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f = r.get("front", {})
        cells = [f"{f.get(k, math.nan):.3f}" for k in ("T=1", "T=2", "T=3")]
        step_s = "-" if r.get("stepping_s") is None else f"{r['stepping_s']:.1f} ({r['stepping_steps']})"
        lines.append(f"| {r['code']} | {r['scheme']} | {r['particles']} | {r.get('steps', '-')} | {r['wall_s']:.1f} | "
                     f"{step_s} | " + " | ".join(cells) + " |")
    lines += ["", "jslug's time to solution is the whole `jslug.simulate` call: set-up, XLA compilation (of its set-up, "
              "`compile_s` in the JSON, and of its step, inside the first output's chunk, `first_chunk_s`) and "
              "stepping; with `JAX_COMPILATION_CACHE_DIR` set and a run before, the compiled programs come from "
              "that cache (the environment of this invocation: "
              f"{'cache ' + os.environ['JAX_COMPILATION_CACHE_DIR'] if os.environ.get('JAX_COMPILATION_CACHE_DIR') else 'no cache'}). "
              "PySPH's is the second run of its example, its generated code already compiled."]
    if how:
        lines += ["", "PySPH runs: " + how]
    (OUT / "peers.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pysph", type=Path, default=None, help="JSON of PySPH records measured on this machine")
    ap.add_argument("--a-over-d", type=int, default=40)
    ap.add_argument("--also-axial", action="store_true",
                    help="run jslug also with the axial coarse space alone (coarse_nodes_across = 1), the earlier default")
    a = ap.parse_args(argv)
    rows = [run_jslug(a.a_over_d, across=c) for c in (["auto", 1] if a.also_axial else ["auto"])]
    print(json.dumps(rows), flush=True)
    how = ""
    if a.pysph is not None:
        data = json.loads(a.pysph.read_text())
        rows += data["rows"]
        how = data.get("how", "")
    extra = "" if argv is None and len(__import__("sys").argv) == 1 else " " + " ".join(
        argv if argv is not None else __import__("sys").argv[1:])
    write(rows, how, extra)


if __name__ == "__main__":
    main()
