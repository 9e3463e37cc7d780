"""The paper's results at the paper's resolution: one table, paper beside jslug (issue 18).

Korzilius et al. (2017) at their particle spacings: Sec. 3.2 (the hybrid model against the
full one, d = 5 mm, to 0.25 s), Sec. 4 (the 1 m slug in the 1 cm pipe, d = 0.5 mm, beta three
ways) and Sec. 5 (the Bozkus pipe, d = 6 mm, through the elbow). Each run is a scene file under
benchmarks/paper/, run by ``jslug run`` and continued by ``jslug run --resume`` across sittings;
the repository keeps one small JSON summary per run (benchmarks/results/paper/<name>.json) and
the figures, never the HDF5 files. The Sec. 4 runs are the D/d = 20 inviscid runs of
benchmarks/holdup_convergence.py, read in place from benchmarks/holdup/out/ (extend them
towards the paper's 22 m of travel with ``jslug run --resume <file> --t-end T``, T the
t_end of benchmarks/paper/sec4_*.toml); a fresh Sec. 4 run from those scene files must be
written to that holdup file's folder to be summarised.

    python benchmarks/paper.py --write                      # the scene files, benchmarks/paper/*.toml
    jslug run benchmarks/paper/<name>.toml --out benchmarks/paper/out/<name>     # each run
    python benchmarks/paper.py --summarise [NAME ...]       # summaries (and particle figures) of runs here
    python benchmarks/paper.py --report [--summaries DIR] [--out DIR]   # the table and curve figures

``--report`` reads the summaries only, so it rebuilds benchmarks/results/paper.md anywhere; a
run with no summary shows "not run" in its rows.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

HERE = Path(__file__).parent
SCENES = HERE / "paper"
RESULTS = HERE / "results"
SUMMARIES = RESULTS / "paper"
#: the summary format; --report refuses another
SCHEMA = 1
#: points kept per stored curve
CURVE_POINTS = 400
#: the Sec. 4 runs' travel, m: the paper's Fig. 6b reaches 22 m (:func:`sec4_t_end` is the time
#: the (B2) slug of beta = 0.04 needs for it)
SEC4_TRAVEL = 22.0


class Run(NamedTuple):
    section: str
    build: object      # () -> jslug.Scene
    path: Path         # its result file
    label: str
    params: dict = {}  # L0 (m) of a pipe run, P (Pa) of a Sec. 4 run


def _modules():
    """The sibling benchmark scripts paper.py builds on (hybrid, holdup_convergence, bozkus)."""
    if str(HERE) not in sys.path:
        sys.path.insert(0, str(HERE))
    import bozkus
    import holdup_convergence as hc
    import hybrid
    return hybrid, hc, bozkus


def sec4_t_end(P):
    """Time (s) at which the corrected (B2) slug of beta = 0.04 has travelled SEC4_TRAVEL, + 5 %."""
    from jslug import oned
    sol = oned.integrate(P=P, L0=1.0, f=0.02, D=0.01, beta=0.04, theta=0.0, t_end=6.0, n_steps=20000)
    x = np.asarray(sol.x)
    j = int(np.argmax(np.nan_to_num(x, nan=-1.0) >= SEC4_TRAVEL))
    if x[j] < SEC4_TRAVEL:
        raise RuntimeError(f"the (B2) slug at P = {P:g} Pa does not reach {SEC4_TRAVEL} m")
    return 1.05 * float(sol.t[j])


def elbow_arrival(L0, f, travel=12.0):
    """Time (s) at which the 1D slug (beta = 0.04, Appendix B with inclination) has travelled
    ``travel`` m, about the Bozkus layout's elbow (as ``bozkus.auto_t_end``)."""
    from jslug import oned
    sol = oned.integrate(P=5e5, L0=L0, f=f, D=0.1, beta=0.04, theta=0.08, t_end=2.0, n_steps=8000)
    return float(sol.t[int(np.searchsorted(np.asarray(sol.x), travel))])


def runs() -> dict[str, Run]:
    import jslug
    hybrid, hc, bozkus = _modules()
    out = {}
    for hyb in (False, True):
        name = "sec32_" + ("hybrid" if hyb else "full")
        out[name] = Run("3.2", lambda hyb=hyb, name=name: hybrid.scene(2.0, 0.005, 0.25, hyb, 0.01).replace(name=name),
                        SCENES / "out" / name / "result.h5", "hybrid" if hyb else "full")
    for P in (1e5, 1e6):
        name = f"sec4_P{P:.0e}".replace("+0", "")
        out[name] = Run("4", lambda P=P, name=name: hc.scene(P, 20, False).replace(t_end=sec4_t_end(P), name=name),
                        hc.SCENES / "out" / hc.name(P, 20, False) / "result.h5", f"P = {P:.0e} Pa",
                        {"P": P})

    def pipe(L0, name, f=0.02, layout=None, t_end=None):
        return lambda: jslug.scenes.bozkus_pipe(L0=L0, d=0.006, dt=1e-4, output_interval=0.001, f=f,
                                                layout=layout, t_end=t_end, solver={"adaptive_dt": True},
                                                name=name)
    for L0 in (3, 5):
        name = f"bozkus_L{L0}"
        out[name] = Run("5", pipe(float(L0), name), SCENES / "out" / name / "result.h5", f"L0 = {L0} m",
                        {"L0": float(L0)})
    for f in (0.01, 0.03):
        name = f"bozkus_L3_f{f:g}"
        out[name] = Run("5", pipe(3.0, name, f=f, t_end=round(elbow_arrival(3.0, f) + 0.015, 3)),
                        SCENES / "out" / name / "result.h5", f"L0 = 3 m, f = {f:g}", {"L0": 3.0})
    name = "bozkus_L3_R0.15"
    out[name] = Run("5", pipe(3.0, name, layout={"R_elbow": 0.15}), SCENES / "out" / name / "result.h5",
                    "L0 = 3 m, elbow radius 0.15 m", {"L0": 3.0})
    return out


def write():
    """The scene files of every run (the Sec. 4 ones extend the holdup study's to 22 m)."""
    SCENES.mkdir(exist_ok=True)
    for name, run in runs().items():
        sc = run.build()
        path = SCENES / f"{name}.toml"
        path.write_text(sc.to_toml())
        print(f"{path}: {len(sc.particles()[0])} particles, dt = {sc.dt:.3g} s, t_end = {sc.t_end:.4g} s"
              f" -> {run.path}")


# ----------------------------------------------------------------------------- summaries

def kept(m, n=CURVE_POINTS):
    """Indices of at most ``n`` evenly spaced entries of ``m`` (the first and last kept)."""
    return np.arange(m) if m <= n else np.unique(np.linspace(0, m - 1, n).round().astype(int))


def thin(a, n=CURVE_POINTS):
    """At most ``n`` evenly spaced entries of ``a`` (first and last kept), as a list of floats."""
    a = np.asarray(a, float)
    return [float(v) for v in a[kept(len(a), n)]]


def curves(**arrays):
    """Thinned curves sharing one index (equal lengths required)."""
    n = {len(np.asarray(v)) for v in arrays.values()}
    if len(n) != 1:
        raise ValueError(f"curves of unequal lengths {sorted(n)}: {list(arrays)}")
    idx = kept(n.pop())
    return {k: [float(x) for x in np.asarray(v, float)[idx]] for k, v in arrays.items()}


def wall_of(res, path):
    """Wall time of a run, s. One sitting: its whole time (set-up and compile, first chunk,
    stepping, reallocations with their discarded chunks: ``Result.timing``). Resumed: every
    sitting's good chunks (``chunks/wall_s``) plus the last sitting's set-up and compile;
    the earlier sittings' set-up and discarded chunks are not stored, so it is a lower bound."""
    import h5py
    t = res.timing or {}
    with h5py.File(path, "r") as f:
        resumed = "resumed_with" in f.attrs
    if not resumed and t:
        return float(sum(float(t.get(k) or 0.0) for k in ("setup_and_compile_s", "first_chunk_s", "run_s",
                                                            "reallocation_s")))
    chunks = float(np.nansum(np.asarray(res.chunks["wall_s"], float))) if "wall_s" in res.chunks else math.nan
    return chunks + float(t.get("setup_and_compile_s") or 0.0)


def base_summary(name, run, res):
    """The fields every summary has (its schema, status, spacing, counts, wall time)."""
    dg = res.diagnostics
    status = "stopped" if res.status == "running" else res.status
    return {"schema": SCHEMA, "name": name, "section": run.section, "label": run.label, "status": status,
            "fault": res.fault, "t_end": float(res.scene.t_end), "t_last": float(dg["time"][-1]),
            "d": float(res.scene.d), "dt": float(res.scene.dt), "particles": int(res.snapshots["x"].shape[1]),
            "n_active_start": int(dg["n_active"][0]) if "n_active" in dg else None,
            "wall_s": wall_of(res, run.path), "steps": int(round(float(dg["steps"][-1]))) if "steps" in dg else None,
            "reallocations": len(res.reallocations)}


def summarise_sec32(name, run, res):
    dg = res.diagnostics
    s = base_summary(name, run, res)
    s["timing"] = res.timing
    s["curves"] = curves(t=dg["time"], front_position=dg["front_position"], tail_position=dg["tail_position"],
                          x_t=dg["x_t"], x_f=dg["x_f"], fluid_volume=dg["fluid_volume"], n_active=dg["n_active"],
                          inner_volume_error=dg["inner_volume_error"] if "inner_volume_error" in dg
                          else np.zeros(len(dg["time"])))
    return s


def sec32_pair(full, hyb):
    """Hausdorff distance between the two runs' free surfaces at every common output, m, and Figs. 2-3."""
    hybrid, _, _ = _modules()
    from scipy.spatial import cKDTree
    sf, sh = full.snapshots, hyb.snapshots
    times, out, p95 = [], [], []
    for k, t in enumerate(full.times[:len(sf["x"])]):  # outputs at the same time in both runs
        j = np.flatnonzero(np.isclose(hyb.times[:len(sh["x"])], t, rtol=0, atol=1e-9))
        if len(j):
            a = sf["x"][k][sf["surface"][k] & sf["active"][k]]
            b = sh["x"][j[0]][sh["surface"][j[0]] & sh["active"][j[0]]]
            times.append(float(t))
            out.append(hybrid.hausdorff(a, b))
            # the symmetric distances' 95th percentile: the Hausdorff distance is one stray particle's
            both = (np.concatenate([cKDTree(b).query(a)[0], cKDTree(a).query(b)[0]])
                    if len(a) and len(b) else np.array([np.nan]))
            p95.append(float(np.percentile(both, 95)))
    hybrid.figures({"full": {"result": full}, "hybrid": {"result": hyb}}, [], tag="_paper", out=SUMMARIES,
                   tail_half=0.3)
    return {"t": times, "hausdorff": [float(v) for v in out], "p95": p95}


def summarise_sec4(name, run, res, P):
    import jslug
    _, hc, _ = _modules()
    s = base_summary(name, run, res)
    est = hc.estimates(run.path, P, end=SEC4_TRAVEL)
    s["estimates"] = {k: v for k, v in est.items() if k not in ("status", "t_last", "wall_s")}
    dg = res.diagnostics
    travel = np.asarray(dg["front_position"]) - float(dg["front_position"][0])
    s["curves"] = curves(t=dg["time"], travel=travel, u=dg["front_velocity"], inner_length=dg["inner_length"])
    # how far the front has left (B1) (the slug that sheds a film is lighter, so faster): at 2 L0 of
    # travel (the paper: "visible" from there) and at the travel reached (the last 3 outputs)
    u_b1 = np.asarray(jslug.oned.tanh_velocity_at(travel, P=P, L0=1.0, f=0.02, D=0.01, rho=1000.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.asarray(dg["front_velocity"]) / u_b1 - 1.0
    ok = np.isfinite(rel) & (travel > 0)
    reached = travel[ok].max() if ok.any() else 0.0
    s["b1_difference"] = {"at_2L0": float(np.interp(2.0, travel[ok], rel[ok])) if reached >= 2.0 else None,
                          "at_reached": float(np.mean(rel[ok][-3:])) if ok.any() else None}
    window = (0.5, max(float(np.nanmax(travel)), 0.6))
    try:
        ln = jslug.holdup.beta_from_length(travel, np.asarray(dg["inner_length"]), window=window)
        s["length_series"] = {"x_mid": thin(ln.x_mid), "beta": thin(ln.beta_series), "fit": float(ln.beta),
                              "slope": float(ln.slope), "intercept": float(ln.intercept), "window": list(ln.window)}
    except (jslug.holdup.HoldupError, ValueError) as e:
        s["length_series"] = {"error": str(e)}
    try:
        tl = jslug.holdup.beta_from_tail(res)
        s["tail_series"] = curves(x=tl.x, beta=tl.beta)
    except (jslug.holdup.HoldupError, ValueError, AttributeError) as e:
        s["tail_series"] = {"error": str(e)}
    return s


def summarise_bozkus(name, run, res):
    _, _, bozkus = _modules()
    s = base_summary(name, run, res)
    s.update({k: v for k, v in bozkus.summarize(res, run.params["L0"], s["wall_s"], out=SUMMARIES,
                                                  stem=name).items()
              if k in ("at_elbow", "monitor", "one_d", "hybrid_engaged", "volume_change_max", "layout", "nu")})
    s["f"] = float(res.scene.f)
    m = res.monitor()
    s["monitor_curves"] = {"t": thin(m["t"]), "p": thin(m["p"][:, 0] if np.ndim(m["p"]) > 1 else m["p"]),
                           "rho_u2": thin(m["rho_u2"]), "t_avg": thin(m["t_avg"]),
                           "p_avg": thin(m["p_avg"][:, 0] if np.ndim(m["p_avg"]) > 1 else m["p_avg"])}
    marks = s.get("layout") or {}
    # the inner slug's tail separation point (Appendix A), not the rearmost particle: the
    # holdup film the slug leaves trails back along the main pipe and never passes the elbow
    tail = np.asarray(res.diagnostics["x_t"])
    past = np.flatnonzero(np.nan_to_num(tail, nan=-math.inf) >= marks.get("s_elbow1", math.inf))
    s["tail_past_elbow"] = float(res.diagnostics["time"][past[0]]) if len(past) else None
    return s


def clean(obj):
    """``obj`` with numpy scalars as Python numbers and NaN or infinite floats as None (JSON null)."""
    if isinstance(obj, dict):
        return {k: clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def dumps(summary) -> str:
    return json.dumps(clean(summary), indent=1, allow_nan=False)


def summarise(names=None):
    """Summaries of the runs whose result files are here; the others keep their stored summary."""
    import jslug
    all_runs = runs()
    names = names or list(all_runs)
    unknown = [n for n in names if n not in all_runs]
    if unknown:
        raise SystemExit(f"unknown run(s) {unknown}; known: {', '.join(all_runs)}")
    SUMMARIES.mkdir(parents=True, exist_ok=True)
    loaded = {}
    for name in names:
        run = all_runs[name]
        if not run.path.exists():
            print(f"{name}: no result file {run.path}; its stored summary (if any) is kept")
            continue
        try:
            res = jslug.load(run.path)
        except OSError as e:  # a run still writing (HDF5 locks the file)
            print(f"{name}: skipped, {run.path} cannot be read now ({e})")
            continue
        if run.section == "3.2":
            s = summarise_sec32(name, run, res)
            loaded[name] = res
        elif run.section == "4":
            s = summarise_sec4(name, run, res, run.params["P"])
        else:
            s = summarise_bozkus(name, run, res)
        if name == "sec32_hybrid" and ("sec32_full" in loaded or all_runs["sec32_full"].path.exists()):
            full = loaded.get("sec32_full") or jslug.load(all_runs["sec32_full"].path)
            s["surface_distance"] = sec32_pair(full, res)
        (SUMMARIES / f"{name}.json").write_text(dumps(s))
        print(f"{name}: {s['status']} at t = {s['t_last']:.4g} s -> {SUMMARIES / (name + '.json')}")


# ----------------------------------------------------------------------------- the report

def load_summaries(folder):
    """name -> summary of every ``*.json`` in ``folder``; a summary of another SCHEMA is refused."""
    out = {}
    for p in sorted(Path(folder).glob("*.json")):
        s = json.loads(p.read_text())
        if s.get("schema") != SCHEMA:
            raise ValueError(f"{p}: summary schema {s.get('schema')!r}, this report reads schema {SCHEMA}; "
                             f"rerun `python benchmarks/paper.py --summarise {p.stem}`")
        out[p.stem] = s
    return out


def num(v):
    """A stored number as a float (NaN for null or a missing one)."""
    return float(v) if isinstance(v, (int, float)) else math.nan


def pct(v):
    """A stored ratio as a signed percentage, "-" for null."""
    return f"{100 * num(v):+.1f} %" if math.isfinite(num(v)) else "-"


def fmt(v, unit="", digits=3):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, int):
        return f"{v:,}{(' ' + unit) if unit else ''}"
    return f"{v:.{digits}g}{(' ' + unit) if unit else ''}"


def fmt_wall(s):
    if s is None or not math.isfinite(s):
        return "-"
    return f"{s / 3600:.1f} h" if s >= 5400 else f"{s / 60:.0f} min" if s >= 90 else f"{s:.0f} s"


def diff(ours, paper):
    if ours is None or paper is None or not math.isfinite(num(ours)) or paper == 0:
        return "-"
    return f"{100 * (ours / paper - 1):+.0f} %"


def _mm(d):
    return f"{d * 1e3:g} mm"


class Table:
    def __init__(self):
        self.rows = []

    def row(self, quantity, paper_text, ours, paper_value=None, s=None, unit="", digits=3, note="", value=None):
        """One row; ``s`` the run's summary (None: "not run"); ``ours`` a number or a text (then
        ``value`` is the number compared with ``paper_value``)."""
        if s is None:
            self.rows.append((quantity, paper_text, "not run", "-", "-", "-"))
            return
        ours_text = ours if isinstance(ours, str) else fmt(ours, unit, digits)
        if note:
            ours_text += f" ({note})"
        dv = diff(num(value if isinstance(ours, str) else ours), paper_value)
        self.rows.append((quantity, paper_text, ours_text, dv, _mm(s["d"]), fmt_wall(s.get("wall_s"))))

    def markdown(self):
        lines = ["| quantity | paper | jslug | difference | d | wall time |", "|---|---|---|---|---|---|"]
        lines += ["| " + " | ".join(r) + " |" for r in self.rows]
        return "\n".join(lines)


def _reach(s):
    """How far a run got, for the jslug column: '' for a completed run."""
    if s is None or s["status"] == "completed":
        return ""
    return f"{s['status']} at t = {s['t_last']:.3g} s of {s['t_end']:.3g} s"


def sec32_rows(tab, S):
    full, hyb = S.get("sec32_full"), S.get("sec32_hybrid")
    tab.row("Sec. 3.2: particles, full model", "9223", full and full["particles"], 9223, full)
    tab.row("Sec. 3.2: particles in the 2D solve at the start, hybrid", "1564",
            hyb and hyb["n_active_start"], 1564, hyb)
    both = full is not None and hyb is not None
    ratio = num(full["wall_s"]) / num(hyb["wall_s"]) if both and num(hyb["wall_s"]) > 0 else math.nan
    tab.row("Sec. 3.2: wall-time ratio full / hybrid, whole run (compile and reallocations included)", "5",
            ratio, 5.0, hyb if both else None)
    if both:
        cf, ch = full["curves"], hyb["curves"]
        tf, th = np.asarray(cf["t"], float), np.asarray(ch["t"], float)
        t_cmp = min(tf[-1], th[-1])  # the last time both runs reached, each curve interpolated there
        for key, label in (("front_position", "front position"), ("tail_position", "tail position"),
                           ("x_t", "tail separation point x_t"), ("x_f", "front separation point x_f")):
            dv = 1e3 * (np.interp(t_cmp, th, np.asarray(ch[key], float)) - np.interp(t_cmp, tf, np.asarray(cf[key], float)))
            tab.row(f"Sec. 3.2: {label}, hybrid - full at t = {t_cmp:.3g} s", "nearly the same (Figs. 2-3)",
                    f"{dv:+.2f} mm" if math.isfinite(dv) else "-", s=hyb)
        sd = hyb.get("surface_distance")
        if sd:
            tab.row(f"Sec. 3.2: free-surface distance hybrid - full at t = {sd['t'][-1]:.3g} s (Hausdorff)",
                    "practically identical (Fig. 2)", 1e3 * num(sd["hausdorff"][-1]), s=hyb, unit="mm")
            if "p95" in sd:
                tab.row(f"Sec. 3.2: free-surface distance hybrid - full at t = {sd['t'][-1]:.3g} s, 95th percentile "
                        "of the particles' distances", "practically identical (Fig. 2)", 1e3 * num(sd["p95"][-1]),
                        s=hyb, unit="mm")
    else:
        tab.row("Sec. 3.2: front, tail and separation points, hybrid - full", "nearly the same (Figs. 2-3)", None)
    for s, label in ((full, "full"), (hyb, "hybrid")):
        if s is None:
            tab.row(f"Sec. 3.2: volume change, {label}", "satisfactorily preserved (App. A)", None)
            continue
        v = np.asarray(s["curves"]["fluid_volume"], float)
        tab.row(f"Sec. 3.2: volume change, {label} (kernel sum, largest)", "satisfactorily preserved (App. A)",
                f"{100 * np.max(np.abs(v / v[0] - 1)):.2f} %", s=s, note=_reach(s))


PAPER_BETA = {1e5: ("0.0415 (Fig. 4a)", 0.0415), 1e6: ("0.043-0.044 (Fig. 4b)", 0.0435)}


def sec4_rows(tab, S):
    for P in (1e5, 1e6):
        s = S.get(f"sec4_P{P:.0e}".replace("+0", ""))
        tag = f"Sec. 4, P = {P:.0e} Pa".replace("+0", "")
        est = (s or {}).get("estimates", {})
        if P == 1e5:
            tab.row(f"{tag}: particles / in the 2D solve at the start", "46,023 / 1564",
                    s and f"{fmt(s['particles'])} / {fmt(s['n_active_start'])}", s=s)
        reached = s and f"{num(est.get('travel')):.2f} m" + (f", {_reach(s)}" if _reach(s) else "")
        tab.row(f"{tag}: travel reached", "22 m (Fig. 6b)" if P == 1e6 else "not stated (Fig. 4a)", reached, s=s)
        dfc = (s or {}).get("b1_difference") or {}
        tab.row(f"{tag}: front velocity against (B1) at 2 L0 of travel / at the travel reached",
                "difference visible from about 2 L0 (Sec. 4.1)",
                s and f"{pct(dfc.get('at_2L0'))} / {pct(dfc.get('at_reached'))}", s=s)

        def beta(key, paper_text, paper_value, label):
            v = est.get(key) or [None, None]
            b, e = num(v[0]), num(v[1])
            text = (f"{b:.4f} +- {fmt(e, digits=1)}" if math.isfinite(b)
                    else est.get(key + " error", "no estimate"))
            tab.row(f"{tag}: beta, {label}", paper_text, text, paper_value, s, value=b)
        beta("velocity fit", *PAPER_BETA[P], "(B2) velocity fit")
        beta("length slope", *(("0.044 (Fig. 6a-b)", 0.044) if P == 1e6 else ("curve only (Fig. 6a)", None)),
             "inner-length slope (Eq. 13)")
        if P == 1e6:
            beta("tail depth", "0.040 (Fig. 6b)", 0.040,
                 "tail depth (Sec. 4.3; paper 4-22 m, jslug 0.5 m to the travel reached)")


PAPER_PIPE = {3: {"particles": 11975, "inner_length": 2.1, "velocity": 46.0},
              5: {"particles": 15577, "inner_length": 4.5, "velocity": 30.0}}


def sec5_rows(tab, S):
    for L0 in (3, 5):
        s = S.get(f"bozkus_L{L0}")
        p = PAPER_PIPE[L0]
        tag = f"Sec. 5, L0 = {L0} m"
        at = (s or {}).get("at_elbow") or {}
        tab.row(f"{tag}: particles", f"{p['particles']:,}", s and s["particles"], p["particles"], s)
        tab.row(f"{tag}: inner length at the elbow", f"{p['inner_length']} m", at.get("inner_length") if s else None,
                p["inner_length"], s, unit="m", note=_reach(s) if not at and s else "")
        tab.row(f"{tag}: inner slug velocity at the elbow (Eq. 10)", f"{p['velocity']:g} m/s",
                at.get("inner_velocity") if s else None, p["velocity"], s, unit="m/s")
        one = (s or {}).get("one_d") or {}
        b0, bl = one.get("beta=0", {}), one.get("beta_from_inner_length", {})
        tab.row(f"{tag}: 1D model's velocity at the elbow, beta = 0 / beta from the run's inner length",
                "similar (L0 = 5 m)", s and (f"{fmt(b0.get('velocity'), 'm/s')} / {fmt(bl.get('velocity'), 'm/s')}"
                                             f" (beta = {fmt(bl.get('beta'))})"), s=s)
        mon = (s or {}).get("monitor") or {}
        tab.row(f"{tag}: peak of the Eq. (15) average / rho u^2 at the elbow", "graph only (Fig. 12)",
                s and f"{fmt(mon.get('p_avg_max'), 'Pa')} / {fmt(mon.get('rho_u2_at_elbow'), 'Pa')}", s=s)
        tab.row(f"{tag}: time the inner slug's tail (x_t) has passed the elbow", "(the whole passage, Fig. 12)",
                s and (fmt(s.get("tail_past_elbow"), "s") if s.get("tail_past_elbow") is not None else
                       f"not passed ({_reach(s) or 'the run ends first'})"), s=s)
    for key, label in (("bozkus_L3_f0.01", "f = 0.01"), ("bozkus_L3", "f = 0.02"), ("bozkus_L3_f0.03", "f = 0.03"),
                       ("bozkus_L3_R0.15", "elbow radius 0.15 m (default 0.2 m)")):
        s = S.get(key)
        at = (s or {}).get("at_elbow") or {}
        tab.row(f"Sec. 5, L0 = 3 m, {label}: inner velocity / length at the elbow",
                "f not stated" if "f =" in label else "radius not stated",
                s and f"{fmt(at.get('inner_velocity'), 'm/s')} / {fmt(at.get('inner_length'), 'm')}", s=s)
    s = S.get("bozkus_L3_R0.15")
    mon = (s or {}).get("monitor") or {}
    tab.row("Sec. 5, L0 = 3 m, elbow radius 0.15 m: peak of the Eq. (15) average / rho u^2 at the elbow / "
            "x_t past the elbow", "radius not stated",
            s and (f"{fmt(mon.get('p_avg_max'), 'Pa')} / {fmt(mon.get('rho_u2_at_elbow'), 'Pa')} / "
                   f"{fmt(s.get('tail_past_elbow'), 's')}"), s=s)


CHOICES = """| choice | ours | paper |
|---|---|---|
| dip leg before the lower bend | L0 + 1 m, horizontal | not given |
| lower bend radius / elbow radius | 1.0 m / 0.2 m (0.15 m measured beside it) | not given |
| outlet after the elbow | 1 m, open | not given |
| friction factor in Sec. 5 | 0.02 (Sec. 4's), 0.01 and 0.03 shown | not stated |
| viscosity | inviscid in Sec. 4; the preset nu = 0.02 h sqrt(2P/rho) in Secs. 3.2 and 5 | inviscid |
| time step | fixed, CFL 0.25 (Sec. 4: 1.3e-5 / 4.2e-6 s); adaptive, CFL 0.25, at most 1e-4 s (Sec. 5) | 1e-5 s; 5e-6 s at 1e6 Pa |
| monitor average (Eq. 15) | 1 ms samples, 5 ms window | 50 samples |
| "at the elbow" | the first output with the front past the elbow's start | not defined |
| hybrid cut faces | moved with the inner slug ('block') | solved in 2D |"""


def _saved(fig, out, name):
    """Lay out, write ``out/name`` and close ``fig``; returns ``name``."""
    import matplotlib.pyplot as plt
    fig.tight_layout()
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    return name


def _fig4(sec4, out, plt, NS):
    """Fig. 4: front velocity against travel with (B1), (B2) at the paper's beta and the fit."""
    from jslug.plot import plot_velocity_vs_travel
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, (P, s) in zip(axes, sec4):
        if s is None:
            ax.set_title(f"P = {P:.0e} Pa: not run")
            continue
        c = {k: np.asarray(v, float) for k, v in s["curves"].items()}
        v = [num(x) for x in (s["estimates"].get("velocity fit") or [None, None])]
        fit = NS(beta=v[0], beta_stderr=v[1], P=P, f=0.02) if math.isfinite(v[0]) else None
        plot_velocity_vs_travel(ax, c["travel"], c["u"], P=P, L0=1.0, f=0.02, D=0.01,
                                betas=(PAPER_BETA[P][1],), fit=fit)
        ax.set_title(f"Fig. 4: P = {P:.0e} Pa, d = {_mm(s['d'])}")
    return _saved(fig, out, "paper_fig4.png")


def _fig6(sec4, out, plt, NS):
    """Fig. 6: the inner length against travel (both P, the Eq. 13 fit at 1e6 Pa) and beta over
    travel at 1e6 Pa (Eq. 13's series and fit, the tail depth, the velocity fit)."""
    from jslug.plot import plot_beta_estimates, plot_inner_length
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for P, s in sec4:
        if s is None:
            continue
        ls = s.get("length_series", {})
        est = (NS(window=ls["window"], intercept=ls["intercept"], slope=ls["slope"], beta=ls["fit"])
               if "fit" in ls and P == 1e6 else None)
        plot_inner_length(axes[0], np.asarray(s["curves"]["travel"], float),
                          np.asarray(s["curves"]["inner_length"], float), est)
        axes[0].lines[-2 if est is not None else -1].set(
            label=f"SPH inner length, P = {P:.0e} Pa", color="0.3" if P == 1e6 else "tab:blue")
        axes[0].legend(fontsize=7)
        if P == 1e6:
            le = (NS(x_mid=np.asarray(ls["x_mid"], float), beta_series=np.asarray(ls["beta"], float),
                     beta=ls["fit"]) if "fit" in ls else None)
            ts = s.get("tail_series", {})
            te = NS(x=np.asarray(ts["x"], float), beta=np.asarray(ts["beta"], float)) if "x" in ts else None
            v = [num(x) for x in (s["estimates"].get("velocity fit") or [None])]
            plot_beta_estimates(axes[1], le, te, NS(beta=v[0]) if math.isfinite(v[0]) else None)
    if sec4[1][1] is None:
        axes[1].text(0.5, 0.5, "P = 1e6 Pa: not run", ha="center", transform=axes[1].transAxes)
    axes[0].set_title("Fig. 6a: inner length")
    axes[1].set_title("Fig. 6b: beta at P = 1e6 Pa")
    return _saved(fig, out, "paper_fig6.png")


def _fig12(pipes, out, plt):
    """Fig. 12: the monitor pressure (Eq. 14), its average (Eq. 15) and rho u^2 of the inner slug."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, (L0, s) in zip(axes, pipes):
        if s is None:
            ax.set_title(f"L0 = {L0} m: not run")
            continue
        m = {k: np.asarray(v, float) for k, v in s["monitor_curves"].items()}  # null -> NaN, a gap
        ax.plot(m["t"], m["p"] / 1e5, lw=0.6, color="0.6", label="Eq. (14) pressure")
        ax.plot(m["t_avg"], m["p_avg"] / 1e5, lw=1.5, color="tab:red", label="Eq. (15) average")
        ax.plot(m["t"], m["rho_u2"] / 1e5, lw=1.0, ls="--", color="k", label="rho u_avg^2")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("pressure (bar)")
        ax.set_title(f"Fig. 12: L0 = {L0} m, d = {_mm(s['d'])}")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    return _saved(fig, out, "paper_fig12.png")


def curve_figures(S, out):
    """Figs. 4, 6 and 12 from the summaries' curves; returns {figure: file name} of those drawn."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from types import SimpleNamespace as NS
    drawn = {}
    sec4 = [(P, S.get(f"sec4_P{P:.0e}".replace("+0", ""))) for P in (1e5, 1e6)]
    if any(s for _, s in sec4):
        drawn["Fig. 4"] = _fig4(sec4, out, plt, NS)
        drawn["Fig. 6"] = _fig6(sec4, out, plt, NS)
    pipes = [(L0, S.get(f"bozkus_L{L0}")) for L0 in (3, 5)]
    if any(s for _, s in pipes):
        drawn["Fig. 12"] = _fig12(pipes, out, plt)
    return drawn


def report(summaries=SUMMARIES, out=RESULTS) -> str:
    """benchmarks/results/paper.md (and the curve figures) from the summaries in ``summaries``."""
    S = load_summaries(summaries)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tab = Table()
    sec32_rows(tab, S)
    sec4_rows(tab, S)
    sec5_rows(tab, S)
    drawn = curve_figures(S, out)
    lines = ["# The paper's results at the paper's resolution", "",
             "Korzilius et al. (2017) beside jslug, run at the paper's particle spacings. Rebuilt by "
             "`python benchmarks/paper.py --report` from the summaries in `benchmarks/results/paper/`; "
             "each run is a scene file in `benchmarks/paper/` (`jslug run`, resumable). \"not run\": no "
             "summary yet. A run that has not reached its end says how far it got (\"stopped\": ended by hand; "
             "its result file continues with `jslug run --resume` where it is kept, and result files are "
             "not in the repository). Difference: jslug "
             "against the paper, where the paper gives a number. Wall time: all sittings on a 2-core CPU.", "",
             tab.markdown(), "", "## Figures", ""]
    if drawn:
        lines += [f"- {k}: ![{k}]({v})" for k, v in drawn.items()]
    else:
        lines.append("None yet: no Sec. 4 or Sec. 5 summary.")
    for k, stem in (("Figs. 2-3 (tail and front, full and hybrid)", "hybrid_shapes_paper.png"),
                    ("Figs. 8, 10, 11 (L0 = 3 m)", "bozkus_L3.png"), ("Figs. 8, 10, 11 (L0 = 5 m)", "bozkus_L5.png")):
        if (Path(summaries) / stem).exists():
            lines.append(f"- {k}: ![{k}](paper/{stem})")
    lines += ["", "## Choices the paper leaves open", "", CHOICES, "",
              "Bozkus et al.'s measured pressure histories are not available to us as data, so Fig. 12 shows "
              "jslug's alone."]
    text = "\n".join(lines)
    (out / "paper.md").write_text(text + "\n")
    return text


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--write", action="store_true", help="write the scene files benchmarks/paper/*.toml")
    g.add_argument("--summarise", nargs="*", metavar="NAME", help="summarise the runs here (default: all)")
    g.add_argument("--report", action="store_true", help="rebuild paper.md and the figures from the summaries")
    ap.add_argument("--summaries", default=str(SUMMARIES), help="folder of summaries (--report)")
    ap.add_argument("--out", default=str(RESULTS), help="folder for paper.md and its figures (--report)")
    a = ap.parse_args(argv)
    if a.write:
        write()
    elif a.summarise is not None:
        summarise(a.summarise)
    else:
        print(report(Path(a.summaries), Path(a.out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
