"""Clocks for the loop: real (monotonic) and virtual (as fast as the CPU allows)."""

from __future__ import annotations

import asyncio
import time
from typing import Protocol


class Clock(Protocol):
    def now_ns(self) -> int: ...

    async def sleep_until(self, t_ns: int) -> None: ...


class VirtualClock:
    """Time moves only when the loop sleeps: deterministic, no waiting."""

    def __init__(self, start_ns: int = 0) -> None:
        self._now = start_ns

    def now_ns(self) -> int:
        return self._now

    async def sleep_until(self, t_ns: int) -> None:
        self._now = max(self._now, t_ns)
        await asyncio.sleep(0)  # let other tasks run, as a real sleep would


class RealClock:
    """time.monotonic_ns; sleeps coarse with asyncio, then spins the last stretch (asyncio's
    timer is 0.5–1 ms late at 1 kHz on these machines)."""

    def __init__(self, spin_ns: int = 300_000) -> None:
        self._t0 = time.monotonic_ns()
        self.spin_ns = spin_ns

    def now_ns(self) -> int:
        return time.monotonic_ns() - self._t0

    async def sleep_until(self, t_ns: int) -> None:
        ahead = t_ns - self.now_ns() - self.spin_ns
        if ahead > 0:
            await asyncio.sleep(ahead / 1e9)
        while self.now_ns() < t_ns:
            pass
