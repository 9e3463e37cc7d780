"""CG iterations against resolution and shape (issue 19): the axial coarse space against the
bilinear grid of ``solver.coarse_nodes_across = "auto"``, in one run.

The PPE preconditioner is two-level: Jacobi plus a Galerkin coarse correction. With hats of the
axial coordinate only (``coarse_nodes_across = 1``, the earlier default) nothing carries the
pressure across the pipe, and the iterations grow as the spacing d shrinks across it; on a
tank or a free blob, whose pressure varies in both directions, the axial hats help little.
The grid adds one node per 4 kernel supports across, plus 1 (bilinear hats; "auto" keeps
the axial hats alone where that gives fewer than 3, a pipe at D/d of 12 or less). The dam
break's 20-step window is early (T of about 0.15-0.3, a tall column, where hats across help
most); benchmarks/peers.py times its whole run to T = 3.

Cases, each from its initial state, a 20-step chunk compiled first (it also moves the
particles off their lattice), then ``--repeats`` round-robin chunks of both variants (median
ms/step, compilation excluded; mean CG iterations a step, all solves of a step):

- the accuracy study's slug (1 m, D = 0.01 m, P = 1e5 Pa, from rest) at D/d = 8 to 40;
- the step-cost benchmark's 10k slug (D/d = 8, 1.4 m, plug flow);
- the Sec. 3.2 slug of benchmarks/hybrid.py (L0 = 2 m, D = 0.1 m, d = 5 mm: D/d = 20), full
  and hybrid model (the hybrid one's grid spans the whole initial slug, its active ends
  hold a few of its nodes);
- the dam break preset (a column a x 2a in a 4a tank, a/d = 40);
- a free-surface patch: a circular blob of 5k particles without walls or gravity, in the
  elliptical-drop velocity field v = A (x, -y).

Writes ``benchmarks/results/coarse_grid.{json,md}``.

    python benchmarks/coarse_grid.py [--repeats 3] [--only NAME ...]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

import jslug
from jslug.step import describe_fault, make_step

jax.config.update("jax_enable_x64", True)

HERE = Path(__file__).parent
OUT = HERE / "results"
STEPS = 20


def patch(n_target=5000, d=1e-3, A=10.0):
    """A circular free-surface blob of about ``n_target`` particles, no walls, no gravity."""
    R = d * math.sqrt(n_target * math.sqrt(3) / 2 / math.pi)
    dy = d * math.sqrt(3) / 2
    pts = [(i * d + (0.5 * d if j % 2 else 0.0), j * dy)
           for j in range(-int(R / dy) - 1, int(R / dy) + 2) for i in range(-int(R / d) - 2, int(R / d) + 3)]
    x = np.array([p for p in pts if p[0] ** 2 + p[1] ** 2 <= R * R])
    v = A * np.stack([x[:, 0], -x[:, 1]], axis=1)
    h = 1.5 * d
    dt = 0.1 * h / (A * R)
    return jslug.Scene(name="patch", d=d, positions=x, velocities=v, g=0.0, dt=dt, t_end=100 * dt,
                       output_interval=10 * dt, effects=("free_surface", "shifting"))


def cases():
    sys.path.insert(0, str(HERE))
    from accuracy_cost import scene as study_scene  # benchmarks/accuracy_cost.py
    from step_cost import scene_for                 # benchmarks/step_cost.py
    for q in (8, 12, 16, 24, 32, 40):
        yield f"study slug D/d = {q}", study_scene(D_over_d=float(q), cfl=0.25)[0]
    yield "step-cost slug, 10k", scene_for(10000)
    from hybrid import scene as sec32                # benchmarks/hybrid.py: the same slug
    for hybrid in (False, True):
        yield f"Sec. 3.2 slug, d = 5 mm, {'hybrid' if hybrid else 'full'}", sec32(2.0, 0.005, 0.1, hybrid, 0.01)
    yield "dam break, a/d = 40", jslug.scenes.dam_break(a_over_d=40)
    yield "free-surface patch, 5k", patch()


def variants(base):
    for across in (1, "auto"):
        yield across, base.replace(solver=dataclasses.replace(base.solver, coarse_nodes_across=across))


def round_robin(scenes, repeats):
    """Each scene of ``{key: scene}`` compiled as a STEPS-step chunk from its start (run once:
    compile_s; it also moves the particles off their lattice), then ``repeats`` round-robin
    chunks of all from that state, so a drift of the machine's speed hits every variant alike.
    Returns {key: dict(times, cg (mean CG it/step a chunk), x (the last chunk's positions),
    compile_s, grid, particles)}."""
    runs = {}
    for key, sc in scenes.items():
        cfg, prm, x, v, act = sc.build()
        init, step = make_step(cfg)
        st = jax.jit(init)(x, v, act, prm)
        chunk = jax.jit(lambda s, p, step=step: jax.lax.scan(lambda c, _: step(c, p), s, None, length=STEPS))
        t0 = time.perf_counter()
        st, _ = chunk(st, prm)
        jax.block_until_ready(st)
        runs[key] = dict(chunk=chunk, st=st, prm=prm, times=[], cg=[], compile_s=time.perf_counter() - t0,
                         grid=(cfg.pressure.coarse_nodes, cfg.pressure.coarse_across),
                         particles=int(np.sum(np.asarray(act))))
    for _ in range(repeats):
        for r in runs.values():
            t0 = time.perf_counter()
            out, info = r["chunk"](r["st"], r["prm"])
            jax.block_until_ready(out)
            r["times"].append(time.perf_counter() - t0)
            r["cg"].append(float(np.mean(np.asarray(info.cg_iters))))
            r["x"] = np.asarray(out.x)
            assert int(out.status) == 0, describe_fault(out.fault)
    return runs


def measure(base, repeats):
    runs = round_robin(dict(variants(base)), repeats)
    ax, gr = runs[1], runs["auto"]
    return dict(particles=ax["particles"], grid_axial=list(ax["grid"]), grid_auto=list(gr["grid"]),
                cg_axial=statistics.mean(ax["cg"]), cg_auto=statistics.mean(gr["cg"]),
                ms_axial=1e3 * statistics.median(ax["times"]) / STEPS,
                ms_auto=1e3 * statistics.median(gr["times"]) / STEPS,
                compile_axial=ax["compile_s"], compile_auto=gr["compile_s"])


def write(rows, repeats, argv):
    OUT.mkdir(exist_ok=True)
    dev = jax.devices()[0]
    head = (f"# CG iterations against resolution and shape: axial hats against the bilinear grid\n\n"
            f"{dev.platform}, {jax.device_count()} device(s), {platform.processor() or platform.machine()}, "
            f"jax {jax.__version__}, float64; one run: `python benchmarks/coarse_grid.py{argv}`. "
            f"{STEPS}-step chunks from each case's start (the first compiles), then the median of "
            f"{repeats} round-robin chunks.")
    (OUT / "coarse_grid.json").write_text(json.dumps({"header": head, "rows": rows}, indent=1))
    lines = [head, "", "| case | particles | axial nodes | CG it/step, axial | ms/step, axial | grid (axial x across) "
             "| CG it/step, grid | ms/step, grid | speed-up |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['particles']} | {r['grid_axial'][0]} | {r['cg_axial']:.1f} | "
                     f"{r['ms_axial']:.1f} | {r['grid_auto'][0]} x {r['grid_auto'][1]} | {r['cg_auto']:.1f} | "
                     f"{r['ms_auto']:.1f} | {r['ms_axial'] / r['ms_auto']:.2f}x |")
    study = [r for r in rows if r["case"].startswith("study slug")]
    if len(study) >= 2:
        for key, name in (("cg_axial", "axial"), ("cg_auto", "grid")):
            vals = [r[key] for r in study]
            lines.append("")
            lines.append(f"Study slug, {name}: CG iterations a step from {study[0]['case'][11:]} to "
                         f"{study[-1]['case'][11:]}: {vals[0]:.1f} -> {vals[-1]:.1f}, largest / smallest "
                         f"{max(vals) / min(vals):.2f}.")
    lines += ["", "CG it/step: all solves of a step (the compatible scheme's lift passes and its increment). "
              "Nodes: at least 4 H apart along the axis and at least the widest coupling apart across.", ""]
    (OUT / "coarse_grid.md").write_text("\n".join(lines))
    print("\n".join(lines))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", nargs="+", default=None, help="cases whose name contains one of these")
    a = ap.parse_args(argv)
    rows = []
    for name, sc in cases():
        if a.only and not any(o in name for o in a.only):
            continue
        row = dict(case=name, **measure(sc, a.repeats))
        print(json.dumps(row), flush=True)
        rows.append(row)
    extra = "" if argv is None and len(sys.argv) == 1 else " " + " ".join(argv if argv is not None else sys.argv[1:])
    write(rows, a.repeats, extra)


if __name__ == "__main__":
    main()
