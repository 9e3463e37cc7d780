"""Observed order in dt (issue 6), on the accuracy study's slug (benchmarks/accuracy_cost.py).

The D/d = 8 and D/d = 12 slugs of the accuracy study (0.1 m, D = 0.01 m, P = 1e4 Pa,
f = 0.02, to t = 0.05 s) at CFL numbers 0.4, 0.2, 0.1 and 0.05 (dt from U = sqrt(2 P /
rho), rounded to whole steps per output). The error of each run is the RMS difference of
its front velocity from the smallest-step run that completed over t >= 5 ms, over that run's largest
velocity, and of its inner length over L0; the order is the slope of log-error against
log-dt. Before the projection guard (jslug/free_surface.py) the CFL 0.1 runs ran away,
so this could not be measured.

    python benchmarks/dt_order.py     # about 8 minutes on 2 cores
    python benchmarks/dt_order.py --scheme compatible --inviscid --sizes 12
        # the compatible scheme without viscosity: dt_order_compatible_inviscid.{json,md}

Writes benchmarks/results/dt_order.{json,md}.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import jax
import numpy as np

from accuracy_cost import L0, observed_order, rms_diff, run  # noqa: E402 (benchmarks/ is the script's directory)

OUT = Path(__file__).parent / "results"
CFLS = (0.4, 0.2, 0.1, 0.05)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scheme", choices=("paper", "compatible"), default=None,
                    help="solver.scheme (default: the solver's); 'compatible' turns the projection guard off")
    ap.add_argument("--inviscid", action="store_true", help="no viscosity (nu = 0)")
    ap.add_argument("--sizes", default="8,12", help="D/d values, comma-separated")
    args = ap.parse_args()
    tag = (f"_{args.scheme}" if args.scheme else "") + ("_inviscid" if args.inviscid else "")
    extra = {k: v for k, v in (("scheme", args.scheme), ("inviscid", args.inviscid)) if v}
    out = {"meta": {"machine": platform.platform(), "jax": jax.__version__, **extra}, "series": {}}
    how = (f"; solver.scheme = '{args.scheme}'" if args.scheme else "") + ("; no viscosity" if args.inviscid else "")
    lines = [f"# Order in dt (benchmarks/dt_order.py{' ' + ' '.join(sys.argv[1:]) if sys.argv[1:] else ''})", "",
             "Accuracy-study slug (0.1 m, D = 0.01 m, P = 1e4 Pa, to 0.05 s)" + how + "; errors against the "
             "smallest-step run of the same spacing that completed: RMS front velocity / its maximum, RMS inner length / L0.", ""]
    for dd in (float(v) for v in args.sizes.split(",")):
        runs = [run(f"D/d = {dd:g}, CFL {c:g}", D_over_d=dd, cfl=c, **extra) for c in CFLS]
        # the reference is the smallest step that completed
        done = [r for r in runs if r["status"] == "completed"]
        ref = done[-1] if done else runs[-1]
        rows = []
        for r in runs:
            if r is ref:
                continue
            ok = r["status"] == "completed" and ref["status"] == "completed" and r["dt"] > ref["dt"]
            eu = rms_diff(r, ref, "u", float(np.nanmax(ref["u"]))) if ok else float("nan")
            ei = rms_diff(r, ref, "inner", L0) if ok else float("nan")
            rows.append({"cfl": r["cfl"], "dt": r["dt"], "status": r["status"], "fault": r["fault"],
                         "t_last": r["t"][-1], "run_s": r["run_s"], "err_u": eu, "err_inner": ei, "beta": r["beta"]})
        fine = [x for x in rows if x["dt"] > ref["dt"]]
        order_u = observed_order([x["dt"] for x in fine], [x["err_u"] for x in fine])
        order_i = observed_order([x["dt"] for x in fine], [x["err_inner"] for x in fine])
        out["series"][f"{dd:g}"] = {"rows": rows, "reference": {k: ref[k] for k in ("cfl", "dt", "status", "fault",
                                                                                    "run_s", "beta")},
                                    "order_u": order_u, "order_inner": order_i}
        lines += [f"## D/d = {dd:g}", "", "| CFL | dt (s) | status (reached t, ms) | run (s) | front velocity error | "
                  "inner length error | fitted beta |", "|---|---|---|---|---|---|---|"]
        for x in rows:
            st = x["status"] if x["status"] == "completed" else f"{x['status']} ({x['t_last'] * 1e3:.1f}: {x['fault']})"
            lines.append(f"| {x['cfl']:g} | {x['dt']:.3g} | {st} | {x['run_s']:.1f} | {x['err_u']:.2e} | "
                         f"{x['err_inner']:.2e} | {x['beta']:.4f} |")
        lines.append(f"| {ref['cfl']:g} (reference) | {ref['dt']:.3g} | {ref['status']} | {ref['run_s']:.1f} | | | "
                     f"{ref['beta']:.4f} |")
        lines += ["", f"Observed order in dt: {order_u:.2f} (front velocity), {order_i:.2f} (inner length).", ""]
        print(f"D/d = {dd:g}: order in dt {order_u:.2f} (u), {order_i:.2f} (inner)", flush=True)
    OUT.mkdir(exist_ok=True)
    (OUT / f"dt_order{tag}.json").write_text(json.dumps(out, indent=1))
    (OUT / f"dt_order{tag}.md").write_text("\n".join(lines) + f"\nMachine: {out['meta']['machine']}, jax {out['meta']['jax']}.\n")
    print(f"wrote {OUT / f'dt_order{tag}.md'}")


if __name__ == "__main__":
    main()
