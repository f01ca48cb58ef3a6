"""The daemon's loop in virtual time, composed from its config as `hammer run` composes it,
timed in this process (no start-up, no exit)."""

from __future__ import annotations

import asyncio
import statistics
import time

from controller.config import DaemonConfig, load_config
from controller.daemon import compose_loop
from hal.clock import VirtualClock


def in_process_run_s(detector: str, repeats: int, impacts: int = 1000) -> float:
    """The median wall time of the default config's loop (auto tuner, sim backend, no
    telemetry) until `impacts` impacts, with `[sensors] impact_detector = detector`; after
    one warm-up run (the kernels loaded, the coils' inductance computed once each)."""
    doc = load_config(None, {"clock": "virtual", "telemetry": False}).model_dump()
    doc["sensors"]["impact_detector"] = detector
    cfg = DaemonConfig.model_validate(doc)
    times = []
    for k in range(repeats + 1):
        loop = compose_loop(cfg, VirtualClock(), None)
        t0 = time.perf_counter()
        summary = asyncio.run(loop.run(impacts=impacts))
        if summary.impacts != impacts:
            raise RuntimeError(
                f"the virtual run stopped at {summary.impacts} impacts: {summary.exit_reason}"
            )
        if k:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)
