"""One driver for every run: chunks of steps under a dt controller, the overflow contract, progress.

- A **dt controller** makes a chunk out of the step: :class:`FixedDt` scans n steps
  (``lax.scan``, each step's :class:`~jslug.step.StepInfo` comes back), :class:`CflDt`
  takes CFL steps up to an output time (``lax.while_loop``, the chunk's
  :class:`Totals` come back).
- A :class:`Runner` holds the jitted init, chunks and diagnostics of one
  :class:`~jslug.step.StepConfig` (cached by :func:`runner_for`): another P, f or theta
  reuses them.
- A :class:`Driver` runs a scene's chunks: after each it reads the status bits once; a
  buffer overflow discards the chunk, grows the capacities to what was needed plus
  headroom (:func:`grow_capacities`), carries the state over (:func:`carry_over`) and
  redoes the chunk -- never a silent truncation. :class:`BatchDriver` does the same for
  the vmapped members of a sweep. ``simulate``, ``sweep`` and ``gradients`` use them.
"""
from __future__ import annotations

import math
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jax_core

from . import diagnostics as diag_mod
from .status import OVERFLOW, is_overflow
from .step import StepConfig, default_model, make_step, stages


# ---------------------------------------------------------------- dt controllers

class Totals(NamedTuple):
    """What an adaptive chunk adds up over its steps."""

    steps: jax.Array
    cg_iters_sum: jax.Array
    cg_iters_max: jax.Array
    cg_residual_max: jax.Array
    cfl_max: jax.Array
    dt_min: jax.Array
    monitor_p_integral: jax.Array   # (M,) time integral of Eq. (14), Pa s
    inner_u_integral: jax.Array     # time integral of the inner-slug velocity, m
    inner_u_time: jax.Array         # time over which it was defined, s
    wall_collisions_max: jax.Array


class FixedDt:
    """Fixed time step: a chunk is ``lax.scan`` over ``n_steps`` steps."""

    adaptive = False

    def chunk(self, step, n_steps: int, masked: bool = False):
        """``run(state, prm) -> (state, StepInfo stacked over the steps)``.

        ``masked``: ``run(state, prm, n_take)`` takes the first ``n_take`` (traced, at most
        ``n_steps``) of its ``n_steps`` steps, and none after a step that failed (its
        status bits set); the rest leave the state as it is (a ``lax.cond``, so they cost
        nothing: before, every step after a failure solved the failed step again, to its
        iteration cap when the pressure solve had failed) and their StepInfo rows repeat
        its time with ``dt = 0``, which the records drop like a frozen step's. Under a
        sweep's vmap the status test is per member, so it becomes a select and saves
        nothing there; the steps past ``n_take`` are skipped for all members alike. A run's
        shorter last chunk (``t_end`` off the output grid) then reuses the program of its
        full chunks instead of compiling its own. The step is traced once
        (``jax.make_jaxpr``); its jaxpr is the taken branch.
        """
        if not masked:
            def run(state, prm):
                return jax.lax.scan(lambda s, _: step(s, prm), state, None, length=n_steps)
            return run

        def run_masked(state, prm, n_take):
            closed, (_, info_shape) = jax.make_jaxpr(step, return_shape=True)(state, prm)
            taken = jax_core.jaxpr_as_fun(closed)
            out_tree = jax.tree_util.tree_structure((state, info_shape))
            prm_leaves = jax.tree_util.tree_leaves(prm)

            def take(s):
                return jax.tree_util.tree_unflatten(out_tree, taken(*jax.tree_util.tree_leaves(s), *prm_leaves))

            def idle(s):
                info = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), info_shape)
                return s, info._replace(t=s.t)

            def live(s):  # a member's own status: under a sweep's vmap this cond becomes a select
                return jax.lax.cond(s.status == 0, take, idle, s)

            def body(s, i):  # i < n_take is the same for every member, so it stays a branch
                return jax.lax.cond(i < n_take, live, idle, s)
            return jax.lax.scan(body, state, jnp.arange(n_steps))
        return run_masked


class CflDt:
    """Adaptive time step (the step picks dt from the CFL limit): a chunk runs up to ``t_stop``
    or a raised status bit, and returns the chunk's :class:`Totals`."""

    adaptive = True

    def __init__(self, n_monitors: int = 0):
        self.n_monitors = n_monitors

    def chunk(self, step):
        """``run(state, prm, t_stop) -> (state, Totals)``."""
        n_mon = self.n_monitors

        def run(state, prm, t_stop):
            zero = jnp.zeros((), state.x.dtype)
            acc0 = Totals(jnp.int32(0), jnp.int32(0), jnp.int32(0), zero, zero, jnp.asarray(jnp.inf, state.x.dtype),
                          jnp.zeros((n_mon,), state.x.dtype), zero, zero, jnp.int32(0))

            def cond(c):
                s, _ = c
                return (s.t < t_stop * (1 - 1e-12)) & (s.status == 0)

            def body(c):
                s, a = c
                s, info = step(s, prm, t_stop)
                m_int, u_int, u_w = a.monitor_p_integral, a.inner_u_integral, a.inner_u_time
                if n_mon:
                    ok = jnp.isfinite(info.inner_u)
                    m_int = m_int + info.monitor_p * info.dt
                    u_int = u_int + jnp.where(ok, info.inner_u * info.dt, 0.0)
                    u_w = u_w + jnp.where(ok, info.dt, 0.0)
                return s, Totals(a.steps + 1, a.cg_iters_sum + info.cg_iters, jnp.maximum(a.cg_iters_max, info.cg_iters),
                                 jnp.maximum(a.cg_residual_max, info.cg_residual), jnp.maximum(a.cfl_max, info.cfl),
                                 jnp.minimum(a.dt_min, info.dt), m_int, u_int, u_w,
                                 jnp.maximum(a.wall_collisions_max, info.wall_collisions))
            return jax.lax.while_loop(cond, body, (state, acc0))
        return run


def controller(cfg: StepConfig):
    """The dt controller a step configuration calls for."""
    return CflDt(len(cfg.monitors) if cfg.has("monitors") else 0) if cfg.time.adaptive_dt else FixedDt()


# ---------------------------------------------------------------- compiled pieces of one config

class Runner:
    """Jitted init, chunks and diagnostics for one StepConfig (cached by :func:`runner_for`)."""

    def __init__(self, cfg: StepConfig):
        self.cfg = cfg
        self.model = default_model(cfg)
        init, step = make_step(cfg, model=self.model)
        self.step = step
        self.init = jax.jit(init)
        self._compiled: dict = {}

    def _cached(self, key, make):
        if key not in self._compiled:
            self._compiled[key] = make()
        return self._compiled[key]

    def fixed(self, n_steps: int, masked: bool = False):
        """Jitted ``chunk(state, prm)`` of ``n_steps`` fixed steps; ``masked``:
        ``chunk(state, prm, n_take)`` that takes the first ``n_take`` of them (:class:`FixedDt`)."""
        return self._cached(("fixed", n_steps, masked), lambda: jax.jit(FixedDt().chunk(self.step, n_steps, masked)))

    def adaptive(self):
        """Jitted ``chunk(state, prm, t_stop)`` of CFL steps."""
        return self._cached(("adaptive",), lambda: jax.jit(controller(self.cfg).chunk(self.step)))

    def diagnostics(self, sigma_ref: float):
        """Jitted ``diag(state, prm) -> dict`` (:func:`jslug.diagnostics.make_diagnostics`)."""
        return self._cached(("diag", sigma_ref), lambda: jax.jit(diag_mod.make_diagnostics(self.cfg, sigma_ref)))

    def batched(self, kind: str, arg=None):
        """vmapped and jitted ``init`` (one particle set), ``init_each`` (a set per member),
        ``diag`` (arg: sigma_ref), ``fixed`` (arg: steps) or ``adaptive``."""
        def make():
            if kind == "init":
                return jax.jit(jax.vmap(self.init, in_axes=(None, None, None, 0)))
            if kind == "init_each":
                return jax.jit(jax.vmap(self.init))
            if kind == "diag":
                return jax.jit(jax.vmap(diag_mod.make_diagnostics(self.cfg, arg)))
            # the chunks are traced inside members_axis, under a named vmap axis, so a choice the
            # members share (the preconditioner's refresh) stays a cond; the adaptive chunk is
            # not the jitted self.adaptive(), whose trace must not carry the axis
            if kind == "fixed":  # masked: chunk(state, prm, n_take), n_take shared by the members
                return jax.jit(jax.vmap(_members(FixedDt().chunk(self.step, arg, masked=True)),
                                        in_axes=(0, 0, None), axis_name=MEMBERS))
            if kind == "adaptive":
                return jax.jit(jax.vmap(_members(controller(self.cfg).chunk(self.step)), in_axes=(0, 0, None),
                                        axis_name=MEMBERS))
            raise ValueError(f"unknown batched kind {kind!r}")
        return self._cached(("batched", kind, arg), make)


MEMBERS = "members"  # the vmap axis name of a sweep's batched chunks


def _members(fn):
    """``fn`` traced inside :func:`jslug.step.stages.members_axis` (the sweep's vmap axis)."""
    def traced(*args):
        with stages.members_axis(MEMBERS):
            return fn(*args)
    return traced


_RUNNERS: dict = {}


def runner_for(cfg: StepConfig) -> Runner:
    """The (cached) :class:`Runner` of a step configuration."""
    if cfg not in _RUNNERS:
        _RUNNERS[cfg] = Runner(cfg)
    return _RUNNERS[cfg]


# ---------------------------------------------------------------- capacities

def _grown(old: int, need: int) -> int:
    """A capacity that held ``old`` slots and needed ``need``: 25 % more, or what was needed plus 20 %."""
    return max(int(math.ceil(old * 1.25)), int(math.ceil(need * 1.2)) + 2) if need > old else old


def grow_capacities(cfg: StepConfig, state) -> dict:
    """Capacities for a reallocation after an overflow (what was needed plus headroom): the
    neighbour search's, and the model's own buffers' (the hybrid model's active buffer,
    layers, strips and bands)."""
    spec = cfg.neighbors
    need = state.nbr.needed
    out = {"max_neighbors": _grown(spec.max_neighbors, int(need.neighbors)),
           "column_capacity": _grown(spec.column_capacity, int(need.column)),
           "ghost_capacity": _grown(spec.ghost_capacity, int(need.ghosts))}
    if spec.two_level:
        out["candidate_capacity"] = _grown(spec.candidates, int(need.candidates))
    extra = default_model(cfg).grow(state, _grown)
    if "ghost_capacity" in extra:
        extra["ghost_capacity"] = max(out["ghost_capacity"], extra["ghost_capacity"])
    return {**out, **extra}


def shrink_capacities(cfg: StepConfig, state) -> dict | None:
    """Smaller capacities the run can go on with (the hybrid model once engaged), or None."""
    return default_model(cfg).shrink(state)


def full_state(cfg: StepConfig, state) -> dict:
    """Particle arrays of a state in scene order (numpy): x, v, p, surface, upstream, active, parked."""
    return default_model(cfg).particles(state)


def carry_over(runner: Runner, old_cfg: StepConfig, state, prm):
    """Start ``runner`` (new capacities) from a running state of ``old_cfg``, keeping time and counters."""
    return runner.model.carry_over(runner.init, state, prm, default_model(old_cfg))


# ---------------------------------------------------------------- the driver

class Driver:
    """Runs one scene chunk by chunk with the overflow contract (see the module docstring).

    Args:
        scene: the scene (its ``build`` makes each configuration).
        start: ``start(runner, cfg, prm) -> State``, the first state (a fresh init by default).
        grow: capacities to start from (a resumed run's last reallocation).
        reallocations: earlier reallocation records to continue.
        tag: fields added to every reallocation record.
    Attributes: ``cfg``, ``prm``, ``runner``, ``state``, ``reallocations`` and ``timing``
    (first_chunk_s, run_s over run_steps steps, reallocation_s: discarded chunks and the
    first chunk after each reallocation, which compiles again).
    """

    def __init__(self, scene, start=None, grow=None, reallocations=(), tag=None):
        self.scene, self.tag = scene, dict(tag or {})
        self.reallocations = list(reallocations)
        self._start = start or (lambda rn, cfg, prm: rn.init(self.x0, self.v0, self.act, prm))
        self.timing = {"first_chunk_s": None, "run_s": 0.0, "run_steps": 0, "reallocation_s": 0.0}
        self._compiling = False
        self._build(grow)
        self.state = self._start(self.runner, self.cfg, self.prm)
        while self.overflowed(self.state):
            grow = self.grow(self.state)
            self.reallocations.append({"time": self.time_of(self.state), **self.tag, **grow})
            self._build(grow)
            self.state = self._start(self.runner, self.cfg, self.prm)

    # hooks a batch of members overrides
    def params(self, prm):
        return prm

    def overflowed(self, state) -> bool:
        return is_overflow(state.status)

    def grow(self, state) -> dict:
        return grow_capacities(self.cfg, state)

    def time_of(self, state) -> float:
        return float(state.t)

    def steps_per_output(self) -> int:
        """Fixed steps between outputs: the length of every fixed-dt chunk's program (a
        shorter chunk, to a ``t_end`` off the output grid, takes only its first steps)."""
        return max(int(round(self.scene.output_interval / self.scene.dt)), 1)

    def carry(self, old_cfg, state):
        return carry_over(self.runner, old_cfg, state, self.prm)

    def run_chunk(self, state, t_target):
        """(new state, raw chunk output): StepInfo stacked over fixed steps, or Totals."""
        if self.cfg.time.adaptive_dt:
            return self.runner.adaptive()(state, self.prm, t_target)
        n_steps = int(round((t_target - self.time_of(state)) / self.scene.dt))
        n_chunk = max(n_steps, self.steps_per_output())
        new, out = self.runner.fixed(n_chunk, masked=True)(state, self.prm, jnp.int32(n_steps))
        return new, _first_steps(out, n_steps, n_chunk, axis=0)

    # the contract
    def _build(self, grow):
        self.cfg, prm, self.x0, self.v0, self.act = self.scene.build(grow=grow, validate=False)
        self.prm = self.params(prm)
        self.runner = runner_for(self.cfg)

    def reallocate(self, capacities: dict, **record):
        """Rebuild the step with new capacities and carry the running state over."""
        self.reallocations.append({"time": self.time_of(self.state), **self.tag, **record, **capacities})
        old_cfg, old = self.cfg, self.state
        self._build(capacities)
        self.state = self.carry(old_cfg, old)
        self._compiling = True

    def advance(self, t_target: float, steps_of=lambda before, out: 0):
        """Run one chunk to ``t_target``, regrowing and redoing it on overflow.

        Returns (state before, state after, raw chunk output, wall time of the good chunk, s);
        the driver's state is advanced. ``steps_of(before, out)`` counts a chunk's steps for the timing.
        """
        while True:
            c0 = time.perf_counter()
            new, out = self.run_chunk(self.state, t_target)
            over = self.overflowed(new)
            wall = time.perf_counter() - c0
            if self.timing["first_chunk_s"] is None:
                self.timing["first_chunk_s"] = wall
            elif self._compiling or over:
                self.timing["reallocation_s"] += wall
            else:
                self.timing["run_s"] += wall
                self.timing["run_steps"] += steps_of(self.state, out)
            self._compiling = False
            if not over:
                old, self.state = self.state, new
                return old, new, out, wall
            self.reallocate(self.grow(new))  # redo the chunk with room


class BatchDriver(Driver):
    """The :class:`Driver` for the vmapped members of a sweep: a member's overflow grows the
    capacities for all (the largest need), and members that did not overflow keep their
    status and fault (a failed one stays failed)."""

    def __init__(self, scene, prm_of, start, grow=None, reallocations=(), tag=None, sharding=None):
        self._prm_of, self.sharding = prm_of, sharding
        super().__init__(scene, start, grow, reallocations, tag)

    def params(self, prm):
        return self._prm_of(prm)

    def overflowed(self, state) -> bool:
        return bool(np.any((np.asarray(state.status) & OVERFLOW) != 0))

    def time_of(self, state) -> float:
        return float(np.max(np.asarray(state.t)))

    def grow(self, state) -> dict:
        out = None
        for i in range(int(np.asarray(state.status).shape[0])):
            g = grow_capacities(self.cfg, jax.tree_util.tree_map(lambda a: a[i], state))
            out = g if out is None else {k: max(out[k], g[k]) for k in g}
        return out

    def carry(self, old_cfg, state):
        fresh = self.runner.model.carry_over_batch(self.runner, state, self.prm, default_model(old_cfg))
        if self.sharding is not None:
            fresh = jax.device_put(fresh, self.sharding)
        return fresh._replace(status=jnp.where(state.status & OVERFLOW, fresh.status, state.status),
                              fault=state.fault)

    def run_chunk(self, state, t_target):
        if self.cfg.time.adaptive_dt:
            return self.runner.batched("adaptive")(state, self.prm, jnp.asarray(t_target, state.t.dtype))
        n_steps = max(int(round((t_target - self.time_of(state)) / self.scene.dt)), 1)
        n_chunk = max(n_steps, self.steps_per_output())
        new, out = self.runner.batched("fixed", n_chunk)(state, self.prm, jnp.int32(n_steps))
        return new, _first_steps(out, n_steps, n_chunk, axis=1)


def _first_steps(out, n_steps: int, n_chunk: int, axis: int):
    """The StepInfo rows of the steps a masked chunk took (host arrays where it left some out)."""
    if n_steps == n_chunk:
        return out
    return jax.tree_util.tree_map(lambda a: np.take(np.asarray(a), np.arange(n_steps), axis=axis), out)


# ---------------------------------------------------------------- progress

class Progress:
    """Progress of a run on stderr: how far it is, its rates, the wall time and an ETA.

    A terminal, and Jupyter (``tqdm.auto``: a widget where ipywidgets is installed), get a
    bar redrawn in place; any other stream (a log file, a pipe) gets plain lines -- no
    ``\\r`` -- at each ``every`` of the run or after ``every_s`` s, whichever comes first,
    so a log stays readable. The rates (steps/s and the rate of work behind the ETA) leave
    out the chunks that compiled (the caller says which: the driver leaves them out of
    ``timing["run_s"]``), so they are those of the run that remains. Nothing is read
    from the device here.

    Args:
        total: the work of the whole run (simulated time, s; a sweep's member-outputs).
        enabled: False prints nothing.
        head: the status text's start, formatted with ``done`` and ``total``.
        rate_unit: the unit of the step rate.
        file: the stream (default ``sys.stderr``).
        clock: the wall clock, s.
        every: fraction of the run between two plain lines.
        every_s: wall time, s, after which a plain line is written anyway.
    """

    def __init__(self, total, enabled, *, head="t = {done:.4g}/{total:.4g} s", rate_unit="steps/s",
                 file=None, clock=time.perf_counter, every=0.1, every_s=30.0):
        self.total, self.enabled, self.head, self.rate_unit = float(total), enabled, head, rate_unit
        self.clock, self.every, self.every_s = clock, every, every_s
        self.file = sys.stderr if file is None else file
        self.t0 = self._last = clock()
        self.done, self.steps = 0.0, 0
        self._run_s, self._run_done, self._run_steps = 0.0, 0.0, 0  # over chunks that did not compile
        self._bar, self._line = None, None  # the tqdm bar; the last status not yet written as a line
        self._next_frac, self._printed = every, self.t0
        if enabled and _draws_in_place(self.file):
            from tqdm.auto import tqdm
            self._bar = tqdm(total=self.total, file=self.file, bar_format="{percentage:3.0f}%|{bar}| {desc}",
                             dynamic_ncols=True, leave=True)

    def update(self, done, steps, *, cg=None, compiled=False):
        """Record a finished chunk and show the status.

        Args:
            done: work done so far, in the unit of ``total``.
            steps: steps taken so far.
            cg: mean CG iterations per step of the chunk, shown when given.
            compiled: the chunk included compilation: left out of the rates.
        """
        if not self.enabled:
            return
        now = self.clock()
        if not compiled:
            self._run_s += now - self._last
            self._run_done += done - self.done
            self._run_steps += steps - self.steps
        self._last, self.done, self.steps = now, done, steps
        text = self.text(now, cg)
        if self._bar is not None:
            # a run's last t falls a rounding short of t_end: a full bar all the same
            self._bar.n = self.total if done >= self.total * (1 - 1e-9) else max(done, 0.0)
            self._bar.set_description_str(text, refresh=False)
            self._bar.refresh()
            return
        frac = self.fraction()
        self._line = f"{100 * frac:3.0f}% | {text}"
        if frac >= self._next_frac - 1e-12 or now - self._printed >= self.every_s:
            self._write_line(now)
            self._next_frac = (math.floor(frac / self.every + 1e-9) + 1) * self.every

    def fraction(self) -> float:
        """The part of the run done, 0 to 1."""
        return min(max(self.done / self.total, 0.0), 1.0) if self.total > 0 else 1.0

    def eta(self):
        """Wall time left, s, at the rate of the chunks that did not compile (None before one)."""
        if self.done >= self.total:
            return 0.0
        return (self.total - self.done) * self._run_s / self._run_done if self._run_done > 0 else None

    def text(self, now=None, cg=None) -> str:
        """The status: head | step rate | CG iterations | wall time | ETA."""
        now = self.clock() if now is None else now
        rate = f"{self._run_steps / self._run_s:6.1f}" if self._run_s > 0 else "    --"
        parts = [self.head.format(done=self.done, total=self.total), f"{rate} {self.rate_unit}"]
        if cg is not None:
            parts.append(f"CG {cg:5.1f} it/step")
        eta = self.eta()
        parts += [f"{now - self.t0:6.1f} s", f"ETA {'--:--' if eta is None else _interval(eta)}"]
        return " | ".join(parts)

    def _write_line(self, now):
        self.file.write(self._line + "\n")
        self.file.flush()
        self._line, self._printed = None, now

    def close(self):
        """End the bar (or write the last status line not yet written)."""
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.close()
        elif self._line is not None:
            self._write_line(self.clock())


def _draws_in_place(file) -> bool:
    """Whether a bar can be redrawn in place on ``file``: a terminal, or a Jupyter kernel."""
    if "ipykernel.zmqshell" in sys.modules:  # tqdm.auto's test for a notebook
        return True
    try:
        return file.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def _interval(s) -> str:
    """A wall time, s, as m:ss or h:mm:ss."""
    m, sec = divmod(int(round(s)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


def clear_runners():
    """Forget every cached :class:`Runner` (their compiled chunks), e.g. to time a cold start."""
    _RUNNERS.clear()
