"""Run the benchmarks; one JSON line each: {"name", "value", "unit", "baseline", "ratio", …}.

Quote medians and ratios measured in one run: the machines are shared and noisy.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from bench.thesis_method import ideal_impact_speeds
from controller.simulation import linspace, run_strategy, sweep
from estimator.params import HammerParams


def _median_time(fn: Callable[[], Any], repeats: int) -> float:
    fn()  # warm-up: compile or load the kernels
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _emit(**row: Any) -> None:
    print(json.dumps(row), flush=True)


def sim_ideal_1000() -> None:
    p = HammerParams()
    exact_s = _median_time(lambda: run_strategy(p, "ideal", 1000), repeats=7)
    t0 = time.perf_counter()
    ref = ideal_impact_speeds(p, 1000)
    ref_s = time.perf_counter() - t0
    ours = run_strategy(p, "ideal", 1000).impact_speeds
    _emit(
        name="sim_ideal_1000",
        value=exact_s,
        unit="s",
        baseline=ref_s,
        ratio=ref_s / exact_s,
        max_rel_diff_impact_speed=float(np.max(np.abs(ours / ref - 1.0))),
        goal="ratio >= 1000",
    )


def sweep_fig43() -> None:
    p = HammerParams()
    freqs = linspace(1.0, 20.0, 40)

    def run() -> None:
        for strategy in ("partial", "open-square", "open-sine"):
            sweep(p, strategy, freqs, 100, 1100)

    wall = _median_time(run, repeats=3)
    _emit(
        name="sweep_fig43",
        value=wall,
        unit="s",
        baseline=2.0,
        ratio=wall / 2.0,
        detail="40 frequencies x 3 strategies x 1100 impacts (+ the ideal reference per sweep)",
        goal="value <= 2 s",
    )


BENCHMARKS = {"sim_ideal_1000": sim_ideal_1000, "sweep_fig43": sweep_fig43}


def main(argv: list[str]) -> int:
    names = argv or list(BENCHMARKS)
    for name in names:
        if name not in BENCHMARKS:
            print(
                f"bench: unknown benchmark {name!r} (known: {', '.join(BENCHMARKS)})",
                file=sys.stderr,
            )
            return 2
        BENCHMARKS[name]()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
