"""The holdup coefficient beta: from SPH runs (Sec. 4.2, Eq. 13; Sec. 4.3) and fitted (Sec. 4.1).

- :func:`beta_from_length`: Eq. (13), beta = s / (s - 1) with s the slope of the
  inner slug length against the front travel; as a first-order finite-difference
  series (Fig. 6b) and from a linear fit over a travel window.
- :func:`beta_from_tail`: Sec. 4.3, the volume of the particles upstream of the
  left flow-separation point x_t over the tail length (x_t minus the axial
  coordinate of the last particle), divided by D.
- :func:`fit_beta` / :func:`fit_beta_batch`: beta (and optionally an effective P
  or f) such that the 1D model's front velocity matches an SPH history u(x)
  (closed form, corrected B2) or u(t) (the ODE of :mod:`jslug.oned`), by
  Levenberg-Marquardt (a gradient-based least-squares method: each
  iteration is a damped Gauss-Newton step built from the residuals' Jacobian,
  which jax differentiates through the model) on a least-squares loss. beta = beta_max sigmoid(phi), P and f are
  P0 exp(phi): kept in range by the parameterisation, never clipped. beta_max =
  L0 / (L0 + x_max) < 1 is the largest beta whose slug still exists at the
  largest travel x_max in the data (larger ones are used up before, Eq. B3).

All accept a :class:`jslug.Result` or plain arrays. Front positions from a
Result are the travel ``front_position - front_position[0]`` (the paper's
L_pipe); plain arrays are taken as the travel already. Windows are travel ranges, m.
"""
from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import oned
from ._optim import least_squares, spd_solve

FREE_NAMES = ("beta", "P", "f")


class HoldupError(ValueError):
    """Bad input to a holdup estimate or fit; the message names the argument."""


# ----------------------------------------------------------------------------- inputs
def _is_result(obj) -> bool:
    return hasattr(obj, "diagnostics") and hasattr(obj, "scene")


def model_parameters(result) -> dict:
    """1D-model parameters of a result's scene: dict(P=Pa, L0=m, f=1, D=m, rho=kg/m^3, theta=rad).

    P is 0 when 'drive' is not among the scene's effects, f is 0 without 'friction',
    theta is 0 without 'gravity'. L0 is the total length of the scene's blocks (one
    block: its length); a scene without blocks uses N V / D. Raises HoldupError when
    the scene has no conduit diameter D.
    """
    return scene_parameters(result.scene, result.snapshots)


def scene_parameters(sc, snapshots=None) -> dict:
    """1D-model parameters of a scene (as :func:`model_parameters`); a scene without blocks
    needs ``snapshots`` (a result's) for its initial particle count."""
    effects = tuple(sc.effects)
    if sc.D is None:
        raise HoldupError(f"scene {sc.name!r} has no conduit diameter D: the 1D model needs one")
    if sc.blocks and sc.positions is None:
        L0 = float(sum(b.length for b in sc.blocks))
    else:
        snaps = snapshots or {}
        if "active" not in snaps or len(snaps["active"]) == 0:
            raise HoldupError("cannot tell the initial slug length L0: the scene has no blocks and the "
                              "result no snapshots; pass L0= explicitly")
        n0 = int(np.sum(snaps["active"][0]))
        L0 = n0 * sc.volume_per_particle / float(sc.D)
    return {"P": float(sc.P) if "drive" in effects else 0.0, "L0": L0,
            "f": float(sc.f) if "friction" in effects else 0.0, "D": float(sc.D), "rho": float(sc.rho),
            "theta": float(sc.theta) if "gravity" in effects else 0.0}


def front_history(result) -> dict:
    """Front history of a result: dict(t=s, x=travel m, u=front velocity m/s, inner_length=m).

    The travel is ``front_position - front_position[0]``.
    """
    dg = result.diagnostics
    for k in ("time", "front_position", "front_velocity"):
        if k not in dg or len(dg[k]) == 0:
            raise HoldupError(f"result has no diagnostics[{k!r}]: was it produced by jslug.simulate?")
    fp = np.asarray(dg["front_position"], float)
    return {"t": np.asarray(dg["time"], float), "x": fp - fp[0], "u": np.asarray(dg["front_velocity"], float),
            "inner_length": np.asarray(dg.get("inner_length", np.full(fp.shape, np.nan)), float)}


def _vector(name, a, n=None, allow_nan=False):
    a = np.asarray(a, dtype=float)
    if a.ndim != 1:
        raise HoldupError(f"{name} must be a 1D array, got shape {a.shape}")
    if a.size == 0:
        raise HoldupError(f"{name} is empty")
    if n is not None and a.size != n:
        raise HoldupError(f"{name} has {a.size} values but front_position has {n}: they must match")
    if not allow_nan and not np.all(np.isfinite(a)):
        bad = int(np.flatnonzero(~np.isfinite(a))[0])
        raise HoldupError(f"{name} holds NaN or Inf (first at index {bad}); select the valid samples "
                          f"(or a window) before estimating beta")
    return a


def window_mask(x, window, name="window"):
    if window is None:
        return np.ones(x.shape, bool)
    try:
        lo, hi = (float(window[0]), float(window[1]))
    except (TypeError, IndexError, ValueError):
        raise HoldupError(f"{name} must be (x_min, x_max) in m of front travel, got {window!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise HoldupError(f"{name} = {window!r} must satisfy x_min < x_max, both finite (m of front travel)")
    return (x >= lo) & (x <= hi)


def _monotone(name, x):
    dx = np.diff(x)
    if np.any(dx < 0):
        k = int(np.flatnonzero(dx < 0)[0])
        raise HoldupError(f"{name} must not decrease (the front travels forward): x[{k + 1}] = {x[k + 1]:.6g} "
                          f"< x[{k}] = {x[k]:.6g}")


# ----------------------------------------------------------------------------- Eq. (13)
class LengthEstimate(NamedTuple):
    """beta from the slope of the inner length against the front travel (Eq. 13).

    beta, stderr: from the linear fit over the window.  slope (1), intercept (m): the fit.
    x_mid: (n-1,) midpoints of the samples, m.  beta_series: (n-1,) first-order finite
    differences through Eq. (13) (NaN where the front did not move).  window: the travel
    range of the samples used (smallest, largest), m.  n_points: their number.
    """

    beta: float
    stderr: float
    slope: float
    intercept: float
    x_mid: np.ndarray
    beta_series: np.ndarray
    window: tuple
    n_points: int


def _beta_of_slope(s):
    return s / (s - 1.0)


def beta_from_length(front_position, inner_length=None, *, window=None) -> LengthEstimate:
    """Holdup coefficient from the inner slug length, Eq. (13): beta = s / (s - 1), s = dL/dx.

    Args:
        front_position: a :class:`jslug.Result`, or (n,) front travel, m.
        inner_length: (n,) inner slug length x_f - x_t, m (taken from the Result if omitted).
        window: (x_min, x_max) travel range of the linear fit, m; default all samples.
    """
    if _is_result(front_position):
        h = front_history(front_position)
        x, L = h["x"], h["inner_length"] if inner_length is None else inner_length
    else:
        if inner_length is None:
            raise HoldupError("inner_length is required when front_position is an array")
        x = front_position
        L = inner_length
    x = _vector("front_position", x)
    L = _vector("inner_length", L, n=x.size)
    _monotone("front_position", x)
    sel = window_mask(x, window)
    if sel.sum() < 3 or np.ptp(x[sel]) <= 0:
        raise HoldupError(f"window {window!r} holds {int(sel.sum())} samples over a travel of "
                          f"{np.ptp(x[sel]) if sel.any() else 0:.3g} m: need at least 3 at distinct positions")
    xs, Ls = x[sel], L[sel]
    A = np.stack([xs, np.ones_like(xs)], axis=1)
    coef, *_ = np.linalg.lstsq(A, Ls, rcond=None)
    slope, intercept = float(coef[0]), float(coef[1])
    r = Ls - A @ coef
    dof = max(xs.size - 2, 1)
    cov = (r @ r / dof) * np.linalg.inv(A.T @ A)
    s_err = math.sqrt(max(cov[0, 0], 0.0))
    beta = _beta_of_slope(slope)
    stderr = s_err / (slope - 1.0) ** 2  # |d beta / d s| = 1 / (s - 1)^2
    dx = np.diff(x)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_k = np.where(dx > 0, np.diff(L) / np.where(dx > 0, dx, 1.0), np.nan)
    return LengthEstimate(beta=float(beta), stderr=float(stderr), slope=slope, intercept=intercept,
                          x_mid=0.5 * (x[1:] + x[:-1]), beta_series=_beta_of_slope(s_k),
                          window=(float(xs.min()), float(xs.max())),
                          n_points=int(xs.size))


# ----------------------------------------------------------------------------- Sec. 4.3
class TailEstimate(NamedTuple):
    """beta from the tail depth (Sec. 4.3), one value per output (all (M,) arrays).

    beta: n_behind V / (D tail_length) (NaN where there is no tail yet: x_t undefined or
    tail_length <= 0).  n_behind: particles upstream of x_t.  tail_length: x_t - s_min, m.
    x: front travel, m (NaN when not given).  t: time, s (NaN when not given).
    """

    beta: np.ndarray
    n_behind: np.ndarray
    tail_length: np.ndarray
    x: np.ndarray
    t: np.ndarray


def beta_from_tail(source, x_t=None, *, V=None, D=None, active=None, travel=None, time=None) -> TailEstimate:
    """Holdup coefficient from the depth of the tail, Sec. 4.3.

    Count the particles upstream of the left flow-separation point x_t, multiply by
    the particle volume V and divide by D times the tail length (x_t minus the
    smallest axial coordinate of the particles). Detached particles count: they are
    liquid left behind too.

    Args:
        source: a :class:`jslug.Result` (its snapshots, diagnostics and scene give
            everything), or (M, N) axial coordinates of the particles, m, or (M, N, 2)
            positions in a straight pipe (axis x).
        x_t: (M,) left flow-separation points, m (array input).
        V: particle volume, m^2.  D: conduit height, m.  active: (M, N) bool mask (default all).
        travel, time: (M,) front travel (m) and times (s), carried into the result.
    """
    if _is_result(source):
        res = source
        snaps = res.snapshots or {}
        if "x" not in snaps or len(snaps["x"]) == 0:
            raise HoldupError("the result holds no particle snapshots (simulate(..., snapshots=True) keeps them)")
        pos = np.asarray(snaps["x"], float)
        conduit = res.scene.conduit
        if conduit is None:
            s = pos[..., 0]
        else:
            s = np.asarray(conduit.axial(pos.reshape(-1, 2))).reshape(pos.shape[:2])
        h = front_history(res)
        if len(h["t"]) != len(pos):
            raise HoldupError(f"result has {len(pos)} snapshots but {len(h['t'])} diagnostics rows")
        x_t = np.asarray(res.diagnostics["x_t"], float)
        V, D = res.scene.volume_per_particle, float(res.scene.D)
        active = np.asarray(snaps.get("active", np.ones(s.shape, bool)), bool)
        travel, time = h["x"], h["t"]
    else:
        s = np.asarray(source, float)
        if s.ndim == 3 and s.shape[-1] == 2:
            s = s[..., 0]
        if s.ndim != 2:
            raise HoldupError(f"source must be a Result, (M, N) axial coordinates or (M, N, 2) positions; "
                              f"got shape {s.shape}")
        if x_t is None or V is None or D is None:
            raise HoldupError("with array input, x_t, V (particle volume, m^2) and D (m) are required")
        x_t = _vector("x_t", x_t, allow_nan=True)
        if x_t.size != s.shape[0]:
            raise HoldupError(f"x_t has {x_t.size} values for {s.shape[0]} outputs")
        active = np.ones(s.shape, bool) if active is None else np.asarray(active, bool)
        if active.shape != s.shape:
            raise HoldupError(f"active has shape {active.shape}, positions {s.shape}")
    if not (V > 0 and D > 0):
        raise HoldupError(f"V = {V!r} and D = {D!r} must be positive")
    M = s.shape[0]
    ok_s = active & np.isfinite(s)
    s_min = np.min(np.where(ok_s, s, np.inf), axis=1)
    behind = ok_s & (s < x_t[:, None])
    n_behind = behind.sum(axis=1)
    tail = x_t - s_min
    good = np.isfinite(tail) & (tail > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        beta = np.where(good, n_behind * V / (D * np.where(good, tail, 1.0)), np.nan)
    nan = np.full(M, np.nan)
    return TailEstimate(beta=beta, n_behind=n_behind, tail_length=np.where(good, tail, np.nan),
                        x=nan if travel is None else np.asarray(travel, float),
                        t=nan if time is None else np.asarray(time, float))


# ----------------------------------------------------------------------------- fitting
class FitResult(NamedTuple):
    """Outcome of :func:`fit_beta` (scalars) or :func:`fit_beta_batch` ((B,) arrays).

    beta, P (Pa), f: fitted values (the nominal ones for parameters not in ``free``).
    beta_stderr, P_stderr, f_stderr: standard errors from the curvature of the loss
        (Gauss-Newton, s^2 (J^T J)^-1 with s^2 = RSS / (n - p)); 0 for fixed parameters.
    residual_rms: RMS of u_model - u_data over the window, m/s.
    noise_rms: velocity noise of the data in the window, m/s (:func:`velocity_noise`).
    loss: final loss (mean squared residual over u_scale^2 / 2).
    iterations: Levenberg-Marquardt iterations.  converged: it stopped (gradient norm below
        tol or step below xtol) before maxiter, with finite values.
    n_points: samples in the window.  free: names of the fitted parameters.  against: 'x' or 't'.
    """

    beta: object
    beta_stderr: object
    P: object
    P_stderr: object
    f: object
    f_stderr: object
    residual_rms: object
    noise_rms: object
    loss: object
    iterations: object
    converged: object
    n_points: object
    free: tuple
    against: str


def velocity_noise(u, mask=None):
    """RMS noise of a sampled signal: the RMS of its third differences over sqrt(20).

    For white noise of variance sigma^2 on a smooth trend, third differences have
    variance 20 sigma^2 and cancel the trend up to its third derivative times the
    sample spacing cubed. Only differences of four consecutive samples inside
    ``mask`` count. A trend that curves sharply between samples inflates it.
    """
    u = jnp.asarray(u)
    m = jnp.ones(u.shape, bool) if mask is None else jnp.asarray(mask, bool)
    d3 = u[3:] - 3.0 * u[2:-1] + 3.0 * u[1:-2] - u[:-3]
    w = (m[3:] & m[2:-1] & m[1:-2] & m[:-3]).astype(u.dtype)
    return jnp.sqrt(jnp.sum(w * d3 * d3) / jnp.maximum(jnp.sum(w), 1.0) / 20.0)


def _model(nat, x, t, consts, use_ode, n_steps):
    """Front velocity of the 1D model at the samples: (B2) in x, or the ODE's u(t)."""
    beta, P, f = nat
    L0, D, rho, theta = consts
    if not use_ode:
        return oned.holdup_velocity(x, P=P, L0=L0, f=f, D=D, beta=beta, rho=rho)
    sol = oned.integrate(P=P, L0=L0, f=f, D=D, beta=beta, theta=theta, rho=rho, t_end=jnp.max(t),
                         n_steps=n_steps, min_length=0.02 * L0)
    return jnp.interp(t, sol.t, sol.u)


def _fit_core(x, u, t, w, nominal, consts, beta0, mask, *, use_ode, n_steps, maxiter, tol, xtol):
    """One fit (pure, vmappable): returns a dict of arrays. mask: (3,) bool, which of FREE_NAMES are fitted."""
    P0, f0 = nominal
    wsum = jnp.maximum(jnp.sum(w), 1.0)
    u_scale = jnp.maximum(jnp.max(jnp.abs(u) * w), 1e-12)

    # the data show a slug still there at their largest travel: beta < L0 / (L0 + x_max)
    beta_max = consts[0] / (consts[0] + jnp.max(jnp.where(w > 0, x, 0.0)))

    def natural(phi):
        beta = beta_max * jax.nn.sigmoid(phi[0])
        P = jnp.where(mask[1], P0 * jnp.exp(phi[1]), P0)
        f = jnp.where(mask[2], f0 * jnp.exp(phi[2]), f0)
        return jnp.stack([beta, P, f])

    def residual_nat(nat):
        um = _model(nat, x, t, consts, use_ode, n_steps)
        # a model slug used up before the last sample (possible on the u(t) route) is
        # NaN there: a large constant residual (zero gradient) makes the solver back off
        um = jnp.where(jnp.isfinite(um), um, u + 10.0 * u_scale)
        return jnp.where(w > 0, um - u, 0.0)

    def scaled_residual(phi):
        return jnp.sqrt(w / wsum) * residual_nat(natural(phi)) / u_scale

    def loss(phi):
        r = scaled_residual(phi)
        return 0.5 * jnp.sum(r * r)

    b0 = jnp.minimum(beta0, 0.5 * beta_max) / beta_max
    phi0 = jnp.stack([jnp.log(b0) - jnp.log1p(-b0), jnp.zeros_like(beta0), jnp.zeros_like(beta0)])
    sol = least_squares(scaled_residual, phi0, maxiter=maxiter, tol=tol, gtol=tol, xtol=xtol)
    phi = sol.x
    nat = natural(phi)
    r = residual_nat(nat)
    # curvature of the least-squares loss (Gauss-Newton) in the natural parameters
    J = jax.jacfwd(residual_nat)(nat) * jnp.sqrt(w)[:, None]
    J = J * mask[None, :]
    JTJ = J.T @ J + jnp.diag(jnp.where(mask, 0.0, 1.0))
    n_free = jnp.sum(mask)
    s2 = jnp.sum(w * r * r) / jnp.maximum(wsum - n_free, 1.0)
    # the diagonal of JTJ^-1, one factorisation for all columns (no LAPACK call in a batched fit)
    inv_diag = jnp.diag(spd_solve(JTJ, jnp.eye(JTJ.shape[0], dtype=JTJ.dtype)))
    se = jnp.where(mask, jnp.sqrt(jnp.maximum(s2 * inv_diag, 0.0)), 0.0)
    final_loss = loss(phi)
    return {"beta": nat[0], "P": nat[1], "f": nat[2], "beta_stderr": se[0], "P_stderr": se[1], "f_stderr": se[2],
            "residual_rms": jnp.sqrt(jnp.sum(w * r * r) / wsum), "noise_rms": velocity_noise(u, w > 0),
            "loss": final_loss, "iterations": sol.iterations,
            "converged": (sol.iterations < maxiter) & jnp.isfinite(final_loss) & jnp.all(jnp.isfinite(phi)),
            "n_points": jnp.sum(w > 0)}


# histories are padded (weight 0) to one of a few lengths, so that fits of different
# lengths and with different free parameters share one compilation
_MIN_BUCKET = 64


def _bucket(n: int) -> int:
    return max(_MIN_BUCKET, 1 << (int(n) - 1).bit_length())


@partial(jax.jit, static_argnames=("use_ode", "n_steps", "maxiter", "tol", "xtol", "batched"))
def _fit_jit(x, u, t, w, nominal, consts, beta0, mask, *, use_ode, n_steps, maxiter, tol, xtol, batched):
    core = partial(_fit_core, use_ode=use_ode, n_steps=n_steps, maxiter=maxiter, tol=tol, xtol=xtol)
    if batched:
        return jax.vmap(core, in_axes=(0, 0, 0, 0, 0, None, 0, None))(x, u, t, w, nominal, consts, beta0, mask)
    return core(x, u, t, w, nominal, consts, beta0, mask)


def compiled_fits() -> int:
    """How many fit programs are compiled (one per shape bucket and option set): a batch of
    fits of one shape compiles once."""
    return _fit_jit._cache_size()


def _padded(x, u, t, w):
    """Pad (..., n) histories to the bucket length: padding repeats the last sample with weight 0."""
    n = x.shape[-1]
    m = _bucket(n)
    if m == n:
        return x, u, t, w
    rep = lambda a: np.concatenate([a, np.repeat(a[..., -1:], m - n, axis=-1)], axis=-1)
    return rep(x), rep(u), rep(t), np.concatenate([w, np.zeros(w.shape[:-1] + (m - n,))], axis=-1)


def _run_fit(x, u, t, w, nominal, consts, beta0, free, *, use_ode, n_steps, maxiter, tol, xtol):
    """Pad (..., n) histories to their bucket and run the jitted fit (batched when x is 2D)."""
    x, u, t, w = _padded(x, u, t, w)
    return _fit_jit(jnp.asarray(x), jnp.asarray(u), jnp.asarray(t), jnp.asarray(w), jnp.asarray(nominal, float),
                    jnp.asarray(consts, float), jnp.asarray(beta0, float),
                    jnp.asarray([n in free for n in FREE_NAMES]), use_ode=use_ode, n_steps=int(n_steps),
                    maxiter=int(maxiter), tol=float(tol), xtol=float(xtol), batched=np.ndim(x) == 2)


def _check_free(free):
    if isinstance(free, str):
        free = (free,)
    free = tuple(free)
    unknown = [n for n in free if n not in FREE_NAMES]
    if unknown or "beta" not in free or len(set(free)) != len(free):
        raise HoldupError(f"free = {free!r}: must contain 'beta' and may add 'P' and/or 'f' "
                          f"(names from {FREE_NAMES})")
    return tuple(n for n in FREE_NAMES if n in free)


def _check_positive(name, v, allow_zero=False):
    v = np.asarray(v, float)
    ok = np.all(np.isfinite(v)) and (np.all(v >= 0) if allow_zero else np.all(v > 0))
    if not ok:
        shown = float(v) if v.size == 1 else v.tolist()  # a number, not numpy's array(...) repr
        raise HoldupError(f"{name} = {shown!r} must be {'non-negative' if allow_zero else 'positive'} and finite")
    return v


def _prepare(x, u, t, window, name_sfx=""):
    x = _vector("front_position" + name_sfx, x)
    u = _vector("front_velocity" + name_sfx, u, n=x.size)
    _monotone("front_position" + name_sfx, x)
    if t is not None:
        t = _vector("time" + name_sfx, t, n=x.size)
        if np.any(np.diff(t) <= 0):
            raise HoldupError(f"time{name_sfx} must increase strictly")
        if t[0] < 0:
            raise HoldupError(f"time{name_sfx} starts at {t[0]:.6g} s < 0: the slug starts from rest at t = 0")
    w = window_mask(x, window).astype(float)
    return x, u, (np.zeros_like(x) if t is None else t), w


def _resolve(data, u, t, params):
    if _is_result(data):
        h = front_history(data)
        prm = model_parameters(data)
        prm.update({k: v for k, v in params.items() if v is not None})
        return h["x"], h["u"], h["t"] if t is None else t, prm
    if u is None:
        raise HoldupError("front_velocity u is required when the first argument is an array of positions")
    missing = [k for k in ("P", "L0", "f", "D") if params.get(k) is None]
    if missing:
        raise HoldupError(f"{', '.join(missing)} required with array input (the 1D model's parameters)")
    prm = {k: v for k, v in params.items() if v is not None}
    prm.setdefault("rho", 1000.0)
    prm.setdefault("theta", 0.0)
    return data, u, t, prm


def _validate_params(prm, free):
    _check_positive("P (driving pressure, Pa)", prm["P"])
    _check_positive("L0 (initial slug length, m)", prm["L0"])
    _check_positive("D (diameter, m)", prm["D"])
    _check_positive("rho (density, kg/m^3)", prm["rho"])
    _check_positive("f (friction factor)", prm["f"], allow_zero="f" not in free)
    if not np.isfinite(prm["theta"]):
        raise HoldupError(f"theta = {prm['theta']!r} must be finite (rad)")


def fit_beta(data, u=None, *, t=None, P=None, L0=None, f=None, D=None, rho=None, theta=None, window=None,
             free=("beta",), beta0=0.05, against=None, n_steps=2000, maxiter=100, tol=1e-10,
             xtol=1e-8) -> FitResult:
    """Fit the holdup coefficient beta (and optionally an effective P and/or f) to a front history.

    The loss is (1/2) mean over the window of ((u_model - u_data) / u_scale)^2, u_scale the
    largest |u| in the window; minimised by Levenberg-Marquardt in phi with beta = beta_max sigmoid(phi_beta)
    (module docstring; a guess beta0 above beta_max / 2 starts at beta_max / 2),
    P = P_nominal exp(phi_P), f = f_nominal exp(phi_f). u_model is the corrected (B2) at the
    samples' travel (against='x', horizontal pipes) or the ODE's u(t) at their times
    (against='t', or any inclined pipe: :func:`jslug.oned.integrate` with n_steps RK4 steps).

    Args:
        data: a :class:`jslug.Result` (history and parameters from it), or (n,) front travel, m.
        u: (n,) front velocity, m/s (array input).  t: (n,) times, s (needed for against='t').
        P, L0, f, D, rho, theta: model parameters (Pa, m, 1, m, kg/m^3, rad); with a Result
            they override the scene's.
        window: (x_min, x_max) travel range used, m; default all samples.
        free: parameters to fit: ('beta',), ('beta', 'P'), ('beta', 'f') or all three.
        beta0: starting guess, 0 < beta0 < 1.  against: 'x' or 't' (default 'x' when horizontal).
        n_steps: RK4 steps of the ODE (u(t) route).  maxiter: iteration cap.
        tol, xtol: stop when the loss gradient norm is below tol or the step below xtol.
    Returns:
        :class:`FitResult` with Python floats.
    """
    free = _check_free(free)
    x, u, t, prm = _resolve(data, u, t, dict(P=P, L0=L0, f=f, D=D, rho=rho, theta=theta))
    against, use_ode = _route(against, prm, t)
    _validate_params(prm, free)
    b0 = float(beta0)
    if not (0.0 < b0 < 1.0):
        raise HoldupError(f"beta0 = {beta0!r} must lie in (0, 1)")
    x, u, tt, w = _prepare(x, u, t, window)
    _enough(w, free, window, x)
    out = _run_fit(x, u, tt, w, [prm["P"], prm["f"]], [prm["L0"], prm["D"], prm["rho"], prm["theta"]], b0,
                   free, use_ode=use_ode, n_steps=n_steps, maxiter=maxiter, tol=tol, xtol=xtol)
    vals = {k: (bool(v) if k == "converged" else int(v) if k in ("iterations", "n_points") else float(v))
            for k, v in out.items()}
    return FitResult(free=free, against=against, **vals)


def _route(against, prm, t):
    inclined = float(prm.get("theta", 0.0)) != 0.0
    if against is None:
        against = "t" if inclined else "x"
    if against not in ("x", "t"):
        raise HoldupError(f"against = {against!r}: use 'x' (u against travel) or 't' (u against time)")
    if inclined and against == "x":
        raise HoldupError("an inclined pipe (theta != 0) has no closed form: fit against='t' with the times t=")
    if against == "t" and t is None:
        raise HoldupError("against='t' needs the times t= of the samples")
    return against, against == "t"


def _enough(w, free, window, x=None):
    n = int(np.sum(w > 0))
    if n < len(free) + 2:
        need = f"need at least {len(free) + 2} to fit {len(free)} parameter(s) and estimate their errors"
        travel = f" (front travel {np.min(x):.3g} to {np.max(x):.3g} m)" if x is not None and np.size(x) else ""
        if window is None:
            raise HoldupError(f"the front history holds {n} samples{travel}: {need}; run longer (t_end) or "
                              f"output more often (a shorter output_interval)")
        raise HoldupError(f"window {tuple(float(c) for c in window)} m holds {n} samples of the history's "
                          f"{np.size(w)}{travel}: {need}; widen the window or run longer")


def fit_beta_batch(x, u, *, t=None, P, L0, f, D, rho=1000.0, theta=0.0, window=None, free=("beta",),
                   beta0=0.05, against=None, n_steps=2000, maxiter=100, tol=1e-10, xtol=1e-8) -> FitResult:
    """Fit many front histories at once (vmap; one compilation per route and padded length).

    Args:
        x, u: (B, n) front travel (m) and velocity (m/s), one history per row.
        t: (B, n) times, s (for against='t').
        P, f: nominal driving pressure (Pa) and friction factor, scalars or (B,) arrays.
        L0, D, rho, theta: shared scalars.  beta0: scalar or (B,) starting guesses.
        window: one travel window for all rows.  Others as :func:`fit_beta`.
    Returns:
        :class:`FitResult` of (B,) numpy arrays.
    """
    free = _check_free(free)
    x = np.asarray(x, float)
    u = np.asarray(u, float)
    if x.ndim != 2 or u.shape != x.shape:
        raise HoldupError(f"x and u must be (B, n) arrays of the same shape; got {x.shape} and {u.shape}")
    B = x.shape[0]
    prm = {"P": P, "L0": L0, "f": f, "D": D, "rho": rho, "theta": theta}
    against, use_ode = _route(against, prm, t)
    Pv = np.broadcast_to(np.asarray(P, float), (B,))
    fv = np.broadcast_to(np.asarray(f, float), (B,))
    b0 = np.broadcast_to(np.asarray(beta0, float), (B,))
    _validate_params(dict(prm, P=Pv, f=fv), free)
    if not np.all((b0 > 0) & (b0 < 1)):
        raise HoldupError(f"beta0 must lie in (0, 1), got {beta0!r}")
    tb = None if t is None else np.asarray(t, float)
    if tb is not None and tb.shape != x.shape:
        raise HoldupError(f"t must have the shape of x {x.shape}, got {tb.shape}")
    rows = [_prepare(x[b], u[b], None if tb is None else tb[b], window, name_sfx=f"[{b}]")
            for b in range(B)]
    for r_ in rows:
        _enough(r_[3], free, window)
    out = _run_fit(*(np.stack([r_[k] for r_ in rows]) for k in range(4)), np.stack([Pv, fv], axis=1),
                   [L0, D, rho, theta], b0, free, use_ode=use_ode, n_steps=n_steps, maxiter=maxiter, tol=tol,
                   xtol=xtol)
    vals = {k: np.asarray(v) for k, v in out.items()}
    return FitResult(free=free, against=against, **vals)
