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
from scipy.optimize import least_squares

from estimator.partial_loop import Plant, delta_t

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
    den = float(np.sum(pre * pre))
    if pre.size == 0 or den <= 0.0:
        return None
    return float(np.clip(np.sum(pre * post) / den, 0.0, 0.999))


@dataclass(frozen=True)
class ForceFit:
    force: float  # N
    friction: float  # N
    rms_dt: float  # s, residual of Δt
    n: int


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
    besides the guess (the cost has long valleys); off, one start from the guess.
    """
    ts_a, v0_a = np.asarray(ts, float), np.asarray(v0, float)
    dt_a, vi_a = np.asarray(dt, float), np.asarray(v_impact, float)
    n = ts_a.size
    if n < (2 if fit_friction else 1):
        return None
    scale_v = float(np.mean(dt_a)) / max(float(np.mean(vi_a)), 1e-9)

    # parametrised by F − f and F + f, the forces of the two phases (along and against the
    # motion): the observables see them nearly separately, F and f only in combination
    def forces(theta: Array) -> tuple[float, float]:
        if not fit_friction:
            return float(theta[0]), guess[1]
        minus, plus = float(theta[0]), max(float(theta[1]), float(theta[0]))
        return 0.5 * (minus + plus), 0.5 * (plus - minus)

    def residual(theta: Array) -> Array:
        force, friction = forces(theta)
        cyc = delta_t(ts_a, v0_a, Plant(k, force, length, mass, min(friction, 0.95 * force)))
        r_dt = np.where(np.isfinite(cyc.dt), cyc.dt - dt_a, 1.0)
        r_v = np.where(np.isfinite(cyc.v_impact), cyc.v_impact - vi_a, 1.0)
        return np.concatenate([r_dt, scale_v * r_v])

    f0 = max(guess[0], 1e-9)
    fr0 = min(max(guess[1], 0.0), 0.9 * f0)
    if fit_friction:
        # the cost has long valleys: start from the guess and from two friction shares
        starts = [(f0 - fr0, f0 + fr0), (0.9 * f0, 1.1 * f0), (0.7 * f0, 1.3 * f0)]
        starts = starts if restarts else starts[:1]
        lower, upper = [1e-3 * f0, 1e-3 * f0], [1e3 * f0, 1e3 * f0]
    else:
        starts, lower, upper = [(f0, f0)], [1e-3 * f0], [1e3 * f0]
    best = None
    good = (1e-6 * float(np.mean(dt_a))) ** 2 * n  # cost of a 1 ppm fit: no more starts
    for start in starts:
        x0 = np.array(start[: len(lower)])
        try:
            sol = least_squares(
                residual, x0, bounds=(lower, upper), x_scale="jac", max_nfev=max_nfev
            )
        except ValueError:
            continue
        if best is None or sol.cost < best.cost:
            best = sol
        if best.cost <= good:
            break
    if best is None:
        return None
    sol = best
    force, friction = forces(sol.x)
    r = residual(sol.x)[:n]
    return ForceFit(force, friction, float(np.sqrt(np.mean(r * r))), n)
