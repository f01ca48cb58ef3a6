"""The daemon's fixed-rate loop: drain the HAL, run the strategy (controller/strategies/
online.py), let the supervisor judge (controller/supervisor.py), command the device, measure
every tick's lateness; the run's summary, and the sink its records go to.

Deadline-based: tick n is due at t0 + n/rate; a tick that starts later than its deadline is
late by the difference; one that finds the next deadline already past is an overrun (the
missed ticks are skipped, not bunched). Dependencies come in through the constructor.
"""

from __future__ import annotations

import asyncio
import collections
import gc
import math
import resource
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from controller.commands import COMMANDS
from controller.strategies.online import Drive, Strategy
from controller.supervisor import HOLDING, GuardedHal, Supervisor
from estimator.params import OPEN_LOOP_FREQ_HZ
from estimator.partial_loop import Plant
from estimator.velocity import estimate_v0
from hal.base import Hal
from hal.clock import Clock, Wakeup
from hal.threads import in_daemon_thread
from hal.types import (
    ArmedTiming,
    CurrentSamples,
    DeviceInfo,
    Event,
    FaultEvent,
    ImpactEvent,
    PositionSamples,
    ReflexPolicy,
)

NS = 1_000_000_000
SPEEDS_KEPT = 1000  # impact speeds kept for the summary's last 100 and for tests
# the device's watchdog trips after 50 ms without one: ten in that time, so that a link that
# loses one frame in ten (1 % of its bytes corrupted) still never starves it
HEARTBEAT_NS = 5_000_000
# faults after which the board has the coils off on its own while the run goes on: the
# strategy in force starts again
REARMING = frozenset({"link_restored", "watchdog_trip"})


_HISTOGRAM_US = 100_000  # the whole run's lateness to 1 µs, up to 100 ms (later: the last bin)
# ticks binned at a time: 4096 of them made one tick in 4 s late by 0.1-0.5 ms (the list's
# conversion, 21 ns a tick, and the add over all the bins); 256 take 11 µs
_BIN_EVERY = 256
# Work handed to another thread (a fit) holds the GIL for 0.3-0.4 ms in real time: started with
# less than this left before the next tick it is still running then, and that tick waits for
# it; the impact goes to the strategy at the next tick instead (at most a period later)
_HAND_OVER_ROOM_NS = 600_000
# woken between ticks with less than this left, the loop leaves what woke it to the tick
# (a t_s sent then ran past the deadline: the next tick 50-160 µs late)
_BETWEEN_TICKS_ROOM_NS = 250_000


class Lateness:
    """Every tick's lateness, in bounded memory however long the daemon runs (a list of
    every tick grew by 2.4 MB a minute): the last `recent` ticks exactly, for the 1 Hz
    statistics and the status line, and the whole run as a histogram of 1 µs bins up to
    100 ms, with the largest kept exactly."""

    def __init__(self, recent: int) -> None:
        self.recent: collections.deque[int] = collections.deque(maxlen=max(recent, 1))
        self._unbinned: list[int] = []
        self._bins = np.zeros(_HISTOGRAM_US + 1, dtype=np.int64)
        self.count = 0
        self.max_ns = 0

    def add(self, lateness_ns: int) -> None:
        self.recent.append(lateness_ns)
        self._unbinned.append(lateness_ns)
        if lateness_ns > self.max_ns:
            self.max_ns = lateness_ns
        if len(self._unbinned) >= _BIN_EVERY:
            self._bin()

    def _bin(self) -> None:
        if self._unbinned:
            us = np.minimum(np.asarray(self._unbinned, dtype=np.int64) // 1000, _HISTOGRAM_US)
            counts = np.bincount(np.maximum(us, 0))  # up to the largest only: short
            self._bins[: counts.size] += counts
            self.count += len(self._unbinned)
            self._unbinned.clear()

    def percentiles_us(self) -> dict[str, float]:
        """p50, p99, p999 of the whole run (to the 1 µs bin), and the exact max."""
        self._bin()
        if self.count == 0:
            return {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0}
        cumulative = np.cumsum(self._bins)
        at = np.searchsorted(cumulative, np.array([0.5, 0.99, 0.999]) * self.count)
        p50, p99, p999 = (float(min(k, self.max_ns / 1e3)) for k in at)
        return {"p50": p50, "p99": p99, "p999": p999, "max": self.max_ns / 1e3}

    def recent_us(self) -> dict[str, float]:
        """The same of the last `recent` ticks, exactly."""
        return _percentiles(np.array(self.recent, dtype=np.float64) / 1e3)


@dataclass
class RunSummary:
    impacts: int
    speeds: list[float]  # the last ones (at most SPEEDS_KEPT)
    t_s_final: float | None
    lateness_us: dict[str, float]
    overruns: int
    cpu_percent: float
    rate_hz: float
    faults: list[dict[str, Any]]
    coils_off_at_exit: bool
    exit_reason: str
    link: dict[str, int] = field(default_factory=dict)
    impact_to_armed: list[ArmedTiming] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        last = self.speeds[-100:]
        return {
            "impacts": self.impacts,
            "v_avg_last100": float(np.mean(last)) if last else None,
            "t_s_final": self.t_s_final,
            "loop": {
                "rate_hz": self.rate_hz,
                "lateness_us": self.lateness_us,
                "overruns": self.overruns,
                "cpu_percent": self.cpu_percent,
            },
            "faults": self.faults,
            "coils_off_at_exit": self.coils_off_at_exit,
            "exit_reason": self.exit_reason,
            "link": self.link,
            "impact_to_armed": armed_summary(self.impact_to_armed, self.link),
        }


def armed_summary(timings: list[ArmedTiming], link: dict[str, int]) -> dict[str, Any]:
    """Impact edge → the device's ack of the t_s computed from it, ms (device time), and the
    medians of its parts; none in process or for a strategy that arms no t_s per impact."""
    if not timings:
        return {"n": 0, "p50_ms": None, "p99_ms": None, "max_ms": None, "stale_t_s_cycles": 0}
    ns = np.array([(t.total_ns, t.report_ns, t.host_ns, t.to_device_ns) for t in timings])
    ms = ns.astype(np.float64) / 1e6
    p50, p99 = np.percentile(ms[:, 0], [50, 99])
    return {
        "n": len(timings),
        "p50_ms": float(p50),
        "p99_ms": float(p99),
        "max_ms": float(ms[:, 0].max()),
        "stale_t_s_cycles": link.get("stale_t_s_cycles", 0),
        # where the median goes: the impact's report to the host, the host, the way back
        "parts_p50_ms": dict(
            zip(("report", "host", "to_device"), np.median(ms[:, 1:], axis=0).tolist(), strict=True)
        ),
    }


class Sink(Protocol):
    """Where the loop's records go (controller.telemetry.Telemetry); every call returns at
    once."""

    def impact(self, doc: dict[str, Any]) -> None: ...

    def fault(self, doc: dict[str, Any]) -> None: ...

    def state(self, doc: dict[str, Any]) -> None: ...

    def samples(self, doc: dict[str, Any]) -> None: ...

    def positions(self, doc: dict[str, Any]) -> None:
        """A batch of the board's position fixes (capability `position`)."""
        ...

    def loop_stats(self, doc: dict[str, Any]) -> None:
        """Once a second; the sink adds what it knows of itself (its drops)."""
        ...


class StrategyFactory(Protocol):
    """The strategies a loop can switch to (controller.strategies.online.DaemonStrategies)."""

    def strategy(self, name: str, t_s: float | None, drive: Drive) -> Strategy: ...

    def plant(self, current_A: float) -> Plant:
        """The estimator's plant at this coil current."""
        ...


STATE_HZ = 25.0
FREQ_MAX_HZ = 100.0  # cmd/freq: the open loops' frequencies


class BenchLoop:
    """The fixed-rate loop. `driving`: the strategy has the coils (False: coils off, the loop
    still runs, heartbeats and reports). An e-stop holds the coils off until `rearm` and an
    explicit `start`; any other safety stop ends the run. Commands (`execute`) run on the
    loop's own event loop, between ticks."""

    def __init__(
        self,
        clock: Clock,
        hal: Hal,
        strategy: Strategy,
        supervisor: Supervisor,
        rate_hz: float = 1000.0,
        *,
        sink: Sink | None = None,
        plant: Plant | None = None,
        strategies: StrategyFactory | None = None,
        drive: Drive | None = None,
        autostart: bool = True,
        on_fault: Callable[[dict[str, Any]], None] | None = None,
        wakeup: Wakeup | None = None,
    ) -> None:
        if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 20_000.0):
            raise ValueError(f"rate_hz = {rate_hz!r}: must be in [1, 20000]")
        self.clock, self.strategy, self.supervisor = clock, strategy, supervisor
        self.hal = GuardedHal(hal, supervisor)
        self.period_ns = round(NS / rate_hz)
        self.rate_hz = rate_hz
        self.sink, self.plant, self.strategies = sink, plant, strategies
        # the drive the operator set (cmd/current, cmd/freq); the strategy runs it
        self.drive = drive or Drive(strategy.current_A, OPEN_LOOP_FREQ_HZ)
        self.on_fault = on_fault  # each fault as it is recorded (the daemon logs it)
        # set by another thread to run `_between_ticks` now: the strategy's and the HAL's,
        # when they were given it (without, nothing sets it and each tick waits its time)
        self.wakeup = wakeup or Wakeup()
        self.driving = autostart
        self.running = False  # between the first tick and the last
        self.stop_reason: str | None = None
        self._stopping = asyncio.Event()  # set with stop_reason: ends a warm-up or an open
        self.impacts = 0
        self.speeds: collections.deque[float] = collections.deque(maxlen=SPEEDS_KEPT)
        self.lateness = Lateness(recent=int(rate_hz))
        self.overruns = 0
        self._faults_sent = 0
        self._last_currents = (0.0, 0.0)
        self._t0 = 0
        # min(the constants above, a share of the period): in virtual time, where the clock
        # stands still within a tick, the whole period is left and nothing waits
        self._hand_over_room = min(_HAND_OVER_ROOM_NS, int(0.6 * self.period_ns))
        self._between_room = min(_BETWEEN_TICKS_ROOM_NS, int(0.25 * self.period_ns))
        self._held: list[ImpactEvent] = []  # impacts the strategy gets at the next tick
        self.device: DeviceInfo | None = None  # what the device said of itself at open

    def request_stop(self, reason: str) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason
        self._stopping.set()

    async def _unless_stopped(self, work: asyncio.Future[Any]) -> bool:
        """Wait for `work`, unless a stop is requested first (then it is cancelled, or, in a
        thread, left to the process's exit): whether it finished."""
        stop = asyncio.ensure_future(self._stopping.wait())
        try:
            await asyncio.wait({work, stop}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stop.cancel()
        if not work.done():
            work.cancel()
            return False
        work.result()  # its exception, if it failed
        return True

    # --- commands (on the loop's event loop) ------------------------------------------------

    async def execute(self, name: str, value: Any) -> dict[str, Any]:
        """One command: `{"ok": true, …}` or `{"ok": false, "error": …}`."""
        sup = self.supervisor
        if name == "status":
            return {"ok": True, **self.status()}
        if name == "estop":
            sup.estop(self.hal.now(), "operator")
            await self._hold_off()
            return {"ok": True, "coils_off": self.hal.coils_off}
        if name == "rearm":
            sup.rearm()
            return {"ok": True, "driving": self.driving}
        if name == "stop":
            await self._hold_off()
            return {"ok": True, "coils_off": self.hal.coils_off}
        if name == "start":
            if sup.stopped_reason is not None:
                return {"ok": False, "error": f"start: refused, {sup.stopped_reason} holds: rearm"}
            if not self.driving:
                await self._start_driving()
            return {"ok": True, "driving": True}
        if name == "mode":
            return await self._set_mode(value)
        if name == "t_s":
            return await self._set_t_s(value)
        if name == "current":
            return await self._set_current(value)
        if name == "freq":
            return await self._set_freq(value)
        return {
            "ok": False,
            "error": f"unknown command {name!r}: choose one of {', '.join(COMMANDS)}",
        }

    async def _rearm_after(self, fault: FaultEvent) -> None:
        """The board left the coils off on its own (a hello after the link came back, a
        watchdog trip): the strategy in force starts again, unless a stop holds."""
        if self.supervisor.stopped_reason is not None:
            return
        if fault.code == "watchdog_trip":  # fed first: a tripped board refuses the reflex
            await self.hal.heartbeat()
        await self.strategy.start(self.hal)

    async def _hold_off(self) -> None:
        self.driving = False
        await self.hal.command(ReflexPolicy("off"))

    async def _start_driving(self) -> None:
        self.supervisor.restart_stall_clock(self.hal.now())
        self.driving = True
        await self.strategy.start(self.hal)

    async def _set_mode(self, value: Any) -> dict[str, Any]:
        if self.strategies is None:
            return {"ok": False, "error": "mode: this loop has no strategy factory"}
        if not isinstance(value, str):
            return {"ok": False, "error": f"mode: value = {value!r}: must be a strategy name"}
        try:
            strategy = self.strategies.strategy(value, None, self.drive)
        except ValueError as exc:
            return {"ok": False, "error": f"mode: {exc}"}
        return await self._switch(strategy)

    @staticmethod
    def _number(name: str, value: Any, low: float, high: float, unit: str) -> str | None:
        """Why `value` is not a number in (low, high] `unit`, or None."""
        if isinstance(value, bool) or not isinstance(value, int | float):
            return f"{name}: value = {value!r}: must be a number of {unit}"
        if not (math.isfinite(value) and low < value <= high):
            return f"{name}: value = {value!r}: must be in ({low:g}, {high:g}] {unit}"
        return None

    async def _set_current(self, value: Any) -> dict[str, Any]:
        """The drive current from now on (the reflex's from the next cycle): the strategy in
        force, made again for it (the tuner starts from its t_s, its model at this force)."""
        i_max = self.supervisor.limits.i_max_A
        error = self._number("current", value, 0.0, i_max, "A")
        if error is not None:
            return {"ok": False, "error": error}
        if self.strategies is None:
            return {"ok": False, "error": "current: this loop has no strategy factory"}
        drive = Drive(float(value), self.drive.freq_hz)
        strategy = self.strategies.strategy(self.strategy.name, self.strategy.t_s, drive)
        self.drive = drive
        self.plant = self.strategies.plant(drive.current_A)
        return await self._switch(strategy)

    async def _set_freq(self, value: Any) -> dict[str, Any]:
        error = self._number("freq", value, 0.0, FREQ_MAX_HZ, "Hz")
        if error is not None:
            return {"ok": False, "error": error}
        if not self.strategy.name.startswith("open-") or self.strategies is None:
            return {
                "ok": False,
                "error": f"freq: only the open loops take a frequency (mode is "
                f"{self.strategy.name}: send mode open-square or open-sine first)",
            }
        drive = Drive(self.drive.current_A, float(value))
        strategy = self.strategies.strategy(self.strategy.name, None, drive)
        self.drive = drive
        return await self._switch(strategy)

    async def _set_t_s(self, value: Any) -> dict[str, Any]:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return {"ok": False, "error": f"t_s: value = {value!r}: must be a number of s"}
        if not (math.isfinite(value) and 0.0 < value <= 1.0):
            return {"ok": False, "error": f"t_s: value = {value!r}: must be in (0, 1] s"}
        if self.strategy.name != "partial" or self.strategies is None:
            return {
                "ok": False,
                "error": f"t_s: only the partial strategy takes a t_s (mode is "
                f"{self.strategy.name}: send mode partial first)",
            }
        return await self._switch(self.strategies.strategy("partial", float(value), self.drive))

    async def _switch(self, strategy: Strategy) -> dict[str, Any]:
        strategy.warm_up()
        self.wakeup.disarm(self.strategy)  # (a fit it left in flight will never be sent)
        self._held.clear()  # (impacts that came under the old one's drive)
        self.strategy = strategy
        if self.driving and self.supervisor.stopped_reason is None:
            await strategy.start(self.hal)
        return {"ok": True, "mode": strategy.name, "t_s": strategy.t_s, **self._drive_state()}

    def _drive_state(self) -> dict[str, Any]:
        return {
            "current_A": self.drive.current_A,
            "freq_hz": self.drive.freq_hz if self.strategy.name.startswith("open-") else None,
        }

    def _state(self) -> dict[str, Any]:
        """What `state` records and the status reply share."""
        return {
            "mode": self.strategy.name,
            "driving": self.driving,
            "stopped_reason": self.supervisor.stopped_reason,
            "impacts": self.impacts,
            "t_s": self.strategy.t_s,
            "v_last": self.speeds[-1] if self.speeds else None,
            "i_ant_A": self._last_currents[0],
            "i_post_A": self._last_currents[1],
            # the drive's commanded level (0 while the coils are held off)
            "i_cmd_A": self.strategy.current_A
            if self.driving and self.supervisor.stopped_reason is None
            else 0.0,
            **self._drive_state(),
        }

    def _last_second_lateness_us(self) -> dict[str, float]:
        return self.lateness.recent_us()

    def status(self) -> dict[str, Any]:
        return {
            **self._state(),
            "t": self.hal.now() / NS,  # device time, s: what impact records' `t` count in
            "coils_off": self.hal.coils_off,
            "uptime_s": (self.clock.now_ns() - self._t0) / NS,
            "loop": {
                "rate_hz": self.rate_hz,
                "lateness_us": self._last_second_lateness_us(),
                "overruns": self.overruns,
            },
            "faults": self.supervisor.faults[-10:],
            "link": self.hal.counters(),
            "device": None
            if self.device is None
            else {
                "name": self.device.name,
                "protocol_version": self.device.protocol_version,
                "capabilities": sorted(self.device.capabilities),
            },
            **self._power_stage(),
        }

    def _power_stage(self) -> dict[str, Any]:
        """Who drives the coils: the board's own stages (confirmed by its acks), or stages the
        host drives itself, one-way, confirmed once a current they drove was measured."""
        stage = None if self.device is None else self.device.power_stage
        if stage is None:
            return {"power_stage": "board", "confirmed": self.device is not None}
        return {
            "power_stage": stage,
            "confirmed": bool(self.hal.counters().get("power_stage_confirmed", 0)),
        }

    # --- records out ------------------------------------------------------------------------

    def _publish_impact(self, event: ImpactEvent, now: int) -> None:
        assert self.sink is not None
        v0_est: float | None = None
        branch: str | None = None
        if self.plant is not None and event.dt_ns is not None and event.t_s > 0:
            est = estimate_v0(event.dt_ns / NS, event.t_s, self.plant)
            v0_est, branch = est.v0, str(est.branch)
        self.sink.impact(
            {
                "seq": event.seq,
                "t": event.t_ns / NS,
                "dt": None if event.dt_ns is None else event.dt_ns / NS,
                "t_s": event.t_s,
                "v_pre": event.v_pre,
                "v_post": event.v_post_prev,
                "detector": event.detector,
                "t_i_pre": event.t_i_pre,
                "t_i_post": event.t_i_post,
                "t_spring": None if event.t_spring_ns is None else event.t_spring_ns / NS,
                "v0_est": v0_est,
                "branch": branch,
                "mode": self.strategy.name,
                "t_host_ns": time.monotonic_ns()
                - (now - event.t_ns),  # when it happened, host clock
            }
        )

    def _report_faults(self) -> None:
        """The faults recorded since the last tick, to the sink and the fault log."""
        faults = self.supervisor.faults
        while self._faults_sent < len(faults):
            fault = faults[self._faults_sent]
            self._faults_sent += 1
            if self.sink is not None:
                self.sink.fault(fault)
            if self.on_fault is not None:
                self.on_fault(fault)

    def _publish_tick(self, n: int, now: int, state_every: int) -> None:
        assert self.sink is not None
        if n % state_every == 0:
            self.sink.state({"t": now / NS, **self._state()})

    def _publish_second(self, cpu_percent: float) -> None:
        assert self.sink is not None
        self.sink.loop_stats(
            {
                "rate_hz": self.rate_hz,
                "lateness_us": self._last_second_lateness_us(),
                "overruns": self.overruns,
                "cpu_percent": cpu_percent,
            }
        )

    # --- the loop ---------------------------------------------------------------------------

    def _warm_up(self) -> None:
        """Every kernel a tick may call, compiled or loaded before the first tick: a first
        one inside a tick costs tens of ms to seconds, and a board's watchdog trips at 50."""
        self.strategy.warm_up()
        self.supervisor.warm_up()
        if self.sink is not None and self.plant is not None:  # the impact records' v0 estimate
            estimate_v0(0.1, 0.03, self.plant)

    async def run(
        self,
        *,
        duration_s: float | None = None,
        impacts: int | None = None,
        on_status: Any = None,
        on_ready: Any = None,
        ahead: Callable[[], Coroutine[Any, Any, None]] | None = None,
    ) -> RunSummary:
        """`ahead`: work before the warm-ups (the daemon's compile ahead), cancelled by a stop
        as they are abandoned."""
        hal, clock = self.hal, self.clock
        started = ahead is None or await self._unless_stopped(asyncio.ensure_future(ahead()))
        started = started and await self._unless_stopped(in_daemon_thread(self._warm_up))
        # what start-up made lives as long as the run: out of the collector's sight, so that a
        # full collection walks only what the run makes (30–70 ms holding the GIL with it in,
        # stalling the ticks and a backend's own threads); before the device is driven, so
        # that the collection itself starves no watchdog
        gc.collect()
        gc.freeze()
        opening = asyncio.ensure_future(hal.open()) if started else None
        if opening is None or not await self._unless_stopped(opening):
            await hal.close()  # a signal while compiling or reaching the device: nothing ran
            return self._summary(0.0)
        self.device = opening.result()
        dev0 = hal.now()  # device time: events, deadlines
        self.supervisor.restart_stall_clock(dev0)
        if self.driving:
            await self.strategy.start(hal)
        else:
            await hal.command(ReflexPolicy("off"))
        self.running = True
        if on_ready is not None:
            on_ready()
        # the ticks' grid starts here: what came before (the start's commands, the ready
        # record, real-time mode's mlockall: 4-5 ms) made the first tick late, an overrun
        t0 = self._t0 = clock.now_ns()
        n = 0
        next_heartbeat = t0
        wall0, cpu0 = time.monotonic(), _cpu_s()
        wall_s, cpu_s = wall0, cpu0
        period, supervisor, sink, lateness, wakeup = (
            self.period_ns,
            self.supervisor,
            self.sink,
            self.lateness,
            self.wakeup,
        )
        end_ns = dev0 + round(duration_s * NS) if duration_s is not None else None
        every_second = max(int(self.rate_hz), 1)
        state_every = max(int(self.rate_hz / STATE_HZ), 1)
        try:
            while self.stop_reason is None:
                due = t0 + n * period
                if wakeup.armed:
                    await self._sleep_until(due)
                else:
                    await clock.sleep_until(due)
                now = clock.now_ns()
                lateness.add(now - due)
                events = hal.drain()
                if now >= next_heartbeat:
                    await hal.heartbeat()
                    next_heartbeat = now + HEARTBEAT_NS
                dev = hal.now()
                if self._held:
                    await self._hand_held_over()
                if events:
                    await self._handle(events, dev, due + period)
                if self.driving:
                    await self.strategy.on_tick(hal, dev)
                    supervisor.check(dev)
                reason = supervisor.stopped_reason
                if reason in HOLDING:
                    if self.driving or not hal.coils_off:
                        await self._hold_off()
                elif reason is not None:
                    self.request_stop(f"fault: {reason}")
                if impacts is not None and self.impacts >= impacts:
                    self.request_stop("impacts")
                if end_ns is not None and dev >= end_ns:
                    self.request_stop("duration")
                if len(supervisor.faults) > self._faults_sent:
                    self._report_faults()
                if sink is not None:
                    self._publish_tick(n, dev, state_every)
                if n % every_second == 0:
                    if on_status is not None:
                        on_status(self)
                    if sink is not None and n:
                        w, c = time.monotonic(), _cpu_s()
                        self._publish_second(100.0 * (c - cpu_s) / max(w - wall_s, 1e-9))
                        wall_s, cpu_s = w, c
                n += 1
                late = clock.now_ns()
                behind = (late - (t0 + n * period)) // period
                if behind > 0:  # skip the ticks already missed
                    self.overruns += 1
                    n += int(behind)
                    supervisor.on_overrun(late, self.rate_hz)
        except BaseException as exc:  # any way out ends with the coils off
            self.request_stop(f"exception: {type(exc).__name__}: {exc}")
            raise
        finally:
            self.running = False
            await hal.close()
            self._report_faults()
            if sink is not None:
                self._publish_tick(0, hal.now(), 1)
        wall = time.monotonic() - wall0
        cpu = 100.0 * (_cpu_s() - cpu0) / wall if wall > 0 else 0.0
        return self._summary(cpu)

    async def _handle(self, events: list[Event], dev: int, next_due: int) -> None:
        """The events of one drain, at device time `dev`; `next_due`: the next tick's time."""
        hal, sink, supervisor = self.hal, self.sink, self.supervisor
        for event in events:
            supervisor.on_event(event)
            if isinstance(event, FaultEvent):
                if event.code in REARMING and self.driving:
                    await self._rearm_after(event)
            elif isinstance(event, ImpactEvent):
                self.impacts += 1
                if event.v_pre is not None:
                    self.speeds.append(event.v_pre)
                if sink is not None:
                    self._publish_impact(event, dev)
                if self.driving:
                    if next_due - self.clock.now_ns() < self._hand_over_room:
                        self._held.append(event)
                    else:
                        await self.strategy.on_impact(hal, event)
            elif isinstance(event, CurrentSamples):
                self._last_currents = (float(event.i_ant_A[-1]), float(event.i_post_A[-1]))
                if sink is not None:
                    sink.samples(
                        {
                            "t0_ns": event.t_ns,
                            "times_ns": event.times_ns.tolist(),
                            "i_ant_A": event.i_ant_A.tolist(),
                            "i_post_A": event.i_post_A.tolist(),
                        }
                    )
            elif isinstance(event, PositionSamples) and sink is not None:
                sink.positions(
                    {
                        "t0_ns": event.t_ns,
                        "times_ns": event.times_ns.tolist(),
                        "z_m": [None if math.isnan(z) else z for z in event.z_m.tolist()],
                        "quality": event.good.astype(int).tolist(),
                    }
                )

    async def _sleep_until(self, due: int) -> None:
        """Until the tick's time, doing what cannot wait for it whenever `wakeup` is set."""
        wakeup = self.wakeup
        while wakeup.armed:
            if not await self.clock.sleep_until_or(due, wakeup):
                return
            if due - self.clock.now_ns() < self._between_room:
                break  # the tick is near: it does what this was woken for
            await self._between_ticks(due)
        await self.clock.sleep_until(due)

    async def _hand_held_over(self) -> None:
        """The impacts the last tick held back (too little of it was left), to the strategy
        first thing in this one, whatever is left of it."""
        held, self._held = self._held, []
        if self.driving:
            for event in held:
                await self.strategy.on_impact(self.hal, event)

    async def _between_ticks(self, due: int) -> None:
        """The loop woken before the tick due at `due` (`wakeup`: an impact's frames in, a fit
        done): what the HAL has, and the strategy's turn; the rest of a tick waits for its time."""
        hal = self.hal
        events = hal.drain()
        dev = hal.now()
        await self._handle(events, dev, due)
        if self.driving:
            await self.strategy.on_tick(hal, dev)

    def _summary(self, cpu_percent: float) -> RunSummary:
        return RunSummary(
            self.impacts,
            list(self.speeds),
            self.strategy.t_s,
            self.lateness.percentiles_us(),
            self.overruns,
            cpu_percent,
            self.rate_hz,
            self.supervisor.faults,
            self.hal.coils_off,
            self.stop_reason or "done",
            self.hal.counters(),
            self.hal.impact_to_armed(),
        )


def _percentiles(lat_us: np.ndarray) -> dict[str, float]:
    if lat_us.size == 0:
        return {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0}
    p50, p99, p999 = np.percentile(lat_us, [50, 99, 99.9])
    return {"p50": float(p50), "p99": float(p99), "p999": float(p999), "max": float(lat_us.max())}


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime
