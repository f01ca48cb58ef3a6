"""The thesis' own method for the ideal closed loop, as the baseline of `sim_ideal_1000`.

One `solve_ivp` call (RK45, rtol 1e-10, atol 1e-13, max_step 1e-3 s) per segment between
switches, with terminal events at the plate and at the velocity reversal; the spring acts
through −k·min(x, 0) inside the right-hand side.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from estimator.params import HammerParams


def ideal_impact_speeds(p: HammerParams, n_impacts: int) -> np.ndarray:
    m, k, force, length, e = p.mass, p.k, p.force, p.length, p.e
    t, x, v, level = 0.0, length, 0.0, -1.0
    speeds: list[float] = []

    def rhs(_t: float, y: np.ndarray, level: float) -> list[float]:
        return [y[1], (force * level - k * min(y[0], 0.0)) / m]

    def impact(_t: float, y: np.ndarray, level: float) -> float:
        return float(y[0] - length)

    def reversal(_t: float, y: np.ndarray, level: float) -> float:
        return float(y[1])

    impact.terminal = True  # type: ignore[attr-defined]
    impact.direction = 1.0  # type: ignore[attr-defined]
    reversal.terminal = True  # type: ignore[attr-defined]
    reversal.direction = 1.0  # type: ignore[attr-defined]
    while len(speeds) < n_impacts:
        events = [reversal] if level < 0 else [impact]
        sol = solve_ivp(
            rhs,
            (t, t + 10.0),
            [x, v],
            method="RK45",
            rtol=1e-10,
            atol=1e-13,
            max_step=1e-3,
            events=events,
            args=(level,),
        )
        t = float(sol.t_events[0][0])
        x, v = (float(c) for c in sol.y_events[0][0])
        if level < 0:
            v, level = 0.0, 1.0
        else:
            speeds.append(v)
            x, v, level = length, -e * v, -1.0
    return np.array(speeds)
