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
import sys
import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from . import diagnostics as diag_mod
from . import io
from .scene import Scene, load_scene
from .status import OVERFLOW as OVERFLOW_MASK, describe_fault
from .step import StepConfig, make_step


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
        """Write the result to an HDF5 file (see :mod:`jslug.io`)."""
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


_CACHE: dict = {}


class Runner:
    """Jitted init, chunk and diagnostics for one StepConfig (cached)."""

    def __init__(self, cfg: StepConfig):
        self.cfg = cfg
        init, step = make_step(cfg)
        self.step = step
        self.init = jax.jit(init)
        self._fixed = {}
        self._adaptive = None
        self.diag = None

    def fixed(self, n_steps: int):
        if n_steps not in self._fixed:
            step = self.step

            def chunk(state, prm):
                return jax.lax.scan(lambda s, _: step(s, prm), state, None, length=n_steps)
            self._fixed[n_steps] = jax.jit(chunk)
        return self._fixed[n_steps]

    def adaptive(self):
        if self._adaptive is None:
            step = self.step

            def chunk(state, prm, t_stop):
                zero = jnp.zeros((), state.x.dtype)
                # time integrals of the monitor pressures and of the inner-slug velocity
                # (zero-size without 'monitors')
                n_mon = len(self.cfg.monitors) if self.cfg.has("monitors") else 0
                mon0 = (jnp.zeros((n_mon,), state.x.dtype), zero, zero)
                acc0 = (jnp.int32(0), jnp.int32(0), jnp.int32(0), zero, zero, jnp.asarray(jnp.inf, state.x.dtype),
                        mon0, jnp.int32(0))

                def cond(c):
                    s, _ = c
                    return (s.t < t_stop * (1 - 1e-12)) & (s.status == 0)

                def body(c):
                    s, (n, it_sum, it_max, res_max, cfl_max, dt_min, (m_int, u_int, u_w), coll_max) = c
                    s, info = step(s, prm, t_stop)
                    if n_mon:
                        ok = jnp.isfinite(info.inner_u)
                        m_int = m_int + info.monitor_p * info.dt
                        u_int = u_int + jnp.where(ok, info.inner_u * info.dt, 0.0)
                        u_w = u_w + jnp.where(ok, info.dt, 0.0)
                    return s, (n + 1, it_sum + info.cg_iters, jnp.maximum(it_max, info.cg_iters),
                               jnp.maximum(res_max, info.cg_residual), jnp.maximum(cfl_max, info.cfl),
                               jnp.minimum(dt_min, info.dt), (m_int, u_int, u_w),
                               jnp.maximum(coll_max, info.wall_collisions))
                return jax.lax.while_loop(cond, body, (state, acc0))
            self._adaptive = jax.jit(chunk)
        return self._adaptive


def runner_for(cfg) -> Runner:
    if cfg not in _CACHE:
        _CACHE[cfg] = Runner(cfg)
    return _CACHE[cfg]


def grow_capacities(cfg: StepConfig, state) -> dict:
    """Capacities for a reallocation after an overflow (what was needed plus headroom)."""
    spec = cfg.neighbors
    nb, col, gh = (int(c) for c in state.nbr.needed)
    grow = lambda old, need: max(int(math.ceil(old * 1.25)), int(math.ceil(need * 1.2)) + 2)
    out = {"max_neighbors": grow(spec.max_neighbors, nb) if nb > spec.max_neighbors else spec.max_neighbors,
           "column_capacity": grow(spec.column_capacity, col) if col > spec.column_capacity else spec.column_capacity,
           "ghost_capacity": grow(spec.ghost_capacity, gh) if gh > spec.ghost_capacity else spec.ghost_capacity}
    hs = cfg.hybrid
    if hs is not None:
        na, nb_layer, n_strip, n_band = (int(c) for c in state.hyb.needed)
        cap = spec.capacity
        out["hybrid_capacity"] = min(hs.total, grow(cap, na)) if na > cap else cap
        out["hybrid_b_capacity"] = grow(hs.b_capacity, nb_layer) if nb_layer > hs.b_capacity else hs.b_capacity
        out["hybrid_strip_capacity"] = (grow(hs.strip_capacity, n_strip) if n_strip > hs.strip_capacity
                                        else hs.strip_capacity)
        out["hybrid_band_capacity"] = grow(hs.band_capacity, n_band) if n_band > hs.band_capacity else hs.band_capacity
        if out["hybrid_capacity"] > cap:
            # mirror slots scale with the active buffer
            out["ghost_capacity"] = max(out["ghost_capacity"],
                                        int(math.ceil(spec.ghost_capacity * out["hybrid_capacity"] / cap)))
    return out


def shrink_capacities(cfg: StepConfig, state) -> dict | None:
    """Smaller hybrid capacities once the model has engaged, or None.

    A slug that starts outside the hybrid model's straight piece (Sec. 5: in the dip)
    fills the whole active buffer until the model engages; from then on the front and
    tail need a fraction of it. Every array of the step is as long as the buffer, so
    the run is rebuilt once with room for the active particles plus 50 % (the holdup
    film keeps growing; rounded up to 256 slots, so that repeated shrinks reuse one
    compiled step) and twice the current wall images.
    """
    hs = cfg.hybrid
    if hs is None or not bool(state.hyb.engaged):
        return None
    spec = cfg.neighbors
    cap = spec.capacity
    n_act = int(jnp.sum(state.active))
    want = int(math.ceil((1.5 * n_act + 64) / 256.0)) * 256
    if want > 0.6 * cap:
        return None
    n_ghost = int(jnp.sum(state.nbr.ghost_valid))
    return {"max_neighbors": spec.max_neighbors, "column_capacity": spec.column_capacity,
            "ghost_capacity": max(16, int(math.ceil((2.0 * n_ghost + 64) / 64.0)) * 64),
            "hybrid_capacity": want, "hybrid_b_capacity": hs.b_capacity,
            "hybrid_strip_capacity": hs.strip_capacity, "hybrid_band_capacity": hs.band_capacity}


def full_state(cfg: StepConfig, state) -> dict:
    """Particle arrays of a state in scene order (numpy): x, v, p, surface, upstream, active, parked.

    Without the hybrid model these are the state's own arrays (``parked`` all false);
    with it, the active and parked buffers merged by scene index.
    """
    if cfg.hybrid is None:
        return {"x": np.asarray(state.x), "v": np.asarray(state.v), "p": np.asarray(state.p),
                "surface": np.asarray(state.surface), "upstream": np.asarray(state.upstream),
                "active": np.asarray(state.active), "parked": np.zeros(state.active.shape, bool)}
    from .hybrid import merge
    return merge(state.hyb, state.x, state.v, state.p, state.active, state.surface, state.upstream,
                 cfg.hybrid.total)


def _snapshot(cfg, state):
    return full_state(cfg, state)


def carry_over(runner, cfg, old_cfg, state, prm):
    """Start ``runner`` (new capacities) from a running state, keeping time and counters."""
    if cfg.hybrid is None:
        fresh = runner.init(state.x, state.v, state.active, prm)
        return fresh._replace(p=state.p, p_aux=state.p_aux, t=state.t, step=state.step, rebuilds=state.rebuilds)
    full = full_state(old_cfg, state)
    dtype = state.x.dtype
    fresh = runner.init(jnp.asarray(full["x"], dtype), jnp.asarray(full["v"], dtype), jnp.asarray(full["active"]),
                        prm, jnp.asarray(full["parked"]), (state.hyb.x_t, state.hyb.x_f))
    hyb = fresh.hyb._replace(volume_error=state.hyb.volume_error, moves=state.hyb.moves)
    return fresh._replace(t=state.t, step=state.step, rebuilds=state.rebuilds, hyb=hyb)


def resume(path, *, t_end: float | None = None, progress: bool = False, throw: bool = True) -> Result:
    """Continue a stopped or interrupted run from the last output in its HDF5 file.

    The file must come from ``simulate(scene, out=path)`` (it holds the scene, the particle
    snapshots and the diagnostics). The run restarts from its last output, the last good
    state of a failed run, with the capacities of its last reallocation, and appends its
    outputs to the same file. Returns the :class:`Result` of the whole run (earlier and new
    outputs). The neighbour list is rebuilt and the correction passes' warm starts begin
    from the stored pressure, so the continuation matches an uninterrupted run to the CG
    tolerance, not bit for bit. A failed run resumed unchanged fails again where it failed;
    ``t_end`` (s) may extend a completed one.
    """
    import tomllib
    raw = io.read_result(path)
    a = raw["attrs"]
    scene = Scene.from_dict(tomllib.loads(a["scene_toml"]))
    snaps, diags = raw["snapshots"], raw["diagnostics"]
    if not snaps or len(snaps.get("x", [])) == 0:
        raise ValueError(f"{path}: the file holds no particle snapshots (run with snapshots=True to be able to resume)")
    n = min(len(snaps["x"]), len(diags["time"]))
    last = {k: np.asarray(v[n - 1]) for k, v in snaps.items()}
    t_last = float(diags["time"][n - 1])
    t_end = scene.t_end if t_end is None else float(t_end)
    if t_end > scene.t_end:
        scene = scene.replace(t_end=t_end)
    if t_last >= t_end * (1 - 1e-12):
        return load(path)
    # outputs beyond the last complete one (an interrupted write) are dropped from the file
    _truncate(path, n, t_last)
    reallocs = json.loads(a["reallocations"]) if "reallocations" in a else []
    grow = None
    for r in reallocs:
        grow = {k: v for k, v in r.items() if k not in ("time", "shrink")}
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
        if cfg.hybrid is None:
            st = runner.init(x, v, jnp.asarray(last["active"]), prm)
            st = st._replace(p=jnp.where(st.active, p, st.p))
            if st.p_aux is not None:
                st = st._replace(p_aux=jnp.broadcast_to(st.p, st.p_aux.shape))
        else:
            x_sep = (jnp.asarray(diags["x_t"][n - 1], dtype), jnp.asarray(diags["x_f"][n - 1], dtype))
            st = runner.init(x, v, jnp.asarray(last["active"] | last["parked"]), prm,
                             jnp.asarray(last["parked"]), x_sep)
        return st._replace(t=jnp.asarray(t_last, dtype), step=jnp.int32(step_count),
                           rebuilds=jnp.int32(rebuilds))

    out_k = int(math.floor(t_last / scene.output_interval * (1 + 1e-9) + 1e-9)) + 1
    return simulate(scene, t_end=t_end, progress=progress, throw=throw,
                    _resume={"path": str(path), "grow": grow, "sigma_ref": sigma_ref, "make_state": make_state,
                             "next_output": out_k, "reallocations": reallocs})


def _truncate(path, n_out, t_last):
    """Drop what an interrupted write left beyond the last complete output (n_out outputs, t_last s)."""
    import h5py
    with h5py.File(str(path), "a") as f:
        keep = {"snapshots": n_out, "diagnostics": n_out, "chunks": n_out - 1}
        for g, m in keep.items():
            for k in f.get(g, {}):
                if f[g][k].shape[0] > m:
                    f[g][k].resize(m, axis=0)
        for g in ("steps", "monitors"):
            if g in f and "t" in f[g]:
                m = int(np.sum(f[g]["t"][()] <= t_last * (1 + 1e-12)))
                for k in f[g]:
                    if f[g][k].shape[0] > m:
                        f[g][k].resize(m, axis=0)


class Progress:
    """One-line progress bar on stderr: a fraction done and a status text."""

    def __init__(self, t_end, enabled):
        self.t_end, self.enabled, self.t0 = t_end, enabled, time.perf_counter()

    def show(self, frac, text):
        if not self.enabled:
            return
        frac = min(max(frac, 0.0), 1.0)
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        sys.stderr.write(f"\r[{bar}] {text} | {time.perf_counter() - self.t0:6.1f} s ")
        sys.stderr.flush()

    def update(self, t, steps, cg):
        """Simulated time t (s), steps taken and CG iterations per step of a run."""
        el = max(time.perf_counter() - self.t0, 1e-9)
        self.show(t / self.t_end if self.t_end > 0 else 1.0,
                  f"t = {t:.4g}/{self.t_end:.4g} s | {steps / el:6.1f} steps/s | CG {cg:5.1f} it/step")

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")


def simulate(scene: Scene | str, *, t_end: float | None = None, out=None, progress: bool = False,
             throw: bool = True, snapshots: bool = True, _resume: dict | None = None) -> Result:
    """Run a scene and return its :class:`Result`.

    Args:
        scene: a :class:`Scene` or the path of a TOML scene file.
        t_end: end time, s (default: the scene's).
        out: optional HDF5 path; outputs are streamed there as they are made.
        progress: print a progress bar (simulated time, steps/s, CG iterations).
        throw: raise :class:`SimulationError` when the run stops; otherwise return
            the result with ``status = 'failed'``.
        snapshots: store particle arrays at output times.
    """
    if isinstance(scene, str):
        scene = load_scene(scene)
    scene.validate()
    t_end = scene.t_end if t_end is None else float(t_end)
    if not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be a positive time in s, got {t_end}")
    t_start = time.perf_counter()
    # a resumed run starts from its file's last output (resume() makes that state)
    start = _resume["make_state"] if _resume else (lambda rn, c, p: rn.init(x0, v0, act, p))
    cfg, prm, x0, v0, act = scene.build(grow=_resume["grow"] if _resume else None, validate=False)
    runner = runner_for(cfg)
    state = start(runner, cfg, prm)
    reallocations = list(_resume["reallocations"]) if _resume else []
    while int(state.status) & OVERFLOW_MASK:
        grow = grow_capacities(cfg, state)
        reallocations.append({"time": float(state.t), **grow})
        cfg, prm, x0, v0, act = scene.build(grow=grow, validate=False)
        runner = runner_for(cfg)
        state = start(runner, cfg, prm)
    # the volume diagnostic's reference always comes from the scene's initial state
    sigma_ref = _resume["sigma_ref"] if _resume else diag_mod.reference_kernel_sum(cfg, state)
    diag_fn = jax.jit(diag_mod.make_diagnostics(cfg, sigma_ref))

    from . import __version__
    if _resume:
        writer = io.ResultWriter.append(_resume["path"])
    else:
        writer = io.ResultWriter(out, scene.to_toml(), diag_mod.UNITS, __version__) if out else None
    snaps = {k: [] for k in io.SNAPSHOT_FIELDS}
    diags: dict = {}
    steps = {k: [] for k in STEP_FIELDS}
    mons: dict = {}
    has_mon = cfg.has("monitors")
    chunks: dict = {k: [] for k in ("time", "steps", "cg_iters_mean", "cg_iters_max", "cg_residual_max",
                                    "cfl_max", "dt_min", "wall_collisions_max", "wall_s")}

    def reallocate(old_cfg, st, capacities):
        """Rebuild the step with new capacities and carry the running state over."""
        new_cfg, new_prm, _, _, _ = scene.build(grow=capacities, validate=False)
        new_runner = runner_for(new_cfg)
        new_state = carry_over(new_runner, new_cfg, old_cfg, st, new_prm)
        return new_cfg, new_prm, new_runner, new_state, jax.jit(diag_mod.make_diagnostics(new_cfg, sigma_ref))

    def record(st, extra):
        d = {k: float(v) for k, v in diag_fn(st, prm).items()}
        d.update(extra)
        for k, v in d.items():
            diags.setdefault(k, []).append(v)
        snap = _snapshot(cfg, st) if snapshots else None
        if snap is not None:
            for k, v in snap.items():
                snaps[k].append(v)
        if writer:
            writer.output(snap, d, diag_mod.UNITS)

    if not _resume:
        record(state, {"cg_iters": 0.0, "cg_residual": 0.0, "cg_iters_max": 0.0, "cfl_max": 0.0,
                       "rebuilds": 0.0, "steps": 0.0})
    compile_s = time.perf_counter() - t_start
    bar = Progress(t_end, progress)
    status, fault_text = "completed", ""
    n_out = int(math.ceil(t_end / scene.output_interval - 1e-9))
    run_s, realloc_s, run_steps, compiling = 0.0, 0.0, 0, False
    first_chunk_s = None
    try:
        k = _resume["next_output"] if _resume else 1
        while k <= n_out:
            t_target = min(k * scene.output_interval, t_end)
            c0 = time.perf_counter()
            if cfg.adaptive_dt:
                new, (n, it_sum, it_max, res_max, cfl_max, dt_min, (m_int, u_int, u_w), coll_max) = \
                    runner.adaptive()(state, prm, t_target)
                n = int(n)
                coll_max = int(coll_max)
                span = float(new.t) - float(state.t)
                mon_rec = None
                if has_mon and n:
                    mon_rec = {"t": np.asarray([float(new.t)]), "dt": np.asarray([span]),
                               "p": np.asarray(m_int)[None] / span,
                               "inner_u": np.asarray([float(u_int) / float(u_w) if float(u_w) > 0 else np.nan])}
                agg = {"steps": n, "cg_iters_mean": float(it_sum) / max(n, 1), "cg_iters_max": int(it_max),
                       "cg_residual_max": float(res_max), "cfl_max": float(cfl_max), "dt_min": float(dt_min),
                       "wall_collisions_max": coll_max}
                per_step = None
            else:
                n_steps = int(round((t_target - float(state.t)) / scene.dt))
                new, info = runner.fixed(n_steps)(state, prm)
                per_step = {k2: np.asarray(getattr(info, k2)) for k2 in STEP_FIELDS}
                # frozen steps (after a fault) do not advance t: keep only the steps taken
                ok_steps = np.nonzero(np.diff(np.concatenate([[float(state.t)], per_step["t"]])) > 0)[0]
                per_step = {k2: v[ok_steps] for k2, v in per_step.items()}
                n = len(ok_steps)
                mon_rec = None
                if has_mon:
                    mon_rec = {"t": per_step["t"], "dt": per_step["dt"],
                               "p": np.asarray(info.monitor_p)[ok_steps],
                               "inner_u": np.asarray(info.inner_u)[ok_steps]}
                agg = {"steps": n,
                       "cg_iters_mean": float(per_step["cg_iters"].mean()) if n else 0.0,
                       "cg_iters_max": int(per_step["cg_iters"].max()) if n else 0,
                       "cg_residual_max": float(per_step["cg_residual"].max()) if n else 0.0,
                       "cfl_max": float(per_step["cfl"].max()) if n else 0.0,
                       "dt_min": float(per_step["dt"].min()) if n else 0.0,
                       "wall_collisions_max": int(per_step["wall_collisions"].max()) if n else 0}
            code = int(new.status)
            wall = time.perf_counter() - c0
            if first_chunk_s is None:
                first_chunk_s = wall
            elif compiling or code & OVERFLOW_MASK:
                # a discarded chunk, or the first chunk of a reallocated step (it compiles)
                realloc_s += wall
            else:
                run_s += wall
                run_steps += n
            compiling = False
            if code & OVERFLOW_MASK:
                grow = grow_capacities(cfg, new)
                reallocations.append({"time": float(state.t), **grow})
                cfg, prm, runner, state, diag_fn = reallocate(cfg, state, grow)
                compiling = True
                continue  # redo the chunk with room
            if per_step is not None:
                for k2 in STEP_FIELDS:
                    steps[k2].append(per_step[k2])
                if writer:
                    writer.steps(per_step)
            if mon_rec is not None:
                for k2, v2 in mon_rec.items():
                    mons.setdefault(k2, []).append(v2)
                if writer:
                    writer.monitors(mon_rec)
            agg = {"time": float(new.t), **agg, "wall_s": wall}
            for k2, v in agg.items():
                chunks[k2].append(v)
            if writer:
                writer.chunk(agg)
            extra = {"cg_iters": agg["cg_iters_mean"], "cg_iters_max": float(agg["cg_iters_max"]),
                     "cg_residual": agg["cg_residual_max"], "cfl_max": agg["cfl_max"],
                     "rebuilds": float(new.rebuilds), "steps": float(new.step)}
            record(new, extra)
            state = new
            bar.update(float(state.t), int(state.step), agg["cg_iters_mean"])
            if code:
                status, fault_text = "failed", describe_fault(new.fault)
                break
            k += 1
            shrink = shrink_capacities(cfg, state) if k <= n_out else None
            if shrink is not None:
                reallocations.append({"time": float(state.t), "shrink": True, **shrink})
                cfg, prm, runner, state, diag_fn = reallocate(cfg, state, shrink)
                compiling = True
    except KeyboardInterrupt:
        status, fault_text = "interrupted", f"interrupted by the user at t = {float(state.t):.6g} s"
    finally:
        bar.close()
    timing = {"setup_and_compile_s": compile_s, "first_chunk_s": first_chunk_s or 0.0, "run_s": run_s,
              "run_steps": run_steps, "reallocation_s": realloc_s, "steps": int(state.step)}
    result = Result(scene=scene,
                    snapshots={k: np.stack(v) for k, v in snaps.items()} if snapshots else {},
                    diagnostics={k: np.asarray(v) for k, v in diags.items()},
                    steps={k: np.concatenate(v) if v else np.zeros(0) for k, v in steps.items()},
                    chunks={k: np.asarray(v) for k, v in chunks.items()},
                    status=status, fault=fault_text, timing=timing, reallocations=reallocations,
                    last_state=state, monitors={k: np.concatenate(v) for k, v in mons.items()})
    if writer:
        writer.finish(status, fault_text, {"timing": json.dumps(timing),
                                           "reallocations": json.dumps(reallocations),
                                           "sigma_ref": float(sigma_ref)})
        writer.close()
    if _resume:
        # the whole run: the file's earlier outputs and this continuation's
        whole = load(_resume["path"])
        whole.timing, whole.last_state = timing, state
        result = whole
    if status == "failed" and throw:
        raise SimulationError(f"simulation of {scene.name!r} stopped at t = {float(state.t):.6g} s: "
                              f"{fault_text}. The last good state is kept in the result "
                              f"(SimulationError.result{', and in ' + str(out) if out else ''}).", result)
    return result
