"""Cost of fitting the holdup coefficient (issue 3's benchmark).

On synthetic front histories (the 1D ODE with beta = 0.0415, P = 1e5 Pa, L0 = 1 m,
D = 0.01 m, f = 0.02, 200 samples over about 19 m of travel, 1 % noise) it measures,
in float64 on this machine:
- one fit of beta to u(x) (closed form B2) and to u(t) (the RK4 ODE, 2000 steps),
- one fit of (beta, P) to u(x),
- a batch of 64 fits of u(x) (fit_beta_batch, vmapped),
each as compile time (first call minus a warm call) and the median of repeated warm
calls, plus the accuracy of the estimates (batch mean and scatter of beta against the
truth, mean standard error). Writes benchmarks/results/fit_beta.json and fit_beta.md.

    python benchmarks/fit_beta.py [--repeats 5]
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np

import jslug  # noqa: F401  (float64)
from jslug import holdup, oned

OUT = Path(__file__).parent / "results"
KW = dict(P=1e5, L0=1.0, D=0.01, f=0.02)
BETA = 0.0415


def histories(rng, n_hist, n=200, noise=0.01):
    s = oned.integrate(**KW, beta=BETA, t_end=1.4, n_steps=20 * n)
    t, x, u = (np.asarray(a)[::20] for a in (s.t, s.x, s.u))
    U = u[None] * (1.0 + noise * rng.standard_normal((n_hist, u.size)))
    return t, x, U


def timed(fn, repeats):
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    warm = statistics.median(ts)
    return {"first_call_s": first, "compile_s": max(first - warm, 0.0), "median_s": warm, "repeats": repeats}, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(7)
    t, x, U = histories(rng, 64)
    rows = {}
    rows["one fit, u(x), beta"], r1 = timed(lambda: holdup.fit_beta(x, U[0], **KW), args.repeats)
    rows["one fit, u(x), beta and P"], r2 = timed(lambda: holdup.fit_beta(x, U[0], **KW, free=("beta", "P")),
                                                  args.repeats)
    rows["one fit, u(t) via the ODE, beta"], r3 = timed(lambda: holdup.fit_beta(x, U[0], t=t, against="t", **KW),
                                                        args.repeats)
    X = np.tile(x, (64, 1))
    rows["batch of 64 fits, u(x), beta"], rb = timed(lambda: holdup.fit_beta_batch(X, U, **KW), args.repeats)
    per_fit_batch = rows["batch of 64 fits, u(x), beta"]["median_s"] / 64
    acc = {"beta_true": BETA, "batch_mean": float(np.mean(rb.beta)), "batch_std": float(np.std(rb.beta, ddof=1)),
           "mean_stderr": float(np.mean(rb.beta_stderr)), "all_converged": bool(np.all(rb.converged)),
           "single_fits": {"u(x)": r1.beta, "u(x) with P": r2.beta, "u(t)": r3.beta}}
    meta = {"machine": platform.platform(), "processor": platform.processor(), "python": platform.python_version(),
            "jax": __import__("jax").__version__, "dtype": "float64", "samples_per_history": int(x.size),
            "note": "compile_s = first call minus the median warm call (tracing and compilation)"}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "fit_beta.json").write_text(json.dumps({"meta": meta, "timings": rows, "accuracy": acc,
                                                   "per_fit_in_batch_s": per_fit_batch}, indent=2))
    lines = ["# Fitting beta: cost and accuracy", "",
             f"Synthetic (B2) histories, beta = {BETA}, {x.size} samples, 1 % noise; float64; "
             f"{meta['machine']}, jax {meta['jax']}. Produced by `python benchmarks/fit_beta.py`.", "",
             "| task | compile (s) | warm call, median (s) |", "|---|---:|---:|"]
    for k, v in rows.items():
        lines.append(f"| {k} | {v['compile_s']:.2f} | {v['median_s']:.4f} |")
    single = rows["one fit, u(x), beta"]["median_s"]
    lines += ["", f"Per fit inside the batch of 64: {per_fit_batch * 1e3:.2f} ms "
                  f"({single / per_fit_batch:.2f} times the throughput of single warm calls, measured in this run).",
              "", "Accuracy over the 64 noise draws: beta = "
              f"{acc['batch_mean']:.5f} +- {acc['batch_std']:.5f} (scatter), mean standard error "
              f"{acc['mean_stderr']:.5f}, all converged: {acc['all_converged']}."]
    (OUT / "fit_beta.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
