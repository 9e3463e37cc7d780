"""The holdup coefficient of the Sec. 4 slug, converged in d, with a band (issue 17).

The runs: the Sec. 4 slug (D = 0.01 m, L0 = 1 m, f = 0.02, gravity, rho = 1000 kg/m^3),
hybrid model, compatible scheme, P = 1e5 Pa (to a travel of 3 m) and 1e6 Pa (6 m), at
D/d in RESOLUTIONS (the paper's d = 0.5 mm is D/d = 20), inviscid and with the preset
viscosity nu = NU_ALPHA h sqrt(2 P / rho). Each run is a scene file under
benchmarks/holdup/ run by ``jslug run``, so a long one continues with
``jslug run --resume``; only the summaries (JSON) stay in the repository.

For each run it estimates beta three ways, each with its standard error:
- from the (B2) velocity fit (:func:`jslug.holdup.fit_beta`, travel > L0 / 2);
- from the slope of the inner length against the travel (Eq. 13, :func:`beta_from_length`);
- from the tail depth (Sec. 4.3, :func:`beta_from_tail`, the mean over the window);
- from the film's growth: the liquid behind the tail's separation point, as a length of
  full slug (its volume / D), fitted linearly against the front's travel over the window;
  its slope r is the volume shed per unit travel, beta = r / (1 + r) (Eq. B3). The tail
  depth divides the same volume by the film's length, so it carries the start-up's extra
  shedding and converges only over long travel (the paper reads it from 4 m to 22 m); the
  growth rate measures the shedding in the window alone;
then, per estimate and P, each series refitted over one window for all its resolutions
(:func:`common_windows`), the observed order from the finest three (:func:`observed_order`,
for any refinement ratios) and an estimate with a band (:func:`extrapolate`: Richardson
extrapolation where an order is measured, else the finest run with the three's spread).

    python benchmarks/holdup_convergence.py --write           # the scene files
    jslug run benchmarks/holdup/<name>.toml --out benchmarks/holdup/out/<name>   # each run
    python benchmarks/holdup_convergence.py --summarise       # summaries from the results
    python benchmarks/holdup_convergence.py --report          # table and plot from the summaries

Writes benchmarks/results/holdup_convergence.{json,md,png}.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

import jslug

HERE = Path(__file__).parent
SCENES = HERE / "holdup"
OUT = HERE / "results"
D, L0, F, RHO = 0.01, 1.0, 0.02, 1000.0
RESOLUTIONS = (7, 10, 14, 20)
TRAVEL = {1e5: 3.0, 1e6: 6.0}
REACHED = 0.9    # share of the target travel a run must reach to enter the extrapolation
#: the paper's values: the velocity fits of Fig. 4 at both pressures; the length slope (Fig. 6a)
#: and the tail depth (Fig. 6b, 4-22 m of travel) only at 1e6 Pa
PAPER = {"velocity fit": {1e5: 0.0415, 1e6: 0.0435}, "length slope": {1e6: 0.044}, "tail depth": {1e6: 0.040}}


def name(P, D_over_d, viscous):
    return f"sec4_P{P:.0e}_Dd{D_over_d}_{'visc' if viscous else 'inviscid'}".replace("+0", "")


def t_end_for(P, travel):
    """Time (s) the (B1) slug needs for ``travel``, plus 30 % for the holdup's slowing."""
    U = math.sqrt(2.0 * P * D / (F * RHO * L0))      # terminal velocity of (B1)
    tau = L0 * U / (P / RHO)                          # its time constant
    # x(t) = U tau ln cosh(t / tau): invert for the travel
    t = tau * math.acosh(math.exp(travel / (U * tau)))
    return 1.3 * t


def scene(P, D_over_d, viscous):
    d = D / D_over_d
    U = math.sqrt(2.0 * P / RHO)
    h = 1.5 * d
    n_out = 20
    dt_out = 0.005 if P < 5e5 else 0.0025
    dt = dt_out / math.ceil(dt_out / (0.25 * h / U))
    t_end = dt_out * math.ceil(t_end_for(P, TRAVEL[P]) / dt_out)
    effects = ("gravity", "free_surface", "shifting", "drive", "friction", "hybrid") + (("viscosity",) if viscous else ())
    kw = {} if viscous else {"nu": 0.0}
    sv = jslug.Solver(scheme="compatible", projection_guard=False)
    del n_out
    return jslug.scenes.horizontal_slug("sec4-p1e5", L0=L0, D=D, d=d, P=P, f=F, dt=dt, t_end=t_end,
                                        output_interval=dt_out, effects=effects, solver=sv,
                                        name=name(P, D_over_d, viscous), **kw)


def runs():
    for P in (1e5, 1e6):
        for q in RESOLUTIONS:
            for viscous in (False, True):
                yield P, q, viscous


def write():
    SCENES.mkdir(exist_ok=True)
    for P, q, viscous in runs():
        sc = scene(P, q, viscous)
        path = SCENES / f"{sc.name}.toml"
        path.write_text(sc.to_toml())
        print(f"{path}: {len(sc.particles()[0])} particles, dt = {sc.dt:.3g} s, t_end = {sc.t_end:.3g} s")


def estimates(result_path, P, end=None):
    """beta four ways (with standard errors) and the travel reached, from one result file, over
    the travel from L0 / 2 to ``end`` (default: the target travel of P), or as far as the run got."""
    res = jslug.load(result_path)
    dg = res.diagnostics
    t = np.asarray(dg["time"])
    travel = np.asarray(dg["front_position"]) - float(dg["front_position"][0])
    u = np.asarray(dg["front_velocity"])
    status = res.status
    if status == "running":  # a run stopped by hand (or still writing)
        status = "stopped"
    out = {"status": status, "t_last": float(t[-1]), "travel": float(np.nanmax(travel)),
           # every sitting's chunks (a resumed run's timing holds its last sitting only)
           "wall_s": float(np.nansum(np.asarray(res.chunks["wall_s"]))) if "wall_s" in res.chunks else math.nan}
    # one window for every resolution: from L0 / 2 to the target travel (a run that went further
    # is cut there; one that stopped short is fitted as far as it got and is not compared)
    late = (L0 / 2, min(TRAVEL[P] if end is None else end, float(np.nanmax(travel))))
    if late[1] <= late[0]:
        why = f"stopped at {late[1]:.2f} m of travel, before the window starts (L0 / 2 = {late[0]:.2f} m)"
        for k in ("velocity fit", "length slope", "tail depth", "film growth"):
            out[k] = (float("nan"), float("nan"))
            out[k + " error"] = why
        out["film speed"] = float("nan")
        return out
    try:
        fit = jslug.holdup.fit_beta(travel, u, t=t, P=P, L0=L0, f=F, D=D, rho=RHO, window=late)
        out["velocity fit"] = (float(fit.beta), float(fit.beta_stderr))
    except (jslug.holdup.HoldupError, ValueError) as e:
        out["velocity fit"] = (float("nan"), float("nan"))
        out["velocity fit error"] = str(e)
    try:
        ln = jslug.holdup.beta_from_length(travel, np.asarray(dg["inner_length"]), window=late)
        out["length slope"] = (float(ln.beta), float(ln.stderr))
    except (jslug.holdup.HoldupError, ValueError) as e:
        out["length slope"] = (float("nan"), float("nan"))
        out["length slope error"] = str(e)
    try:
        tl = jslug.holdup.beta_from_tail(res)
        b = np.asarray(tl.beta, float)
        tr = np.asarray(tl.x, float)
        m = np.isfinite(b) & (tr > late[0]) & (tr <= late[1])
        if m.any():
            out["tail depth"] = (float(np.mean(b[m])), float(np.std(b[m]) / math.sqrt(m.sum())))
        else:
            out["tail depth"] = (float("nan"), float("nan"))
            out["tail depth error"] = "no tail-depth estimate inside the window"
    except (jslug.holdup.HoldupError, ValueError, AttributeError) as e:
        out["tail depth"] = (float("nan"), float("nan"))
        out["tail depth error"] = str(e)
    out["film growth"], out["film speed"] = film_growth(res, travel, late)
    # the film's structure at the window's last output: how many particle rows carry the volume
    # that beta measures
    k = int(np.flatnonzero(travel <= late[1])[-1])
    k = min(k, len(res.snapshots["x"]) - 1)
    out["film thickness (d)"], out["film first-row share"] = film_rows(
        np.asarray(res.snapshots["x"][k]), np.asarray(res.snapshots["active"][k]).astype(bool),
        float(dg["x_t"][k]), float(dg["tail_position"][k]), res.scene.d, res.scene.volume_per_particle)
    return out


def film_rows(x, active, x_t, x_end, d, V):
    """(mean thickness / d, share of its particles in the first row) of the holdup film: the
    active particles from the rear end ``x_end`` of the liquid to D behind the tail's separation
    point ``x_t`` (m) in a horizontal pipe of diameter D (walls at y = 0 and y = D). The mean
    thickness is the film's volume over its length (n V / L, for particle volume V); the first
    row holds the particles within one row spacing (d sqrt(3) / 2) of a wall. NaN for no film.

    A film thinner than one spacing is a sparse chain of particles on the wall: its volume, and
    so beta, is set by how many particles the tail drops, not by a resolved film."""
    L = (x_t - D) - x_end
    film = active & (x[:, 0] < x_t - D)
    if not (math.isfinite(L) and L > 0 and film.any()):
        return float("nan"), float("nan")
    wall = np.minimum(x[film, 1], D - x[film, 1])
    return float(film.sum() * V / L / d), float(np.mean(wall < d * math.sqrt(3) / 2))


def film_growth(res, travel, window):
    """(beta, stderr) from the film's growth rate over ``window`` (m of front travel), and the
    film's mean axial speed over the slug's front speed at the window's end.

    The film's volume / D grows by r per unit travel where Eq. (B3)'s slug length falls by
    r = beta / (1 - beta), so its negative is fitted as a length (:func:`beta_from_length`)."""
    snaps, dg = res.snapshots, res.diagnostics
    x_t = np.asarray(dg["x_t"], float)
    n = min(len(snaps["x"]), len(x_t), len(travel))
    V = res.scene.volume_per_particle
    vol, speed = np.zeros(n), np.full(n, np.nan)
    for k in range(n):
        x, v, act = (np.asarray(snaps[q][k]) for q in ("x", "v", "active"))
        film = act & (x[:, 0] < x_t[k])
        vol[k] = film.sum() * V / D
        u_f = float(dg["front_velocity"][k])
        if film.any() and u_f > 0:
            speed[k] = float(np.mean(v[film, 0])) / u_f
    ok = np.isfinite(x_t[:n])
    try:
        est = jslug.holdup.beta_from_length(travel[:n][ok], -vol[ok], window=window)
    except (jslug.holdup.HoldupError, ValueError):
        return (float("nan"), float("nan")), float("nan")
    in_window = np.flatnonzero(ok & (travel[:n] >= window[0]) & (travel[:n] <= window[1]))
    return (est.beta, est.stderr), float(speed[in_window[-1]])


#: results made with earlier code, kept in ``out/<name><suffix>/``, listed, not extrapolated:
#: before the hybrid model's cut faces took the corrected gradient with the compatible scheme
#: (commit 02774e2)
EARLIER = {".pre-fix": "before the cut faces took the corrected gradient (commit 02774e2; the D/d = 14 run "
                       "then stopped at t = 25 ms)",
           ".full-carry": "before shifting's velocity carry was weighted to zero at the surface (commit 75971b9; "
                          "the inviscid D/d = 10 run then stopped at t = 0.247 s on a film particle)",
           ".solved-faces": "with the hybrid model's boundary layers moving with their own 2D velocities "
                            "(solver.hybrid_cut_faces = 'solved', the paper's; the default until commit aa3de47; "
                            "the inviscid D/d = 7 run then stopped at t = 0.335 s at the tail cut)"}


def summarise():
    """Summaries of the runs whose result files are here; a run whose file is not here (made
    on another machine, or in an earlier session: only the summaries are kept in the
    repository) keeps its stored summary."""
    stored = OUT / "holdup_convergence.json"
    summary = json.loads(stored.read_text()) if stored.exists() else {}
    for P, q, viscous in runs():
        n = name(P, q, viscous)
        for suffix in ("",) + tuple(EARLIER):
            path = SCENES / "out" / (n + suffix) / "result.h5"
            if not path.exists():
                if n + suffix in summary:
                    print(f"{n + suffix}: no result file here; its stored summary is kept")
                continue
            try:
                summary[n + suffix] = {"P": P, "D_over_d": q, "viscous": viscous, "earlier": suffix,
                                       **estimates(path, P)}
            except OSError as e:  # a run still writing its file (HDF5 locks it)
                print(f"{n + suffix}: skipped, {path} cannot be read now ({e})")
                continue
            print(n + suffix, summary[n + suffix])
    common_windows(summary)
    OUT.mkdir(exist_ok=True)
    (OUT / "holdup_convergence.json").write_text(json.dumps(summary, indent=1))


KEYS = ("velocity fit", "length slope", "tail depth", "film growth")


#: series compared in d: the current runs, and the earlier ones that made a whole series
SERIES = ("", ".solved-faces")


def series(summary, P, viscous, tag=""):
    """The runs of one P, viscosity and series tag (SERIES; "" the current runs) that reached
    REACHED of their travel, coarse to fine."""
    rows = [r for r in summary.values() if r["P"] == P and r["viscous"] == viscous and r["earlier"] == tag
            and reached(r)]
    return sorted(rows, key=lambda r: r["D_over_d"])


def common_windows(summary):
    """Each series' estimates over one window for all its resolutions: from L0 / 2 to the
    shortest travel among them (the target where all got there), stored under "common" (a run
    whose result file is not here keeps its stored common estimates if their window matches,
    else it has none and leaves the extrapolation)."""
    for P, tag in ((P, tag) for P in TRAVEL for tag in SERIES):
        for viscous in (False, True):
            rows = series(summary, P, viscous, tag)
            if not rows:
                continue
            end = round(min([TRAVEL[P]] + [r["travel"] for r in rows]), 2)
            for r in rows:
                n = name(P, r["D_over_d"], viscous) + tag
                path = SCENES / "out" / n / "result.h5"
                if end >= TRAVEL[P]:  # every run got there: its own window is the common one
                    r["common"] = {"end": end, **{k: r[k] for k in KEYS}}
                elif path.exists():
                    est = estimates(path, P, end=end)
                    r["common"] = {"end": end, **{k: est[k] for k in KEYS}}
                elif r.get("common", {}).get("end") != end:
                    r.pop("common", None)
                    print(f"{n}: no result file here to refit over 0.5-{end} m; left out of the extrapolation")


def reached(r):
    """Whether a summarised run got to REACHED of its target travel (only those are compared)."""
    return r["travel"] >= REACHED * TRAVEL[r["P"]]


def observed_order(hs, b):
    """The order p of b(h) = b* + C h^p through three points (h coarse to fine, any ratios):
    the root of (h1^p - h2^p) / (h2^p - h3^p) = (b1 - b2) / (b2 - b3), by bisection over
    0.05 <= p <= 8; NaN where the differences change sign or do not shrink (no asymptotic
    range: no order can be claimed)."""
    (h1, h2, h3), (b1, b2, b3) = hs, b
    e1, e2 = b1 - b2, b2 - b3
    if not (e1 * e2 > 0 and abs(e2) < abs(e1)):
        return float("nan")
    target = e1 / e2

    def g(p):
        return (h1 ** p - h2 ** p) / (h2 ** p - h3 ** p) - target
    lo, hi = 0.05, 8.0
    if g(lo) * g(hi) > 0:
        return float("nan")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if g(lo) * g(mid) <= 0:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def extrapolate(hs, betas, errs):
    """(observed order, estimate, band) from the finest three resolutions (coarse to fine).

    With a measured order (:func:`observed_order`): the Richardson extrapolation, with a band
    that is the largest of the distance from the finest run to it, the finest run's standard
    error, and the distance to the extrapolation from the coarser pair. With three or more
    resolutions but no asymptotic range (the differences change sign or grow): no order is
    claimed (NaN); the estimate is the finest run and the band the spread of the three finest
    (with the finest's standard error), as nothing supports extrapolating. With two: no order
    can be observed either, so likewise the finest run, with the two's difference as its band
    (assuming an order would extrapolate a difference of unknown sign of convergence: at
    P = 1e6 Pa, 0.046 at D/d = 7 and 0.023 at 10 extrapolate to -0.03 with order 1)."""
    hs, betas, errs = (np.asarray(a, float) for a in (hs, betas, errs))
    ok = np.isfinite(betas)
    hs, betas, errs = hs[ok], betas[ok], errs[ok]
    if len(betas) < 2:
        return float("nan"), float("nan"), float("nan")
    err = float(errs[-1]) if math.isfinite(errs[-1]) else 0.0
    order = observed_order(hs[-3:], betas[-3:]) if len(betas) >= 3 else float("nan")
    if not math.isfinite(order):
        spread = float(np.max(betas[-3:]) - np.min(betas[-3:]))
        return order, float(betas[-1]), max(spread, err)
    p = order

    def richardson(i, j):
        r = hs[i] / hs[j]
        return betas[j] + (betas[j] - betas[i]) / (r ** p - 1.0)
    ext = richardson(-2, -1)
    band = max(abs(ext - betas[-1]), err, abs(ext - richardson(-3, -2)))
    return order, float(ext), float(band)


def report():
    summary = json.loads((OUT / "holdup_convergence.json").read_text())
    lines = ["# Holdup coefficient of the Sec. 4 slug against d (benchmarks/holdup_convergence.py)", "",
             "D = 0.01 m, L0 = 1 m, f = 0.02, gravity, hybrid model, compatible scheme. Travel: 3 m at "
             "P = 1e5 Pa, 6 m at 1e6 Pa (runs that stopped early say how far they got). beta +- its "
             "standard error; estimates over the travel from L0 / 2 to the target (the same window at every d), "
             "or as far as a shorter run got. Film thickness: the holdup film's volume over its length (from the "
             "liquid's rear end to D behind the tail's separation point), in d, at the window's last output, and the "
             "share of its particles within one row spacing (0.87 d) of the wall. A film thinner than one spacing "
             "is a sparse chain of particles on the wall: its volume, which beta measures, is then set by how many "
             "particles the tail drops, not by a resolved film (beta = 0.05 is a film 0.05 D thick: three rows "
             "need D/d >= 3 x 0.87 / 0.05 = 52). Stepping: the chunks' wall time summed over every sitting of a "
             "resumed run, on whichever machine ran it and with the pauses of a run stopped by hand (SIGSTOP) "
             "included.", "",
             "| run | P (Pa) | D/d | viscosity | status (t reached, s) | travel (m) | velocity fit | length slope | tail depth | film growth | film speed / front speed | film thickness (d) | film in the first row | stepping, all sittings (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for n, r in sorted(summary.items(), key=lambda kv: (kv[1]["P"], kv[1]["viscous"], kv[1]["D_over_d"])):
        cells = [f"{r[k][0]:.4f} +- {r[k][1]:.4f}" if math.isfinite(r.get(k, (math.nan,))[0]) else "-" for k in
                 ("velocity fit", "length slope", "tail depth", "film growth")]
        cells.append(f"{r['film speed']:.2f}" if math.isfinite(r.get("film speed", math.nan)) else "-")
        cells.append(f"{r['film thickness (d)']:.2f}" if math.isfinite(r.get("film thickness (d)", math.nan)) else "-")
        cells.append(f"{r['film first-row share']:.0%}" if math.isfinite(r.get("film first-row share", math.nan)) else "-")
        lines.append(f"| {n} | {r['P']:.0e} | {r['D_over_d']} | {'preset' if r['viscous'] else 'none'} | "
                     f"{r['status']} ({r['t_last']:.3f}) | {r['travel']:.2f} | " + " | ".join(cells) + f" | {r['wall_s']:.0f} |")
    used = sorted({r["earlier"] for r in summary.values()} - {""})
    for suffix in used:
        use = "compared in d as a series of its own below" if suffix in SERIES else "listed for comparison, not used below"
        lines += ["", f"Runs named `{suffix}` were made {EARLIER[suffix]}: {use}."]
    lines += ["", f"Convergence in d, from the runs that reached at least {REACHED:.0%} of their travel, each "
              "series refitted over one window for all its resolutions (from L0 / 2 to the shortest travel among "
              "them). The order is observed on the finest three resolutions. Where their differences change sign "
              "or grow, no order is claimed (nan): the estimate is the finest run and the band the spread of the "
              "three. With two resolutions no order can be observed either (nan): the finest run, with the two's difference as its band.", "",
              "| series | P (Pa) | viscosity | window (m of travel) | estimate | D/d: value, coarse to fine | order | "
              "estimate (extrapolated where an order is measured) | band | paper |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for tag, P in ((tag, P) for tag in SERIES for P in (1e5, 1e6)):
        for viscous in (False, True):
            rows = [r for r in series(summary, P, viscous, tag) if "common" in r]
            if len(rows) < 2:
                continue
            end = rows[0]["common"]["end"]
            for key in KEYS:
                hs = [D / r["D_over_d"] for r in rows]
                b = [r["common"][key][0] for r in rows]
                e = [r["common"][key][1] for r in rows]
                order, ext, band = extrapolate(hs, b, e)
                paper = PAPER.get(key, {}).get(P, float("nan"))
                lines.append(f"| {tag or 'current'} | {P:.0e} | {'preset' if viscous else 'none'} | 0.5-{end:.2f} | {key} | "
                             + ", ".join(f"{r['D_over_d']}: {v:.4f}" for r, v in zip(rows, b))
                             + f" | {order:.2f} | {ext:.4f} | {band:.4f} | "
                             + (f"{paper:.4f}" if math.isfinite(paper) else "-") + " |")
    if lines[-1].startswith("|---"):
        lines += ["", "(None yet: no P and viscosity has two resolutions that reached their travel.)"]
    (OUT / "holdup_convergence.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(1, 2, figsize=(10, 4))
        for i, P in enumerate((1e5, 1e6)):
            for viscous, mk in ((False, "o"), (True, "s")):
                for key, c in (("velocity fit", "C0"), ("length slope", "C1"), ("tail depth", "C2"),
                               ("film growth", "C3")):
                    rows = sorted((r for r in summary.values() if r["P"] == P and r["viscous"] == viscous
                                   and not r["earlier"]), key=lambda r: r["D_over_d"])
                    if not rows:
                        continue
                    full = [r for r in rows if reached(r)]
                    part = [r for r in rows if not reached(r)]
                    for grp, style in ((full, {"ls": "-" if not viscous else ":"}), (part, {"ls": "none", "mfc": "none"})):
                        if grp:
                            ax[i].errorbar([D / r["D_over_d"] * 1e3 for r in grp],
                                           [r.get(key, (math.nan,))[0] for r in grp],
                                           yerr=[r.get(key, (math.nan, math.nan))[1] for r in grp], marker=mk, color=c, **style,
                                           label=f"{key}{' (viscous)' if viscous else ''}{' (partial run)' if grp is part else ''}")
            for key, ls in (("velocity fit", "--"), ("length slope", ":"), ("tail depth", "-.")):
                if P in PAPER[key]:
                    ax[i].axhline(PAPER[key][P], color="k", ls=ls, lw=0.8, label=f"paper, {key}")
            ax[i].set_xlabel("d (mm)")
            ax[i].set_ylabel("beta")
            ax[i].set_title(f"P = {P:.0e} Pa")
        ax[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(OUT / "holdup_convergence.png", dpi=100)
    except ImportError:
        pass
    print(f"wrote {OUT / 'holdup_convergence.md'}")


if __name__ == "__main__":
    if "--write" in sys.argv:
        write()
    if "--summarise" in sys.argv:
        summarise()
    if "--report" in sys.argv:
        report()
