"""Gradients of whole SPH runs with respect to P, f and theta.

:func:`run_function` turns a fixed-dt scene into a pure function of its physical
parameters, ``q -> History``, that ``jax.grad`` and ``jax.jacfwd`` go through.

Steps run in chunks of ``chunk`` steps inside a ``lax.scan``. With ``checkpoint=True``
each chunk is a ``jax.checkpoint``: reverse mode stores one state per chunk and
recomputes a chunk's steps on the way back. The stored data is then
O(n_chunks x state + chunk x per-step residuals) instead of O(n_steps x per-step
residuals), so long runs fit in memory at about one extra forward pass of cost.

What is differentiated, and what is held fixed:
- The PPE solves are differentiated implicitly (:func:`jslug.pressure.krylov_solve`: a
  ``jax.custom_jvp`` around the warm-started solve whose tangent, and transposed its
  adjoint, is a zero-start ``lax.custom_linear_solve`` with the same operator).
- The neighbour lists (built under ``stop_gradient``), the free-surface flags, the
  rebuild decisions, the wall collisions and the hybrid bookkeeping are discrete.
  They are constants of the derivative. The gradient is therefore that of the run
  with its discrete events as they happened: exact where the events do not change
  within a perturbation. The tests check it against central differences.
- Where the outcome is "at a given travel", the crossing time moves with the
  parameters, and :func:`at_level` differentiates through the interpolation.
- The viscosity nu is held at the scene's value: a scene's ``nu = "auto"`` is resolved
  at its own P, so d/dP does not include the rule's dnu/dP.

The outcomes recorded per chunk end (and at t = 0): time, front position and
velocity, mean axial velocity, kinetic energy, inner length (Sec. 4) and, with the
'monitors' effect, the chunk-mean Eq. (14) pressure at each monitor point.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._optim import minimize
from .diagnostics import make_diagnostics, reference_kernel_sum
from .status import describe_fault, is_overflow
from .driver import FixedDt
from .step import make_step
from .step.types import with_values

PARAMETERS = ("P", "f", "theta")


class History(NamedTuple):
    """Outcomes of a differentiable run, one entry per chunk end plus t = 0 (C + 1,)."""

    t: jax.Array                    # s
    front_position: jax.Array       # m
    front_velocity: jax.Array       # m/s
    mean_axial_velocity: jax.Array  # m/s
    kinetic_energy: jax.Array       # J/m
    inner_length: jax.Array         # m
    monitor_p: jax.Array            # (C + 1, M) chunk-mean Eq. (14) pressure, Pa (row 0: zeros)
    status: jax.Array               # () int32 status bits of the final state (0: every step ok)
    fault: jax.Array                # (3,) int32 first fault (see jslug.step.describe_fault)


def run_function(scene, t_end: float | None = None, *, chunk: int = 25, checkpoint: bool = True):
    """A pure, differentiable function of (P, f, theta) that runs ``scene`` to ``t_end``.

    Args:
        scene: a :class:`jslug.Scene` with a fixed time step.
        t_end: end time, s (default the scene's); a whole number of chunks of steps.
        chunk: steps per chunk (per checkpoint and per recorded sample).
        checkpoint: recompute each chunk in the backward pass instead of storing it.
    Returns:
        (fn, q0): ``fn(q) -> History`` where ``q`` maps any of ``PARAMETERS`` to a scalar
        (missing ones keep the scene's values), and ``q0`` the scene's own values.
        Check ``History.status == 0`` (see :func:`check`): a run that raised a status bit
        froze at its last good state, and its derivative is that of the frozen state.
    """
    scene.validate()
    if scene.solver.adaptive_dt:
        raise ValueError("run_function needs a fixed time step: set solver.adaptive_dt = False "
                         "(the adaptive step's while loop cannot be reverse-differentiated)")
    if not (isinstance(chunk, int) and chunk >= 1):
        raise ValueError(f"chunk (steps per checkpoint) must be a positive integer, got {chunk!r}")
    t_end = scene.t_end if t_end is None else float(t_end)
    n_steps = int(round(t_end / scene.dt))
    if n_steps < 1 or abs(n_steps * scene.dt - t_end) > 1e-9 * t_end:
        raise ValueError(f"t_end = {t_end} s is not a whole number of time steps dt = {scene.dt} s")
    if n_steps % chunk:
        raise ValueError(f"{n_steps} steps to t_end are not a whole number of chunks of {chunk}: "
                         f"choose chunk dividing {n_steps} or another t_end")
    n_chunks = n_steps // chunk
    cfg, prm, x, v, act = scene.build(validate=False)
    init, step = make_step(cfg)
    s_first = jax.jit(init)(x, v, act, prm)
    if is_overflow(s_first.status):
        raise ValueError(f"the initial neighbour search overflows ({describe_fault(s_first.fault)}, "
                         f"needed {dict((k, int(c)) for k, c in s_first.nbr.needed._asdict().items())}): raise solver.max_neighbors, "
                         "column_capacity or ghost_capacity")
    diag = make_diagnostics(cfg, reference_kernel_sum(cfg, s_first))
    n_mon = len(cfg.monitors) if cfg.has("monitors") else 0
    q0 = {"P": float(scene.P), "f": float(scene.f), "theta": float(scene.theta)}
    g0 = float(scene.g)
    dtype = x.dtype

    def params(q):
        unknown = set(q) - set(PARAMETERS)
        if unknown:
            raise ValueError(f"unknown parameter(s) {sorted(unknown)}: differentiable ones are {PARAMETERS}")
        return with_values(prm, g0, dtype, **q)

    def sample(s, pr, mon):
        d = diag(s, pr)
        return (d["time"], d["front_position"], d["front_velocity"], d["mean_axial_velocity"],
                d["kinetic_energy"], d["inner_length"], mon)

    steps = FixedDt().chunk(step, chunk)

    def fn(q) -> History:
        pr = params(q)
        s0 = init(x, v, act, pr)

        def body(s, _):
            s, info = steps(s, pr)
            return s, sample(s, pr, jnp.mean(info.monitor_p, axis=0))
        if checkpoint:
            body = jax.checkpoint(body)
        s, rows = jax.lax.scan(body, s0, None, length=n_chunks)
        first = sample(s0, pr, jnp.zeros((n_mon,), dtype))
        cols = [jnp.concatenate([jnp.asarray(a)[None], b]) for a, b in zip(first, rows)]
        return History(*cols, status=s.status, fault=s.fault)

    return fn, q0


def check(history: History):
    """Raise ``RuntimeError`` with the diagnosis if the run behind ``history`` stopped."""
    if int(history.status) != 0:
        raise RuntimeError(f"the differentiable run stopped: {describe_fault(history.fault)}; its outcomes "
                           "(and their derivatives) are those of the frozen last good state")


def at_level(values, levels, level):
    """``values`` where ``levels`` (increasing through the run) first reaches ``level``.

    Linear interpolation between the two samples that bracket the crossing; it is
    differentiable in both arrays (the crossing time moves with the parameters).
    NaN if ``levels`` never reaches ``level`` after its first sample.
    """
    values, levels = jnp.asarray(values), jnp.asarray(levels)
    hit = levels >= level
    k = jnp.argmax(hit)
    ok = jnp.any(hit) & (k > 0)
    k = jnp.maximum(k, 1)
    y0, y1 = levels[k - 1], levels[k]
    w = (level - y0) / jnp.where(y1 > y0, y1 - y0, 1.0)
    return jnp.where(ok, values[k - 1] + w * (values[k] - values[k - 1]), jnp.nan)


def front_velocity_at_travel(history: History, travel: float):
    """Front velocity when the front has travelled ``travel`` m from its start, m/s."""
    return at_level(history.front_velocity, history.front_position - history.front_position[0], travel)


def fit(scene, target: History, names=("f",), *, t_end=None, chunk: int = 25, x0=None, maxiter: int = 20,
        tol: float = 1e-8, key: str = "front_velocity", scale=None):
    """Fit parameters of ``scene`` so that its ``key`` history matches ``target``'s, through the SPH run.

    Least squares over the chunk samples after t = 0, minimised by ``jaxopt.LBFGS`` with
    gradients of the whole run (checkpointed). Parameters are scaled by their start
    values (``scale``) so that one step size fits P (Pa) and f alike.

    Args:
        target: a :class:`History` of the same sampling (e.g. from another ``run_function``).
        names: parameters to fit, from ``PARAMETERS``.
        x0: start values {name: value} (default the scene's).
    Returns:
        dict: ``values`` (fitted), ``loss_start`` and ``loss`` (final), ``iterations``,
        ``grad_norm`` and ``history`` (the final run's :class:`History`).
    """
    for nm in names:
        if nm not in PARAMETERS:
            raise ValueError(f"unknown parameter {nm!r}: differentiable ones are {PARAMETERS}")
    fn, q0 = run_function(scene, t_end, chunk=chunk)
    start = {nm: float((x0 or {}).get(nm, q0[nm])) for nm in names}
    sc = {nm: (abs(start[nm]) if start[nm] != 0 else 1.0) for nm in names} if scale is None else dict(scale)
    y_t = jnp.asarray(getattr(target, key))[1:]
    n_run = int(round((scene.t_end if t_end is None else float(t_end)) / scene.dt)) // chunk
    if y_t.shape[0] != n_run:
        raise ValueError(f"target has {y_t.shape[0]} samples after t = 0 but this run records {n_run}: "
                         "give a target with the same t_end and chunk")
    if not bool(jnp.all(jnp.isfinite(y_t))):
        raise ValueError(f"target.{key} has non-finite samples: choose another key or t_end")
    norm = jnp.maximum(jnp.mean(y_t * y_t), jnp.finfo(y_t.dtype).tiny)
    misfit = lambda h: jnp.mean((getattr(h, key)[1:] - y_t) ** 2) / norm

    def loss(z):
        return misfit(fn({nm: z[i] * sc[nm] for i, nm in enumerate(names)}))

    # the whole minimisation is one compiled program (outside jit every optimiser step
    # would trace the SPH gradient again)
    z0 = jnp.asarray([start[nm] / sc[nm] for nm in names])
    sol = minimize(loss, z0, maxiter=maxiter, tol=tol)
    z = sol.x
    fitted = {nm: float(z[i] * sc[nm]) for i, nm in enumerate(names)}
    forward = jax.jit(fn)  # one compiled forward run for the start and the fitted values
    loss0 = float(misfit(forward(start)))
    final = forward(fitted)
    return {"values": fitted, "loss_start": loss0, "loss": float(sol.value), "iterations": int(sol.iterations),
            "history": final, "grad_norm": float(sol.error)}
