"""The daemon's fixed-rate loop: drain the HAL, run the strategy, let the supervisor judge,
command the device, measure every tick's lateness.

Deadline-based: tick n is due at t0 + n/rate; a tick that starts later than its deadline is
late by the difference; one that finds the next deadline already past is an overrun (the
missed ticks are skipped, not bunched). Dependencies come in through the constructor.
"""

from __future__ import annotations

import asyncio
import math
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from controller.tuner import ImpactRecord, Tuner
from estimator.partial_loop import Plant
from estimator.thermal import i2t_heat
from estimator.velocity import estimate_v0
from hal.base import Hal
from hal.clock import Clock
from hal.types import (
    CoilCommand,
    Command,
    CurrentSamples,
    DeviceInfo,
    Event,
    FaultEvent,
    ImpactEvent,
    ReflexPolicy,
)

NS = 1_000_000_000
HEARTBEAT_NS = 10_000_000  # the device's watchdog trips after 50 ms without one


class Strategy(Protocol):
    name: str

    async def start(self, hal: Hal) -> None: ...

    async def on_impact(self, hal: Hal, event: ImpactEvent) -> None: ...

    async def on_tick(self, hal: Hal, now_ns: int) -> None: ...

    def warm_up(self) -> None:
        """Before the loop runs: whatever would otherwise stall the first ticks."""
        ...

    @property
    def t_s(self) -> float | None:
        """The switching time in force, s (None: an open-loop drive has none)."""
        ...


class FixedReflex:
    """`partial` at a fixed t_s, or `ideal`: the device's reflex does all the switching."""

    def __init__(self, mode: str, t_s: float = 0.0, current_A: float = 15.0) -> None:
        self.name = mode
        self._policy = ReflexPolicy(mode, t_s, current_A)  # type: ignore[arg-type]

    @property
    def t_s(self) -> float:
        return self._policy.t_s

    def warm_up(self) -> None:
        """Nothing to compile: the device does the switching."""

    async def start(self, hal: Hal) -> None:
        await hal.command(self._policy)

    async def on_impact(self, hal: Hal, event: ImpactEvent) -> None:
        pass

    async def on_tick(self, hal: Hal, now_ns: int) -> None:
        pass


class OpenLoop:
    """`open-square` / `open-sine` at freq_hz (thesis §4.3): the host drives the coils,
    time-tagged up to `lookahead_ns` ahead so that the waveform carries none of the loop's
    jitter. Square: posterior for the first half period, then anterior. Sine: F = −F_mag·
    sin(2πft), held over each loop period at its value in the middle of the period (a
    zero-order hold without the half-period delay); each coil's current is I·√|F/F_mag|."""

    def __init__(
        self,
        kind: str,
        freq_hz: float,
        current_A: float = 15.0,
        period_ns: int = 1_000_000,
        lookahead_ns: int = 10_000_000,
    ) -> None:
        if kind not in ("square", "sine"):
            raise ValueError(f"open loop kind = {kind!r}: choose square or sine")
        if not (math.isfinite(freq_hz) and 0 < freq_hz <= 1000):
            raise ValueError(f"freq_hz = {freq_hz!r}: must be in (0, 1000] Hz")
        self.name = f"open-{kind}"
        self.kind, self.freq_hz, self.current_A = kind, freq_hz, current_A
        self.period_ns, self.lookahead_ns = period_ns, lookahead_ns
        self._t0 = 0
        self._k = 0  # the next edge (square) or hold (sine) to send

    @property
    def t_s(self) -> float | None:
        return None

    def _command(self, k: int) -> CoilCommand:
        i = self.current_A
        if self.kind == "square":
            at = self._t0 + round(k * NS / (2.0 * self.freq_hz))
            return CoilCommand(i, 0.0, at) if k % 2 else CoilCommand(0.0, i, at)
        at = self._t0 + k * self.period_ns
        level = -math.sin(2.0 * math.pi * self.freq_hz * (k + 0.5) * self.period_ns / NS)
        return CoilCommand(i * math.sqrt(max(level, 0.0)), i * math.sqrt(max(-level, 0.0)), at)

    async def _send_ahead(self, hal: Hal, now_ns: int) -> None:
        while True:
            cmd = self._command(self._k)
            if cmd.at_ns is None or cmd.at_ns > now_ns + self.lookahead_ns:
                return
            await hal.command(cmd)
            self._k += 1

    def warm_up(self) -> None:
        """Nothing to compile."""

    async def start(self, hal: Hal) -> None:
        self._t0, self._k = hal.now(), 0
        await self._send_ahead(hal, self._t0)

    async def on_impact(self, hal: Hal, event: ImpactEvent) -> None:
        pass

    async def on_tick(self, hal: Hal, now_ns: int) -> None:
        await self._send_ahead(hal, now_ns)


class AutoStrategy:
    """The partial reflex with t_s from the tuner after every impact record; an impact
    overdue by the tuner's deadline restarts the reflex (if the device saw none either).

    offload: run the tuner (its identification is a least-squares fit) in a worker thread,
    so that a slow fit never holds up a tick; the answer is sent when it is ready, well
    before t_s. Off in virtual time, where the run must be deterministic."""

    name = "auto"

    def __init__(self, tuner: Tuner, current_A: float = 15.0, offload: bool = False) -> None:
        self.tuner = tuner
        self.current_A = current_A
        self.offload = offload
        self._last_ns = 0
        self._last_seq = 0
        self._pending: asyncio.Future[float] | None = None
        self._queued: list[ImpactRecord] = []

    @property
    def t_s(self) -> float:
        return self.tuner.t_s

    def warm_up(self) -> None:
        self.tuner.warm_up()

    async def start(self, hal: Hal) -> None:
        self._last_ns = hal.now()
        await hal.command(ReflexPolicy("partial", self.tuner.t_s, self.current_A))

    async def on_impact(self, hal: Hal, event: ImpactEvent) -> None:
        rec = ImpactRecord(
            seq=event.seq,
            dt=None if event.dt_ns is None else event.dt_ns / NS,
            t_s=event.t_s,
            v_pre=event.v_pre,
            v_post_prev=event.v_post_prev,
        )
        self._last_ns, self._last_seq = event.t_ns, event.seq
        if not self.offload:
            await hal.command(ReflexPolicy("partial", self.tuner.on_impact(rec), self.current_A))
            return
        self._queued.append(rec)
        await self._pump(hal)

    async def _pump(self, hal: Hal) -> None:
        if self._pending is not None and self._pending.done():
            t_s = self._pending.result()
            self._pending = None
            await hal.command(ReflexPolicy("partial", t_s, self.current_A))
        if self._pending is None and self._queued:
            rec = self._queued.pop(0)
            self._pending = asyncio.get_running_loop().run_in_executor(
                None, self.tuner.on_impact, rec
            )

    async def on_tick(self, hal: Hal, now_ns: int) -> None:
        if self.offload:
            await self._pump(hal)
        if self._pending is None and now_ns - self._last_ns > self.tuner.deadline_s() * NS:
            t_s = self.tuner.on_missed()
            await hal.command(ReflexPolicy("partial", t_s, self.current_A))
            await hal.restart(self._last_seq)
            self._last_ns = now_ns


@dataclass(frozen=True)
class SafetyLimits:
    """Defaults for the Table 5.1 coil: 15 A continuous; 0.16 Ω dissipates 36 W there."""

    i_max_A: float = 15.0  # instantaneous clamp (a sample above 105 % of it is a fault)
    i2t_limit_A: float = 15.0  # RMS current the winding may carry indefinitely
    thermal_tau_s: float = 60.0  # the winding's thermal time constant (a 10 AWG, 0.4 kg coil)
    stall_s: float = 2.0  # no impact for this long while driving: stop
    max_overrun_share: float = 0.2  # more skipped ticks than this share over a second: stop
    stop_on_link_loss: bool = True  # a lost device link stops the run (False: wait for it)


# device faults that end a run; the others are reported and the run goes on
STOPPING_FAULTS = frozenset({"power_stage_trip", "overcurrent"})


@dataclass
class Supervisor:
    """Judges every event and tick; a stop reason latches until `rearm()`.

    I²t: per coil, θ = the exponentially weighted mean of i² over thermal_tau_s (the winding's
    temperature rise is proportional to it); θ > i2t_limit² stops the run."""

    limits: SafetyLimits
    faults: list[dict[str, Any]] = field(default_factory=list)
    stopped_reason: str | None = None
    heat_A2: list[float] = field(default_factory=lambda: [0.0, 0.0])
    _last_impact_ns: int = 0
    _last_sample_ns: int | None = None
    _overruns: list[int] = field(default_factory=list)
    link_down: bool = False  # waiting for a lost link: no stall verdicts meanwhile

    def fault(self, t_ns: int, code: str, detail: str, stop: bool) -> None:
        self.faults.append({"t": t_ns / NS, "code": code, "detail": detail})
        if stop and self.stopped_reason is None:
            self.stopped_reason = code

    def estop(self, t_ns: int, why: str = "operator") -> None:
        self.fault(t_ns, "estop", why, stop=True)

    def warm_up(self) -> None:
        """Load the compiled I²t kernel before the loop runs (a first load inside a tick
        holds it up for tens of ms, a first compile for a second)."""
        i2t_heat(np.zeros(1, np.int64), np.zeros(1), 0, 0.0, 1.0, 1.0)

    def rearm(self) -> None:
        """The explicit step back after an e-stop or a safety stop."""
        self.stopped_reason = None
        self._last_impact_ns = self._last_sample_ns or self._last_impact_ns

    def on_event(self, event: Event) -> None:
        if isinstance(event, ImpactEvent):
            self._last_impact_ns = event.t_ns
        elif isinstance(event, FaultEvent):
            stop = event.code in STOPPING_FAULTS
            if event.code == "link_lost":
                stop, self.link_down = self.limits.stop_on_link_loss, True
            elif event.code == "link_restored":
                self.link_down, self._last_impact_ns = False, event.t_ns
            self.fault(event.t_ns, event.code, event.detail, stop=stop)
        elif isinstance(event, CurrentSamples):
            self._on_samples(event)

    def _on_samples(self, batch: CurrentSamples) -> None:
        times = batch.times_ns
        prev = int(times[0]) if self._last_sample_ns is None else self._last_sample_ns
        tau, limit = self.limits.thermal_tau_s, self.limits.i2t_limit_A**2
        for c, (coil, currents) in enumerate(
            (("anterior", batch.i_ant_A), ("posterior", batch.i_post_A))
        ):
            heat, hot_at, worst = i2t_heat(times, currents, prev, self.heat_A2[c], tau, limit)
            if abs(worst) > 1.05 * self.limits.i_max_A:
                self.fault(int(times[0]), "overcurrent", f"{coil} coil at {worst:.3g} A", stop=True)
            self.heat_A2[c] = heat
            if hot_at >= 0:
                rms = math.sqrt(heat)
                self.fault(hot_at, "i2t", f"{coil} coil at {rms:.3g} A rms", stop=True)
        self._last_sample_ns = int(times[-1])

    def on_overrun(self, t_ns: int, rate_hz: float) -> None:
        """One more late tick; too many of them within a second stops the run."""
        self._overruns = [t for t in self._overruns if t_ns - t <= NS]
        self._overruns.append(t_ns)
        if len(self._overruns) > self.limits.max_overrun_share * rate_hz:
            self.fault(t_ns, "overrun", f"{len(self._overruns)} late ticks in 1 s", stop=True)

    def check(self, now_ns: int) -> None:
        if not self.link_down and now_ns - self._last_impact_ns > self.limits.stall_s * NS:
            self.fault(now_ns, "stall", f"no impact for {self.limits.stall_s:g} s", stop=True)


class GuardedHal:
    """The HAL as the strategies see it: every command passes the supervisor first. Currents
    are clamped to i_max_A (the first clamp is logged as a fault that does not stop the
    run); while the supervisor holds a stop, only `off` gets through, until `rearm()`."""

    def __init__(self, hal: Hal, supervisor: Supervisor) -> None:
        self.hal, self.supervisor = hal, supervisor
        self.refused = 0
        self._clamped = False
        # reading needs no guard: the tick's calls go straight to the HAL
        self.drain: Callable[[], list[Event]] = hal.drain
        self.now: Callable[[], int] = hal.now

    def _clamp(self, current_A: float) -> float:
        limit = self.supervisor.limits.i_max_A
        if current_A > limit and not self._clamped:
            self._clamped = True
            self.supervisor.fault(
                self.hal.now(), "clamp", f"{current_A:.3g} A asked, {limit:.3g} A sent", stop=False
            )
        return min(current_A, limit)

    async def command(self, command: Command) -> None:
        if isinstance(command, ReflexPolicy) and command.mode == "off":
            await self.hal.command(command)
            return
        if self.supervisor.stopped_reason is not None:
            self.refused += 1
            return
        if isinstance(command, CoilCommand):
            command = CoilCommand(
                self._clamp(command.i_ant_A), self._clamp(command.i_post_A), command.at_ns
            )
        else:
            command = ReflexPolicy(command.mode, command.t_s, self._clamp(command.current_A))
        await self.hal.command(command)

    async def restart(self, since_seq: int) -> bool:
        if self.supervisor.stopped_reason is not None:
            self.refused += 1
            return False
        return await self.hal.restart(since_seq)

    async def open(self) -> DeviceInfo:
        return await self.hal.open()

    async def heartbeat(self) -> None:
        await self.hal.heartbeat()

    async def close(self) -> None:
        await self.hal.close()

    @property
    def coils_off(self) -> bool:
        return self.hal.coils_off

    def counters(self) -> dict[str, int]:
        return self.hal.counters()


@dataclass
class RunSummary:
    impacts: int
    speeds: list[float]
    t_s_final: float | None
    lateness_ns: np.ndarray
    overruns: int
    cpu_percent: float
    rate_hz: float
    faults: list[dict[str, Any]]
    coils_off_at_exit: bool
    exit_reason: str
    link: dict[str, int] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        last = self.speeds[-100:]
        return {
            "impacts": self.impacts,
            "v_avg_last100": float(np.mean(last)) if last else None,
            "t_s_final": self.t_s_final,
            "loop": {
                "rate_hz": self.rate_hz,
                "lateness_us": _percentiles(self.lateness_ns / 1e3),
                "overruns": self.overruns,
                "cpu_percent": self.cpu_percent,
            },
            "faults": self.faults,
            "coils_off_at_exit": self.coils_off_at_exit,
            "exit_reason": self.exit_reason,
            "link": self.link,
        }


class Sink(Protocol):
    """Where the loop's records go (controller.telemetry.Telemetry); every call returns at
    once."""

    def impact(self, doc: dict[str, Any]) -> None: ...

    def fault(self, doc: dict[str, Any]) -> None: ...

    def state(self, doc: dict[str, Any]) -> None: ...

    def samples(self, doc: dict[str, Any]) -> None: ...

    def loop_stats(self, doc: dict[str, Any]) -> None:
        """Once a second; the sink adds what it knows of itself (its drops)."""
        ...


StrategyFactory = Callable[[str, "float | None"], Strategy]
STATE_HZ = 25.0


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
        make_strategy: StrategyFactory | None = None,
        autostart: bool = True,
    ) -> None:
        if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 20_000.0):
            raise ValueError(f"rate_hz = {rate_hz!r}: must be in [1, 20000]")
        self.clock, self.strategy, self.supervisor = clock, strategy, supervisor
        self.hal = GuardedHal(hal, supervisor)
        self.period_ns = round(NS / rate_hz)
        self.rate_hz = rate_hz
        self.sink, self.plant, self.make_strategy = sink, plant, make_strategy
        self.driving = autostart
        self.running = False  # between the first tick and the last
        self.stop_reason: str | None = None
        self.impacts = 0
        self.speeds: list[float] = []
        self.lateness: list[int] = []
        self.overruns = 0
        self._faults_sent = 0
        self._last_currents = (0.0, 0.0)
        self._t0 = 0

    def request_stop(self, reason: str) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason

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
        known = "start, stop, estop, rearm, mode, t_s, status, config"
        return {"ok": False, "error": f"unknown command {name!r}: choose one of {known}"}

    async def _hold_off(self) -> None:
        self.driving = False
        await self.hal.command(ReflexPolicy("off"))

    async def _start_driving(self) -> None:
        self.supervisor._last_impact_ns = self.hal.now()  # the stall clock starts now
        self.driving = True
        await self.strategy.start(self.hal)

    async def _set_mode(self, value: Any) -> dict[str, Any]:
        if self.make_strategy is None:
            return {"ok": False, "error": "mode: this loop has no strategy factory"}
        if not isinstance(value, str):
            return {"ok": False, "error": f"mode: value = {value!r}: must be a strategy name"}
        try:
            strategy = self.make_strategy(value, None)
        except ValueError as exc:
            return {"ok": False, "error": f"mode: {exc}"}
        return await self._switch(strategy)

    async def _set_t_s(self, value: Any) -> dict[str, Any]:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return {"ok": False, "error": f"t_s: value = {value!r}: must be a number of s"}
        if not (math.isfinite(value) and 0.0 < value <= 1.0):
            return {"ok": False, "error": f"t_s: value = {value!r}: must be in (0, 1] s"}
        if self.strategy.name != "partial" or self.make_strategy is None:
            return {
                "ok": False,
                "error": f"t_s: only the partial strategy takes a t_s (mode is "
                f"{self.strategy.name}: send mode partial first)",
            }
        return await self._switch(self.make_strategy("partial", float(value)))

    async def _switch(self, strategy: Strategy) -> dict[str, Any]:
        strategy.warm_up()
        self.strategy = strategy
        if self.driving and self.supervisor.stopped_reason is None:
            await strategy.start(self.hal)
        return {"ok": True, "mode": strategy.name, "t_s": strategy.t_s}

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
        }

    def _last_second_lateness_us(self) -> dict[str, float]:
        recent = np.array(self.lateness[-int(self.rate_hz) :], dtype=np.float64) / 1e3
        return _percentiles(recent)

    def status(self) -> dict[str, Any]:
        return {
            **self._state(),
            "coils_off": self.hal.coils_off,
            "uptime_s": (self.clock.now_ns() - self._t0) / NS,
            "loop": {
                "rate_hz": self.rate_hz,
                "lateness_us": self._last_second_lateness_us(),
                "overruns": self.overruns,
            },
            "faults": self.supervisor.faults[-10:],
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
                "v0_est": v0_est,
                "branch": branch,
                "mode": self.strategy.name,
                "t_host_ns": time.monotonic_ns()
                - (now - event.t_ns),  # when it happened, host clock
            }
        )

    def _publish_tick(self, n: int, now: int, state_every: int) -> None:
        assert self.sink is not None
        faults = self.supervisor.faults
        while self._faults_sent < len(faults):
            self.sink.fault(faults[self._faults_sent])
            self._faults_sent += 1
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
    ) -> RunSummary:
        hal, clock = self.hal, self.clock
        self._warm_up()
        await hal.open()
        t0 = self._t0 = clock.now_ns()
        dev0 = self.supervisor._last_impact_ns = hal.now()  # device time: events, deadlines
        if self.driving:
            await self.strategy.start(hal)
        else:
            await hal.command(ReflexPolicy("off"))
        self.running = True
        if on_ready is not None:
            on_ready()
        lateness: list[int] = []
        self.lateness = lateness  # live, for status lines and the status command
        n = 0
        next_heartbeat = t0
        wall0, cpu0 = time.monotonic(), _cpu_s()
        wall_s, cpu_s = wall0, cpu0
        period, supervisor, sink = self.period_ns, self.supervisor, self.sink
        end_ns = dev0 + round(duration_s * NS) if duration_s is not None else None
        every_second = max(int(self.rate_hz), 1)
        state_every = max(int(self.rate_hz / STATE_HZ), 1)
        try:
            while self.stop_reason is None:
                due = t0 + n * period
                await clock.sleep_until(due)
                now = clock.now_ns()
                lateness.append(now - due)
                events = hal.drain()
                if now >= next_heartbeat:
                    await hal.heartbeat()
                    next_heartbeat = now + HEARTBEAT_NS
                dev = hal.now()
                for event in events:
                    supervisor.on_event(event)
                    if isinstance(event, FaultEvent):
                        if event.code == "link_restored" and self.driving:
                            await self.strategy.start(hal)  # the board's hello left coils off
                    elif isinstance(event, ImpactEvent):
                        self.impacts += 1
                        if event.v_pre is not None:
                            self.speeds.append(event.v_pre)
                        if sink is not None:
                            self._publish_impact(event, dev)
                        if self.driving:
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
                if self.driving:
                    await self.strategy.on_tick(hal, dev)
                    supervisor.check(dev)
                reason = supervisor.stopped_reason
                if reason == "estop":
                    if self.driving or not hal.coils_off:
                        await self._hold_off()
                elif reason is not None:
                    self.request_stop(f"fault: {reason}")
                if impacts is not None and self.impacts >= impacts:
                    self.request_stop("impacts")
                if end_ns is not None and dev >= end_ns:
                    self.request_stop("duration")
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
            if sink is not None:
                self._publish_tick(0, hal.now(), 1)
        wall = time.monotonic() - wall0
        cpu = 100.0 * (_cpu_s() - cpu0) / wall if wall > 0 else 0.0
        return RunSummary(
            self.impacts,
            self.speeds,
            self.strategy.t_s,
            np.array(lateness, dtype=np.float64),
            self.overruns,
            cpu,
            self.rate_hz,
            self.supervisor.faults,
            hal.coils_off,
            self.stop_reason or "done",
            hal.counters(),
        )


def _percentiles(lat_us: np.ndarray) -> dict[str, float]:
    if lat_us.size == 0:
        return {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0}
    p50, p99, p999 = np.percentile(lat_us, [50, 99, 99.9])
    return {"p50": float(p50), "p99": float(p99), "p999": float(p999), "max": float(lat_us.max())}


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime
