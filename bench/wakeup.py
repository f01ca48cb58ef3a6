"""How to wake an asyncio loop at 1 kHz on time: the study behind hal.clock.RealClock.

Each variant runs a bare fixed-rate loop (sleep until the deadline, note the lateness) for a
few seconds in a fresh process, and reports lateness percentiles (µs) and the process's CPU
share; `floor` is the same loop in C on clock_nanosleep(TIMER_ABSTIME), the best this machine
can do. `python -m bench.wakeup [SECONDS]` prints one JSON line per variant.
"""

from __future__ import annotations

import asyncio
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from controller.config import LoopConfig
from hal.clock import RealClock, Wake

HERE = Path(__file__).resolve().parent
RATE_HZ = 1000.0


def _stats(lateness_ns: list[int], cpu_s: float, wall_s: float) -> dict[str, float]:
    lat = np.array(lateness_ns, dtype=np.float64) / 1e3
    return {
        "ticks": float(lat.size),
        "p50": float(np.percentile(lat, 50)),
        "p99": float(np.percentile(lat, 99)),
        "p999": float(np.percentile(lat, 99.9)),
        "max": float(np.max(lat)),
        "cpu_percent": 100.0 * cpu_s / wall_s,
    }


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


class _Clock(Protocol):
    def now_ns(self) -> int: ...

    async def sleep_until(self, t_ns: int) -> None: ...

    def close(self) -> None: ...


async def _fixed_rate(clock: _Clock, seconds: float) -> dict[str, float]:
    period = round(1e9 / RATE_HZ)
    n_ticks = int(seconds * RATE_HZ)
    t0 = clock.now_ns() + period
    lateness = []
    wall0, cpu0 = time.monotonic(), _cpu_s()
    try:
        for n in range(n_ticks):
            due = t0 + n * period
            await clock.sleep_until(due)
            lateness.append(clock.now_ns() - due)
    finally:
        clock.close()
    return _stats(lateness, _cpu_s() - cpu0, time.monotonic() - wall0)


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


class _ThreadTimerClock:
    """A helper thread sleeps (clock_nanosleep, relative) and wakes the loop through its
    self-pipe."""

    def now_ns(self) -> int:
        return time.monotonic_ns()

    async def sleep_until(self, t_ns: int) -> None:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[None] = loop.create_future()

        def wait() -> None:
            ahead = t_ns - time.monotonic_ns()
            if ahead > 0:
                time.sleep(ahead / 1e9)
            loop.call_soon_threadsafe(_resolve, fut)

        threading.Thread(target=wait, daemon=True).start()
        await fut

    def close(self) -> None:
        pass


def _real(spin_us: int, slack_ns: int | None, wake: Wake) -> Callable[[], _Clock]:
    """The daemon's own clock (hal.clock.RealClock), set up one way."""
    return lambda: RealClock(wake=wake, spin_ns=spin_us * 1000, slack_ns=slack_ns)


RT_SPIN_US = LoopConfig(realtime=True).tick_spin_us
RT_WAKE = f"clock_nanosleep_slack1us_spin{RT_SPIN_US:g}us"  # the real-time daemon's wake-up
VARIANTS: dict[str, tuple[Callable[[], _Clock], bool]] = {
    # name: (clock factory, needs uvloop)
    "asyncio_sleep": (_real(0, None, "asyncio"), False),
    "asyncio_sleep_spin300us": (_real(300, None, "asyncio"), False),
    "thread_timer": (_ThreadTimerClock, False),
    "timerfd": (_real(0, None, "timerfd"), False),
    "timerfd_slack1us": (_real(0, 1000, "timerfd"), False),
    "timerfd_slack1us_spin50us": (_real(50, 1000, "timerfd"), False),
    "clock_nanosleep": (_real(0, None, "sleep"), False),
    "clock_nanosleep_slack1us": (_real(0, 1000, "sleep"), False),
    # real-time mode's wake-up ([loop] rt_spin_us): under SCHED_FIFO it wakes early enough
    RT_WAKE: (_real(round(RT_SPIN_US), 1000, "sleep"), False),
    "uvloop_sleep": (_real(0, None, "asyncio"), True),
    "uvloop_timerfd_slack1us": (_real(0, 1000, "timerfd"), True),
}


def run_variant(name: str, seconds: float) -> dict[str, Any]:
    """One variant in this process."""
    factory, wants_uvloop = VARIANTS[name]
    if wants_uvloop:
        import uvloop

        row: dict[str, Any] = uvloop.run(_fixed_rate(factory(), seconds))
    else:
        row = asyncio.run(_fixed_rate(factory(), seconds))
    return {"variant": name, **row}


def c_compiler() -> str | None:
    """The C compiler the floor is built with (cc, else gcc), or None."""
    return shutil.which("cc") or shutil.which("gcc")


class Floor:
    """The C loop (under SCHED_FIFO at `rt_priority`, memory locked, if > 0), compiled on
    entry and run in a process of its own from `start`; `result()` waits for its line. Started
    beside a daemon, it shows what the machine did to a bare loop in the same seconds (other
    processes starting, the host). An `error` row if no C compiler is found or the scheduler
    refuses. A context manager: on exit the process is gone and its build removed."""

    def __init__(self, slack_ns: int = 1000, rt_priority: int = 0) -> None:
        self.slack_ns, self.rt_priority = slack_ns, rt_priority
        self._proc: subprocess.Popen[str] | None = None
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self._exe: Path | None = None  # built on entry, when a compiler is found

    def __enter__(self) -> Floor:
        cc = c_compiler()
        if cc is None:
            return self
        self._tmp = tempfile.TemporaryDirectory(prefix="hammer-floor-")
        try:
            exe = Path(self._tmp.name) / "floor"
            subprocess.run([cc, "-O2", "-o", str(exe), str(HERE / "floor.c")], check=True)
        except BaseException:
            self._tmp.cleanup()
            raise
        self._exe = exe
        return self

    def __exit__(self, *exc: object) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()
        if self._tmp is not None:
            self._tmp.cleanup()

    @property
    def pid(self) -> int | None:
        """The loop's process, once started."""
        return None if self._proc is None else self._proc.pid

    def start(self, seconds: float) -> Floor:
        if self._exe is not None:
            argv = [str(self._exe), str(RATE_HZ), str(seconds), str(self.slack_ns)]
            argv.append(str(self.rt_priority))
            self._proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
        return self

    def result(self) -> dict[str, Any]:
        if self._proc is None:
            error = "no C compiler" if self._exe is None else "not started"
            return {"variant": "c_clock_nanosleep", "error": error}
        out, _ = self._proc.communicate()
        if self._proc.returncode != 0:
            raise subprocess.CalledProcessError(self._proc.returncode, self._proc.args)
        return {"variant": "c_clock_nanosleep", "slack_ns": self.slack_ns, **json.loads(out)}


def floor(seconds: float, slack_ns: int = 1000, rt_priority: int = 0) -> dict[str, Any]:
    """The C loop alone, for `seconds` from now (`Floor`)."""
    with Floor(slack_ns, rt_priority) as c:
        return c.start(seconds).result()


def study(seconds: float) -> list[dict[str, Any]]:
    """Every variant in its own process (timer slack and event-loop policy are per process),
    then the C floor."""
    rows = []
    for name, (_, wants_uvloop) in VARIANTS.items():
        if wants_uvloop:
            try:
                import uvloop  # noqa: F401
            except ImportError:
                rows.append({"variant": name, "error": "uvloop not installed"})
                continue
        rows.append(run_in_own_process(name, seconds))
    rows.append(floor(seconds))
    return rows


def run_in_own_process(name: str, seconds: float, rt_priority: int = 0) -> dict[str, Any]:
    """One variant in a process of its own (timer slack and event-loop policy are per
    process), under SCHED_FIFO at rt_priority when > 0 (`chrt`)."""
    argv = [sys.executable, "-m", "bench.wakeup", "--one", name, str(seconds)]
    if rt_priority > 0:
        argv = ["chrt", "-f", str(rt_priority), *argv]
    out = subprocess.run(
        argv,
        check=True,
        capture_output=True,
        text=True,
        cwd=HERE.parent,
        env={**os.environ, "PYTHONPATH": str(HERE.parent)},
    )
    row: dict[str, Any] = json.loads(out.stdout)
    return row


def main(argv: list[str]) -> int:
    if argv[:1] == ["--one"]:
        print(json.dumps(run_variant(argv[1], float(argv[2]))))
        return 0
    seconds = float(argv[0]) if argv else 5.0
    for row in study(seconds):
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
