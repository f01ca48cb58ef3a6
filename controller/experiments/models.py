"""The model curves a plan's measurements are set beside: the optimum oscillation frequency
and impact speed against the coil current (thesis Fig. 5.15), and friction fitted to them.

The optimum is the ideal closed loop's (switch at the velocity reversal): what the partial
loop reaches when t_s is tuned to resonance (§4.2.1), so what the auto tuner and the thesis'
manual tuning aim at. Three models:

- `no_friction`: the closed form (eqs. 4.1–4.8), frequency 1/t_res and v_res;
- `coulomb`: the exact plant with a Coulomb friction (N);
- `rolling`: the exact plant with the §5.5.1 rolling/sliding model (μ_k).

The plant's F_mag at a current follows the daemon's coil law (`nominal_params`). A model
point is the steady state of a run from rest: `MODEL_IMPACTS` impacts, the mean over the last
`AVERAGED`; a run that stalls (friction holds the sphere) has no frequency (None).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import optimize, stats

from controller.config import DaemonConfig
from controller.strategies.online import nominal_params
from estimator import closed_form as cf
from estimator.params import HammerParams
from firmware_sim.plant import simulate_exact
from firmware_sim.policies import IdealClosedLoop

MODEL_IMPACTS = 300
AVERAGED = 100
MODELS = ("no_friction", "coulomb", "rolling")
# the model curves' default Coulomb friction: this share of F_mag at the sweep's lowest
# current, so that the curve exists at every current of the sweep
COULOMB_SHARE = 0.1
ROLLING_MU_K = 0.2  # the thesis' (§5.5.1)


@dataclass(frozen=True)
class ModelPoint:
    """The optimum at one current: oscillation frequency (Hz) and impact speed (m/s)."""

    current_A: float
    freq_hz: float | None
    v: float | None

    def as_json(self) -> dict[str, Any]:
        return {"current_A": self.current_A, "freq_hz": self.freq_hz, "v": self.v}


def frictionless(params: HammerParams) -> HammerParams:
    return dataclasses.replace(params, friction=0.0, friction_model="coulomb")


def with_coulomb(params: HammerParams, friction_N: float) -> HammerParams:
    return dataclasses.replace(params, friction=friction_N, friction_model="coulomb")


def with_rolling(params: HammerParams, mu_k: float) -> HammerParams:
    return dataclasses.replace(params, friction=0.0, friction_model="rolling", mu_k=mu_k)


def closed_form_point(params: HammerParams, current_A: float) -> ModelPoint:
    """The ideal loop at resonance without friction, eqs. 4.1–4.8."""
    args = (params.k, params.e, params.force, params.length, params.mass, 0.0)
    return ModelPoint(current_A, 1.0 / cf.t_res(*args), cf.v_res(*args))


def simulated_point(params: HammerParams, current_A: float) -> ModelPoint:
    """The ideal loop on the exact plant, from rest to its steady state."""
    traj = simulate_exact(params, IdealClosedLoop(), MODEL_IMPACTS, log_events=False)
    if traj.impact_times.size < MODEL_IMPACTS:
        return ModelPoint(current_A, None, None)
    dt = np.diff(traj.impact_times[-(AVERAGED + 1) :])
    return ModelPoint(
        current_A, float(np.mean(1.0 / dt)), float(np.mean(traj.impact_speeds[-AVERAGED:]))
    )


class CurrentModels:
    """The model curves of one daemon's config (its `[robot]` and `[coils]`)."""

    def __init__(self, cfg: DaemonConfig, workers: int = 2) -> None:
        self.cfg = cfg
        self.workers = workers

    def params(self, current_A: float) -> HammerParams:
        return nominal_params(self.cfg, current_A)

    def _map(
        self, currents: Sequence[float], point: Callable[[float], ModelPoint]
    ) -> list[ModelPoint]:
        # the compiled plant releases the GIL: threads run the currents side by side
        with ThreadPoolExecutor(max_workers=max(1, min(self.workers, len(currents)))) as pool:
            return list(pool.map(point, currents))

    def no_friction(self, currents: Sequence[float]) -> list[ModelPoint]:
        return [closed_form_point(frictionless(self.params(i)), i) for i in currents]

    def coulomb(self, currents: Sequence[float], friction_N: float) -> list[ModelPoint]:
        return self._map(
            currents, lambda i: simulated_point(with_coulomb(self.params(i), friction_N), i)
        )

    def rolling(self, currents: Sequence[float], mu_k: float) -> list[ModelPoint]:
        return self._map(currents, lambda i: simulated_point(with_rolling(self.params(i), mu_k), i))

    def default_coulomb_N(self, currents: Sequence[float]) -> float:
        """The config's Coulomb friction if it has one, else COULOMB_SHARE of F_mag at the
        lowest current."""
        robot = self.cfg.robot
        if robot.friction_model == "coulomb" and robot.friction > 0:
            return robot.friction
        return COULOMB_SHARE * self.params(min(currents)).force

    def curves(
        self, currents: Sequence[float], friction_N: float, mu_k: float
    ) -> dict[str, list[dict[str, Any]]]:
        """The three curves as the plan's JSON gives them."""
        return {
            "no_friction": [p.as_json() for p in self.no_friction(currents)],
            "coulomb": [p.as_json() for p in self.coulomb(currents, friction_N)],
            "rolling": [p.as_json() for p in self.rolling(currents, mu_k)],
        }


# --- friction from a measured curve --------------------------------------------------------


@dataclass(frozen=True)
class FrictionFit:
    """One friction parameter fitted to the measured optimum frequencies: the value, its
    95 % confidence interval (profile likelihood, the noise estimated from the residuals),
    the rms residual (Hz) and the model at the fit."""

    name: str  # "mu_k" or "friction_N"
    value: float
    ci95: tuple[float, float]
    rms_hz: float
    points: list[ModelPoint]
    evaluations: int

    def as_json(self) -> dict[str, Any]:
        return {
            "parameter": self.name,
            "value": self.value,
            "ci95": list(self.ci95),
            "rms_hz": self.rms_hz,
            "evaluations": self.evaluations,
            "model": [p.as_json() for p in self.points],
        }


def fit_friction(
    currents: Sequence[float],
    freqs_hz: Sequence[float],
    model: Callable[[float], list[ModelPoint]],
    *,
    name: str,
    grid: Sequence[float],
    progress: Callable[[int], None] | None = None,
) -> FrictionFit:
    """The friction value whose model curve is nearest (least squares in Hz) to the measured
    one: the best of `grid`, polished by bounded Brent between its neighbours; the interval
    where SSE ≤ SSE_min·(1 + F(0.95; 1, n−1)/(n−1)), found by Brent's root finder.

    A model point without a frequency (the sphere held by friction) counts as 0 Hz.
    """
    measured = np.asarray(freqs_hz, dtype=np.float64)
    n = measured.size
    if n < 2:
        raise ValueError(f"fit: {n} measured point(s); the fit and its interval need >= 2")
    seen: dict[float, float] = {}
    best: dict[str, Any] = {}

    def sse(value: float) -> float:
        if value in seen:
            return seen[value]
        points = model(value)
        f = np.array([p.freq_hz if p.freq_hz is not None else 0.0 for p in points])
        s = float(np.sum((f - measured) ** 2))
        seen[value] = s
        if not best or s < best["sse"]:
            best.update(sse=s, value=value, points=points)
        if progress is not None:
            progress(len(seen))
        return s

    values = sorted(set(float(g) for g in grid))
    costs = [sse(g) for g in values]
    j = int(np.argmin(costs))
    lo, hi = values[max(j - 1, 0)], values[min(j + 1, len(values) - 1)]
    if hi > lo:
        optimize.minimize_scalar(
            sse, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6 * max(hi, 1e-12)}
        )
    value, s_min = float(best["value"]), float(best["sse"])
    threshold = s_min * (1.0 + stats.f.ppf(0.95, 1, n - 1) / (n - 1))

    def edge(inside: float, outside: float) -> float:
        if sse(outside) <= threshold:
            return outside  # the interval reaches the grid's end: it says no more than that
        return float(
            optimize.brentq(
                lambda x: sse(x) - threshold, inside, outside, xtol=1e-6 * max(abs(outside), 1e-12)
            )
        )

    ci = (
        edge(value, values[0]) if value > values[0] else value,
        edge(value, values[-1]) if value < values[-1] else value,
    )
    return FrictionFit(
        name=name,
        value=value,
        ci95=ci,
        rms_hz=math.sqrt(s_min / n),
        points=list(best["points"]),
        evaluations=len(seen),
    )


# --- the drive sweeps -------------------------------------------------------------------------


def exact_drive_point(
    params: HammerParams, strategy: str, *, t_s: float | None = None, freq_hz: float | None = None
) -> tuple[float | None, float | None]:
    """(mean 1/Δt, mean impact speed) over the last AVERAGED of MODEL_IMPACTS impacts of one
    strategy on the exact plant (ideal coils: the force switches at once); (None, None)
    when it does not run that long."""
    from controller.simulation import run_strategy

    kwargs: dict[str, Any] = {"t_s": t_s}
    if freq_hz is not None:
        kwargs["freq"] = freq_hz
    traj = run_strategy(params, strategy, MODEL_IMPACTS, **kwargs)
    if traj.impact_times.size < MODEL_IMPACTS:
        return None, None
    dt = np.diff(traj.impact_times[-(AVERAGED + 1) :])
    return float(np.mean(1.0 / dt)), float(np.mean(traj.impact_speeds[-AVERAGED:]))


def exact_drive_points(
    cfg: DaemonConfig,
    plan: str,
    steps: Sequence[dict[str, Any]],
    strategy: str,
    current_A: float | None,
    workers: int = 2,
) -> list[dict[str, Any]]:
    """The exact plant beside a freq-sweep's or ts-scan's steps, at the plan's current, with
    the config's own friction."""
    params = nominal_params(cfg, current_A if current_A is not None else cfg.coils.current_A)

    def point(step: dict[str, Any]) -> dict[str, Any]:
        if plan == "ts-scan":
            f, v = exact_drive_point(params, "partial", t_s=step["t_s_set"])
            return {"t_s_set": step["t_s_set"], "freq_hz": f, "v": v}
        f_set = step["freq_hz_set"]
        if strategy == "partial":
            f, v = exact_drive_point(params, "partial", t_s=1.0 / (2.0 * f_set))
        else:
            f, v = exact_drive_point(params, strategy, freq_hz=f_set)
        return {"freq_hz_set": f_set, "freq_hz": f, "v": v}

    with ThreadPoolExecutor(max_workers=max(1, min(workers, len(steps)))) as pool:
        return list(pool.map(point, steps))
