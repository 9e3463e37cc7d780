"""Recover the friction factor from an SPH front history, through the SPH solver itself (issue 6).

Target: the front-velocity history of a short driven slug (L0 = 0.1 m, D = 0.01 m,
P = 2 kPa, theta = 0.05 rad) run with f = 0.05. Start: f = 0.02. jaxopt's LBFGS
minimises the mean squared difference of the front velocities at the chunk samples,
with gradients of the whole checkpointed SPH run (jslug.gradients.fit). For
comparison the 1D model (B2 with holdup) is fitted to the same SPH front history for
(beta, f) with jslug.holdup.fit_beta. Writes benchmarks/results/fit_friction.{json,md}.

    python benchmarks/fit_friction.py [--f-true 0.05] [--f-start 0.02] [--maxiter 15]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

import jslug
from jslug import gradients, holdup

OUT = Path(__file__).parent / "results"


def scene(f):
    return jslug.scenes.horizontal_slug("coarse", L0=0.1, P=2e3, f=f, theta=0.05, dt=2.5e-4, t_end=0.04,
                                        output_interval=0.005)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--f-true", type=float, default=0.05)
    ap.add_argument("--f-start", type=float, default=0.02)
    ap.add_argument("--maxiter", type=int, default=15)
    a = ap.parse_args()
    target_fn, q0 = gradients.run_function(scene(a.f_true), chunk=20)
    target = jax.jit(target_fn)(q0)
    gradients.check(target)
    t0 = time.perf_counter()
    fit = gradients.fit(scene(a.f_start), target, names=("f",), chunk=20, maxiter=a.maxiter)
    wall = time.perf_counter() - t0
    # the 1D model fitted to the same SPH front history
    t = np.asarray(target.t)[1:]
    u = np.asarray(target.front_velocity)[1:]
    x = np.asarray(target.front_position - target.front_position[0])[1:]
    sc = scene(a.f_true)
    one_d = holdup.fit_beta(x, u, t=t, P=sc.P, L0=0.1, f=a.f_start, D=sc.D, rho=sc.rho, theta=sc.theta,
                            free=("beta", "f"), against="t")
    res = {"f_true": a.f_true, "f_start": a.f_start, "sph_fit_f": fit["values"]["f"],
           "sph_fit_iterations": fit["iterations"], "sph_fit_loss_start": fit["loss_start"],
           "sph_fit_loss": fit["loss"], "sph_fit_wall_s": wall,
           "sph_fit_grad_norm": fit["grad_norm"],
           "oned_fit": {k: (v if isinstance(v, (str, tuple, bool)) else float(v)) for k, v in one_d._asdict().items()}}
    OUT.mkdir(exist_ok=True)
    (OUT / "fit_friction.json").write_text(json.dumps(res, indent=1, default=str))
    lines = ["Recovering f from an SPH front history (float64, this machine)", "",
             f"- target: SPH run with f = {a.f_true}; start f = {a.f_start}",
             f"- fit through the SPH solver (jaxopt LBFGS, {fit['iterations']} iterations, {wall:.1f} s "
             f"including compilation): f = {fit['values']['f']:.6f} "
             f"(relative error {fit['values']['f'] / a.f_true - 1:+.2e}), loss {fit['loss_start']:.3e} -> {fit['loss']:.3e}",
             f"- 1D model (the ODE with holdup, through jslug.holdup.fit_beta) fitted to the same front history "
             f"for (beta, f): beta = {one_d.beta:.4f}, f = {one_d.f:.5f} +- {one_d.f_stderr:.1e} "
             f"(relative error {one_d.f / a.f_true - 1:+.2e}), residual rms {one_d.residual_rms:.3g} m/s"]
    (OUT / "fit_friction.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
