"""The axial coarse space's size (issue 19): 64 fixed nodes against ``coarse_nodes = "auto"``,
and the coarse inverse by the sweep operator against the inverse by halves, in one run.

- **Slugs** of the step-cost benchmark (D/d = 8, plug flow, default solver; ``--sizes``,
  default 1k, 4k, 10k and 40k particles, L0 = 0.14-5.6 m): ms/step (a 20-step chunk, median of
  ``--repeats`` round-robin repeats, compilation excluded) and CG iterations a step with
  ``solver.coarse_nodes = 64`` (the earlier default) and ``"auto"`` (one node per 4 kernel
  supports of the slug's length, plus 2; 16 to 512).
- **The coarse inverse** of an m x m SPD matrix (a 1D Laplacian plus 1e-6 I), m = 64-512:
  ``jslug.pressure._sweep_inverse`` (m rank-one updates) against ``_spd_inverse`` (by halves,
  matrix products), median of 7 calls, and ||X E - I||.

Writes ``benchmarks/results/coarse_nodes.{json,md}``.

    python benchmarks/coarse_nodes.py [--sizes 1000 4000 10000 40000] [--repeats 5]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jslug import pressure
from jslug.step import make_step

jax.config.update("jax_enable_x64", True)

HERE = Path(__file__).parent
OUT = HERE / "results"


def slugs(sizes, repeats):
    sys.path.insert(0, str(HERE))
    from step_cost import scene_for  # benchmarks/step_cost.py: the same slugs
    rows = []
    for n in sizes:
        base = scene_for(n)
        runs = {}
        for cn in (64, "auto"):
            sc = base.replace(solver=dataclasses.replace(base.solver, coarse_nodes=cn))
            cfg, prm, x, v, act = sc.build()
            init, step = make_step(cfg)
            st = jax.jit(init)(x, v, act, prm)
            chunk = jax.jit(lambda s, p, step=step: jax.lax.scan(lambda c, _: step(c, p), s, None, length=20))
            st, _ = chunk(st, prm)  # compiles, and moves the slug off its lattice
            jax.block_until_ready(st)
            ax = np.asarray(cfg.conduit.axial(jnp.asarray(x)))
            runs[cn] = dict(chunk=chunk, st=st, prm=prm, m=cfg.pressure.coarse_nodes, times=[],
                            L0=float(ax.max() - ax.min()), particles=int(np.sum(np.asarray(act))))
        for _ in range(repeats):  # round-robin: a drift of the machine's speed hits both alike
            for r in runs.values():
                t0 = time.perf_counter()
                out, info = r["chunk"](r["st"], r["prm"])
                jax.block_until_ready(out)
                r["times"].append(time.perf_counter() - t0)
                r["cg"] = float(np.mean(np.asarray(info.cg_iters)))
        fixed, auto = runs[64], runs["auto"]
        row = dict(particles=fixed["particles"], L0=fixed["L0"], m_auto=auto["m"],
                   ms_64=1e3 * statistics.median(fixed["times"]) / 20, cg_64=fixed["cg"],
                   ms_auto=1e3 * statistics.median(auto["times"]) / 20, cg_auto=auto["cg"])
        row["speedup"] = row["ms_64"] / row["ms_auto"]
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def inverses(ms=(64, 128, 256, 512)):
    rows = []
    for m in ms:
        E = jnp.asarray(np.diag(2.0 * np.ones(m)) - np.diag(np.ones(m - 1), 1) - np.diag(np.ones(m - 1), -1)
                        + 1e-6 * np.eye(m))
        row = dict(m=m)
        for name, fn in (("sweep", pressure._sweep_inverse), ("halves", pressure._spd_inverse)):
            f = jax.jit(lambda E, fn=fn: fn(E, 1e-12))
            X = jax.block_until_ready(f(E))
            ts = []
            for _ in range(7):
                t0 = time.perf_counter()
                jax.block_until_ready(f(E))
                ts.append(time.perf_counter() - t0)
            row[f"{name}_ms"] = 1e3 * statistics.median(ts)
            row[f"{name}_err"] = float(jnp.max(jnp.abs(X @ E - jnp.eye(m))))
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def write(slug_rows, inv_rows, repeats):
    OUT.mkdir(exist_ok=True)
    dev = jax.devices()[0]
    head = (f"Axial coarse space ({dev.platform}, {jax.device_count()} device(s), "
            f"{platform.processor() or platform.machine()}, jax {jax.__version__}, float64; one run)")
    (OUT / "coarse_nodes.json").write_text(json.dumps({"header": head, "slugs": slug_rows,
                                                       "inverses": inv_rows}, indent=1))
    lines = [head, "", f"## Slugs (D/d = 8, plug flow; 20-step chunks, median of {repeats} round-robin repeats)",
             "", "| particles | L0, m | nodes (auto) | ms/step, 64 nodes | CG it/step, 64 | ms/step, auto "
             "| CG it/step, auto | speed-up |", "|---|---|---|---|---|---|---|---|"]
    for r in slug_rows:
        lines.append(f"| {r['particles']} | {r['L0']:.2f} | {r['m_auto']} | {r['ms_64']:.1f} | {r['cg_64']:.1f} | "
                     f"{r['ms_auto']:.1f} | {r['cg_auto']:.1f} | {r['speedup']:.2f}x |")
    lines += ["", "Nodes are at least 4 H apart: with 64 of them a slug longer than 63 such widths gets "
              "wider ones, and its iterations grow with its length.", "",
              "## The coarse inverse (median of 7 calls)", "",
              "| m | sweep ms | by halves ms | sweep: max abs(X E - I) | by halves |", "|---|---|---|---|---|"]
    for r in inv_rows:
        lines.append(f"| {r['m']} | {r['sweep_ms']:.2f} | {r['halves_ms']:.2f} | {r['sweep_err']:.1e} | "
                     f"{r['halves_err']:.1e} |")
    lines += ["", "Up to 64 rows the inverse by halves is the sweep itself.", "",
              "Reproduce: `python benchmarks/coarse_nodes.py`.", ""]
    (OUT / "coarse_nodes.md").write_text("\n".join(lines))
    print(f"wrote {OUT / 'coarse_nodes.md'}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 4000, 10000, 40000])
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)
    inv_rows = inverses()
    slug_rows = slugs(a.sizes, a.repeats)
    write(slug_rows, inv_rows, a.repeats)


if __name__ == "__main__":
    main()
