"""Batch parameter sweeps: one scene over arrays of physical scalars, vmapped, compiled once.

:func:`sweep` runs the members of a sweep side by side as one batched program: the
step is built once for the scene's structure, ``jax.vmap`` adds a batch axis to the
state and to the traced parameters (P, f, theta, rho, nu), and every chunk of steps
runs the whole batch. The initial slug length L0 can be swept too (a scene with one
block): every member gets the longest member's particle slots, its own slots beyond
its particles left inactive, so the shapes stay those of one step. Capacities are shared: they are sized for the scene and grow
for the batch when any member overflows (that chunk is redone for every member).
A member that fails (NaN, wall crossing, CFL, CG) freezes at its last good state,
is marked failed with its diagnosis, and the others run on.

Members run in batches of ``batch_size`` (all at once by default). With several
local devices (GPUs, or ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` on a
CPU) the batch axis is sharded over them with ``jax.sharding`` (a batch is padded
to a multiple of the device count); the compiled program is the same.

The hybrid model (Appendix A) runs in sweeps too: its fixed-size buffers are part of
the batched state, so each member engages, parks and releases on its own inside the
one compiled step. On a reallocation each member's active and parked buffers are
merged and repacked on the host (as :func:`jslug.simulate` does), then stacked again.
Unlike a single run, a sweep does not shrink the active buffer once the model has
engaged (the members would each want their own size): a hybrid sweep keeps the
scene's active capacity throughout.

Beyond one machine, ``executor=`` farms the batches out: any object with the
``concurrent.futures`` ``submit`` method will do, such as a Dask distributed ``Client``
(``pip install "jslug[distributed]"``) or a ``ProcessPoolExecutor`` with the "spawn" start
method (JAX does not survive a fork). Each task is one batch: the worker runs it as a
sweep of its own, compiled for and sharded over the worker's devices, and the parent
merges the parts in member order into one :class:`SweepResult`. Members are checked in
the parent first, so a bad member fails before any work is sent. A member that fails
on a worker is marked failed with its diagnosis, as in a local sweep; a task that raises
(a worker that dies, a lost connection) marks its members failed with the error, and
the other tasks' members finish. Every task gets the particle slots of the sweep's longest
member (an L0 sweep), as a local batch does; each sizes its neighbour and ghost capacities
on its own, where a local sweep carries grown capacities from one batch to the next.

Not in sweeps: particle snapshots (only diagnostics and summaries are kept).
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace

import jax
import jax.numpy as jnp
import numpy as np

from . import diagnostics as diag_mod
from . import io
from .scene import Scene, SceneError
from .step.types import with_values
from .driver import BatchDriver, Progress
from .status import describe_fault

SWEEP_AXES = ("P", "f", "theta", "rho", "nu", "L0")
SCALAR_AXES = ("P", "f", "theta", "rho", "nu")


@dataclass
class SweepResult:
    """Outcomes of a sweep.

    axes: name -> (B,) the swept values.  diagnostics: name -> (M, B) at the output times
    (``diagnostics['time']`` is (M, B) too; frozen members repeat their last state).
    status: (B,) 'completed' or 'failed'; faults: (B,) diagnosis text ('' if none).
    summary: name -> (B,) per-member figures (see :func:`sweep`).  timing: wall times, s.
    """

    scene: Scene
    axes: dict
    diagnostics: dict
    status: list
    faults: list
    summary: dict
    units: dict = field(default_factory=lambda: dict(diag_mod.UNITS))
    timing: dict = field(default_factory=dict)
    reallocations: list = field(default_factory=list)
    monitors: dict = field(default_factory=dict)

    def table(self) -> str:
        """The per-member summary as a markdown table."""
        keys = list(self.summary)
        lines = ["| member | " + " | ".join(keys) + " | status |", "|---" * (len(keys) + 2) + "|"]
        for b in range(len(self.status)):
            vals = [_fmt(self.summary[k][b]) for k in keys]
            lines.append(f"| {b} | " + " | ".join(vals) + f" | {self.status[b]}"
                         + (f": {self.faults[b]}" if self.faults[b] else "") + " |")
        return "\n".join(lines)

    def save(self, path):
        """One HDF5 file (layout: :func:`jslug.io.write_sweep`)."""
        return io.write_sweep(path, self)


def load_sweep(path) -> SweepResult:
    """Read a file written by :meth:`SweepResult.save`."""
    import tomllib
    raw = io.read_sweep(path)
    a = raw["attrs"]
    return SweepResult(scene=Scene.from_dict(tomllib.loads(a["scene_toml"])), axes=raw["axes"],
                       diagnostics=raw["diagnostics"], status=raw["status"], faults=raw["faults"],
                       summary=raw["summary"], units=json.loads(a["units"]), timing=json.loads(a["timing"]),
                       reallocations=json.loads(a["reallocations"]), monitors=raw["monitors"])


def _fmt(v):
    v = float(v)
    return "nan" if not math.isfinite(v) else f"{v:.5g}"


def _axes(scene, axes):
    if not axes:
        raise ValueError(f"give at least one axis to sweep, from {SWEEP_AXES} (e.g. P=[1e5, 2e5])")
    out = {}
    for k, val in axes.items():
        if k not in SWEEP_AXES:
            raise ValueError(f"cannot sweep {k!r}: the axes that keep the step's shapes are {SWEEP_AXES}")
        a = np.atleast_1d(np.asarray(val, float))
        if a.ndim != 1 or len(a) == 0 or not np.all(np.isfinite(a)):
            raise ValueError(f"axis {k} must be a non-empty 1D array of finite values, got {val!r}")
        out[k] = a
    lengths = {k: len(a) for k, a in out.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"swept axes must have equal lengths (members are zipped), got {lengths}; "
                         "use numpy.meshgrid(...).ravel() for a grid")
    return out


def _base(scene, ax):
    """The scene whose particle slots and capacities every member gets: the longest member
    with an L0 axis, else the scene itself."""
    return _member(scene, ax, int(np.argmax(ax["L0"]))) if "L0" in ax else scene


def _member(scene, ax, b):
    """Member b of a sweep as a scene of its own."""
    kw = {k: float(a[b]) for k, a in ax.items() if k in SCALAR_AXES}
    if "L0" in ax:
        kw["blocks"] = [replace(scene.blocks[0], length=float(ax["L0"][b]))]
    return scene.replace(**kw)


def sweep(scene: Scene, *, t_end: float | None = None, batch_size: int | None = None, travel: float | None = None,
          validate_members: bool = True, progress: bool = False, out=None, fit_beta: bool = False,
          executor=None, **axes) -> SweepResult:
    """Run ``scene`` for every member of the swept axes, batched with ``vmap``.

    Args:
        scene: the base scene (fixed or adaptive dt, with or without the hybrid model).
        axes: arrays of equal length B for any of ``SWEEP_AXES`` (P in Pa, f, theta in rad,
            rho in kg/m^3, nu in m^2/s, L0 in m: the length of the scene's one block);
            axes not given keep the scene's value (a scene's ``nu = "auto"`` follows each
            member's P and rho, as in the member's own scene).
        t_end: end time, s (default the scene's).
        batch_size: members per batch (default all B; with an executor, B split evenly over its
            workers where it says how many it has, else all B); each batch reuses the compiled
            chunk.
        travel: front travel (m) at which the summary reports the front velocity
            (default: the velocity at the last output).
        validate_members: check every member as a scene of its own first (errors name the member).
        progress: one progress bar over the whole sweep.  out: HDF5 path for :meth:`SweepResult.save`.
        fit_beta: also fit the holdup coefficient beta of the corrected (B2) to every completed
            member's front history (:func:`jslug.holdup.fit_beta`, all outputs after the first);
            needs a scene with one block and a diameter D.
        executor: None runs the batches here, one after another. Otherwise an object with
            ``submit(fn, *args)`` returning a future with ``result()`` (``concurrent.futures``
            executors, a Dask distributed ``Client``): each batch is one task, run on a
            worker as a sweep of its own, and the parts are merged here (see the module
            docstring). ``timing`` then holds the parts' summed times and ``tasks``.
    Returns:
        :class:`SweepResult`; ``summary`` holds the axes, ``final_time``, ``front_travel``,
        ``front_velocity`` (at ``travel`` or at the end), ``inner_length`` at the end,
        ``volume_change`` (relative), ``steps`` and, with monitors, ``peak_monitor_p``
        (largest Eq. (15) average at the first monitor point, Pa), with ``fit_beta`` also
        ``beta`` and ``beta_stderr`` (NaN for failed members).
    """
    if executor is not None and not callable(getattr(executor, "submit", None)):
        raise TypeError(f"executor must have a concurrent.futures-style submit(fn, *args) method "
                        f"(a concurrent.futures executor, a dask.distributed Client), got {type(executor).__name__}")
    scene.validate()
    ax = _axes(scene, axes)
    B = len(next(iter(ax.values())))
    _check_members(scene, ax, fit_beta, validate_members)
    t_end = scene.t_end if t_end is None else float(t_end)
    if not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be a positive time in s, got {t_end}")
    bs = B if batch_size is None else int(batch_size)
    if bs < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    if executor is not None:
        if batch_size is None:
            bs = int(math.ceil(B / _worker_count(executor, B)))
        diags, monitors, status, faults, timing, reallocs = _farm_out(executor, scene, ax, t_end, bs, progress)
    else:
        diags, monitors, status, faults, timing, reallocs = _run_local(scene, ax, t_end, bs, progress)
    summary = _summary(scene, ax, diags, travel, monitors)
    if fit_beta:
        summary.update(_fit_beta(scene, ax, diags, status))
    res = SweepResult(scene=scene, axes=ax, diagnostics=diags, status=status, faults=faults, summary=summary,
                      timing=timing, reallocations=reallocs, monitors=monitors)
    if out is not None:
        res.save(out)
    return res


def _run_local(scene, ax, t_end, bs, progress, base=None):
    """The batches of bs members one after another, here. base: the scene whose particle
    slots and capacities every member gets (default: the longest member with an L0 axis,
    else the scene; a farmed-out task is given the whole sweep's, so its shapes are the
    local sweep's)."""
    B = len(next(iter(ax.values())))
    run = _SweepRun(scene, ax, t_end, progress, base)
    bs_dev = int(math.ceil(bs / run.n_dev)) * run.n_dev
    try:
        parts = [run.batch(list(range(m0, min(m0 + bs, B))), bs_dev) for m0 in range(0, B, bs)]
    finally:
        run.bar.close()  # the last status line, also when a batch raises
    diags = {name: np.concatenate([d[name] for d, _ in parts], axis=1) for name in parts[0][0]}
    mons = [m for _, m in parts if m is not None]
    monitors = {"t": np.concatenate([m[0] for m in mons]), "p": np.concatenate([m[1] for m in mons])} if mons else {}
    run.timing["total_s"] = time.perf_counter() - run.t0
    return diags, monitors, run.status, run.faults, run.timing, run.reallocs


def _worker_count(executor, B):
    """How many tasks the executor runs at once, where it says (concurrent.futures executors,
    a Dask Client), at most B; 1 (one task for all members) where it does not."""
    n = getattr(executor, "_max_workers", None)  # ThreadPoolExecutor, ProcessPoolExecutor
    if n is None and callable(getattr(executor, "nthreads", None)):  # dask.distributed.Client
        try:
            n = len(executor.nthreads())
        except Exception:  # a client that cannot reach its scheduler says so at submit
            n = None
    return max(1, min(int(n), B)) if n else 1


def _sweep_part(scene, ax_part, t_end, base):
    """One task of a farmed-out sweep, run on a worker: the part's members (checked by the
    parent) in one local batch, as plain arrays and lists."""
    B = len(next(iter(ax_part.values())))
    keys = ("diagnostics", "monitors", "status", "faults", "timing", "reallocations")
    return dict(zip(keys, _run_local(scene, ax_part, t_end, B, False, base)))


def _farm_out(executor, scene, ax, t_end, bs, progress):
    """Submit one task per batch of bs members and merge the parts in member order."""
    B = len(next(iter(ax.values())))
    t0 = time.perf_counter()
    starts = list(range(0, B, bs))
    base = _base(scene, ax)  # every task gets the local sweep's slots and capacities
    futures = [executor.submit(_sweep_part, scene, {k: a[m0:m0 + bs] for k, a in ax.items()}, t_end, base)
               for m0 in starts]
    n_out = int(math.ceil(t_end / scene.output_interval - 1e-9))
    bar = Progress(B * n_out, progress, head="{done:.0f}/{total:.0f} member-outputs", rate_unit="member-steps/s")
    parts, errors, done, steps = [], {}, 0, 0
    try:
        for m0, fut in zip(starts, futures):
            n = min(bs, B - m0)
            try:
                part = fut.result()
            except Exception as e:  # the task's members fail; the other tasks' members finish
                part, errors[m0] = None, f"the worker's task raised {type(e).__name__}: {e}"
            parts.append(part)
            done += n * n_out
            if part is not None:
                steps += int(np.sum(part["diagnostics"]["steps"][-1]))
            bar.update(done, steps, compiled=True)
    finally:
        bar.close()
    ok = [p for p in parts if p is not None]
    if not ok:
        raise RuntimeError("every task of the sweep failed; the first: " + next(iter(errors.values())))
    names, M = list(ok[0]["diagnostics"]), ok[0]["diagnostics"]["time"].shape[0]
    diags = {k: [] for k in names}
    status, faults, reallocs, mt, mp = [], [], [], [], []
    timing = {"compile_and_first_chunk_s": 0.0, "run_s": 0.0, "batches": 0, "tasks": len(starts)}
    for m0, part in zip(starts, parts):
        n = min(bs, B - m0)
        if part is None:
            for k in names:
                diags[k].append(np.full((M, n), np.nan))
            status += ["failed"] * n
            faults += [errors[m0]] * n
            if ok[0]["monitors"]:
                mt.append(np.full((n,) + ok[0]["monitors"]["t"].shape[1:], np.nan))
                mp.append(np.full((n,) + ok[0]["monitors"]["p"].shape[1:], np.nan))
            continue
        for k in names:
            diags[k].append(part["diagnostics"][k])
        status += part["status"]
        faults += part["faults"]
        reallocs += [{**r, "batch_start": m0 + r.get("batch_start", 0)} for r in part["reallocations"]]
        if part["monitors"]:
            mt.append(part["monitors"]["t"])
            mp.append(part["monitors"]["p"])
        for k in ("compile_and_first_chunk_s", "run_s", "batches"):
            timing[k] += part["timing"][k]
    diags = {k: np.concatenate(v, axis=1) for k, v in diags.items()}
    monitors = {"t": np.concatenate(mt), "p": np.concatenate(mp)} if mt else {}
    timing["total_s"] = time.perf_counter() - t0
    return diags, monitors, status, faults, timing, reallocs


def _check_members(scene, ax, fit_beta, validate_members):
    """The sweep's own checks, then every member as a scene of its own (errors name the member)."""
    B = len(next(iter(ax.values())))
    one_block = len(scene.blocks) == 1 and scene.positions is None
    if "L0" in ax:
        if not one_block:
            raise SceneError(f"sweeping L0 needs a scene with exactly one block and no explicit positions; "
                             f"{scene.name!r} has {len(scene.blocks)} blocks"
                             f"{' and explicit positions' if scene.positions is not None else ''}")
        if np.any(ax["L0"] <= 0):
            raise SceneError(f"L0 (initial slug length, m) must be positive, got {ax['L0'].tolist()}")
    if fit_beta and not (one_block and scene.D is not None):
        raise SceneError("fit_beta needs a slug scene with one block and a conduit diameter D "
                         "(the 1D model's L0 and D)")
    if validate_members:
        for b in range(B):
            try:
                _member(scene, ax, b).validate()
            except SceneError as e:
                raise SceneError(f"sweep member {b} ({', '.join(f'{k} = {a[b]:g}' for k, a in ax.items())}): {e}") from None


class _SweepRun:
    """What the batches of one sweep share: capacities (grown by earlier batches), the volume
    reference, member status, reallocations, timing and the progress bar."""

    def __init__(self, scene, ax, t_end, progress, base=None):
        self.scene, self.ax, self.t_end = scene, ax, t_end
        self.devices = jax.local_devices()
        self.n_dev = len(self.devices)
        self.t0 = time.perf_counter()
        B = len(next(iter(ax.values())))
        # slots, neighbour and wall capacities for the longest member (all members with an L0 axis)
        self.base = _base(scene, ax) if base is None else base
        _, _, self.x0, self.v0, self.act = self.base.build(validate=False)
        self.n_out = int(math.ceil(t_end / scene.output_interval - 1e-9))
        self.done, self.total, self.steps = 0, B * self.n_out, 0  # steps: of the members of finished batches
        self.bar = Progress(self.total, progress, head="{done:.0f}/{total:.0f} member-outputs",
                            rate_unit="member-steps/s")
        self.status, self.faults = ["completed"] * B, [""] * B
        self.reallocs, self.grown, self.sigma_ref = [], None, None
        self.timing = {"compile_and_first_chunk_s": 0.0, "run_s": 0.0, "batches": 0, "devices": self.n_dev}

    def _driver(self, pad, start_m):
        scene, ax = self.scene, self.ax
        sharding = None
        if self.n_dev > 1:
            from jax.sharding import Mesh, NamedSharding, PartitionSpec
            sharding = NamedSharding(Mesh(np.array(self.devices), ("batch",)), PartitionSpec("batch"))
        if "L0" in ax:  # each member its own particles, in the longest member's slots (as build pads)
            per = [_member(scene, ax, b).build(n_capacity=self.x0.shape[0], validate=False)[2:] for b in pad]
            xb, vb, ab = (jnp.stack(a) for a in zip(*per))
        else:
            xb, vb, ab = self.x0, self.v0, self.act

        def prm_of(prm):
            pb = _batched_params(scene, prm, ax, pad)
            return pb if sharding is None else jax.device_put(pb, sharding)

        def start(runner, cfg, prm_b):
            return runner.batched("init_each" if "L0" in ax else "init")(xb, vb, ab, prm_b)

        return BatchDriver(self.base, prm_of, start, grow=self.grown, reallocations=self.reallocs,
                           tag={"batch_start": start_m}, sharding=sharding)

    def batch(self, members, bs_dev):
        """Run one batch; returns (diagnostics (M, b), monitor samples or None)."""
        pad = members + [members[-1]] * (bs_dev - len(members))
        drv = self._driver(pad, members[0])
        if self.sigma_ref is None:
            self.sigma_ref = diag_mod.reference_kernel_sum(drv.cfg, jax.tree_util.tree_map(lambda a: a[0], drv.state))
        # the driver's runner changes on reallocation: sample reads the current one
        sample = lambda st: {**jax.device_get(drv.runner.batched("diag", self.sigma_ref)(st, drv.prm)),
                             "steps": np.asarray(st.step)}
        rows, mt, mp = [sample(drv.state)], [], []
        failed = np.zeros(len(pad), bool)
        for k in range(1, self.n_out + 1):
            run_s = drv.timing["run_s"]
            before, new, raw, _ = drv.advance(min(k * self.scene.output_interval, self.t_end))
            mon = _monitor_samples(drv.cfg, before, new, raw)
            codes = np.asarray(new.status)
            rows.append(sample(new))
            if mon is not None:
                mt.append(mon[0])
                mp.append(mon[1])
            for i, b in enumerate(members):
                if codes[i] != 0 and not failed[i]:
                    self.status[b], self.faults[b] = "failed", describe_fault(np.asarray(new.fault)[i],
                                                                              _member(self.scene, self.ax, b))
            failed = codes != 0
            self.done += len(members)
            # a chunk that compiled (the driver left it out of run_s) is left out of the bar's rates
            self.bar.update(self.done, self.steps + int(np.sum(rows[-1]["steps"][:len(members)])),
                            compiled=drv.timing["run_s"] == run_s)
            if np.all(failed[:len(members)]):
                break
        self.steps += int(np.sum(rows[-1]["steps"][:len(members)]))
        self.reallocs, self.grown = drv.reallocations, _last_capacities(drv.reallocations)
        self.timing["compile_and_first_chunk_s"] += (drv.timing["first_chunk_s"] or 0.0) + drv.timing["reallocation_s"]
        self.timing["run_s"] += drv.timing["run_s"]
        self.timing["batches"] += 1
        n = len(members)
        d = {name: np.stack([np.asarray(r[name]) for r in rows])[:, :n] for name in rows[0]}
        if len(rows) < self.n_out + 1:  # every member stopped: repeat the frozen state
            d = {name: np.concatenate([a, np.repeat(a[-1:], self.n_out + 1 - len(rows), axis=0)]) for name, a in d.items()}
        mon = (np.concatenate(mt, axis=1)[:n], np.concatenate(mp, axis=1)[:n]) if mt else None
        return d, mon


def _batched_params(scene, prm, ax, members):
    n = len(members)
    pb = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), prm)
    dt = prm.P.dtype
    values = {k: a[members] for k, a in ax.items() if k in SCALAR_AXES}
    if scene.nu == "auto" and "nu" not in ax and ({"P", "rho"} & set(ax)):
        # the rule follows each member's P and rho, as in the member's own scene
        values["nu"] = np.asarray([_member(scene, ax, b).resolved_nu for b in members])
    return with_values(pb, scene.g, dt, **values)


def _monitor_samples(cfg, before, new, raw):
    """(t (B, S), p (B, S, M)) monitor samples of a batched chunk, or None without monitors:
    one per step at fixed dt, the chunk's time mean when adaptive."""
    if not cfg.has("monitors"):
        return None
    if cfg.time.adaptive_dt:
        span = np.asarray(new.t) - np.asarray(before.t)
        m_int = np.asarray(raw.monitor_p_integral)
        return np.asarray(new.t)[:, None], (m_int / np.maximum(span, 1e-300)[:, None])[:, None, :]
    return np.asarray(raw.t), np.asarray(raw.monitor_p)


def _last_capacities(reallocations):
    """The capacities of the last reallocation record (the next batch starts from them), or None."""
    if not reallocations:
        return None
    return {k: v for k, v in reallocations[-1].items() if k not in ("time", "shrink", "batch_start")}


def _summary(scene, ax, d, travel, monitors):
    B = d["time"].shape[1]
    s = {k: np.asarray(a, float) for k, a in ax.items()}
    fp = d["front_position"]
    trav = fp - fp[0]
    s["final_time"] = d["time"][-1]
    s["front_travel"] = trav[-1]
    if travel is None:
        s["front_velocity"] = d["front_velocity"][-1]
    else:
        u = np.full(B, np.nan)
        for b in range(B):
            ok = np.nonzero(trav[:, b] >= travel)[0]
            if len(ok) and ok[0] > 0:
                k = ok[0]
                w = (travel - trav[k - 1, b]) / max(trav[k, b] - trav[k - 1, b], 1e-300)
                u[b] = d["front_velocity"][k - 1, b] + w * (d["front_velocity"][k, b] - d["front_velocity"][k - 1, b])
        s[f"front_velocity_at_{travel:g}m"] = u
    s["inner_length"] = d["inner_length"][-1]
    s["volume_change"] = d["fluid_volume"][-1] / d["fluid_volume"][0] - 1.0
    s["steps"] = d["steps"][-1].astype(float)
    if monitors:
        t = monitors["t"]
        p = monitors["p"]
        peak = np.full(B, np.nan)
        for b in range(B):
            tb = t[b].reshape(-1)
            dtb = np.diff(np.concatenate([[0.0], tb]))
            pb = p[b].reshape(len(tb), -1)[:, 0]
            _, avg = diag_mod.moving_average(tb, dtb, pb, scene.solver.monitor_window)
            peak[b] = np.max(avg) if len(avg) else np.nan
        s["peak_monitor_p"] = peak
    return s


def _fit_beta(scene, ax, d, status):
    """beta of (B2) fitted to every completed member's front history (NaN otherwise)."""
    from .holdup import HoldupError, fit_beta, scene_parameters
    B = d["time"].shape[1]
    beta, err = np.full(B, np.nan), np.full(B, np.nan)
    for b in range(B):
        if status[b] != "completed":
            continue
        member = _member(scene, ax, b)
        prm = scene_parameters(member)
        fp, u, t = d["front_position"][:, b], d["front_velocity"][:, b], d["time"][:, b]
        try:
            fit = fit_beta(fp[1:] - fp[0], u[1:], t=t[1:], **prm)
        except HoldupError:
            continue
        beta[b], err[b] = fit.beta, fit.beta_stderr
    return {"beta": beta, "beta_stderr": err}
