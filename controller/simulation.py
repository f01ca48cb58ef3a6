"""Offline runs: a strategy composed with the exact plant, and frequency sweeps (thesis §4.3)."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from controller.strategies import plant_policy
from estimator import closed_form as cf
from estimator.bench_coils import Bench
from estimator.closed_form import default_t_s as default_t_s  # (re-exported)
from estimator.force_law import BenchForceLaw
from estimator.magnetics import MS_STEEL_A_PER_M
from estimator.params import OPEN_LOOP_FREQ_HZ, HammerParams
from firmware_sim.coils import BenchCoilForceLaw, CoilParams
from firmware_sim.numeric import simulate_numeric
from firmware_sim.plant import Trajectory, simulate_exact


def ideal_loop_summary(params: HammerParams) -> dict[str, float]:
    """v_res, t_res, its four parts, x_cs (at resonance) and ω (eqs. 4.1–4.8)."""
    args = (params.force, params.length, params.mass, params.friction)
    k, e = params.k, params.e
    v = cf.v_res(k, e, *args)
    x = float(cf.x_cs(e * v, k, *args))
    return {
        "v_res": v,
        "t_res": cf.t_res(k, e, *args),
        "t_pos1": float(cf.t_pos1(e * v, *args)),
        "t_pos2": float(cf.t_pos2(e * v, k, *args)),
        "t_ant1": float(cf.t_ant1(x, k, params.force, params.mass, params.friction)),
        "t_ant2": float(cf.t_ant2(v, *args)),
        "x_cs": x,
        "omega": cf.omega(k, params.mass),
    }


def run_strategy(
    params: HammerParams,
    strategy: str,
    n_impacts: int,
    *,
    t_s: float | None = None,
    freq: float = OPEN_LOOP_FREQ_HZ,
    beams: tuple[float, ...] = (),
    log_events: bool = False,
) -> Trajectory:
    """One run from rest on the plate."""
    policy = plant_policy(strategy, t_s=default_t_s(params) if t_s is None else t_s, freq=freq)
    return simulate_exact(params, policy, n_impacts, beams=beams, log_events=log_events)


@dataclass(frozen=True)
class BenchDrive:
    """The bench force law with real coil transients instead of the constant F_mag."""

    current_A: float = 15.0
    gap_m: float = 0.05
    position_m: float = 0.0  # bench z of the middle of the free region
    mu_r: float = 1000.0
    ms_A_per_m: float = MS_STEEL_A_PER_M

    def force_law(self, params: HammerParams) -> BenchCoilForceLaw:
        bench = Bench(gap=self.gap_m)
        law = BenchForceLaw(
            bench,
            params.length,
            position=self.position_m,
            sphere_radius=params.sphere_radius,
            mu_r=self.mu_r,
            ms=self.ms_A_per_m,
        )
        return BenchCoilForceLaw(law, CoilParams.from_bench(bench), current_A=self.current_A)

    def equivalent_params(self, params: HammerParams) -> HammerParams:
        """params with F_mag = the posterior pull at the middle of the free region, the
        constant force that best stands for this law (for default t_s and comparisons)."""
        law = self.force_law(params).law
        pull = abs(law.force_scalar(0.5 * params.length, 0.0, self.current_A))
        return dataclasses.replace(params, force=pull)


def run_bench_strategy(
    params: HammerParams,
    strategy: str,
    n_impacts: int,
    drive: BenchDrive,
    *,
    t_s: float | None = None,
    freq: float = OPEN_LOOP_FREQ_HZ,
    rtol: float = 1e-8,
) -> Trajectory:
    """One run from rest on the plate, numeric mode with the bench force law and coil
    transients (rtol 1e-8 reproduces rtol 1e-10 to 2e-8 in impact speed, docs/magnetics.md)."""
    if t_s is None:
        t_s = default_t_s(drive.equivalent_params(params))
    policy = plant_policy(strategy, t_s=t_s, freq=freq)
    return simulate_numeric(
        params, policy, n_impacts, force_law=drive.force_law(params), rtol=rtol, atol=rtol * 1e-3
    )


def average_speed(traj: Trajectory, first: int, last: int) -> float | None:
    """Mean impact speed over impacts first..last (1-based, both included); None if none ran."""
    speeds = traj.impact_speeds[first - 1 : last]
    return float(np.mean(speeds)) if speeds.size else None


@dataclass(frozen=True)
class SweepResult:
    freq: list[float]
    v_avg: list[float | None]
    v_avg_ideal: float | None
    complete: list[bool]  # every impact up to avg_to happened


def sweep(
    params: HammerParams,
    strategy: str,
    freqs: Sequence[float],
    avg_from: int,
    avg_to: int,
    *,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SweepResult:
    """Average impact speed against driving frequency; partial uses t_s = 1/(2f).

    The compiled plant releases the GIL, so threads run the frequencies in parallel.
    """
    if strategy not in ("partial", "open-square", "open-sine"):
        raise ValueError(f"strategy = {strategy!r}: choose partial, open-square or open-sine")

    def one(f: float) -> Trajectory:
        return run_strategy(params, strategy, avg_to, t_s=1.0 / (2.0 * f), freq=f)

    if not freqs:
        raise ValueError("freqs: need at least one frequency")
    # compile (or load) the kernel for this policy type before the threads need it
    run_strategy(params, strategy, 1, t_s=1.0 / (2.0 * freqs[0]), freq=freqs[0])
    n_workers = workers or min(len(freqs), os.cpu_count() or 1) or 1
    results: list[Trajectory] = []
    with ThreadPoolExecutor(max_workers=n_workers) as pool:
        for i, traj in enumerate(pool.map(one, freqs)):
            results.append(traj)
            if progress is not None:
                progress(i + 1, len(freqs))
    ideal = run_strategy(params, "ideal", avg_to)
    return SweepResult(
        freq=[float(f) for f in freqs],
        v_avg=[average_speed(t, avg_from, avg_to) for t in results],
        v_avg_ideal=average_speed(ideal, avg_from, avg_to),
        complete=[t.impact_speeds.size >= avg_to for t in results],
    )


def linspace(lo: float, hi: float, n: int) -> list[float]:
    """n evenly spaced values including both ends."""
    if n == 1:
        return [lo]
    return [lo + (hi - lo) * i / (n - 1) for i in range(n)]
