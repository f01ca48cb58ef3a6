"""Clocks for the loop: real (monotonic) and virtual (as fast as the CPU allows)."""

from __future__ import annotations

import asyncio
import contextlib
import sys
import threading
import time
from typing import Literal, Protocol

from hal.timerfd import Timerfd, set_timer_slack
from hal.timerfd import available as timerfd_available

Wake = Literal["sleep", "timerfd", "asyncio"]


class Wakeup:
    """What another thread sets to end a loop's `sleep_until_or` before its deadline (a fit
    done, an impact's frame in). A raw lock, held while unset: threading.Event's Python-level
    Condition woke 10-20 µs later at the median beside threads that want the GIL; even so a
    daemon's sleeps on it were 5-10 µs later than clock_nanosleep's (docs/loop.md), so the
    loop waits on it only while `armed`: while some source may set it (a fit in flight, a
    CAN link open). `arm` and `disarm` come from the loop's own thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._lock.acquire()
        self._sources: set[int] = set()  # ids of the objects that may set it now

    @property
    def armed(self) -> bool:
        return bool(self._sources)

    def arm(self, source: object) -> None:
        self._sources.add(id(source))

    def disarm(self, source: object) -> None:
        self._sources.discard(id(source))

    def set(self) -> None:
        """From any thread; never blocks."""
        with contextlib.suppress(RuntimeError):  # (set already)
            self._lock.release()

    def take(self, timeout_s: float = 0.0) -> bool:
        """Whether it was set, or is set within timeout_s; unset again either way."""
        if timeout_s <= 0.0:
            return self._lock.acquire(blocking=False)
        return self._lock.acquire(timeout=timeout_s)


class Clock(Protocol):
    def now_ns(self) -> int: ...

    async def sleep_until(self, t_ns: int) -> None: ...

    async def sleep_until_or(self, t_ns: int, wakeup: Wakeup) -> bool: ...

    def close(self) -> None: ...


class VirtualClock:
    """Time moves only when the loop sleeps: deterministic, no waiting. Every `yield_every`
    sleeps it lets the other tasks (signal handlers among them) run, as a real sleep would;
    a pass through the event loop costs more than a whole tick."""

    def __init__(self, start_ns: int = 0, yield_every: int = 64) -> None:
        self._now = start_ns
        self.yield_every = yield_every
        self._sleeps = 0

    def now_ns(self) -> int:
        return self._now

    async def sleep_until(self, t_ns: int) -> None:
        self._now = max(self._now, t_ns)
        self._sleeps += 1
        if self._sleeps % self.yield_every == 0:
            await asyncio.sleep(0)

    async def sleep_until_or(self, t_ns: int, wakeup: Wakeup) -> bool:
        """As sleep_until: no thread runs between two instants of virtual time."""
        await self.sleep_until(t_ns)
        return False

    def close(self) -> None:
        pass


class RealClock:
    """time.monotonic_ns, and a loop woken at each deadline one of three ways (the study:
    bench/wakeup.py, docs/loop.md):

    - "sleep": the event loop first runs what is ready (two passes: the I/O its poll finds,
      then those callbacks), then the thread blocks in clock_nanosleep until the deadline
      (`time.sleep`, an absolute CLOCK_MONOTONIC sleep on Linux since Python 3.11). On time
      to the machine's floor, and no event-loop pass between the deadline and the tick; I/O
      that arrives while it blocks is read just before the next sleep. A deadline more than
      `block_ns` ahead is waited for on asyncio up to then, so a slow loop stays responsive.
    - "timerfd": a timerfd on the loop's epoll (Linux); asyncio's own timers round epoll's
      timeout up to whole ms, and are 0.5–1 ms late at 1 kHz on these machines.
    - "asyncio": asyncio.sleep.

    The process's timer slack is taken down to `slack_ns` while the clock is in use, and, if
    given, the interpreter's switch interval to `switch_interval_s`: a thread holding the GIL
    when the loop wakes (the tuner's fit, telemetry's writer, a command's handler) hands it
    over within that, where Python's default (5 ms) is five periods of a 1 kHz loop. `spin_ns`
    spins the last stretch before each deadline (costs that share of a core). Off Linux,
    "timerfd" falls back to "asyncio"."""

    def __init__(
        self,
        wake: Wake = "sleep",
        spin_ns: int = 0,
        slack_ns: int | None = 1000,
        block_ns: int = 2_000_000,
        switch_interval_s: float | None = None,
    ) -> None:
        if wake not in ("sleep", "timerfd", "asyncio"):
            raise ValueError(f"wake = {wake!r}: choose sleep, timerfd or asyncio")
        self._t0 = time.monotonic_ns()
        self.spin_ns, self.block_ns = spin_ns, block_ns
        self._timer = Timerfd() if wake == "timerfd" and timerfd_available() else None
        self.wake: Wake = "asyncio" if wake == "timerfd" and self._timer is None else wake
        # None: leave the process's timer slack as it is
        wants_slack = self.wake != "asyncio" and slack_ns is not None
        self._slack_before = set_timer_slack(slack_ns) if wants_slack and slack_ns else -1
        # None: leave the interpreter's switch interval as it is
        self._switch_before: float | None = None
        if switch_interval_s is not None:
            self._switch_before = sys.getswitchinterval()
            sys.setswitchinterval(switch_interval_s)
        self._waiter: asyncio.Future[None] | None = None
        self._reader_on: asyncio.AbstractEventLoop | None = None
        self._last_target = 0  # monotonic ns
        self._interval = 0  # ns between expiries of the armed timer (0: one-shot)

    def now_ns(self) -> int:
        return time.monotonic_ns() - self._t0

    def _fired(self) -> None:
        assert self._timer is not None
        self._timer.clear()
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    async def sleep_until(self, t_ns: int) -> None:
        await self._sleep(t_ns, None)

    async def sleep_until_or(self, t_ns: int, wakeup: Wakeup) -> bool:
        """sleep_until, or True as soon as another thread sets `wakeup` before t_ns (the caller
        does what it was woken for, then sleeps on): in the "sleep" wake's blocking stretch
        (the last `block_ns`, all of a 1 kHz period); the other wakes wait it out."""
        return await self._sleep(t_ns, wakeup)

    async def _sleep(self, t_ns: int, wakeup: Wakeup | None) -> bool:
        target = self._t0 + t_ns - self.spin_ns  # monotonic ns
        if self.wake == "sleep":
            if await self._block_until(target, wakeup):
                return True
        elif target > time.monotonic_ns():
            if self._timer is None:
                await asyncio.sleep((target - time.monotonic_ns()) / 1e9)
            else:
                await self._timerfd_wait(target)
        deadline = self._t0 + t_ns
        while time.monotonic_ns() < deadline:
            pass
        return False

    async def _block_until(self, target: int, wakeup: Wakeup | None) -> bool:
        """Whether `wakeup` was set before the target (monotonic ns)."""
        ahead = target - time.monotonic_ns()
        if ahead > self.block_ns:
            await asyncio.sleep((ahead - self.block_ns) / 1e9)
        # the passes come first even when late: a busy loop must not starve the event loop
        await asyncio.sleep(0)
        await asyncio.sleep(0)
        ahead = target - time.monotonic_ns()
        if wakeup is not None:
            return wakeup.take(ahead / 1e9)
        if ahead > 0:
            time.sleep(ahead / 1e9)
        return False

    async def _timerfd_wait(self, target: int) -> None:
        """The timer runs periodically at the step between the last two deadlines, so that a
        fixed-rate loop arms it once (a settime call costs more than the rest of a wake-up);
        a deadline off that grid re-arms it. Expiries before the target are slept through."""
        assert self._timer is not None
        loop = asyncio.get_running_loop()
        if self._reader_on is not loop:
            loop.add_reader(self._timer.fd, self._fired)
            self._reader_on = loop
        step = target - self._last_target
        on_grid = self._interval > 0 and step > 0 and step % self._interval == 0
        if not on_grid:
            self._interval = step if 0 < step <= 1_000_000_000 else 0
            self._timer.arm_at(target, self._interval)
        self._last_target = target
        while time.monotonic_ns() < target:
            self._waiter = loop.create_future()
            await self._waiter

    def close(self) -> None:
        """Give back the timer, the timer slack and the switch interval."""
        if self._timer is not None:
            if self._reader_on is not None and not self._reader_on.is_closed():
                self._reader_on.remove_reader(self._timer.fd)
            self._timer.close()
            self._timer = None
        if self._slack_before > 0:
            set_timer_slack(self._slack_before)
            self._slack_before = -1
        if self._switch_before is not None:
            sys.setswitchinterval(self._switch_before)
            self._switch_before = None
