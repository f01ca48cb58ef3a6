"""Benchmarks: `python -m bench` prints one JSON object per line."""

from __future__ import annotations

from pathlib import Path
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


def proc_status_kb(pid: int) -> dict[str, int]:
    """The kB figures of /proc/PID/status (VmRSS, VmHWM, RssAnon, RssFile, …); OSError once the
    process is gone."""
    found = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if value.endswith(" kB"):
            found[key] = int(value.split()[0])
    return found
