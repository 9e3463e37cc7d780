"""PySPH's side of the dam-break race (benchmarks/peers.py): run with PySPH's own Python.

PySPH is not a dependency of jslug. Install it apart (``python -m venv /tmp/pysph_venv &&
/tmp/pysph_venv/bin/pip install pysph==1.0b2``; it builds with gcc and OpenMP) and run

    OMP_NUM_THREADS=2 /tmp/pysph_venv/bin/python benchmarks/peers_pysph.py [--dx 0.025]

It runs PySPH's example ``pysph/examples/dam_break_2d.py`` (a column 1 m x 2 m in a 4 m tank)
with SISPH and with WCSPH, with OpenMP, to T = t sqrt(2 g / a) = 3, twice each (the first run
compiles PySPH's generated code; the second, timed, finds it compiled), and writes
``benchmarks/results/peers_pysph.json`` for ``python benchmarks/peers.py --pysph ...``.

Two settings of the example as shipped (1.0b2) are corrected, and said so in the record: its
particles keep the example's module-level mass and smoothing length (for dx = 0.03) whatever
``--dx`` is, so they are set to m = dx^2 rho0 and h = hdx dx; and SISPH's solver is rebuilt
after its time step is set, so the intended dt (0.000648528 s at dx = 0.025) is passed as
``--timestep``. Outputs are written only at T = 1, 2 and 3.
"""
from __future__ import annotations

import argparse
import glob
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

A, G = 1.0, 9.81
UNIT = math.sqrt(A / (2 * G))         # t of T = 1, s
OUT = Path(__file__).parent / "results"


def app_main():
    """Inside the child process: the example's class, with the two corrections."""
    from pysph.examples import dam_break_2d as db

    class App(db.DamBreak2D):
        def configure_scheme(self):
            super().configure_scheme()
            self.scheme.get_solver().set_output_at_times([UNIT, 2 * UNIT])

        def create_particles(self):
            arrays = super().create_particles()
            for pa in arrays:
                pa.m[:] = self.dx ** 2 * db.ro
                pa.h[:] = self.hdx * self.dx
            return arrays

        def post_process(self, info_fname):
            pass

    App().run()


def fronts(out_dir):
    """{T: (largest x / a within 0.05 a of the floor)} and the fluid count, from an output folder."""
    import numpy as np
    from pysph.solver.utils import get_files, load
    info = glob.glob(os.path.join(out_dir, "*.info"))
    name = os.path.splitext(os.path.basename(info[0]))[0]
    res, n, steps = {}, 0, 0
    for f in get_files(out_dir, name):
        data = load(f)
        fl = data["arrays"]["fluid"]
        x, y = fl.get("x"), fl.get("y")
        n = len(x)
        T = data["solver_data"]["t"] / UNIT
        low = y < 0.05 * A
        for mark in (1.0, 2.0, 3.0):
            if abs(T - mark) < 1e-3:
                res[f"T={mark:g}"] = float(x[low].max() / A) if low.any() else math.nan
        steps = int(data["solver_data"]["count"])
    return res, n, steps


def run(scheme, dx, out_dir):
    args = [sys.executable, __file__, "--child", "--scheme", scheme, "--dx", str(dx), "--openmp",
            "--tf", str(3 * UNIT), "--pfreq", "100000000", "-d", str(out_dir)]  # outputs at T = 1, 2, 3 only
    if scheme == "sisph":
        # the example's own dt for SISPH (0.25 h / c with its c), which it then discards
        args += ["--timestep", str(0.000648528 * dx / 0.025)]
    t0 = time.perf_counter()
    subprocess.run(args, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main():
    if "--child" in sys.argv:
        sys.argv.remove("--child")
        return app_main()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dx", type=float, default=0.025)
    ap.add_argument("--work", type=Path, default=Path("/tmp/pysph_race"))
    a = ap.parse_args()
    import pysph
    rows = []
    for scheme in ("sisph", "wcsph"):
        compile_s = run(scheme, a.dx, a.work / f"{scheme}_compile")
        wall = run(scheme, a.dx, a.work / scheme)
        fr, n, steps = fronts(a.work / scheme)
        rows.append({"code": f"PySPH {pysph.__version__}", "scheme": scheme.upper(), "particles": n, "wall_s": wall,
                     "first_run_s": compile_s, "steps": steps, "front": fr,
                     "threads": f"OpenMP, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}"})
        print(json.dumps(rows[-1]), flush=True)
    how = (f"`OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')} python benchmarks/peers_pysph.py "
           f"--dx {a.dx}` with PySPH {pysph.__version__}: its example dam_break_2d.py (a = 1 m; "
           f"{rows[0]['particles']} fluid particles, its block holds both edges), OpenMP, m = dx^2 rho0 and "
           f"h = hdx dx set for this dx (the example keeps those of dx = 0.03), SISPH at the example's own dt "
           f"passed as --timestep (the example discards it); time: the second run of each (the first, which compiles "
           f"PySPH's generated code unless its cache in ~/.pysph is warm, took {rows[0]['first_run_s']:.0f} s and {rows[1]['first_run_s']:.0f} s).")
    OUT.mkdir(exist_ok=True)
    (OUT / "peers_pysph.json").write_text(json.dumps({"rows": rows, "how": how}, indent=1))
    print(how)


if __name__ == "__main__":
    main()
