"""The post-impact velocity estimator (thesis §4.2.3): v0+ from the measured Δt and t_s.

For a fixed t_s, Δt(v0+) has two branches (Figs. 4.7/4.8). Below v* the sphere turns back
before the spring (case 1) and Δt grows with v0+; from v* on it compresses the spring and Δt
falls (for friction up to ~0.4·F; beyond, the bracket search below still finds a root). v* is
where t_c1(v0+) = t_s, in closed form from the quadratic of eq. 4.10. Region B: one branch holds
the measured Δt (branch "unique"); region A: both do, and the spring-contact flag (or, without
one, the root nearer a prior such as the model's prediction) picks "high" (spring compressed)
or "low". Infeasible (Δt, t_s), from noise: the nearest feasible estimate, flagged; never NaN,
never an exception. Compiled scalar core, a vectorised loop over it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from estimator._jit import njit, njit_parallel, prange
from estimator.partial_loop import Plant, cycle_scalar

Array = npt.NDArray[np.float64]
Branch = Literal["unique", "low", "high"]
BRANCHES: tuple[Branch, Branch, Branch] = ("unique", "low", "high")
CONTACT_UNKNOWN, CONTACT_NO, CONTACT_YES = -1, 0, 1
_V_CAP_FACTOR = 1e3  # the high branch is searched up to this many √(2aL)
_NEVER_S = 1e6


@njit
def _residual(
    v: float, dt: float, ts: float, k: float, F: float, f: float, L: float, m: float
) -> float:
    """Δt(t_s, v) − dt; a sphere that never returns (case 0) counts as Δt = _NEVER_S, a
    finite stand-in for ∞ that keeps Brent's interpolation arithmetic finite."""
    d, _, _ = cycle_scalar(ts, v, k, F, f, L, m)
    return (_NEVER_S if math.isnan(d) else d) - dt


@njit
def _brent(
    lo: float,
    hi: float,
    g_lo: float,
    g_hi: float,
    dt: float,
    ts: float,
    k: float,
    F: float,
    f: float,
    L: float,
    m: float,
) -> float:
    """Root of the residual in [lo, hi] with g_lo, g_hi of opposite signs (Brent, 1973).
    Not shared with the exact kernel's Brent: numba (0.68) caches no function that takes
    another compiled function as an argument, so every process would compile both anew."""
    a, b, fa, fb = lo, hi, g_lo, g_hi
    c, fc = a, fa
    d = e = b - a
    for _ in range(200):
        if fb * fc > 0.0:
            c, fc = a, fa
            d = e = b - a
        if abs(fc) < abs(fb):
            a, b, c = b, c, b
            fa, fb, fc = fb, fc, fb
        tol = 1e-13 * abs(b) + 1e-300  # v0+ to ~1e-13: far inside the 1e-9 goal
        half = 0.5 * (c - b)
        if abs(half) <= tol or fb == 0.0:
            return b
        if abs(e) >= tol and abs(fa) > abs(fb):
            s = fb / fa
            if a == c:
                p, q = 2.0 * half * s, 1.0 - s
            else:
                q0, r = fa / fc, fb / fc
                p = s * (2.0 * half * q0 * (q0 - r) - (b - a) * (r - 1.0))
                q = (q0 - 1.0) * (r - 1.0) * (s - 1.0)
            if p > 0.0:
                q = -q
            else:
                p = -p
            if 2.0 * p < min(3.0 * half * q - abs(tol * q), abs(e * q)):
                e, d = d, p / q
            else:
                d = e = half
        else:
            d = e = half
        a, fa = b, fb
        b += d if abs(d) > tol else math.copysign(tol, half)
        fb = _residual(b, dt, ts, k, F, f, L, m)
    return b


@njit
def _scan_spring_side(
    dt: float,
    ts: float,
    v_star: float,
    prior: float,
    v_scale: float,
    k: float,
    F: float,
    f: float,
    L: float,
    m: float,
) -> tuple[float, int]:
    """Every sign change of the residual on a geometric grid over [v*, cap], refined; the
    root nearest the prior (the fastest without one) and how many there were."""
    v_lo = max(v_star, 1e-4 * v_scale)
    a, g_a = v_lo, _residual(v_lo, dt, ts, k, F, f, L, m)
    best, n_roots = math.nan, 0
    while a < _V_CAP_FACTOR * v_scale:
        b = a * 1.15
        g_b = _residual(b, dt, ts, k, F, f, L, m)
        if g_a == 0.0 or g_a * g_b < 0.0:
            root = a if g_a == 0.0 else _brent(a, b, g_a, g_b, dt, ts, k, F, f, L, m)
            n_roots += 1
            if math.isnan(best) or (
                abs(root - prior) < abs(best - prior) if not math.isnan(prior) else root > best
            ):
                best = root
        a, g_a = b, g_b
    return best, n_roots


@njit
def _v_star(ts: float, F: float, f: float, L: float, m: float) -> float:
    """v0+ at which t_c1 = t_s: below it the sphere turns before the spring (0: never)."""
    a1, a2 = (F - f) / m, (F + f) / m
    s = a1 + a2
    num = 2.0 * a2 * L - a1 * s * ts * ts
    if num <= 0.0:
        return 0.0
    return num / (math.sqrt(a2 * (s * ts * ts + 2.0 * L)) + s * ts)


@njit
def estimate_scalar(
    dt: float,
    ts: float,
    contact: int,
    prior: float,
    k: float,
    F: float,
    f: float,
    L: float,
    m: float,
) -> tuple[float, int, int, bool]:
    """(v0+ m/s, case, branch index into BRANCHES, feasible) for one measurement.

    contact: CONTACT_YES / CONTACT_NO / CONTACT_UNKNOWN; prior: a v0+ guess (NaN: none)
    that picks the root in region A when the contact is unknown.
    """
    bad_input = not (math.isfinite(dt) and dt >= 0.0 and math.isfinite(ts) and ts >= 0.0)
    if not (math.isfinite(dt) and dt >= 0.0):
        dt = 0.0  # no such cycle: the nearest feasible one below
    if not (math.isfinite(ts) and ts >= 0.0):
        ts = 0.0
    v_star = _v_star(ts, F, f, L, m)
    # low branch [0, v*): Δt increases with v0+, so the ends' signs tell if it holds a root
    g0 = _residual(0.0, dt, ts, k, F, f, L, m)
    g_star = _residual(v_star, dt, ts, k, F, f, L, m)
    in_low = v_star > 0.0 and g0 <= 0.0 <= g_star
    # high branch [v*, ∞): Δt falls; grow the bracket until Δt drops below the measurement
    v_scale = math.sqrt(2.0 * (F - f) / m * L)
    hi, g_hi = v_star, g_star
    lo, g_lo = v_star, g_star
    if g_star >= 0.0:
        hi = max(2.0 * v_star, 0.5 * v_scale)
        g_hi = _residual(hi, dt, ts, k, F, f, L, m)
        while g_hi > 0.0 and hi < _V_CAP_FACTOR * v_scale:
            lo, g_lo = hi, g_hi
            hi *= 2.0
            g_hi = _residual(hi, dt, ts, k, F, f, L, m)
    in_high = g_star >= 0.0 and g_hi <= 0.0
    want_low = in_low and (
        contact == CONTACT_NO
        or (contact == CONTACT_UNKNOWN and (not in_high or not math.isnan(prior)))
    )
    want_high = in_high and (
        contact == CONTACT_YES
        or (contact == CONTACT_UNKNOWN and (not in_low or not math.isnan(prior)))
    )
    low = high = math.nan
    if want_low or (in_low and not in_high and contact != CONTACT_YES):
        low = 0.0 if g0 == 0.0 else _brent(0.0, v_star, g0, g_star, dt, ts, k, F, f, L, m)
    if want_high or (in_high and contact == CONTACT_UNKNOWN and math.isnan(prior)):
        high = hi if g_hi == 0.0 else _brent(lo, hi, g_lo, g_hi, dt, ts, k, F, f, L, m)
    feasible = True
    if in_low and in_high:  # region A: the flag, else the prior, else the spring side
        if contact == CONTACT_YES or (contact == CONTACT_UNKNOWN and math.isnan(prior)):
            v, branch = high, 2
        elif contact == CONTACT_NO or abs(prior - low) < abs(prior - high):
            v, branch = low, 1
        else:
            v, branch = high, 2
    elif in_low and contact != CONTACT_YES:
        v, branch = low, 0
    elif in_high and contact != CONTACT_NO:
        if math.isnan(high):
            high = hi if g_hi == 0.0 else _brent(lo, hi, g_lo, g_hi, dt, ts, k, F, f, L, m)
        v, branch = high, 0
    else:
        # infeasible, or the flag contradicts the only root: the nearest point of the
        # flagged branch (of both when unknown), judged by |Δt − dt|
        feasible = False
        cands_v = (0.0, v_star, hi)
        cands_g = (g0, g_star, g_hi)
        best_v, best_g = v_star, math.inf
        for i in range(3):
            on_low = i < 2 and v_star > 0.0
            on_high = i > 0
            allowed = (
                (contact == CONTACT_UNKNOWN)
                or (contact == CONTACT_NO and on_low)
                or (contact == CONTACT_YES and on_high)
            )
            if allowed and abs(cands_g[i]) < best_g:
                best_v, best_g = cands_v[i], abs(cands_g[i])
        v, branch = best_v, 0
    # Δt(v0+) on the spring side need not be monotone (long t_s, strong friction): when
    # the fast path found nothing there, or a root far from the prior, scan the whole side
    far = not math.isnan(prior) and abs(v - prior) > 0.25 * prior + 0.01 * v_scale
    if contact != CONTACT_NO and (not feasible or far):
        v_scan, n_roots = _scan_spring_side(dt, ts, v_star, prior, v_scale, k, F, f, L, m)
        if n_roots > 0 and (not feasible or abs(v_scan - prior) < abs(v - prior)):
            v, feasible = v_scan, True
            branch = 2 if (in_low or n_roots > 1) else 0
    feasible = feasible and not bad_input
    _, _, case = cycle_scalar(ts, v, k, F, f, L, m)
    return v, case, branch, feasible


@njit_parallel
def _estimate_kernel(
    dt: Array,
    ts: Array,
    contact: npt.NDArray[np.int64],
    prior: Array,
    k: float,
    F: float,
    f: float,
    L: float,
    m: float,
    v0: Array,
    case: npt.NDArray[np.int64],
    branch: npt.NDArray[np.int64],
    feasible: npt.NDArray[np.bool_],
) -> None:
    for i in prange(dt.size):
        v0[i], case[i], branch[i], feasible[i] = estimate_scalar(
            dt[i], ts[i], contact[i], prior[i], k, F, f, L, m
        )


@dataclass(frozen=True)
class Estimate:
    """v0+ (m/s), the case of eq. 4.9 it implies, the branch, and whether (Δt, t_s) was
    feasible (if not, v0 is the nearest feasible estimate)."""

    v0: float
    case: int
    branch: Branch
    feasible: bool


def estimate_v0(
    dt: float,
    t_s: float,
    plant: Plant,
    spring_contact: bool | None = None,
    prior: float | None = None,
) -> Estimate:
    """v0+ from one (Δt s, t_s s); spring_contact None: unknown."""
    contact = CONTACT_UNKNOWN if spring_contact is None else int(bool(spring_contact))
    v, case, branch, ok = estimate_scalar(
        float(dt),
        float(t_s),
        contact,
        math.nan if prior is None else float(prior),
        *plant.constants,
    )
    return Estimate(float(v), int(case), BRANCHES[branch], bool(ok))


@dataclass(frozen=True)
class Estimates:
    v0: Array
    case: npt.NDArray[np.int64]
    branch: npt.NDArray[np.int64]  # index into BRANCHES
    feasible: npt.NDArray[np.bool_]


def estimate_v0_many(
    dt: npt.ArrayLike,
    t_s: npt.ArrayLike,
    plant: Plant,
    spring_contact: npt.ArrayLike | None = None,
    prior: npt.ArrayLike | None = None,
) -> Estimates:
    """Vectorised `estimate_v0` over broadcast arrays (contact: 1, 0 or −1 unknown)."""
    dt_a = np.asarray(dt, dtype=np.float64)
    ts_a = np.asarray(t_s, dtype=np.float64)
    contact_a = np.asarray(CONTACT_UNKNOWN if spring_contact is None else spring_contact)
    prior_a = np.asarray(math.nan if prior is None else prior, dtype=np.float64)
    shape = np.broadcast_shapes(dt_a.shape, ts_a.shape, contact_a.shape, prior_a.shape)

    def flat(a: npt.NDArray[Any]) -> Array:
        return np.ascontiguousarray(np.broadcast_to(a, shape), dtype=np.float64).ravel()

    n = int(np.prod(shape))
    v0 = np.empty(n)
    case = np.empty(n, dtype=np.int64)
    branch = np.empty(n, dtype=np.int64)
    feasible = np.empty(n, dtype=np.bool_)
    contact_flat = np.ascontiguousarray(np.broadcast_to(contact_a, shape), dtype=np.int64).ravel()
    _estimate_kernel(
        flat(dt_a),
        flat(ts_a),
        contact_flat,
        flat(prior_a),
        *plant.constants,
        v0,
        case,
        branch,
        feasible,
    )
    return Estimates(
        v0.reshape(shape), case.reshape(shape), branch.reshape(shape), feasible.reshape(shape)
    )
