"""A 16-member sweep against 16 sequential runs, in one process (issue 6).

The scene: a short driven slug (L0 = 0.1 m, D = 0.01 m, 420 particles, dt = 2.5e-4 s,
to t = 0.02 s), swept over 16 values of P. Sequential: jslug.simulate for each member
(the first run compiles, the others reuse the compiled step). Sweep: jslug.sweep
over the same 16 values in one batch, and in batches of 4. Wall time with compile
included (a fresh process state: the step caches are cleared first) and excluded
(a second, warm call). With ``--dask-workers N``, also the sweep farmed out to a Dask
``LocalCluster`` of N single-threaded worker processes (``executor=``): cold (the workers
compile; no shared compilation cache) and warm (a second sweep on the same cluster), and
whether the merged result equals the in-process one. Writes
benchmarks/results/sweep_cost.{json,md}.

    python benchmarks/sweep_cost.py [--members 16] [--dask-workers 2]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

import jslug

from jslug import driver  # noqa: E402

OUT = Path(__file__).parent / "results"


def scene():
    return jslug.scenes.horizontal_slug("coarse", L0=0.1, P=2e3, f=0.02, dt=2.5e-4, t_end=0.02,
                                        output_interval=0.005)


def clear():
    driver.clear_runners()
    jax.clear_caches()


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--members", type=int, default=16)
    ap.add_argument("--dask-workers", type=int, default=0)
    a = ap.parse_args()
    sc = scene()
    Ps = np.linspace(2e3, 5e3, a.members)
    seq = lambda: [jslug.simulate(sc.replace(P=float(P)), snapshots=False) for P in Ps]
    clear()
    t_seq_cold, runs = timed(seq)
    t_seq_warm, _ = timed(seq)
    rows = {"sequential": {"cold_s": t_seq_cold, "warm_s": t_seq_warm}}
    for bs in (a.members, 4):
        clear()
        t_cold, res = timed(lambda: jslug.sweep(sc, P=Ps, batch_size=bs))
        t_warm, res = timed(lambda: jslug.sweep(sc, P=Ps, batch_size=bs))
        err = max(float(np.max(np.abs(res.diagnostics["front_velocity"][:, b] - runs[b].diagnostics["front_velocity"])))
                  for b in range(a.members))
        rows[f"sweep, batches of {bs}"] = {"cold_s": t_cold, "warm_s": t_warm, "max_abs_front_velocity_diff": err}
    if a.dask_workers:
        from dask.distributed import Client, LocalCluster
        bs = int(np.ceil(a.members / a.dask_workers))
        ref = jslug.sweep(sc, P=Ps, batch_size=bs)
        with LocalCluster(n_workers=a.dask_workers, threads_per_worker=1, processes=True,
                          dashboard_address=None) as cluster, Client(cluster) as client:
            t_cold, res = timed(lambda: jslug.sweep(sc, P=Ps, executor=client))
            t_warm, res = timed(lambda: jslug.sweep(sc, P=Ps, executor=client))
        err = max(float(np.max(np.abs(res.diagnostics["front_velocity"][:, b] - runs[b].diagnostics["front_velocity"])))
                  for b in range(a.members))
        same = all(np.array_equal(res.diagnostics[k], ref.diagnostics[k]) for k in ref.diagnostics)
        rows[f"sweep, {a.dask_workers} Dask workers (batches of {bs})"] = {
            "cold_s": t_cold, "warm_s": t_warm, "max_abs_front_velocity_diff": err, "equals_in_process": same}
    dev = jax.devices()[0]
    meta = {"device": f"{dev.platform}: {getattr(dev, 'device_kind', '')}", "devices": len(jax.devices()),
            "jax": jax.__version__, "machine": platform.machine(), "cpus": os.cpu_count(), "members": a.members,
            "particles": int(sc.build()[4].sum()), "steps_per_member": int(round(sc.t_end / sc.dt))}
    OUT.mkdir(exist_ok=True)
    (OUT / "sweep_cost.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    base = rows["sequential"]
    lines = [f"{a.members}-member sweep against {a.members} sequential runs ({meta['device']}, {meta['cpus']} cores, "
             f"{meta['particles']} particles, {meta['steps_per_member']} steps each, float64)", "",
             "| how | wall s, compile included | wall s, compile excluded | sequential / this (incl.) | "
             "sequential / this (excl.) |", "|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['cold_s']:.1f} | {r['warm_s']:.1f} | {base['cold_s'] / r['cold_s']:.2f} | "
                     f"{base['warm_s'] / r['warm_s']:.2f} |")
    lines += ["", "Largest difference of any member's front velocity from its own sequential run: "
              + ", ".join(f"{k}: {r['max_abs_front_velocity_diff']:.1e} m/s" for k, r in rows.items()
                          if "max_abs_front_velocity_diff" in r)]
    lines += [f"{k}: merged result equal to the in-process sweep with the same batches: {r['equals_in_process']}"
              for k, r in rows.items() if "equals_in_process" in r]
    (OUT / "sweep_cost.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
