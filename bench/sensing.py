"""`detector_table`: each impact detector on the simulated board (the partial reflex at the
default t_s, 1 kHz host ticks, the host's restart of an overdue cycle) at three noise
levels: detection latency (report − true impact) p50/p99, false detections and misses per
1,000 impacts, and the board's CPU per device second beside the exact path's (the baseline:
the plant alone, measured in the same run)."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from estimator.closed_form import default_t_s
from estimator.params import HammerParams
from firmware_sim.detectors import match_detections
from firmware_sim.device import DeviceSettings, SimDevice
from firmware_sim.sensors import SensorSettings

NOISE_LEVELS = {"quiet": 0.3, "default": 1.0, "noisy": 5.0}
DETECTORS = ("microphone", "laser", "both")
_OVERDUE_NS = 500_000_000  # the host restarts a cycle with no impact for this long
_MATCH_S = 5e-3


def _run(sensors: SensorSettings, impacts: int, seed: int) -> dict[str, Any]:
    params = HammerParams()
    device = SimDevice(params, DeviceSettings(sensors=sensors, seed=seed))
    device.warm_up()
    device.power_on(0)
    device.set_reflex("partial", default_t_s(params), 15.0)
    reported: list[int] = []
    last_report = 0
    t_ns = 0
    cpu0 = time.process_time()
    # from rest the reflex needs ~10 s to resonate: the table is of the impacts after it
    settle = 15_000_000_000
    before = 0  # impacts before the settling time
    while len(device.true_impact_ns) - before < impacts and t_ns < settle + impacts * 200_000_000:
        t_ns += 1_000_000
        if t_ns <= settle:
            before = len(device.true_impact_ns)
        if t_ns % 10_000_000 == 0:
            device.heartbeat()
        device.advance_to(t_ns)
        found, _, _ = device.drain()
        reported += [i.t_ns for i in found]
        if found or (t_ns - last_report > _OVERDUE_NS and device.restart(device.seq)):
            last_report = t_ns
    cpu = time.process_time() - cpu0
    true = np.array(device.true_impact_ns) / 1e9
    heard = np.array(reported) / 1e9
    true, heard = true[true >= settle / 1e9], heard[heard >= settle / 1e9]
    latencies, misses, false = match_detections(true, heard, _MATCH_S)
    n = true.size
    return {
        "impacts": n,
        "latency_p50_us": float(np.percentile(latencies, 50) * 1e6) if latencies.size else None,
        "latency_p99_us": float(np.percentile(latencies, 99) * 1e6) if latencies.size else None,
        "false_per_1000": 1000.0 * false / n,
        "misses_per_1000": 1000.0 * misses / n,
        "cpu_s_per_device_s": cpu / (t_ns / 1e9),
        "seconds_settled": settle / 1e9,
    }


def detector_table(impacts: int = 1000, seed: int = 0) -> list[dict[str, Any]]:
    base = _run(SensorSettings(impact_detector="exact"), impacts, seed)
    rows = []
    for level, factor in NOISE_LEVELS.items():
        for detector in DETECTORS:
            sensors = SensorSettings(impact_detector=detector, seed=seed).scaled_noise(factor)
            row = _run(sensors, impacts, seed)
            rows.append(
                {
                    "name": "detector_table",
                    "detector": detector,
                    "noise": level,
                    "noise_factor": factor,
                    **row,
                    "value": row["latency_p99_us"],
                    "unit": "us",
                    "baseline": base["cpu_s_per_device_s"],
                    "baseline_what": "the exact path's CPU s per device s (no signals)",
                    "ratio": row["cpu_s_per_device_s"] / base["cpu_s_per_device_s"]
                    if base["cpu_s_per_device_s"] > 0
                    else math.inf,
                }
            )
    return rows
