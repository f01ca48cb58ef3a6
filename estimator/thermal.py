"""The coils' I²t thermal model: the winding's temperature rise follows the exponentially
weighted mean of i² over its thermal time constant (the supervisor's heat budget)."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from estimator._jit import njit


@njit
def i2t_heat(
    times_ns: npt.NDArray[np.int64],
    currents_A: npt.NDArray[np.float64],
    prev_ns: int,
    heat_A2: float,
    tau_s: float,
    limit_A2: float,
) -> tuple[float, int, float]:
    """θ over samples i_k at times t_k (the previous sample at prev_ns, θ then heat_A2):
    θ ← θ + w·(i² − θ), w = 1 − e^(−Δt/τ). Returns (θ after the last sample, A²; the time of
    the first sample that took θ above limit_A2, or −1; the sample of largest magnitude, A)."""
    hot_at = -1
    worst = 0.0
    prev = prev_ns
    for k in range(times_ns.size):
        i = currents_A[k]
        if abs(i) > abs(worst):
            worst = i
        w = -math.expm1(-(times_ns[k] - prev) / 1e9 / tau_s)
        prev = times_ns[k]
        heat_A2 += w * (i * i - heat_A2)
        if hot_at < 0 and heat_A2 > limit_A2:
            hot_at = times_ns[k]
    return heat_A2, hot_at, worst
