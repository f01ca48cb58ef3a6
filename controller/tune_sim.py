"""The tuner against the exact plant it cannot see, cycle by cycle, with the sensing faults of
a real bench: timing noise, lost records, undetected impacts, a step in the coil force.

The simulated device runs the partial reflex: posterior at each detected impact, anterior t_s
later. Each cycle is one run of the exact plant from the post-impact state; the laser beam sits
just clear of the plate (x_b = L − r_s − 0.5 mm) and its blocked intervals give the speeds
v = 2·r_s/t_i. An undetected impact fires no reflex: the anterior force holds the sphere at the
plate until the host's deadline, which restarts the cycle (its bounces there are not counted
as hammer impacts). A lost record: the reflex fired, the tuner hears nothing, the device
keeps the last t_s.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize_scalar

from controller.strategies import ConstantLevel, IdealClosedLoop, PartiallyClosedLoop
from controller.tuner import ImpactRecord, Tuner, TunerSettings
from estimator import closed_form as cf
from estimator.params import HammerParams
from estimator.partial_loop import Plant, thresholds
from firmware_sim.plant import Start, beam_speeds, laser_beam_x, simulate_exact

STEADY_FROM, STEADY_TO = 201, 250  # v_best: mean of these impacts of a run from rest


@dataclass(frozen=True)
class TuneSimConfig:
    plant: HammerParams  # the real plant
    nominal: HammerParams  # what the controller is told
    t_s0: float
    impacts: int = 300
    timing_noise_s: float = 0.0  # Gaussian σ on every reported impact time
    lost_rate: float = 0.0  # records lost on the way (the reflex fired)
    miss_rate: float = 0.0  # impacts not detected at all
    force_step_at: int | None = None  # impact after which F changes
    force_step: float = 1.0  # the ratio F changes by
    laser: bool = True
    seed: int = 0
    settings: TunerSettings = field(default_factory=TunerSettings)

    def __post_init__(self) -> None:
        for name in ("lost_rate", "miss_rate"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"{name} = {value!r}: must be in [0, 1)")
        if not (math.isfinite(self.timing_noise_s) and self.timing_noise_s >= 0):
            raise ValueError(f"timing_noise_s = {self.timing_noise_s!r}: must be >= 0")
        if not (math.isfinite(self.t_s0) and self.t_s0 > 0):
            raise ValueError(f"t_s0 = {self.t_s0!r}: must be > 0 s")
        if not (math.isfinite(self.force_step) and self.force_step > 0):
            raise ValueError(f"force_step = {self.force_step!r}: must be > 0")

    @property
    def beam_x(self) -> float:
        return laser_beam_x(self.plant)


@dataclass(frozen=True)
class TuneSimResult:
    t_s: list[float]  # the t_s of the cycle that ended in each impact
    impact_velocities: list[float]
    missed: list[int]  # impact numbers (1-based) the device did not detect
    lost: list[int]  # impact numbers whose record was lost
    recovery: list[int | None]  # per miss: impacts until back at 99 % of the speed before it


def run_tune_sim(
    cfg: TuneSimConfig, progress: Callable[[int, int], None] | None = None
) -> TuneSimResult:
    rng = np.random.default_rng(cfg.seed)
    settings = dataclasses.replace(cfg.settings, laser_x=cfg.beam_x if cfg.laser else None)
    tuner = Tuner(cfg.nominal, cfg.t_s0, settings)
    plant = cfg.plant
    beams = (cfg.beam_x,)
    start = Start.rest_on_plate(plant)
    t_s_device = cfg.t_s0
    t_now = 0.0
    t_last_reported: float | None = 0.0  # the host started the cycle at t = 0: a known time
    seq = 0
    speeds: list[float] = []
    used: list[float] = []
    missed: list[int] = []
    lost: list[int] = []
    while len(speeds) < cfg.impacts:
        n = len(speeds) + 1
        if cfg.force_step_at is not None and n == cfg.force_step_at + 1:
            plant = dataclasses.replace(plant, force=plant.force * cfg.force_step)
        traj = simulate_exact(
            plant, PartiallyClosedLoop(t_s_device), 1, start=start, beams=beams, log_events=True
        )
        if traj.impact_times.size == 0:
            # stalled before any impact: the host's deadline restarts the cycle
            t_now += traj.final_time
            t_s_device = tuner.on_missed()
            start = Start.where_ended(traj, plant)
            t_last_reported = t_now
            continue
        t_impact = t_now + float(traj.impact_times[0])
        v_imp = float(traj.impact_speeds[0])
        speeds.append(v_imp)
        used.append(t_s_device)
        v_out, v_in = beam_speeds(traj, plant.sphere_radius)
        after = Start.after_impact(plant, plant.e * v_imp, traj.final_slip)  # just after it
        if rng.random() < cfg.miss_rate:
            missed.append(n)
            # no reflex: anterior until the host's deadline, then a restart from there
            deadline = (t_now if t_last_reported is None else t_last_reported) + tuner.deadline_s()
            hold = max(deadline - t_impact, 1e-4)
            held = simulate_exact(plant, ConstantLevel(1.0), 10_000, start=after, t_max=hold)
            t_now = t_impact + held.final_time
            start = Start.where_ended(held, plant)
            t_s_device = tuner.on_missed()
            t_last_reported = t_now  # the restart: a cycle start the host knows the time of
            continue
        seq += 1
        t_reported = (
            t_impact + rng.normal(0.0, cfg.timing_noise_s) if cfg.timing_noise_s else t_impact
        )
        if rng.random() >= cfg.lost_rate:
            rec = ImpactRecord(
                seq=seq,
                dt=None if t_last_reported is None else t_reported - t_last_reported,
                t_s=t_s_device,
                v_pre=v_in if cfg.laser else None,
                v_post_prev=v_out if cfg.laser else None,  # this cycle's outbound pass
            )
            t_s_device = tuner.on_impact(rec)
        else:
            lost.append(n)
        t_last_reported = t_reported
        t_now = t_impact
        start = after
        if progress is not None and n % 25 == 0:
            progress(n, cfg.impacts)
    return TuneSimResult(used, speeds, missed, lost, _recoveries(speeds, missed))


def _recoveries(speeds: list[float], missed: list[int]) -> list[int | None]:
    out: list[int | None] = []
    for n in missed:
        before = float(np.mean(speeds[max(0, n - 6) : n - 1])) if n > 1 else 0.0
        back = next((j for j in range(n, len(speeds)) if speeds[j] >= 0.99 * before), None)
        out.append(None if back is None else back - n + 1)
    return out


# --- references the tuner is judged against ------------------------------------------------


def steady_speed(plant: HammerParams, t_s: float) -> float:
    """Mean of impacts 201–250 of a fixed-t_s run from rest (0 if it stalls before)."""
    traj = simulate_exact(plant, PartiallyClosedLoop(t_s), STEADY_TO, log_events=False)
    v = traj.impact_speeds[STEADY_FROM - 1 : STEADY_TO]
    return float(np.mean(v)) if v.size == STEADY_TO - STEADY_FROM + 1 else 0.0


def best_fixed_t_s(plant: HammerParams, points: int = 200) -> tuple[float, float]:
    """(v_best, ts_best) by brute force: a grid over (0, t_c5] at the ideal loop's post-impact
    speed, then a bounded scalar search around the best grid point."""
    friction = plant.friction if plant.friction < plant.force else 0.0
    v_res = cf.v_res(plant.k, plant.e, plant.force, plant.length, plant.mass, friction)
    p = Plant.from_params(dataclasses.replace(plant, friction=friction))
    th = thresholds(np.array(plant.e * v_res), p)
    top = float(th.t_c5) if math.isfinite(float(th.t_c5)) else float(th.t_end)
    grid = np.linspace(top / points, top, points)
    speeds = np.array([steady_speed(plant, float(t)) for t in grid])
    i = int(np.argmax(speeds))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, points - 1)]
    res = minimize_scalar(
        lambda t: -steady_speed(plant, float(t)),
        bounds=(lo, hi),
        method="bounded",
        options={"xatol": 1e-7},
    )
    if -float(res.fun) >= speeds[i]:
        return -float(res.fun), float(res.x)
    return float(speeds[i]), float(grid[i])


def impacts_to_fraction(
    speeds: list[float] | np.ndarray,
    v_best: float,
    fraction: float = 0.99,
    window: int = 5,
    start: int = 1,
) -> int | None:
    """The impact (1-based, ≥ start) from which the trailing moving average of `window`
    impacts stays ≥ fraction·v_best to the end of the run; None if never."""
    v = np.asarray(speeds, dtype=np.float64)
    if v.size < window:
        return None
    ma = np.convolve(v, np.ones(window) / window, mode="valid")  # ma[j]: impacts j+1..j+window
    ok = ma >= fraction * v_best
    first = max(start - window, 0)
    bad = np.nonzero(~ok[first:])[0]
    if bad.size == 0:
        return first + window
    j = first + int(bad[-1]) + 1
    return j + window if j < ok.size else None


def ideal_impacts_to_99(plant: HammerParams, v_best: float, impacts: int = 300) -> int | None:
    """N_ideal: the same measure for the ideal closed loop from rest on the same plant."""
    traj = simulate_exact(plant, IdealClosedLoop(), impacts, log_events=False)
    return impacts_to_fraction(traj.impact_speeds, v_best)
