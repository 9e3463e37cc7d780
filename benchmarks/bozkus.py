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

    python benchmarks/bozkus.py [--d 0.01283] [--lengths 3,5] [--t-end T]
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


def auto_t_end(L0, P=5e5, f=0.02, D=0.1, theta=0.08, beta=0.04, travel=12.0):
    """Arrival of the 1D slug (beta = 0.04) at the elbow plus 1.5 slug passages, s."""
    sol = oned.integrate(P=P, L0=L0, f=f, D=D, beta=beta, theta=theta, t_end=2.0, n_steps=8000)
    x, u = np.asarray(sol.x), np.asarray(sol.u)
    j = int(np.searchsorted(x, travel))
    return float(sol.t[j] + 1.5 * L0 / u[j])


def run_one(L0, d, dt, out_dt, t_end, nu_alpha=None, tag="", scheme=None, inviscid=False, divergence_at=None):
    t_end = auto_t_end(L0) if t_end is None else t_end
    extra = {} if nu_alpha is None else {"nu": nu_alpha * 1.5 * d * math.sqrt(2 * 5e5 / 1000.0)}
    solver = {"adaptive_dt": True}
    if scheme is not None:
        solver["scheme"] = scheme
        if scheme == "compatible":
            solver["projection_guard"] = False
    if divergence_at is not None:
        solver["divergence_at"] = divergence_at
    sc = jslug.scenes.bozkus_pipe(L0=L0, d=d, dt=dt, t_end=t_end, output_interval=out_dt,
                                  solver=solver, **extra)
    if inviscid:
        sc = sc.replace(effects=tuple(e for e in sc.effects if e != "viscosity"), nu=0.0)
    print(f"L0 = {L0} m: {len(sc.particles()[0])} particles, d = {d} m", flush=True)
    t0 = time.perf_counter()
    r = jslug.simulate(sc, throw=False, progress=True, out=OUT / f"bozkus_L0={L0:g}{tag}.h5")
    wall = time.perf_counter() - t0
    (OUT / f"bozkus_L0={L0:g}{tag}.wall").write_text(f"{wall}\n")
    return summarize(r, L0, wall, tag), r


def trusted_until(r):
    """End of the trustworthy record, s: a run that stopped on a run-away particle is cut
    2 ms before the stop (the run-away builds up over the last steps)."""
    t_last = float(r.diagnostics["time"][-1])
    return t_last - 0.002 if r.status != "completed" else t_last


def summarize(r, L0, wall, tag="", out=OUT, stem=None):
    """Elbow, monitor and 1D numbers of one run; draws <out>/<stem>.png (default bozkus_L0=<L0><tag>)."""
    sc = r.scene
    marks = jslug.scenes.bozkus_marks(sc.conduit)
    n = len(sc.particles()[0])
    dg = r.diagnostics
    t = dg["time"]
    s_e = marks["s_elbow0"]
    hit = np.nonzero(dg["front_position"] >= s_e)[0]
    m = r.monitor()
    at = {}
    if len(hit):
        k = int(hit[0])
        j = min(int(np.searchsorted(m["t"], t[k])), len(m["t"]) - 1)
        at = {"time": float(t[k]), "front_position": float(dg["front_position"][k]),
              "inner_length": float(dg["inner_length"][k]),
              "front_velocity": float(dg["front_velocity"][k]),
              "inner_velocity": float(m["rho_u2"][j] / sc.rho) ** 0.5}
    t_ok = trusted_until(r)
    ok = np.isfinite(m["p_avg"]) & (m["t_avg"] + sc.solver.monitor_window <= t_ok)
    peak = {"trusted_until": t_ok}
    if ok.any():
        i = int(np.argmax(np.where(ok, m["p_avg"], -np.inf)))
        raw_ok = m["t"] <= t_ok
        peak.update({"p_avg_max": float(m["p_avg"][i]), "t_of_max": float(m["t_avg"][i]),
                     "p_raw_max": float(np.nanmax(m["p"][raw_ok])),
                     "rho_u2_max": float(np.nanmax(m["rho_u2"][raw_ok]))})
        if at:
            after = raw_ok & (m["t"] >= at["time"])
            peak["rho_u2_at_elbow"] = float(m["rho_u2"][min(int(np.searchsorted(m["t"], at["time"])), len(m["t"]) - 1)])
            peak["p_raw_mean_after_elbow"] = float(np.mean(m["p"][after])) if after.any() else float("nan")
    engaged = t[dg["hybrid_engaged"] > 0]
    travel = s_e - float(dg["front_position"][0])
    one_d = {}
    betas = [("beta=0", 0.0)]
    if at:
        betas.append(("beta_from_inner_length",
                      max(0.0, (L0 - at["inner_length"]) / (L0 - at["inner_length"] + travel))))
    for label, beta in betas:
        sol = oned.integrate(P=sc.P, L0=L0, f=sc.f, D=sc.D, beta=beta, theta=sc.theta, t_end=1.2, n_steps=12000)
        x, u, L = (np.asarray(a_) for a_ in (sol.x, sol.u, sol.L))
        j = int(np.searchsorted(x, travel))
        one_d[label] = {"beta": beta, "time": float(sol.t[j]), "velocity": float(u[j]), "length": float(L[j])}
    keep = t <= t_ok
    vol = dg["fluid_volume"][keep]
    res = {"L0": L0, "d": sc.d, "particles": n, "status": r.status, "fault": r.fault, "wall_s": wall,
           "stopped_at": float(t[-1]), "timing": r.timing, "steps": int(r.timing.get("steps", 0)),
           "reallocations": r.reallocations, "at_elbow": at, "monitor": peak, "one_d": one_d,
           "paper": PAPER.get(L0, {}),
           "hybrid_engaged": [float(engaged.min()), float(engaged.max())] if len(engaged) else None,
           "volume_change_max": float(np.max(np.abs(vol / vol[0] - 1))), "layout": marks}
    res["nu"] = sc.nu
    stem = stem or f"bozkus_L0={L0:g}{tag}"
    plot.pipe_figure(r, Path(out) / f"{stem}.png", times=[0.0, 0.1, at.get("time", t[-1]) - 0.1,
                                                             min(at.get("time", t[-1]) + 0.03, t_ok)])
    return res


def write(results, runs, args):
    OUT.mkdir(exist_ok=True)
    meta = {"machine": platform.platform(), "processor": platform.processor(), "jax": jslug.__version__,
            "args": vars(args)}
    tag = args.tag
    (OUT / f"bozkus{tag}.json").write_text(json.dumps({"meta": meta, "runs": results}, indent=1))
    lines = ["# Sec. 5: the Bozkus pipe (benchmarks/bozkus.py)", "",
             f"`python benchmarks/bozkus.py --d {args.d:.6g} --lengths {args.lengths}"
             f"{'' if args.t_end is None else f' --t-end {args.t_end}'}"
             f"{'' if args.nu_alpha is None else f' --nu-alpha {args.nu_alpha}'}"
             f"{'' if getattr(args, 'scheme', None) is None else f' --scheme {args.scheme}'}"
             f"{' --inviscid' if getattr(args, 'inviscid', False) else ''}"
             f"{'' if getattr(args, 'divergence_at', None) is None else f' --divergence-at {args.divergence_at}'}"
             f"{f' --tag {args.tag}' if args.tag else ''}`, "
             f"{meta['machine']}; float64, adaptive dt (CFL 0.25, at most {args.dt} s), outputs every "
             f"{args.out_dt} s.", "",
             "| L0 (m) | particles | status (stop, s) | wall (s) | steps | hybrid on (s) | inner length at elbow (m) "
             "| paper | velocity at elbow (m/s) | paper | 1D (beta=0) | 1D (beta from length) | peak 5 ms p (bar) "
             "| rho u^2 at elbow (bar) |", "|" + "---|" * 14]
    for r in results:
        a, mo, od, pp = r["at_elbow"], r["monitor"], r["one_d"], r["paper"]
        f = lambda v, fmt="{:.3g}": fmt.format(v) if isinstance(v, (int, float)) and math.isfinite(v) else "-"
        hy = r["hybrid_engaged"]
        b = od.get("beta_from_inner_length", {})
        lines.append(
            f"| {r['L0']:g} | {r['particles']} (paper {pp.get('particles', '-')}) | {r['status']} ({r['stopped_at']:.3f}) "
            f"| {r['wall_s']:.0f} "
            f"| {r['steps']} | {f'{hy[0]:.3f}-{hy[1]:.3f}' if hy else '-'} | {f(a.get('inner_length'))} "
            f"| {pp.get('inner_length', '-')} | {f(a.get('inner_velocity'))} (front {f(a.get('front_velocity'))}) "
            f"| {pp.get('velocity', '-')} | {f(od['beta=0']['velocity'])} m/s "
            f"| {f(b.get('velocity'))} m/s, L = {f(b.get('length'))} m (beta {f(b.get('beta'))}) "
            f"| {f(mo.get('p_avg_max', math.nan) / 1e5)} at {f(mo.get('t_of_max', math.nan))} s "
            f"| {f(mo.get('rho_u2_at_elbow', math.nan) / 1e5)} |")
    for r in results:
        if r["status"] != "completed":
            lines += ["", f"L0 = {r['L0']:g} m stopped at t = {r['stopped_at']:.4f} s: {r['fault']}. Monitor "
                      f"values are taken up to {r['monitor']['trusted_until']:.4f} s."]
        lines += ["", f"L0 = {r['L0']:g} m: volume kept within {100 * r['volume_change_max']:.2f} % (trusted part); "
                  + (f"reallocations at t = {', '.join('%.3f' % a_['time'] for a_ in r['reallocations'])} s; "
                     if r["reallocations"] else "no reallocation; ")
                  + f"compile {r['timing'].get('setup_and_compile_s', 0):.0f} s + first chunk "
                  f"{r['timing'].get('first_chunk_s', 0):.0f} s, run {r['timing'].get('run_s', 0):.0f} s, "
                  f"reallocated chunks {r['timing'].get('reallocation_s', 0):.0f} s."]
    (OUT / f"bozkus{tag}.md").write_text("\n".join(lines) + "\n")
    from matplotlib.figure import Figure
    fig = Figure(figsize=(7, 3.2 * len(runs)), layout="constrained")
    for i, (L0, run) in enumerate(runs.items()):
        ax = fig.add_subplot(len(runs), 1, i + 1)
        res = next(r_ for r_ in results if r_["L0"] == L0)
        t_ok = res["monitor"]["trusted_until"]
        m = run.monitor()
        keep = {k: m[k] for k in ("t", "p", "rho_u2")}
        ax.plot(m["t"][m["t"] <= t_ok], m["p"][m["t"] <= t_ok] / 1e5, color="0.7", lw=0.6, label="Eq. (14)")
        sel = m["t_avg"] + run.scene.solver.monitor_window <= t_ok
        ax.plot(m["t_avg"][sel], m["p_avg"][sel] / 1e5, color="C0", lw=1.6, label="Eq. (15), 5 ms average")
        ax.plot(keep["t"], keep["rho_u2"] / 1e5, "C3--", lw=1.0, label=r"$\rho u_{avg}^2$ (inner slug)")
        t0 = res["at_elbow"].get("time", 0.0) - 0.03
        ax.set_xlim(t0, max(t_ok, t0 + 0.01))
        ax.set_xlabel("t (s)"); ax.set_ylabel("gauge pressure (bar)"); ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
        ax.set_title(f"L0 = {L0:g} m: monitor (11.965, -0.09) m; record trusted to t = {t_ok:.3f} s")
    fig.savefig(OUT / f"bozkus_fig12{tag}.png", dpi=120)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--d", type=float, default=0.1 / (9 * math.sqrt(3) / 2),
                    help="particle spacing, m (default: 9 hexagonal rows fit D)")
    ap.add_argument("--dt", type=float, default=1e-4)
    ap.add_argument("--out-dt", type=float, default=0.001)
    ap.add_argument("--t-end", type=float, default=None,
                    help="end time, s (default: the 1D arrival at the elbow plus 1.5 L0 / u)")
    ap.add_argument("--lengths", default=None, help="L0 values in m, comma-separated (default 3,5; with "
                    "--report, those of the stored run)")
    ap.add_argument("--nu-alpha", type=float, default=None,
                    help="viscosity nu = ALPHA 1.5 d sqrt(2P/rho) (default: the preset's NU_ALPHA = 0.02)")
    ap.add_argument("--scheme", choices=("paper", "compatible"), default=None,
                    help="solver.scheme (default: the preset's); 'compatible' also turns the projection guard off")
    ap.add_argument("--inviscid", action="store_true", help="drop the 'viscosity' effect (nu = 0)")
    ap.add_argument("--divergence-at", choices=("start", "end"), default=None,
                    help="solver.divergence_at (default: the solver's, 'start')")
    ap.add_argument("--tag", default="", help="suffix of the output files")
    ap.add_argument("--report", action="store_true",
                    help="rebuild the tables and figures from the stored bozkus_L0=*.h5 files, no runs; "
                         "the run options are those stored with them (bozkus<tag>.json)")
    args = ap.parse_args()
    OUT.mkdir(exist_ok=True)
    stored = OUT / f"bozkus{args.tag}.json"
    report = args.report
    if report and stored.exists():
        # the tables (and the JSON's meta) name the command that made the runs, not the report's
        made = json.loads(stored.read_text())["meta"]["args"]
        asked = args.lengths
        for k, val in made.items():
            if k != "tag":
                setattr(args, k, val)
        if asked is not None:
            args.lengths = asked
        args.report = False
    if args.lengths is None:
        args.lengths = "3,5"
    results, runs = [], {}
    for L0 in (float(v) for v in args.lengths.split(",") if v):
        if report:
            r = jslug.load(OUT / f"bozkus_L0={L0:g}{args.tag}.h5")
            wf = OUT / f"bozkus_L0={L0:g}{args.tag}.wall"
            res = summarize(r, L0, float(wf.read_text()) if wf.exists() else float("nan"), args.tag)
        else:
            res, r = run_one(L0, args.d, args.dt, args.out_dt, args.t_end, args.nu_alpha, args.tag,
                             args.scheme, args.inviscid, getattr(args, "divergence_at", None))
        results.append(res)
        runs[L0] = r
        write(results, runs, args)
        print(json.dumps({k: res[k] for k in ("L0", "status", "wall_s", "at_elbow", "monitor", "one_d")}, indent=1),
              flush=True)


if __name__ == "__main__":
    main()
