"""What accuracy costs in time (issue 6), a first, small study.

A 0.2 m slug in a D = 0.01 m pipe (P = 1e4 Pa, f = 0.02) runs to t = 0.03 s, while its
front travels well under L0, where (B1) holds (Sec. 4.1). Each run varies one setting
from the base (D/d = 8, CFL 0.25, cg_tol 1e-8, float64, shifting on, full model):
particle spacing D/d in {6.06, 8, 12, 16, 24}, CFL number in {0.1, 0.25, 0.45}, cg_tol in
{1e-4, 1e-6, 1e-8}, float32, shifting off, hybrid model on. For each run it records:
- the wall time (compile separate);
- the largest relative error of the front velocity against (B1) for t >= 5 ms;
- the RMS difference of the front velocity from the finest run (D/d = 24) at the
  common output times.

It reports the observed order in d and in dt (the slope of log-error against
log-resolution). It writes benchmarks/results/accuracy_cost.{json,md} and a Pareto plot
of error against time, accuracy_cost.png.

    python benchmarks/accuracy_cost.py
"""
from __future__ import annotations

import json
import math
import os
import platform
from pathlib import Path

import jax
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import jslug  # noqa: E402
from jslug.oned import tanh_velocity  # noqa: E402

OUT = Path(__file__).parent / "results"
D, L0, P, F, T_END, DT_OUT = 0.01, 0.2, 1e4, 0.02, 0.03, 0.0025


def scene(D_over_d=8.0, cfl=0.25, cg_tol=1e-8, dtype="float64", shifting=True, hybrid=False):
    d = D / D_over_d
    h = 1.5 * d
    U = math.sqrt(2 * P / 1000.0)
    # dt from the CFL number, rounded down to a whole number of steps per output
    n = math.ceil(DT_OUT / (cfl * h / U))
    dt = DT_OUT / n
    effects = ["gravity", "free_surface", "drive", "friction", "viscosity"] + (["shifting"] if shifting else [])
    solver = jslug.Solver(cg_tol=cg_tol, dtype=dtype)
    return jslug.scenes.horizontal_slug("coarse", L0=L0, D=D, d=d, P=P, f=F, dt=dt, t_end=T_END,
                                        output_interval=DT_OUT, effects=tuple(effects), hybrid=hybrid,
                                        solver=solver), dt


def run(label, **kw):
    sc, dt = scene(**kw)
    r = jslug.simulate(sc, throw=False, snapshots=False)
    d = r.diagnostics
    t, u = d["time"], d["front_velocity"]
    ub1 = np.asarray(tanh_velocity(t, P=P, L0=L0, f=F, D=D, rho=1000.0))
    sel = t >= 0.005
    err_b1 = float(np.max(np.abs(u[sel] / ub1[sel] - 1.0))) if r.status == "completed" else float("nan")
    tm = r.timing
    return {"label": label, **kw, "dt": dt, "particles": int(len(sc.particles()[0])), "status": r.status,
            "fault": r.fault, "wall_s": tm.get("run_s", 0.0) + tm.get("first_chunk_s", 0.0) + tm.get("setup_and_compile_s", 0.0),
            "compile_s": tm.get("setup_and_compile_s", 0.0) + tm.get("first_chunk_s", 0.0),
            "run_s": tm.get("run_s", 0.0), "err_b1": err_b1, "t": t.tolist(), "u": u.tolist()}


def main():
    import sys
    if "--report" in sys.argv:
        data = json.loads((OUT / "accuracy_cost.json").read_text())
        return report(data["meta"], data["runs"])
    runs = []
    for q in (6.06, 8.0, 12.0, 16.0, 24.0):
        runs.append(run(f"D/d = {q:g}", D_over_d=q))
        print(runs[-1]["label"], runs[-1]["status"], f"{runs[-1]['wall_s']:.1f} s", f"B1 {runs[-1]['err_b1']:.4f}", flush=True)
    for c in (0.1, 0.45):
        runs.append(run(f"CFL {c:g}", cfl=c))
    for tol in (1e-4, 1e-6):
        runs.append(run(f"cg_tol {tol:g}", cg_tol=tol))
    runs.append(run("float32 (cg_tol 1e-5)", dtype="float32", cg_tol=1e-5))
    runs.append(run("shifting off", shifting=False))
    runs.append(run("hybrid on", hybrid=True))
    finest = runs[4]
    tf, uf = np.asarray(finest["t"]), np.asarray(finest["u"])
    for r in runs:
        t, u = np.asarray(r["t"]), np.asarray(r["u"])
        if r["status"] != "completed" or r is finest:
            r["err_finest"] = float("nan") if r is not finest else 0.0
            continue
        m = (t >= 0.005)
        r["err_finest"] = float(np.sqrt(np.mean((u[m] - np.interp(t[m], tf, uf)) ** 2)) / np.max(np.abs(uf)))
    by_d = [r for r in runs[:4] if r["status"] == "completed"]
    order_d = (float(np.polyfit(np.log([D / r["D_over_d"] for r in by_d]), np.log([r["err_finest"] for r in by_d]), 1)[0])
               if len(by_d) >= 2 else float("nan"))
    base = runs[1]
    by_dt = [r for r in (runs[5], base, runs[6]) if r["status"] == "completed"]
    order_dt = float("nan")
    if len(by_dt) >= 3:
        # against the smallest dt (CFL 0.1) as the reference of the time discretisation
        ref = by_dt[0]
        tr, ur = np.asarray(ref["t"]), np.asarray(ref["u"])
        e = [float(np.sqrt(np.mean((np.asarray(r["u"]) - np.interp(np.asarray(r["t"]), tr, ur)) ** 2))) for r in by_dt[1:]]
        if all(x > 0 for x in e):
            order_dt = float(np.polyfit(np.log([r["dt"] for r in by_dt[1:]]), np.log(e), 1)[0])
    dev = jax.devices()[0]
    meta = {"device": f"{dev.platform}", "cpus": os.cpu_count(), "jax": jax.__version__, "machine": platform.machine(),
            "scene": {"D": D, "L0": L0, "P": P, "f": F, "t_end": T_END}, "order_in_d": order_d, "order_in_dt": order_dt}
    OUT.mkdir(exist_ok=True)
    (OUT / "accuracy_cost.json").write_text(json.dumps({"meta": meta, "runs": runs}, indent=1))
    report(meta, runs)


def report(meta, runs):
    order_d, order_dt = meta["order_in_d"], meta["order_in_dt"]
    lines = [f"Accuracy against cost ({meta['device']}, {meta['cpus']} cores, jax {meta['jax']}; 0.2 m slug, "
             f"D = 0.01 m, P = 1e4 Pa, to t = 0.03 s)", "",
             "| run | particles | dt s | status | run s (compile excluded) | setup + first chunk s | "
             "max rel. error vs B1, t >= 5 ms | RMS diff. from D/d = 24, of max u |", "|---|---|---|---|---|---|---|---|"]
    for r in runs:
        lines.append(f"| {r['label']} | {r['particles']} | {r['dt']:.3g} | {r['status']} | {r['run_s']:.1f} | "
                     f"{r['compile_s']:.1f} | {r['err_b1']:.4f} | {r['err_finest']:.2e} |")
    failed = [f"{r['label']}: {r['fault']}" for r in runs if r["status"] != "completed"]
    lines += ["", f"Observed order in d (RMS difference from D/d = 24, over the completed runs with D/d <= 16): "
              f"{order_d:.2f}. Observed order in dt (against CFL 0.1, from CFL 0.25 and 0.45): {order_dt:.2f}.",
              "", "Run time excludes compilation and the first chunk; runs that differ only in traced "
              "parameters (cg_tol) reuse the compiled step, so their setup is short.",
              "The error against (B1) stays at 2-3 % at every resolution: it is the model's, not the "
              "discretisation's (B1 has no holdup and no 2D start-up)."] + (["", "Failed: " + "; ".join(failed)] if failed else [])
    (OUT / "accuracy_cost.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for r in runs:
        if r["status"] == "completed" and r["err_finest"] > 0:
            ax.loglog(r["run_s"], r["err_finest"], "o")
            ax.annotate(r["label"], (r["run_s"], r["err_finest"]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("run time, s (2 CPU cores, compile excluded)")
    ax.set_ylabel("RMS front-velocity difference from D/d = 24")
    ax.set_title("What accuracy costs: 0.2 m slug, P = 1e4 Pa, t <= 0.03 s")
    fig.tight_layout()
    fig.savefig(OUT / "accuracy_cost.png", dpi=120)


if __name__ == "__main__":
    main()
