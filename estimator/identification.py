"""Online model identification from impact records: e, F and the Coulomb friction.

Pure functions of arrays of consecutive records (no state): the tuner keeps the window.
- e: least squares through the origin of the post-impact on the pre-impact laser speed;
- F and f: least squares on both cycle observables, Δt and the impact speed, of cycles whose
  start speed v0+ and end speed the lasers measured (the closed form of eq. 4.9 with
  friction as the model);
- laser speeds are measured at the beam, not at the plate: `speed_at_plate` carries them
  there along the known force (v² = v_b² + 2·a·d).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from estimator._jit import njit
from estimator.partial_loop import cycle_scalar

Array = npt.NDArray[np.float64]


def speed_at_plate(v_beam: float, distance: float, acceleration: float) -> float:
    """Speed at the plate of a sphere seen at v_beam a distance (m) from it, accelerating
    toward it at `acceleration` (m/s², negative: slowing)."""
    v_sq = v_beam * v_beam + 2.0 * acceleration * distance
    return math.sqrt(v_sq) if v_sq > 0.0 else 0.0


def fit_restitution(v_pre: npt.ArrayLike, v_post: npt.ArrayLike) -> float | None:
    """e = Σ v_pre·v_post / Σ v_pre², or None without data."""
    pre = np.asarray(v_pre, dtype=np.float64)
    post = np.asarray(v_post, dtype=np.float64)
    den = float(pre @ pre)
    if pre.size == 0 or den <= 0.0:
        return None
    return min(max(float(pre @ post) / den, 0.0), 0.999)


@dataclass(frozen=True)
class ForceFit:
    force: float  # N
    friction: float  # N
    rms_dt: float  # s, residual of Δt
    n: int


@njit
def _forces(theta: Array, fit_friction: bool, friction_fixed: float) -> tuple[float, float]:
    """θ = (F − f, F + f), the forces of the two phases (along and against the motion): the
    observables see them nearly separately, F and f only in combination; or θ = (F,)."""
    if not fit_friction:
        return theta[0], friction_fixed
    minus, plus = theta[0], max(theta[1], theta[0])
    return 0.5 * (minus + plus), 0.5 * (plus - minus)


@njit
def _residual(
    theta: Array,
    fit_friction: bool,
    friction_fixed: float,
    ts: Array,
    v0: Array,
    dt: Array,
    vi: Array,
    scale_v: float,
    k: float,
    length: float,
    mass: float,
    out: Array,
) -> float:
    """Δt and (weighted) impact-speed residuals of every cycle into out; the cost ½·|r|²."""
    force, friction = _forces(theta, fit_friction, friction_fixed)
    friction = min(friction, 0.95 * force)
    n = ts.size
    cost = 0.0
    for j in range(n):
        d, v, _ = cycle_scalar(ts[j], v0[j], k, force, friction, length, mass)
        out[j] = d - dt[j] if math.isfinite(d) else 1.0
        out[n + j] = scale_v * (v - vi[j] if math.isfinite(v) else 1.0)
        cost += out[j] * out[j] + out[n + j] * out[n + j]
    return 0.5 * cost


@njit
def _clip(x: Array, lower: Array, upper: Array) -> Array:
    """x projected onto the bounds, a new array; a NaN stays NaN (a singular step's cost is
    then NaN, and the step refused, as with np.minimum and np.maximum)."""
    out = x.copy()
    for i in range(x.size):
        if x[i] < lower[i]:
            out[i] = lower[i]
        elif x[i] > upper[i]:
            out[i] = upper[i]
    return out


@njit
def _normal_equations(jac: Array, r: Array) -> tuple[Array, Array]:
    """JᵀJ and Jᵀr by loops: one or two parameters, and `@` would compile numba's BLAS
    wrapper (with its error formatting) into the fit, ~1 s of every cold start."""
    n_res, n_par = jac.shape
    a = np.zeros((n_par, n_par))
    g = np.zeros(n_par)
    for i in range(n_par):
        for j in range(i, n_par):
            s = 0.0
            for q in range(n_res):
                s += jac[q, i] * jac[q, j]
            a[i, j] = a[j, i] = s
        s = 0.0
        for q in range(n_res):
            s += jac[q, i] * r[q]
        g[i] = s
    return a, g


@njit
def _solve(m: Array, b: Array) -> Array:
    """m·x = b by Gaussian elimination with partial pivoting (m is JᵀJ plus its damping: one
    or two rows); np.linalg.solve would compile LAPACK's wrapper, ~3.6 s of every cold
    start, for a 2×2 system."""
    n = b.size
    u = m.copy()
    x = b.copy()
    for c in range(n):
        pivot = c
        for row in range(c + 1, n):
            if abs(u[row, c]) > abs(u[pivot, c]):
                pivot = row
        if pivot != c:
            for col in range(n):
                u[c, col], u[pivot, col] = u[pivot, col], u[c, col]
            x[c], x[pivot] = x[pivot], x[c]
        for row in range(c + 1, n):
            factor = u[row, c] / u[c, c]
            for col in range(c, n):
                u[row, col] -= factor * u[c, col]
            x[row] -= factor * x[c]
    for c in range(n - 1, -1, -1):
        s = x[c]
        for col in range(c + 1, n):
            s -= u[c, col] * x[col]
        x[c] = s / u[c, c]
    return x


@njit
def _levenberg_marquardt(
    x0: Array,
    lower: Array,
    upper: Array,
    max_nfev: int,
    fit_friction: bool,
    friction_fixed: float,
    ts: Array,
    v0: Array,
    dt: Array,
    vi: Array,
    scale_v: float,
    k: float,
    length: float,
    mass: float,
) -> tuple[Array, float]:
    """Bounded Levenberg–Marquardt (Marquardt's diagonal scaling, steps projected onto the
    bounds, forward-difference Jacobian); stops at a relative cost or step change of 1e-8,
    as scipy's least_squares does by default. (x, cost)."""
    n_par, n_res = x0.size, 2 * ts.size
    x = _clip(x0, lower, upper)
    r = np.empty(n_res)
    r_try = np.empty(n_res)
    jac = np.empty((n_res, n_par))
    cost = _residual(x, fit_friction, friction_fixed, ts, v0, dt, vi, scale_v, k, length, mass, r)
    lam = 1e-3
    nfev = 1
    eps = math.sqrt(2.2e-16)
    while nfev < max_nfev:
        for i in range(n_par):
            h = eps * max(abs(x[i]), 1e-12)
            if x[i] + h > upper[i]:
                h = -h
            xh = x.copy()
            xh[i] += h
            _residual(
                xh, fit_friction, friction_fixed, ts, v0, dt, vi, scale_v, k, length, mass, r_try
            )
            for q in range(n_res):
                jac[q, i] = (r_try[q] - r[q]) / h
        a, g = _normal_equations(jac, r)
        g_max = 0.0
        for i in range(n_par):
            g_max = max(g_max, abs(g[i]))
        if cost == 0.0 or g_max == 0.0:  # exact fit, or nowhere to go
            break
        improved = False
        step_small = False
        while nfev < max_nfev:
            m = a.copy()
            for i in range(n_par):
                m[i, i] += lam * max(a[i, i], 1e-300)
            step = _solve(m, -g)
            x_try = _clip(x + step, lower, upper)
            cost_try = _residual(
                x_try, fit_friction, friction_fixed, ts, v0, dt, vi, scale_v, k, length, mass, r_try
            )
            nfev += 1
            moved = 0.0
            for i in range(n_par):
                moved = max(moved, abs(x_try[i] - x[i]) / (1e-8 + abs(x[i])))
            if cost_try < cost:
                gain = (cost - cost_try) / max(cost, 1e-300)
                x = x_try
                r, r_try = r_try, r
                cost = cost_try
                lam = max(lam / 3.0, 1e-12)
                improved = True
                step_small = gain < 1e-8 or moved < 1e-8
                break
            lam *= 4.0
            if moved < 1e-8 or lam > 1e12:
                step_small = True
                break
        if step_small or not improved:
            break
    return x, cost


def fit_force_friction(
    ts: npt.ArrayLike,
    v0: npt.ArrayLike,
    dt: npt.ArrayLike,
    v_impact: npt.ArrayLike,
    *,
    k: float,
    length: float,
    mass: float,
    guess: tuple[float, float],
    fit_friction: bool = True,
    restarts: bool = True,
    max_nfev: int = 100,
) -> ForceFit | None:
    """F and f from cycles (t_s, v0+) → (Δt, impact speed); None if too few cycles.

    The speed residual is weighted by the cycle time over the speed, so that both observables
    count alike; f is bounded to [0, 0.9·F]. restarts: also start from two friction shares
    besides the guess (the cost has long valleys); off, one start from the guess. The fit is
    compiled whole (the tuner runs one after every impact).
    """
    ts_a, v0_a = np.ascontiguousarray(ts, float), np.ascontiguousarray(v0, float)
    dt_a, vi_a = np.ascontiguousarray(dt, float), np.ascontiguousarray(v_impact, float)
    n = ts_a.size
    if n < (2 if fit_friction else 1):
        return None
    mean_dt = float(dt_a.sum()) / n  # not np.mean: its dispatch costs ~5 µs a call, per impact
    scale_v = mean_dt / max(float(vi_a.sum()) / n, 1e-9)
    f0 = max(guess[0], 1e-9)
    fr0 = min(max(guess[1], 0.0), 0.9 * f0)
    if fit_friction:
        # the cost has long valleys: start from the guess and from two friction shares
        starts = [(f0 - fr0, f0 + fr0), (0.9 * f0, 1.1 * f0), (0.7 * f0, 1.3 * f0)]
        starts = starts if restarts else starts[:1]
        lower, upper = np.array([1e-3 * f0] * 2), np.array([1e3 * f0] * 2)
    else:
        starts, lower, upper = [(f0, f0)], np.array([1e-3 * f0]), np.array([1e3 * f0])
    best: tuple[Array, float] | None = None
    good = (1e-6 * mean_dt) ** 2 * n  # cost of a 1 ppm fit: no more starts
    for start in starts:
        x, cost = _levenberg_marquardt(
            np.array(start[: lower.size]),
            lower,
            upper,
            max_nfev,
            fit_friction,
            fr0,
            ts_a,
            v0_a,
            dt_a,
            vi_a,
            scale_v,
            float(k),
            float(length),
            float(mass),
        )
        if not math.isfinite(cost):
            continue
        if best is None or cost < best[1]:
            best = (x, cost)
        if best[1] <= good:
            break
    if best is None:
        return None
    force, friction = _forces(best[0], fit_friction, fr0)
    r = np.empty(2 * n)
    _residual(
        best[0],
        fit_friction,
        fr0,
        ts_a,
        v0_a,
        dt_a,
        vi_a,
        scale_v,
        float(k),
        float(length),
        float(mass),
        r,
    )
    return ForceFit(force, friction, math.sqrt(float(r[:n] @ r[:n]) / n), n)
