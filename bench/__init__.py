"""Benchmarks: `python -m bench` prints one JSON object per line."""

from __future__ import annotations

from typing import Any


def realtime_refused(name: str) -> dict[str, Any] | None:
    """The row of a benchmark's real-time mode that this process may not run (SCHED_FIFO at
    the daemon's priority, locked memory), with the reason; None when it may."""
    from controller.config import LoopConfig
    from firmware_sim.realtime import RealtimeError, probe_realtime

    try:
        probe_realtime(LoopConfig().rt_priority, None)
    except RealtimeError as exc:
        return {"name": name, "realtime": True, "value": None, "skipped": str(exc)}
    return None
