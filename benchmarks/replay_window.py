"""Replay a window of a stored run and print its pressure output by output.

Two ways, both from output I of a run's HDF5 file (the file is not changed):

- ``resume`` (default): a copy of the file cut after output I continues for T seconds with the
  installed code (and ``--solver key=value`` changes), as ``jslug run --resume`` would. Each
  new output prints its step count, smallest step, CG iterations, pressure percentiles, the
  monitors' average over the output interval and the kernel-sum volume.
- ``--fixed-dt DT``: a new scene starts from output I's particles and velocities (all of them
  active: the hybrid model off, the run must have had it disengaged there) with the fixed
  step DT, and prints the first monitor's largest sample and time integral over the window.
  Comparing several DT shows whether a pressure peak scales as 1/dt (an impulse removed in
  one step) or is a pressure.

Used for the pressure spikes after the 6 mm Bozkus elbow impact
(benchmarks/results/2026-12-25-landing-step.md):

    python benchmarks/replay_window.py benchmarks/paper/out/bozkus_L3/result.h5 451 0.008
    python benchmarks/replay_window.py benchmarks/paper/out/bozkus_L3/result.h5 452 5e-4 --fixed-dt 2.5e-6
"""
import argparse
import contextlib
import dataclasses
import shutil
import tempfile
import time
import tomllib
from pathlib import Path

import h5py
import numpy as np

import jslug
from jslug import io


def _value(text):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def _scene_of(f):
    text = f.attrs["scene_toml"]
    return jslug.Scene.from_dict(tomllib.loads(text.decode() if isinstance(text, bytes) else text))


@contextlib.contextmanager
def window_copy(path, index):
    """(copy, t0, output interval): a temporary copy of a run's file cut after output ``index``
    (removed on exit), that output's time and the run's output interval, s."""
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "window.h5"
        shutil.copy(path, copy)
        io.truncate(copy, index + 1)
        with h5py.File(copy, "r") as f:
            t0 = float(f["diagnostics/time"][index])
            interval = float(_scene_of(f).output_interval)
        yield copy, t0, interval


def resume_window(path, index, T, solver):
    with window_copy(path, index) as (copy, t0, _):
        w = time.perf_counter()
        r = jslug.resume(copy, t_end=round(t0 + T, 9), solver=solver or None, throw=False)
        print(f"resumed from t = {t0:.4f} s: {r.status}, {time.perf_counter() - w:.0f} s of wall time")
        with h5py.File(copy, "r") as f:
            c, s = f["chunks"], f["snapshots"]
            mon = f["monitors/p"][:, 0] if "monitors/p" in f else None
            for j in range(index, len(c["time"])):  # the window's outputs only (none if it failed at once)
                p = s["p"][j + 1] / 1e5
                m = f"monitor {mon[j] / 1e5:6.2f} bar  " if mon is not None else ""
                print(f"t = {c['time'][j]:.4f} s  {c['steps'][j]:3d} steps, smallest {c['dt_min'][j]:.1e} s  "
                      f"CG {c['cg_iters_mean'][j]:4.0f}  p max / 99th / median {p.max():7.1f} {np.percentile(p, 99):7.1f} "
                      f"{np.median(p):7.1f} bar  {m}volume {f['diagnostics/fluid_volume'][j + 1]:.5f} m^2")


def fixed_dt_window(path, index, T, dt):
    """The new scene starts at t = 0 (a constant drive makes that the same as t0)."""
    with h5py.File(path, "r") as f:
        s = f["snapshots"]
        x, v = s["x"][index], s["v"][index]
        active, parked = s["active"][index].astype(bool), s["parked"][index].astype(bool)
        scene = _scene_of(f)
    if not active.all() or parked.any():
        raise SystemExit(f"output {index}: {int((~active).sum())} inactive and {int(parked.sum())} parked particles; "
                         "pick an output where the hybrid model is disengaged")
    n = max(1, int(round(T / dt)))
    sc = dataclasses.replace(scene, positions=x, velocities=v, blocks=(), dt=dt, t_end=n * dt,
                             output_interval=max(1, n // 10) * dt,
                             effects=tuple(e for e in scene.effects if e != "hybrid"),
                             solver=dataclasses.replace(scene.solver, adaptive_dt=False))
    # a running state may hold pairs closer than the d/2 a new scene's particles are checked
    # for: the check is switched off for this call only (a benchmark's patch, undone below)
    check = jslug.scene._closest_pair
    jslug.scene._closest_pair = lambda x_, d: (d, 0, 1)
    try:
        w = time.perf_counter()
        r = jslug.simulate(sc, throw=False)
    finally:
        jslug.scene._closest_pair = check
    mp, dts = np.asarray(r.monitors["p"])[:, 0], np.asarray(r.steps["dt"])
    print(f"dt = {dt:.3g} s, {len(mp)} steps: {r.status}, {time.perf_counter() - w:.0f} s of wall time")
    print(f"first monitor: largest {mp.max() / 1e5:.1f} bar, mean {mp.mean() / 1e5:.2f} bar, "
          f"integral {np.sum(mp * dts):.1f} Pa s; largest x dt {mp.max() * dt:.3g} Pa s")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("path")
    ap.add_argument("index", type=int, help="the output to start from")
    ap.add_argument("T", type=float, help="window length, s")
    ap.add_argument("--fixed-dt", type=float, default=None)
    ap.add_argument("--solver", nargs="*", default=[], help="key=value solver changes (resume only)")
    a = ap.parse_args()
    if a.fixed_dt is not None:
        fixed_dt_window(a.path, a.index, a.T, a.fixed_dt)
    else:
        resume_window(a.path, a.index, a.T, {k: _value(v) for k, v in (kv.split("=", 1) for kv in a.solver)})


if __name__ == "__main__":
    main()
