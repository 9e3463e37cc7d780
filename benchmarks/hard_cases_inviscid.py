"""The hard-case suite (tests/test_hard_cases.py) inviscid with the compatible scheme (issue 17).

Each test function of tests/test_hard_cases.py runs with every scene it simulates rewritten:
no 'viscosity' effect (nu = 0), solver.scheme = 'compatible', projection guard off, shifting
as the test declares it, density relaxation as the test sets it. The tests' own assertions
were measured on the paper's scheme with the presets' viscosity; they are recorded (pass or
the first failed assertion), but the criteria here are the issue's "complete":
- the run completes (no fault);
- no particle faster than 3 times the 1D slug speed: the larger of the scene's own velocity
  scale (sqrt(2 P / rho), or sqrt(2 g extent) without a drive) and the largest bulk speed
  (the magnitude of the mean particle velocity) the run reaches, since a slug driven over
  many lengths runs faster than sqrt(2 P / rho) as a block;
- the particle count is exact;
- the kernel-sum volume within 1 % (on runs without density relaxation, where the solver does
  not drive the kernel sum).

    python benchmarks/hard_cases_inviscid.py    # about 10 minutes on 2 cores
    python benchmarks/hard_cases_inviscid.py --only twenty   # rerun matching tests, merge the rest
    python benchmarks/hard_cases_inviscid.py --divergence-at end   # the projection on the end configuration

Writes benchmarks/results/hard_cases_inviscid.{json,md} (with ``--divergence-at end``:
hard_cases_inviscid_end.{json,md}).
"""
from __future__ import annotations

import dataclasses
import inspect
import json
import platform
import sys
import time
import traceback
from pathlib import Path

import jax
import numpy as np

import jslug

ROOT = Path(__file__).parent.parent
OUT = Path(__file__).parent / "results"
sys.path.insert(0, str(ROOT / "tests"))

import test_hard_cases as hc  # noqa: E402

RECORDS: list = []
_simulate = jslug.simulate
#: solver.divergence_at of every run ("start", the default, or "end": --divergence-at)
DIVERGENCE_AT = sys.argv[sys.argv.index("--divergence-at") + 1] if "--divergence-at" in sys.argv else "start"
STEM = "hard_cases_inviscid" + ("" if DIVERGENCE_AT == "start" else "_" + DIVERGENCE_AT)


def inviscid(sc):
    return sc.replace(nu=0.0, effects=tuple(e for e in sc.effects if e != "viscosity"),
                      solver=dataclasses.replace(sc.solver, scheme="compatible", projection_guard=False,
                                                 divergence_at=DIVERGENCE_AT))


def simulate(sc, *a, **kw):
    sc = inviscid(sc if isinstance(sc, jslug.Scene) else jslug.Scene.from_toml(sc))
    kw["throw"] = False
    r = _simulate(sc, *a, **kw)
    rec = {"scene": sc.name, "particles": int(len(sc.particles()[0])), "status": r.status, "fault": r.fault,
           "t_last": float(r.times[-1]) if len(r.times) else 0.0}
    U = sc.velocity_scale()
    if r.snapshots and len(r.snapshots.get("v", [])):
        v = r.snapshots["v"]
        act = r.snapshots["active"]
        bulk = max(float(np.linalg.norm(np.mean(v[k][act[k]], axis=0))) for k in range(len(v)))
        rec["bulk_speed_max"] = bulk
        rec["velocity_scale"] = U
        U = max(U, bulk)
        rec["vmax_over_U"] = float(max(np.max(np.linalg.norm(v[k][act[k]], axis=1)) for k in range(len(v)))) / U
        rec["count_exact"] = bool(all(int(a_.sum()) == int(act[0].sum()) for a_ in act))
    vol = np.asarray(r.diagnostics.get("fluid_volume", [np.nan]))
    rec["volume_change"] = float(np.nanmax(np.abs(vol / vol[0] - 1)))
    rec["density_relaxation"] = float(sc.solver.density_relaxation)
    RECORDS.append(rec)
    return r


def main():
    jslug.simulate = simulate
    hc.jslug.simulate = simulate
    only = sys.argv[sys.argv.index("--only") + 1] if "--only" in sys.argv else None
    tests = [(n, f) for n, f in inspect.getmembers(hc, inspect.isfunction) if n.startswith("test_")]
    kept = {}
    if only is not None:
        tests = [(n, f) for n, f in tests if only in n]
        old = OUT / f"{STEM}.json"
        kept = {r["test"]: r for r in json.loads(old.read_text())["rows"]} if old.exists() else {}
    rows = []
    for name, fn in tests:
        if inspect.signature(fn).parameters:
            continue
        start = len(RECORDS)
        t0 = time.perf_counter()
        try:
            fn()
            outcome = "passed"
        except AssertionError as e:
            outcome = "assertion: " + (str(e).splitlines()[0][:120] if str(e) else traceback.format_exc().splitlines()[-2][:120])
        except Exception as e:  # noqa: BLE001 (recorded, the study goes on)
            outcome = f"{type(e).__name__}: {str(e)[:120]}"
        runs = RECORDS[start:]
        ok = all(r["status"] == "completed" and r.get("vmax_over_U", 0) < 3 and r.get("count_exact", True)
                 and (r["density_relaxation"] > 0 or r["volume_change"] < 0.01) for r in runs)
        rows.append({"test": name, "outcome": outcome, "complete": ok, "runs": runs, "wall_s": time.perf_counter() - t0})
        print(name, outcome, ok, runs, flush=True)
    fresh = {r["test"] for r in rows}
    rows = sorted(rows + [r for n, r in kept.items() if n not in fresh], key=lambda r: r["test"])
    meta = {"machine": platform.platform(), "jax": jax.__version__}
    OUT.mkdir(exist_ok=True)
    (OUT / f"{STEM}.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1, default=str))
    L = ["# The hard cases inviscid with the compatible scheme (benchmarks/hard_cases_inviscid.py"
         + ("" if DIVERGENCE_AT == "start" else f" --divergence-at {DIVERGENCE_AT}") + ")", "",
         "Every scene of tests/test_hard_cases.py without the 'viscosity' effect (nu = 0), "
         f"`solver.scheme = 'compatible'`, `solver.divergence_at = '{DIVERGENCE_AT}'`, projection guard off. 'complete': every run of the test completed, no "
         "particle above 3 times the 1D slug speed (the larger of the scene's velocity scale, sqrt(2 P / rho) or "
         "sqrt(2 g extent) without a drive, and the run's largest bulk speed |mean v|), the particle count exact, the kernel-sum volume within 1 % where density relaxation is off. "
         "'test's assertions': the test's own checks, measured on the paper's scheme with the presets' "
         "viscosity (a failure there is a different answer, not necessarily a worse one).", "",
         "| test | complete | runs: status, max speed / 1D speed, volume change | test's assertions | wall (s) |",
         "|---|---|---|---|---|"]
    for r in rows:
        runs = "; ".join(f"{x['status']}, {x.get('vmax_over_U', float('nan')):.2f}, {x['volume_change']:.2%}"
                         + (f" ({x['fault']})" if x["status"] != "completed" else "") for x in r["runs"])
        L.append(f"| {r['test']} | {'yes' if r['complete'] else 'no'} | {runs} | {r['outcome'].replace('|', '/')} | "
                 f"{r['wall_s']:.0f} |")
    L += ["", f"Machine: {meta['machine']}, jax {meta['jax']}."]
    (OUT / f"{STEM}.md").write_text("\n".join(L) + "\n")
    print(f"wrote {OUT / (STEM + '.md')}")


if __name__ == "__main__":
    main()
