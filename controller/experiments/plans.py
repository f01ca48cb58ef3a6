"""The thesis' experiments as plans (ch. 5): each a function of a `Run`, the same against
the bench over Zenoh and the simulated bench in this process.

- `current_sweep` (Fig. 5.15): the optimum oscillation frequency against I_max, found by the
  auto tuner, and optionally by hand as in §5.5 (a t_s scan, the t_s of the highest
  frequency);
- `freq_sweep` (Fig. 4.3 on the bench): an open loop, or the partial loop at t_s = 1/(2f),
  against the driving frequency;
- `ts_scan` (the manual tuning curve): the partial loop's frequency and speed against t_s.

Every step waits for steady state (the trailing oscillation frequencies within 0.5 %, or a
timeout: the step says `settled: false` and the plan goes on), measures, and is written.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.experiments.api import Run

PLANS = ("current-sweep", "freq-sweep", "ts-scan")
FREQ_SWEEP_STRATEGIES = ("open-square", "open-sine", "partial")


@dataclass(frozen=True)
class StepSettings:
    """How long a step waits and how much it measures (impacts; bench time, s)."""

    settle_impacts: int = 20
    measure_impacts: int = 30
    settle_timeout_s: float = 60.0
    measure_timeout_s: float = 60.0


# a fault during a measurement (a watchdog trip cuts the coils for a cycle): settle and
# measure again, this many times at most
MEASURE_ATTEMPTS = 3


def _step(
    run: Run, key: str, setpoint: float, settings: StepSettings, **extra: Any
) -> dict[str, Any]:
    label = f"{key}={setpoint:g}"
    first = run.disturbances
    for _ in range(MEASURE_ATTEMPTS):
        settled = run.wait_steady(
            settings.settle_impacts, timeout_s=settings.settle_timeout_s, label=label
        )
        if not settled:
            run.check_driving()  # a safety stop ends the plan, not every step's timeout
        before = run.disturbances
        measured = run.measure(
            settings.measure_impacts, timeout_s=settings.measure_timeout_s, label=label
        )
        run.poll_faults()
        if run.disturbances == before:
            break
    step = {key: setpoint, "settled": settled, **measured.as_json(), **extra}
    # faults during the step (each one's measurement was taken again, up to the attempts)
    return step | {
        "disturbances": run.disturbances - first,
        "disturbed": before != run.disturbances,
    }


def manual_tuning(
    run: Run, t_s_center: float, points: int, span: float, settings: StepSettings
) -> dict[str, Any]:
    """§5.5 by hand: the partial loop at `points` t_s across t_s_center·(1 ± span); the t_s
    of the highest frequency."""
    scan = []
    for t_s in np.linspace(t_s_center * (1.0 - span), t_s_center * (1.0 + span), points):
        run.set(mode="partial", t_s=float(t_s))
        step = _step(run, "t_s_set", float(t_s), settings)
        scan.append(step)
    measured = [s for s in scan if s["freq_hz"] is not None]
    best = max(measured, key=lambda s: s["freq_hz"]) if measured else None
    return {
        "manual_t_s": None if best is None else best["t_s_set"],
        "manual_freq_hz": None if best is None else best["freq_hz"],
        "manual_scan": scan,
    }


def current_sweep(
    run: Run,
    currents: Sequence[float],
    settings: StepSettings,
    *,
    manual_points: int = 0,
    manual_span: float = 0.3,
) -> None:
    """Fig. 5.15: per current, the auto tuner settles, then the frequency, speed and t_s are
    measured; with `manual_points`, also the manual tuning and its t_s beside the tuner's."""
    run.set(mode="auto", current_A=currents[0])
    run.start()  # after the first current: the tuner starts at the plan's first force
    for current in currents:
        run.set(current_A=current)  # the tuner goes on from its t_s, at the new force
        step = _step(run, "current_A", current, settings)
        if manual_points and step["t_s"] is not None:
            step.update(manual_tuning(run, step["t_s"], manual_points, manual_span, settings))
            run.set(mode="auto")  # back to the tuner (from the model's t_s at this force)
        run.record(step)
    run.stop()


def freq_sweep(run: Run, strategy: str, freqs: Sequence[float], settings: StepSettings) -> None:
    """An open loop at each frequency, or the partial loop at t_s = 1/(2f) (Fig. 4.3)."""
    if strategy not in FREQ_SWEEP_STRATEGIES:
        raise ValueError(f"strategy = {strategy!r}: choose {', '.join(FREQ_SWEEP_STRATEGIES)}")
    for i, f in enumerate(freqs):
        if strategy == "partial":
            run.set(mode="partial", t_s=1.0 / (2.0 * f))
        else:
            run.set(mode=strategy, freq_hz=f)
        if i == 0:
            run.start()
        run.record(_step(run, "freq_hz_set", f, settings))
    run.stop()


def ts_scan(
    run: Run, t_s_values: Sequence[float], settings: StepSettings, current_A: float | None = None
) -> None:
    """The partial loop at each t_s: the manual tuning curve."""
    setpoints: dict[str, Any] = {"mode": "partial"}
    if current_A is not None:
        setpoints["current_A"] = current_A
    for i, t_s in enumerate(t_s_values):
        run.set(**setpoints, t_s=t_s)
        if i == 0:
            run.start()
        run.record(_step(run, "t_s_set", t_s, settings))
    run.stop()
