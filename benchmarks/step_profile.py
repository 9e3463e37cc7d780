"""Where a step's time goes, stage by stage, from a profile of the compiled step (issue 19).

A chunk of steps is compiled, run once to move the particles, then run under
``jax.profiler.trace``; every leaf kernel of the trace is attributed to the stage whose JAX
name scope its HLO instruction carries (``jslug.stage.*`` of :func:`jslug.step.core.make_step`,
the effects' ``jslug.effect.*``, and within the solve ``preconditioner``, ``lift``,
``increment``, ``matvec``, ``precond``). Kernel times are summed over XLA's threads, so their
total exceeds the wall time on a multi-core machine; the shares are what to read. Neighbour
rebuilds fall inside the chunk as they do in a run (the rebuild fraction is printed).

Cases: the step-cost benchmark's 10k slug (plug flow, no rebuild) and the dam break preset
(a/d = 40, after 150 steps: rebuilds in about half the steps).

Writes ``benchmarks/results/step_profile.{json,md}``.

    python benchmarks/step_profile.py [--steps 20] [--only NAME ...]
"""
from __future__ import annotations

import argparse
import collections
import glob
import json
import platform
import re
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import jslug
from jslug.step import make_step

jax.config.update("jax_enable_x64", True)

HERE = Path(__file__).parent
OUT = HERE / "results"
SOLVE_PARTS = ("preconditioner", "system", "lift", "increment")
INNER = ("matvec", "precond")


def cases():
    sys.path.insert(0, str(HERE))
    from step_cost import scene_for  # benchmarks/step_cost.py
    yield "step-cost slug, 10k", scene_for(10000), 0
    yield "dam break, a/d = 40, from step 150", jslug.scenes.dam_break(a_over_d=40), 150


def stage_of(op_name: str) -> str:
    """The stage an HLO op_name path belongs to: its jslug scopes, the solve split further."""
    parts = op_name.split("/")
    tags = [p for p in parts if p.startswith("jslug.")]
    if not tags:
        return "(outside the stages)"
    head = tags[0][len("jslug."):]
    if head == "stage.solve":
        sub = [p for p in parts if p in SOLVE_PARTS]
        inner = [p for p in parts if p in INNER]
        head += "/" + (sub[0] if sub else "other") + ("/" + inner[0] if inner and sub and sub[0] in ("lift", "increment") else "")
    elif len(tags) > 1 and tags[1].startswith("jslug.effect."):
        head += "/" + tags[1][len("jslug."):]
    return head


def op_names(compiled_text: str) -> dict:
    out = {}
    for line in compiled_text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = .*?op_name=\"([^\"]*)\"", line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def measure(sc, warm, steps):
    cfg, prm, x, v, act = sc.build()
    init, step = make_step(cfg)
    st = jax.jit(init)(x, v, act, prm)
    if warm:
        st, _ = jax.jit(lambda s, p: jax.lax.scan(lambda c, _: step(c, p), s, None, length=warm))(st, prm)
    chunk = jax.jit(lambda s, p: jax.lax.scan(lambda c, _: step(c, p), s, None, length=steps))
    st1, _ = chunk(st, prm)
    jax.block_until_ready(st1)
    t0 = time.perf_counter()
    st2, info = chunk(st1, prm)
    jax.block_until_ready(st2)
    wall = (time.perf_counter() - t0) / steps
    names = op_names(chunk.lower(st1, prm).compile().as_text())
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            out, _ = chunk(st2, prm)
            jax.block_until_ready(out)
        pd = jax.profiler.ProfileData.from_file(glob.glob(d + "/**/*.xplane.pb", recursive=True)[0])
        agg = collections.Counter()
        for plane in pd.planes:
            for line in plane.lines:
                for ev in line.events:
                    if ev.name in names:
                        agg[stage_of(names[ev.name])] += ev.duration_ns
    total = sum(agg.values())
    return dict(particles=int(np.sum(np.asarray(act))), ms_per_step=1e3 * wall,
                cg_per_step=float(np.mean(np.asarray(info.cg_iters))),
                rebuild_fraction=float(np.mean(np.asarray(info.rebuilt))),
                kernel_ms_per_step=total / 1e6 / steps,
                stages={k: t / total for k, t in agg.most_common()})


def write(rows, steps, argv):
    OUT.mkdir(exist_ok=True)
    head = (f"# Where a step's time goes: a profile of the compiled step, by stage\n\n"
            f"{jax.devices()[0].platform}, {platform.processor() or platform.machine()}, jax {jax.__version__}, "
            f"float64; one run: `python benchmarks/step_profile.py{argv}`. A {steps}-step chunk under "
            f"`jax.profiler.trace`, each leaf kernel attributed to the name scope of its HLO instruction; "
            f"shares of the summed kernel time (summed over XLA's threads, so more than the wall time).")
    (OUT / "step_profile.json").write_text(json.dumps({"header": head, "rows": rows}, indent=1))
    lines = [head]
    for r in rows:
        lines += ["", f"## {r['case']}", "",
                  f"{r['particles']} particles; {r['ms_per_step']:.1f} ms a step (wall, the chunk before the "
                  f"profiled one); {r['cg_per_step']:.1f} CG iterations a step; neighbour rebuilds in "
                  f"{100 * r['rebuild_fraction']:.0f} % of steps; kernel time {r['kernel_ms_per_step']:.1f} ms a step.",
                  "", "| stage | share of kernel time |", "|---|---|"]
        for k, share in r["stages"].items():
            if share >= 0.003:
                lines.append(f"| {k} | {100 * share:.1f} % |")
    lines.append("")
    (OUT / "step_profile.md").write_text("\n".join(lines))
    print("\n".join(lines))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--only", nargs="+", default=None, help="cases whose name contains one of these")
    a = ap.parse_args(argv)
    rows = []
    for name, sc, warm in cases():
        if a.only and not any(o in name for o in a.only):
            continue
        row = dict(case=name, **measure(sc, warm, a.steps))
        print(json.dumps(row), flush=True)
        rows.append(row)
    extra = "" if argv is None and len(sys.argv) == 1 else " " + " ".join(argv if argv is not None else sys.argv[1:])
    write(rows, a.steps, extra)


if __name__ == "__main__":
    main()
