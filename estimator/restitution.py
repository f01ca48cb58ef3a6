"""The coefficient of restitution from a drop test (thesis §5.2): a sphere dropped on the rod
bounces with flight times T_n = 2·e^n·v0/g, so successive flights shrink by e.

`fit_bounces` takes the detected bounce times, keeps the run of flights that shrink
geometrically (a spurious onset splits a flight, a missed bounce merges two, the last
bounces blur into each other: those break the progression and are rejected), and fits
log T_n = log T_0 + n·log e by least squares: e with a 95 % interval from the slope's
standard error. With the drop height, e also follows from the first flight alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

Floats = npt.NDArray[np.float64]
_RATIO_TOLERANCE = 0.08  # a flight's ratio to the last kept one: within this of the median
_MIN_FLIGHTS = 3


@dataclass(frozen=True)
class RestitutionFit:
    """e and its 95 % interval; the bounce times used and rejected (s); e from the first
    flight and the height (None without a height)."""

    e: float
    e_ci95: tuple[float, float]
    bounce_times_s: tuple[float, ...]
    used: tuple[float, ...]
    rejected: tuple[float, ...]
    ratios: tuple[float, ...]  # T_{n+1}/T_n of the used flights
    e_height: float | None = None
    height_m: float | None = None


class NoBounces(ValueError):
    """Too few bounces that shrink geometrically to estimate e."""


def first_flight_e(flight_s: float, height_m: float, g: float) -> float:
    """e from the first flight after a drop from height_m: T_1 = 2·e·√(2 g H)/g (§5.2)."""
    return flight_s * g / (2.0 * math.sqrt(2.0 * g * height_m))


def _t_975(dof: int) -> float:
    from scipy.stats import t  # the interval's quantile: loaded only here

    return float(t.ppf(0.975, dof))


def fit_bounces(
    times_s: Floats, *, height_m: float | None = None, g: float = 9.80665
) -> RestitutionFit:
    """e from bounce times (s, in order). Raises NoBounces with fewer than four bounces
    whose flights shrink geometrically."""
    times = np.sort(np.asarray(times_s, np.float64))
    if times.size < _MIN_FLIGHTS + 1:
        raise NoBounces(
            f"{times.size} bounce(s) found: e needs at least {_MIN_FLIGHTS + 1} "
            f"({_MIN_FLIGHTS} flights)"
        )
    flights = np.diff(times)
    ratios = flights[1:] / flights[:-1]
    plausible = ratios[(ratios > 0.05) & (ratios < 1.0)]
    if plausible.size == 0:
        raise NoBounces("no two successive flights shrink: these are not the bounces of a drop")
    median = float(np.median(plausible))
    # the longest run of bounces from which every flight is ~median × the one before
    best: list[int] = []
    for start in range(times.size - 1):
        run = [start, start + 1]
        for k in range(start + 2, times.size):
            last = times[run[-1]] - times[run[-2]]
            flight = times[k] - times[run[-1]]
            if abs(flight / last - median) <= _RATIO_TOLERANCE * median:
                run.append(k)
            elif flight / last > median * (1 + _RATIO_TOLERANCE):
                break  # a gap: a missed bounce (or the end of the drop)
            # a flight too short: a spurious onset inside it, skipped
        if len(run) > len(best):
            best = run
    if len(best) < _MIN_FLIGHTS + 1:
        raise NoBounces(
            f"only {len(best)} bounces shrink geometrically (ratio ~{median:.3g}): e needs "
            f"at least {_MIN_FLIGHTS + 1}"
        )
    used = times[best]
    used_flights = np.diff(used)
    n = np.arange(used_flights.size, dtype=np.float64)
    y = np.log(used_flights)
    slope, intercept = np.polyfit(n, y, 1)
    residual = y - (intercept + slope * n)
    dof = used_flights.size - 2
    if dof > 0:
        se = math.sqrt(float(residual @ residual) / dof / float(((n - n.mean()) ** 2).sum()))
        half = _t_975(dof) * se
    else:
        half = math.inf
    e = math.exp(slope)
    rejected = tuple(float(t) for k, t in enumerate(times) if k not in set(best))
    e_height = None
    if height_m is not None:
        e_height = first_flight_e(float(used_flights[0]), height_m, g) if best[0] == 0 else None
    return RestitutionFit(
        e=e,
        e_ci95=(math.exp(slope - half), math.exp(slope + half)),
        bounce_times_s=tuple(times.tolist()),
        used=tuple(used.tolist()),
        rejected=rejected,
        ratios=tuple((used_flights[1:] / used_flights[:-1]).tolist()),
        e_height=e_height,
        height_m=height_m,
    )
