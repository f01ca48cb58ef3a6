"""How long the loop's thread waits for the GIL when it wakes: the real-time daemon's main
thread traced with `perf trace` (its clock_nanosleep calls and the futex waits right after
them, which are its waits for the GIL), while `hammer cmd status` calls come in one after the
other, at the interpreter's own switch interval (5 ms) and at the daemon's
(`[loop] rt_switch_interval_us`)."""

from __future__ import annotations

import itertools
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from controller.config import LoopConfig
from controller.hil import Daemon
from firmware_sim.realtime import RealtimeError, probe_realtime

HAMMER = [sys.executable, "-m", "controller.cli"]
_LINE = re.compile(r"\s*[\d.]+ \(\s*([\d.]*)\s*(?:ms)?\): \S+/(\d+) (\w+)\((.*?)\)")


def gil_waits_ms(trace: str, tid: int) -> tuple[int, list[float]]:
    """(the thread's wake-ups from clock_nanosleep, the futex waits that came right after
    them, ms) in a `perf trace` output."""
    calls = []
    for line in trace.splitlines():
        m = _LINE.match(line)
        if m and int(m.group(2)) == tid:
            calls.append((m.group(3), float(m.group(1) or 0.0), m.group(4)))
    waits = [
        b[1]
        for a, b in itertools.pairwise(calls)
        if a[0] == "clock_nanosleep" and b[0] == "futex" and "WAIT" in b[2]
    ]
    return sum(c[0] == "clock_nanosleep" for c in calls), waits


def _traced_run(switch_interval_us: float, seconds: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="hammer-gil-") as tmp:
        out = Path(tmp) / "trace.txt"
        daemon = Daemon(
            clock="real",
            strategy="auto",
            duration=seconds + 4.0,
            config={"loop": {"rt_switch_interval_us": switch_interval_us}},
            workdir=Path(tmp),
            realtime=True,
        )
        try:
            daemon.ready()
            time.sleep(1.0)
            perf = ["perf", "trace", "-p", str(daemon.pid), "-e", "clock_nanosleep,futex"]
            trace = subprocess.Popen(
                [*perf, "-o", str(out), "--", "sleep", str(seconds)],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            calls, t0 = 0, time.monotonic()
            while time.monotonic() - t0 < seconds - 0.5:
                argv = [*HAMMER, "cmd", "status", "--connect", daemon.endpoint]
                subprocess.run(
                    [*argv, "--bench-id", daemon.bench_id], capture_output=True, timeout=60
                )
                calls += 1
            _, err = trace.communicate(timeout=seconds + 30)
            if trace.returncode != 0:
                raise RuntimeError(f"perf trace: {err.strip()[:300]}")
            doc = daemon.summary(timeout=seconds + 60)
            ticks, waits = gil_waits_ms(out.read_text(), daemon.pid)
        finally:
            daemon.stop()
    loop = doc["loop"]
    return {
        "switch_interval_us": switch_interval_us,
        "ticks_traced": ticks,
        "cmd_calls": calls,
        "waits_over_0_1ms": sum(w > 0.1 for w in waits),
        "waits_over_1ms": sum(w > 1.0 for w in waits),
        "max_wait_ms": max(waits, default=0.0),
        "total_wait_ms": sum(waits),
        "overruns": loop["overruns"],
        "lateness_us": loop["lateness_us"],
    }


def loop_gil_wait(seconds: float = 10.0, pairs: int = 2) -> dict[str, Any]:
    """The daemon (sim backend, auto tuner, telemetry on, real clock, `--realtime`) at
    Python's switch interval and at its own, alternated `pairs` times; the worst wait of each
    setting."""
    if shutil.which("perf") is None:
        return {"name": "loop_gil_wait", "value": None, "skipped": "perf is not installed"}
    try:
        probe_realtime(LoopConfig().rt_priority, None)
    except RealtimeError as exc:
        return {"name": "loop_gil_wait", "value": None, "skipped": str(exc)}
    ours = LoopConfig().rt_switch_interval_us
    rows = []
    try:
        for _ in range(pairs):
            rows += [_traced_run(5000.0, seconds), _traced_run(ours, seconds)]
    except RuntimeError as exc:  # (perf_event_paranoid, no tracefs: not this machine's)
        return {"name": "loop_gil_wait", "value": None, "skipped": str(exc)}
    worst = max(r["max_wait_ms"] for r in rows if r["switch_interval_us"] == ours)
    python_worst = max(r["max_wait_ms"] for r in rows if r["switch_interval_us"] == 5000.0)
    return {
        "name": "loop_gil_wait",
        "value": worst,
        "unit": "ms (the longest wait for the GIL after a wake-up)",
        "baseline": python_worst,
        "ratio": worst / python_worst if python_worst else None,
        "runs": rows,
        "detail": f"--realtime; baseline: Python's switch interval (5 ms); value: [loop] "
        f"rt_switch_interval_us = {ours:g}; {seconds:g} s traced per run, hammer cmd status "
        "calls one after the other meanwhile",
        "goal": "value <= 1 ms (a worker never costs the loop a period)",
    }
