"""Pressure noise of the compatible scheme against the paper's (issue 17).

The accuracy study's slug (benchmarks/accuracy_cost.py) at D/d = 12, CFL 0.2, inviscid, to
t = 20 ms. At each output from 5 ms on, the pressure of the particles more than 1.5 D from
both ends is fitted by a quadratic in (x, y); the noise is the RMS of p minus the fit over P.
Runs: the paper's scheme (guard on) and the compatible scheme (guard off) with the pressure
stabilisation eps = 0.1 (default), 0.01 and 0.

    python benchmarks/pressure_noise.py    # about 5 minutes on 2 cores

Writes benchmarks/results/pressure_noise.{json,md}.
"""
from __future__ import annotations

import dataclasses
import json
import platform
import time
from pathlib import Path

import jax
import numpy as np

import jslug
from accuracy_cost import D, P, scene  # noqa: E402 (benchmarks/ is the script's directory)

OUT = Path(__file__).parent / "results"


def noise(r):
    vals = []
    for k, t in enumerate(r.times):
        if t < 0.005:
            continue
        x, p = r.snapshots["x"][k], r.snapshots["p"][k]
        s = x[:, 0]
        mid = (s > s.min() + 1.5 * D) & (s < s.max() - 1.5 * D)
        X, Y = x[mid, 0], x[mid, 1]
        A = np.stack([np.ones_like(X), X, Y, X * X, X * Y, Y * Y], axis=1)
        c, *_ = np.linalg.lstsq(A, p[mid], rcond=None)
        vals.append(float(np.sqrt(np.mean((p[mid] - A @ c) ** 2)) / P))
    return vals


def main():
    rows = []
    for scheme, eps in (("paper", None), ("compatible", 0.1), ("compatible", 0.01), ("compatible", 0.0)):
        sc, _ = scene(D_over_d=12.0, cfl=0.2)
        sv = dataclasses.replace(sc.solver, scheme=scheme, projection_guard=(scheme == "paper"),
                                 **({} if eps is None else {"stabilization": eps}))
        sc = sc.replace(nu=0.0, effects=tuple(e for e in sc.effects if e != "viscosity"), solver=sv, t_end=0.02)
        t0 = time.perf_counter()
        r = jslug.simulate(sc, throw=False)
        wall = time.perf_counter() - t0
        n = noise(r) if r.status == "completed" else []
        rows.append({"scheme": scheme, "eps": eps, "status": r.status, "noise_mean": float(np.mean(n)) if n else None,
                     "noise_max": float(np.max(n)) if n else None, "cg_per_step": float(np.mean(r.steps["cg_iters"])),
                     "wall_s": wall})
        print(rows[-1], flush=True)
    meta = {"machine": platform.platform(), "jax": jax.__version__}
    OUT.mkdir(exist_ok=True)
    (OUT / "pressure_noise.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    L = ["# Pressure noise (benchmarks/pressure_noise.py)", "",
         "D/d = 12 slug of the accuracy study (L0 = 0.1 m, P = 1e4 Pa), CFL 0.2, inviscid, outputs from 5 to 20 ms. "
         "Noise: RMS of p minus a quadratic fit in (x, y) over the particles more than 1.5 D from both ends, over P.", "",
         "| scheme | stabilisation eps | status | noise, mean | noise, max | CG iterations / step | wall (s) |",
         "|---|---|---|---|---|---|---|"]
    for r in rows:
        eps = "-" if r["eps"] is None else f"{r['eps']:g}"
        nm = "-" if r["noise_mean"] is None else f"{r['noise_mean']:.2e}"
        nx = "-" if r["noise_max"] is None else f"{r['noise_max']:.2e}"
        L.append(f"| {r['scheme']} | {eps} | {r['status']} | {nm} | {nx} | {r['cg_per_step']:.0f} | {r['wall_s']:.0f} |")
    L += ["", f"Machine: {meta['machine']}, jax {meta['jax']}."]
    (OUT / "pressure_noise.md").write_text("\n".join(L) + "\n")
    print(f"wrote {OUT / 'pressure_noise.md'}")


if __name__ == "__main__":
    main()
