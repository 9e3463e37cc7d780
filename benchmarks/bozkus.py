"""Sec. 5: slugs of L0 = 3 m and 5 m pushed by 5 bar up the 12 m Bozkus pipe into the elbow.

For each L0: the ``bozkus_pipe`` preset (D = 0.1 m, theta = 0.08 rad, P = 5e5 Pa,
f = 0.02, hybrid model on the main pipe, monitor point (11.965, -0.09) m) at the
particle spacing ``--d``, adaptive time step (CFL 0.25, dt at most ``--dt``), one
output every ``--out-dt`` s (the monitor history is sampled at that resolution:
with adaptive dt each sample is the time mean over its interval).

Measured and written to benchmarks/results/bozkus.{json,md}:
- at the elbow (the first output at which the front passes the elbow's start): the
  inner length x_f - x_t and the inner slug's velocity, against the paper's 2.1 m and
  46 m/s (L0 = 3 m) and 4.5 m and 30 m/s (L0 = 5 m);
- the monitor pressure (Eq. 14), its 5 ms average (Eq. 15) and its peak, against
  rho u_avg^2 of the inner slug;
- the 1D model of Appendix B with inclination on the same layout (front travel from
  its start to the elbow), with beta = 0 and with the beta that the run's own inner
  length gives through Eq. (13);
- wall time, steps, particle counts, reallocations.
Figures: bozkus_fig12.png (Fig. 12 for both lengths) and bozkus_L0=<L0>.png (the
slug in the pipe, Figs. 8, 10, 11).

    python benchmarks/bozkus.py [--d 0.01] [--lengths 3,5] [--t-end 0.75]
"""
from __future__ import annotations

import argparse
import json
import math
import platform
import time
from pathlib import Path

import numpy as np

import jslug
from jslug import oned, plot

OUT = Path(__file__).parent / "results"
PAPER = {3.0: {"inner_length": 2.1, "velocity": 46.0, "particles": 11975},
         5.0: {"inner_length": 4.5, "velocity": 30.0, "particles": 15577}}


def run_one(L0, d, dt, out_dt, t_end):
    sc = jslug.scenes.bozkus_pipe(L0=L0, d=d, dt=dt, t_end=t_end, output_interval=out_dt,
                                  solver=jslug.Solver(adaptive_dt=True))
    marks = jslug.scenes.bozkus_marks(sc.conduit)
    n = len(sc.particles()[0])
    print(f"L0 = {L0} m: {n} particles, d = {d} m", flush=True)
    t0 = time.perf_counter()
    r = jslug.simulate(sc, throw=False, progress=True, out=OUT / f"bozkus_L0={L0:g}.h5")
    wall = time.perf_counter() - t0
    dg = r.diagnostics
    t = dg["time"]
    s_e = marks["s_elbow0"]
    hit = np.nonzero(dg["front_position"] >= s_e)[0]
    at = {}
    if len(hit):
        k = int(hit[0])
        at = {"time": float(t[k]), "front_position": float(dg["front_position"][k]),
              "inner_length": float(dg["inner_length"][k]),
              "front_velocity": float(dg["front_velocity"][k])}
        m = r.monitor()
        j = int(np.searchsorted(m["t"], t[k]))
        at["inner_velocity"] = float(m["rho_u2"][min(j, len(m["t"]) - 1)] / sc.rho) ** 0.5
    m = r.monitor()
    ok = np.isfinite(m["p_avg"])
    peak = {}
    if ok.any():
        i = int(np.nanargmax(m["p_avg"]))
        peak = {"p_avg_max": float(m["p_avg"][i]), "t_of_max": float(m["t_avg"][i]),
                "p_raw_max": float(np.nanmax(m["p"])), "rho_u2_max": float(np.nanmax(m["rho_u2"]))}
    engaged = t[dg["hybrid_engaged"] > 0]
    # 1D model: front travel from the initial front to the elbow's start
    travel = s_e - float(dg["front_position"][0])
    one_d = {}
    for label, beta in (("beta=0", 0.0),) + ((("beta_from_inner_length",
                                                 max(0.0, (L0 - at["inner_length"]) / (L0 - at["inner_length"] + travel))),)
                                               if at else ()):
        sol = oned.integrate(P=sc.P, L0=L0, f=sc.f, D=sc.D, beta=beta, theta=sc.theta, t_end=1.2, n_steps=12000)
        x, u, L = (np.asarray(a) for a in (sol.x, sol.u, sol.L))
        j = int(np.searchsorted(x, travel))
        one_d[label] = {"beta": beta, "time": float(sol.t[j]), "velocity": float(u[j]), "length": float(L[j])}
    res = {"L0": L0, "d": d, "particles": n, "status": r.status, "fault": r.fault, "wall_s": wall,
           "timing": r.timing, "steps": int(r.timing.get("steps", 0)), "reallocations": r.reallocations,
           "at_elbow": at, "monitor": peak, "one_d": one_d, "paper": PAPER.get(L0, {}),
           "hybrid_engaged": [float(engaged.min()), float(engaged.max())] if len(engaged) else None,
           "volume_change": float(dg["fluid_volume"][-1] / dg["fluid_volume"][0] - 1),
           "layout": marks}
    plot.pipe_figure(r, OUT / f"bozkus_L0={L0:g}.png")
    return res, r


def write(results, runs, args):
    OUT.mkdir(exist_ok=True)
    meta = {"machine": platform.platform(), "processor": platform.processor(), "jax": jslug.__version__,
            "args": vars(args)}
    (OUT / "bozkus.json").write_text(json.dumps({"meta": meta, "runs": results}, indent=1))
    lines = ["# Sec. 5: the Bozkus pipe (benchmarks/bozkus.py)", "",
             f"`python benchmarks/bozkus.py --d {args.d} --lengths {args.lengths} --t-end {args.t_end}`, "
             f"{meta['machine']}; float64, adaptive dt (CFL 0.25, at most {args.dt} s), outputs every "
             f"{args.out_dt} s.", "",
             "| L0 (m) | particles | status | wall (s) | steps | hybrid on (s) | inner length at elbow (m) "
             "| paper | velocity at elbow (m/s) | paper | 1D (beta=0) | 1D (beta from length) | peak 5 ms p (bar) "
             "| max rho u^2 (bar) |", "|" + "---|" * 15]
    for r in results:
        a, mo, od, pp = r["at_elbow"], r["monitor"], r["one_d"], r["paper"]
        f = lambda v, fmt="{:.3g}": fmt.format(v) if isinstance(v, (int, float)) and math.isfinite(v) else "-"
        hy = r["hybrid_engaged"]
        b = od.get("beta_from_inner_length", {})
        lines.append(
            f"| {r['L0']:g} | {r['particles']} (paper {pp.get('particles', '-')}) | {r['status']} | {r['wall_s']:.0f} "
            f"| {r['steps']} | {f'{hy[0]:.3f}-{hy[1]:.3f}' if hy else '-'} | {f(a.get('inner_length'))} "
            f"| {pp.get('inner_length', '-')} | {f(a.get('inner_velocity'))} (front {f(a.get('front_velocity'))}) "
            f"| {pp.get('velocity', '-')} | {f(od['beta=0']['velocity'])} m/s "
            f"| {f(b.get('velocity'))} m/s, L = {f(b.get('length'))} m (beta {f(b.get('beta'))}) "
            f"| {f(mo.get('p_avg_max', math.nan) / 1e5)} | {f(mo.get('rho_u2_max', math.nan) / 1e5)} |")
    for r in results:
        if r["status"] != "completed":
            lines += ["", f"L0 = {r['L0']:g} m stopped: {r['fault']}"]
    (OUT / "bozkus.md").write_text("\n".join(lines) + "\n")
    from matplotlib.figure import Figure
    fig = Figure(figsize=(7, 3.2 * len(runs)), layout="constrained")
    for i, (L0, run) in enumerate(runs.items()):
        ax = fig.add_subplot(len(runs), 1, i + 1)
        plot.plot_monitor(ax, run)
        ax.set_title(f"L0 = {L0:g} m: " + ax.get_title())
    fig.savefig(OUT / "bozkus_fig12.png", dpi=120)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--d", type=float, default=0.01)
    ap.add_argument("--dt", type=float, default=1e-4)
    ap.add_argument("--out-dt", type=float, default=0.001)
    ap.add_argument("--t-end", type=float, default=0.75)
    ap.add_argument("--lengths", default="3,5")
    args = ap.parse_args()
    OUT.mkdir(exist_ok=True)
    results, runs = [], {}
    for L0 in (float(v) for v in args.lengths.split(",") if v):
        res, r = run_one(L0, args.d, args.dt, args.out_dt, args.t_end)
        results.append(res)
        runs[L0] = r
        write(results, runs, args)
        print(json.dumps({k: res[k] for k in ("L0", "status", "wall_s", "at_elbow", "monitor", "one_d")}, indent=1),
              flush=True)


if __name__ == "__main__":
    main()
