"""Run a scene: chunks of ``lax.scan`` steps, flags checked once per chunk.

:func:`simulate` builds the step once per scene structure (cached, so the same
scene with another P, f, rho, theta or dt reuses the compiled code), runs one
output interval per chunk and after each chunk looks at the status bits:

- neighbour/ghost/cell overflow: the chunk is discarded, capacities grow to
  what the failed build needed (plus headroom), and the chunk is redone from
  its start -- never a silent truncation;
- NaN, a wall crossing, a CFL violation or a CG failure: the run stops with a
  diagnosis (step, particle, quantity); the frozen last good state is stored
  as a final output and :class:`SimulationError` is raised (``throw=False``
  returns the result with ``status`` set instead).
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, fields
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from . import diagnostics as diag_mod
from . import io
from .driver import Driver, Progress, full_state, runner_for, shrink_capacities
from .errors import SceneError
from .scene import CAPACITY_FIELDS, Scene, Solver, load_scene
from .status import describe_fault


class SimulationError(RuntimeError):
    """A run stopped: NaN, wall crossing, CFL or CG failure. ``.result`` keeps the last good state."""

    def __init__(self, message, result):
        super().__init__(message)
        self.result = result


STEP_FIELDS = ("t", "dt", "cg_iters", "cg_residual", "cfl", "rebuilt", "shift_limited", "wall_collisions")


@dataclass
class Result:
    """Outputs of a run.

    snapshots: name -> (M, N, ...) particle arrays at output times (x in m, v in m/s, p in Pa,
        surface/upstream/active flags, parked: in the hybrid model's inner part), in scene order.
    diagnostics: name -> (M,) arrays; units in ``units``.
    steps: name -> (S,) per-step records (fixed dt): t, dt, cg_iters, cg_residual, cfl, rebuilt.
    monitors: with the 'monitors' effect: t, dt (sample end times and lengths, s), p (S, M)
        pressure of Eq. (14) at the monitor points, Pa, inner_u (S,) inner-slug velocity, m/s;
        see :meth:`monitor`.
    chunks: name -> per-chunk aggregates (both fixed and adaptive dt).
    status: 'completed', 'failed' or 'interrupted'; fault: diagnosis text.
    timing: setup_and_compile_s, first_chunk_s (compiles the chunk), run_s over run_steps
        steps of the other chunks, reallocation_s (discarded chunks and the first chunk
        after each reallocation, which compiles again), steps.
    """

    scene: Scene
    snapshots: dict
    diagnostics: dict
    steps: dict = field(default_factory=dict)
    chunks: dict = field(default_factory=dict)
    units: dict = field(default_factory=lambda: dict(diag_mod.UNITS))
    status: str = "completed"
    fault: str = ""
    timing: dict = field(default_factory=dict)
    reallocations: list = field(default_factory=list)
    last_state: object = None
    monitors: dict = field(default_factory=dict)

    def monitor(self, k: int = 0, window: float | None = None) -> dict:
        """Pressure history at monitor point k (Eqs. 14-15) and the estimate rho u_avg^2.

        Returns a dict of arrays: ``t`` (sample end times, s), ``p`` (Eq. 14, Pa),
        ``t_avg`` and ``p_avg`` (Eq. 15: the mean over the ``window`` s starting at each
        sample, default ``solver.monitor_window``; samples closer than a window to the
        end are left out), ``rho_u2`` (rho u_avg^2 of the inner slug, Pa) and ``point``.
        With a fixed dt there is one sample per step; with adaptive dt one per output
        interval (the chunk's time mean).
        """
        if not self.monitors or "p" not in self.monitors or len(self.monitors["t"]) == 0:
            raise ValueError("this result has no monitor samples: declare the 'monitors' effect and "
                             "give Scene.monitors")
        p_all = np.asarray(self.monitors["p"])
        if not (0 <= k < p_all.shape[1]):
            raise ValueError(f"monitor index k = {k} out of range: the scene has {p_all.shape[1]} monitor point(s)")
        window = self.scene.solver.monitor_window if window is None else float(window)
        t, dt = np.asarray(self.monitors["t"]), np.asarray(self.monitors["dt"])
        t_avg, p_avg = diag_mod.moving_average(t, dt, p_all[:, k], window)
        u = np.asarray(self.monitors["inner_u"])
        return {"t": t, "p": p_all[:, k], "t_avg": t_avg, "p_avg": p_avg,
                "rho_u2": self.scene.rho * u * np.abs(u), "point": tuple(self.scene.monitors[k])}

    @property
    def times(self):
        return self.diagnostics["time"]

    def __getitem__(self, name):
        return self.diagnostics[name]

    def save(self, path):
        """Write the result to an HDF5 file and ``<stem>.xdmf`` beside it (see :mod:`jslug.io`)."""
        io.write_result(path, self)
        return path


def load(path) -> Result:
    """Read a result written by :meth:`Result.save` or streamed by ``simulate(out=...)``."""
    from .scene import Scene
    import tomllib
    raw = io.read_result(path)
    a = raw["attrs"]
    scene = Scene.from_dict(tomllib.loads(a["scene_toml"]))
    return Result(scene=scene, snapshots=raw["snapshots"], diagnostics=raw["diagnostics"],
                  steps=raw["steps"], chunks=raw["chunks"], units=json.loads(a.get("units", "{}")),
                  status=a.get("status", "unknown"), fault=a.get("fault", ""),
                  timing=json.loads(a["timing"]) if "timing" in a else {},
                  reallocations=json.loads(a["reallocations"]) if "reallocations" in a else [],
                  monitors=raw.get("monitors", {}))


def resume(path, *, t_end: float | None = None, solver=None, progress: bool = False,
           throw: bool = True) -> Result:
    """Continue a stopped or interrupted run from the last output in its HDF5 file.

    The file must come from ``simulate(scene, out=path)`` (it holds the scene, the particle
    snapshots and the diagnostics). The run restarts from its last output, the last good
    state of a failed run, with the capacities of its last reallocation, and appends its
    outputs to the same file. Returns the :class:`Result` of the whole run (earlier and new
    outputs). The neighbour list is rebuilt and the correction passes' warm starts begin
    from the stored pressure, so the continuation matches an uninterrupted run to the CG
    tolerance, not bit for bit. A failed run resumed unchanged fails again where it failed;
    ``t_end`` (s) may extend a completed one.

    Args:
        path: the run's HDF5 file.
        t_end: a new end time, s (default: the scene's; a later one extends the run).
        solver: solver settings changed from here on: a preset name ('fast', 'balanced',
            'accurate'), a dict of :class:`Solver` fields (the others kept) or a
            :class:`Solver`. For example ``solver={"max_cg_iter": 4000}`` continues a run
            that failed because a pressure solve hit its iteration cap. The file's scene
            becomes the changed one (a later resume keeps the change), and the change is
            recorded in the file's ``resumed_with`` attribute: the time it took effect and
            each changed field as ``[old, new]``. A capacity set here (``max_neighbors``,
            ...) replaces the one grown by the run's reallocations.
    """
    import tomllib
    raw = io.read_result(path)
    a = raw["attrs"]
    scene = Scene.from_dict(tomllib.loads(a["scene_toml"]))
    snaps, diags = raw["snapshots"], raw["diagnostics"]
    n = _restart_output(path, snaps, diags)
    last = {k: np.asarray(v[n - 1]) for k, v in snaps.items()}
    t_last = float(diags["time"][n - 1])
    t_end = scene.t_end if t_end is None else float(t_end)
    if not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be a positive time in s, got {t_end}")
    scene, changed = _continuing_scene(scene, t_end, solver)
    if t_last >= t_end * (1 - 1e-12):
        if changed:
            raise ValueError(f"{path}: the run is complete to t = {t_last:.6g} s, so the changed solver settings "
                             f"({', '.join(changed)}) would not be used: give a later t_end to continue with them")
        return load(path)
    # outputs beyond the last complete one (an interrupted write) are dropped from the file
    io.truncate(path, n)
    reallocs = json.loads(a["reallocations"]) if "reallocations" in a else []
    grow = _resumed_capacities(reallocs, changed, t_last)
    if "sigma_ref" in a:
        sigma_ref = float(a["sigma_ref"])
    else:  # an interrupted run (killed before its last attributes): the scene's initial state
        cfg0, prm0, x0, v0, act0 = scene.build(grow=grow, validate=False)
        sigma_ref = diag_mod.reference_kernel_sum(cfg0, runner_for(cfg0).init(x0, v0, act0, prm0))
    step_count = int(round(float(diags["steps"][n - 1]))) if "steps" in diags else 0
    rebuilds = int(round(float(diags["rebuilds"][n - 1]))) if "rebuilds" in diags else 0

    def make_state(runner, cfg, prm):
        dtype = jnp.float64 if scene.solver.dtype == "float64" else jnp.float32
        x = jnp.asarray(last["x"], dtype)
        v = jnp.asarray(last["v"], dtype)
        p = jnp.asarray(last["p"], dtype)
        x_sep = (jnp.asarray(diags["x_t"][n - 1], dtype), jnp.asarray(diags["x_f"][n - 1], dtype))
        st = runner.model.restart(runner.init, x, v, p, jnp.asarray(last["active"]), jnp.asarray(last["parked"]),
                                  prm, x_sep)
        return st._replace(t=jnp.asarray(t_last, dtype), step=jnp.int32(step_count),
                           rebuilds=jnp.int32(rebuilds))

    out_k = int(math.floor(t_last / scene.output_interval * (1 + 1e-9) + 1e-9)) + 1
    return simulate(scene, t_end=t_end, progress=progress, throw=throw,
                    _resume={"path": str(path), "grow": grow, "sigma_ref": sigma_ref, "make_state": make_state,
                             "next_output": out_k, "reallocations": reallocs,
                             "record": {"time": t_last, "t_end": t_end, "solver_changes": changed}})


def _restart_output(path, snaps, diags) -> int:
    """How many of a result file's outputs a resume keeps: the last one with a snapshot, and of
    two at one time (an older jslug stored a failed run's last good state twice) the first."""
    if not snaps or len(snaps.get("x", [])) == 0:
        raise ValueError(f"{path}: the file holds no particle snapshots (run with snapshots=True to be able to resume)")
    n = min(len(snaps["x"]), len(diags["time"]))
    while n >= 2 and float(diags["time"][n - 1]) <= float(diags["time"][n - 2]):
        n -= 1
    return n


def _continuing_scene(scene, t_end, solver):
    """(the scene a resume continues with: ``t_end`` extended, ``solver`` set over its own;
    the solver fields it changes, {name: [old, new]})."""
    before = scene
    if t_end > scene.t_end:
        scene = scene.replace(t_end=t_end)
    if solver is not None:
        try:
            scene = scene.replace(solver=solver)
        except SceneError as e:
            raise SceneError(f"resume(solver=...): {e}") from None
        scene.validate()
    changed = {f.name: [getattr(before.solver, f.name), getattr(scene.solver, f.name)]
               for f in fields(Solver) if getattr(before.solver, f.name) != getattr(scene.solver, f.name)}
    return scene, changed


def _resumed_capacities(reallocs: list, changed: dict, t_last: float):
    """The capacities a resume starts from: the last reallocation's, with those the resume sets
    (a changed capacity field) in their place. A changed capacity is appended to ``reallocs``
    as a record of its own, so a later resume starts from it too (0, 'auto', drops the grown
    value: the scene's rule sizes it again)."""
    grow = None
    for r in reallocs:
        grow = {k: v for k, v in r.items() if k not in ("time", "shrink", "resumed")}
    caps = {k: new for k, (_, new) in changed.items() if k in CAPACITY_FIELDS}
    if not caps:
        return grow
    grow = {k: v for k, v in (grow or {}).items() if k not in caps}
    grow.update({k: v for k, v in caps.items() if v})
    reallocs.append({"time": t_last, "resumed": True, **grow})
    return grow


class Recorder:
    """Collects a run's outputs (and streams them to its HDF5 writer): snapshots and diagnostics
    at output times, per-step records (fixed dt), monitor samples and per-chunk aggregates."""

    CHUNK_FIELDS = ("time", "steps", "cg_iters_mean", "cg_iters_max", "cg_residual_max", "cfl_max", "dt_min",
                    "wall_collisions_max", "wall_s")

    def __init__(self, writer, snapshots: bool):
        self.writer, self.keep_snapshots = writer, snapshots
        self.snaps = {k: [] for k in io.SNAPSHOT_FIELDS}
        self.diags: dict = {}
        self.steps = {k: [] for k in STEP_FIELDS}
        self.mons: dict = {}
        self.chunks: dict = {k: [] for k in self.CHUNK_FIELDS}

    def output(self, cfg, diag_fn, state, prm, extra):
        """Diagnostics (and a snapshot) of ``state`` at an output time."""
        d = {k: float(v) for k, v in diag_fn(state, prm).items()}
        d.update(extra)
        for k, v in d.items():
            self.diags.setdefault(k, []).append(v)
        snap = full_state(cfg, state) if self.keep_snapshots else None
        if snap is not None:
            for k, v in snap.items():
                self.snaps[k].append(v)
        if self.writer:
            self.writer.output(snap, d, diag_mod.UNITS)

    def chunk(self, rec: "ChunkRecord", wall):
        """A completed chunk's per-step records, monitor samples and aggregates."""
        if rec.per_step is not None:
            for k in STEP_FIELDS:
                self.steps[k].append(rec.per_step[k])
            if self.writer:
                self.writer.steps(rec.per_step)
        if rec.monitors is not None:
            for k, v in rec.monitors.items():
                self.mons.setdefault(k, []).append(v)
            if self.writer:
                self.writer.monitors(rec.monitors)
        agg = {"time": rec.time, **rec.totals, "wall_s": wall}
        for k, v in agg.items():
            self.chunks[k].append(v)
        if self.writer:
            self.writer.chunk(agg)

    def result(self, scene, status, fault, timing, reallocations, state) -> Result:
        return Result(scene=scene,
                      snapshots={k: np.stack(v) for k, v in self.snaps.items() if v} if self.keep_snapshots else {},
                      diagnostics={k: np.asarray(v, np.int64 if k in diag_mod.COUNTS else None)
                                   for k, v in self.diags.items()},
                      steps={k: np.concatenate(v) if v else np.zeros(0) for k, v in self.steps.items()},
                      chunks={k: np.asarray(v) for k, v in self.chunks.items()},
                      status=status, fault=fault, timing=timing, reallocations=reallocations,
                      last_state=state, monitors={k: np.concatenate(v) for k, v in self.mons.items()})


class ChunkRecord(NamedTuple):
    """Host-side records of one completed chunk."""

    time: float
    steps: int
    per_step: dict | None      # STEP_FIELDS -> (S,) at fixed dt (None when adaptive)
    monitors: dict | None      # t, dt, p, inner_u with the 'monitors' effect
    totals: dict               # the chunk's aggregates (Recorder.CHUNK_FIELDS)


def chunk_record(cfg, before, after, out) -> ChunkRecord:
    """The records of a chunk from ``before`` to ``after`` with the raw output ``out`` of its
    controller (stacked StepInfo at fixed dt, Totals when adaptive)."""
    has_mon = cfg.has("monitors")
    if cfg.time.adaptive_dt:
        n, span = int(out.steps), float(after.t) - float(before.t)
        mon = None
        if has_mon and n:
            u_w = float(out.inner_u_time)
            mon = {"t": np.asarray([float(after.t)]), "dt": np.asarray([span]),
                   "p": np.asarray(out.monitor_p_integral)[None] / span,
                   "inner_u": np.asarray([float(out.inner_u_integral) / u_w if u_w > 0 else np.nan])}
        totals = {"steps": n, "cg_iters_mean": float(out.cg_iters_sum) / max(n, 1),
                  "cg_iters_max": int(out.cg_iters_max), "cg_residual_max": float(out.cg_residual_max),
                  "cfl_max": float(out.cfl_max), "dt_min": float(out.dt_min),
                  "wall_collisions_max": int(out.wall_collisions_max)}
        return ChunkRecord(float(after.t), n, None, mon, totals)
    per_step = {k: np.asarray(getattr(out, k)) for k in STEP_FIELDS}
    # frozen steps (after a fault) do not advance t: keep only the steps taken
    ok = np.nonzero(np.diff(np.concatenate([[float(before.t)], per_step["t"]])) > 0)[0]
    per_step = {k: v[ok] for k, v in per_step.items()}
    n = len(ok)
    mon = None
    if has_mon:
        mon = {"t": per_step["t"], "dt": per_step["dt"], "p": np.asarray(out.monitor_p)[ok],
               "inner_u": np.asarray(out.inner_u)[ok]}
    it = per_step["cg_iters"]
    totals = {"steps": n, "cg_iters_mean": float(it.mean()) if n else 0.0, "cg_iters_max": int(it.max()) if n else 0,
              "cg_residual_max": float(per_step["cg_residual"].max()) if n else 0.0,
              "cfl_max": float(per_step["cfl"].max()) if n else 0.0,
              "dt_min": float(per_step["dt"].min()) if n else 0.0,
              "wall_collisions_max": int(per_step["wall_collisions"].max()) if n else 0}
    return ChunkRecord(float(after.t), n, per_step, mon, totals)


def _steps_of(cfg):
    """Counts a chunk's steps taken (frozen steps after a fault do not advance t)."""
    if cfg.time.adaptive_dt:
        return lambda before, out: int(out.steps)
    return lambda before, out: int(np.count_nonzero(np.diff(np.concatenate([[float(before.t)], np.asarray(out.t)])) > 0))


def simulate(scene: Scene | str, *, t_end: float | None = None, out=None, progress: bool = False,
             throw: bool = True, snapshots: bool = True, _resume: dict | None = None) -> Result:
    """Run a scene and return its :class:`Result`.

    Args:
        scene: a :class:`Scene` or the path of a TOML scene file.
        t_end: end time, s (default: the scene's).
        out: optional HDF5 path; outputs are streamed there as they are made, and
            ``<stem>.xdmf`` beside it (rewritten after each output) opens them in ParaView.
        progress: print a progress bar (simulated time, steps/s, CG iterations).
        throw: raise :class:`SimulationError` when the run stops; otherwise return
            the result with ``status = 'failed'``.
        snapshots: store particle arrays at output times.
    """
    scene = load_scene(scene) if isinstance(scene, str) else scene
    scene.validate()
    t_end = scene.t_end if t_end is None else float(t_end)
    if not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be a positive time in s, got {t_end}")
    if out is not None and not _resume:
        # the result's folder is made before anything is compiled, so a bad path fails at once
        from pathlib import Path
        try:
            Path(out).parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ValueError(f"out = {str(out)!r}: cannot create its folder ({e}); give a writable path") from None
    t_start = time.perf_counter()
    r = _resume or {}
    drv = Driver(scene, start=r.get("make_state"), grow=r.get("grow"), reallocations=r.get("reallocations", ()))
    # the volume diagnostic's reference always comes from the scene's initial state
    sigma_ref = r["sigma_ref"] if r else diag_mod.reference_kernel_sum(drv.cfg, drv.state)
    from . import __version__
    writer = (io.ResultWriter.append(r["path"], scene.to_toml(), r.get("record")) if r else
              io.ResultWriter(out, scene.to_toml(), diag_mod.UNITS, __version__) if out else None)
    rec = Recorder(writer, snapshots)
    if not r:
        rec.output(drv.cfg, drv.runner.diagnostics(sigma_ref), drv.state, drv.prm,
                   {"cg_iters": 0.0, "cg_residual": 0.0, "cg_iters_max": 0.0, "cfl_max": 0.0, "rebuilds": 0.0,
                    "steps": 0.0})
    compile_s = time.perf_counter() - t_start
    status, fault_text = _run_outputs(scene, drv, rec, sigma_ref, t_end, r.get("next_output", 1), progress)
    timing = {"setup_and_compile_s": compile_s, **drv.timing, "steps": int(drv.state.step)}
    timing["first_chunk_s"] = timing["first_chunk_s"] or 0.0
    result = rec.result(scene, status, fault_text, timing, drv.reallocations, drv.state)
    if writer:
        writer.finish(status, fault_text, {"timing": json.dumps(timing), "sigma_ref": float(sigma_ref),
                                           "reallocations": json.dumps(drv.reallocations)})
        writer.close()
    if r:  # the whole run: the file's earlier outputs and this continuation's
        result = load(r["path"])
        result.timing, result.last_state = timing, drv.state
    if status == "failed" and throw:
        raise SimulationError(f"simulation of {scene.name!r} stopped at t = {float(drv.state.t):.6g} s: "
                              f"{fault_text}. The last good state is kept in the result "
                              f"(SimulationError.result{', and in ' + str(out) if out else ''}).", result)
    return result


def _run_outputs(scene, drv: Driver, rec: Recorder, sigma_ref, t_end, k, progress):
    """Chunks from output ``k`` to ``t_end``; returns (status, fault text)."""
    bar = Progress(t_end, progress)
    n_out = int(math.ceil(t_end / scene.output_interval - 1e-9))
    try:
        while k <= n_out:
            run_s = drv.timing["run_s"]
            before, new, raw, wall = drv.advance(min(k * scene.output_interval, t_end), _steps_of(drv.cfg))
            cr = chunk_record(drv.cfg, before, new, raw)
            rec.chunk(cr, wall)
            tot = cr.totals
            failed_at_once = bool(int(new.status)) and float(new.t) == float(before.t)
            if not failed_at_once:  # else the last good state is the previous output's: not stored twice
                rec.output(drv.cfg, drv.runner.diagnostics(sigma_ref), new, drv.prm,
                           {"cg_iters": tot["cg_iters_mean"], "cg_iters_max": float(tot["cg_iters_max"]),
                            "cg_residual": tot["cg_residual_max"], "cfl_max": tot["cfl_max"],
                            "rebuilds": float(new.rebuilds), "steps": float(new.step)})
            # a chunk that compiled is one the driver left out of run_s: the bar's rates too
            bar.update(float(new.t), int(new.step), cg=tot["cg_iters_mean"], compiled=drv.timing["run_s"] == run_s)
            if int(new.status):
                return "failed", describe_fault(new.fault, scene, cfl=getattr(raw, "cfl", None))  # with the fix
            k += 1
            shrink = shrink_capacities(drv.cfg, drv.state) if k <= n_out else None
            if shrink is not None:
                drv.reallocate(shrink, shrink=True)
    except KeyboardInterrupt:
        return "interrupted", f"interrupted by the user at t = {float(drv.state.t):.6g} s"
    finally:
        bar.close()
    return "completed", ""
