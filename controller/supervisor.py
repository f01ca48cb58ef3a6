"""The safety supervisor: limits, the faults that stop a run, and the HAL as the strategies
see it (every command judged first).

The supervisor judges every event and tick of the loop (controller/loop.py) against
`SafetyLimits`: overcurrent, I²t per coil, a stalled sphere, too many late ticks, and the
device's own faults; a stop reason latches until `rearm()`. `GuardedHal` clamps the currents
the strategies ask for and lets only `off` through while a stop holds.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from estimator.thermal import i2t_heat
from hal.base import Hal
from hal.types import (
    ArmedTiming,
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
# stops that hold the coils off with the loop still running (an operator's rearm lifts them);
# any other stop ends the run
HOLDING = frozenset({"estop", "latched"})


class SafetyLatch:
    """A safety stop kept in a file until an operator's rearm, so that a restarted daemon
    (systemd's Restart=on-failure, a reboot) starts with the coils off instead of driving
    again with nobody at the bench. Written when the stop happens (it survives a SIGKILL),
    atomically; a file that cannot be read still holds."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def held(self) -> dict[str, Any] | None:
        """What the latched stop was, or None."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return None
        except OSError as err:
            return {"code": "unreadable", "detail": f"{self.path}: {err.strerror}"}
        try:
            doc = json.loads(text)
        except ValueError:
            doc = None
        if not isinstance(doc, dict):
            return {"code": "unreadable", "detail": f"{self.path}: not a latch record"}
        return doc

    def hold(self, code: str, detail: str) -> None:
        record = {"code": code, "detail": detail, "at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        partial = self.path.with_name(self.path.name + ".new")
        partial.write_text(json.dumps(record) + "\n")
        partial.replace(self.path)

    def release(self) -> None:
        self.path.unlink(missing_ok=True)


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
    latch: SafetyLatch | None = None  # stops kept across restarts until a rearm

    def __post_init__(self) -> None:
        held = self.latch.held() if self.latch is not None else None
        if held is not None:  # a stop from before this start: coils off until a rearm
            what = f"{held.get('code')} ({held.get('detail')}) at {held.get('at', '?')}"
            self.faults.append({"t": 0.0, "code": "latched", "detail": f"{what}: rearm to lift"})
            self.stopped_reason = "latched"

    def fault(self, t_ns: int, code: str, detail: str, stop: bool) -> None:
        self.faults.append({"t": t_ns / NS, "code": code, "detail": detail})
        if stop and self.stopped_reason is None:
            self.stopped_reason = code
            if self.latch is not None:
                self.latch.hold(code, detail)

    def estop(self, t_ns: int, why: str = "operator") -> None:
        self.fault(t_ns, "estop", why, stop=True)

    def warm_up(self) -> None:
        """Load the compiled I²t kernel before the loop runs (a first load inside a tick
        holds it up for tens of ms, a first compile for a second)."""
        i2t_heat(np.zeros(1, np.int64), np.zeros(1), 0, 0.0, 1.0, 1.0)

    def rearm(self) -> None:
        """The explicit step back after an e-stop or a safety stop (latched or not)."""
        if self.latch is not None:
            self.latch.release()
        self.stopped_reason = None
        self._last_impact_ns = self._last_sample_ns or self._last_impact_ns

    def restart_stall_clock(self, t_ns: int) -> None:
        """The drive starts (again) at device time t_ns: no stall verdict before stall_s."""
        self._last_impact_ns = t_ns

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
        # (replace: a field the clamp does not touch goes through as it came)
        if isinstance(command, CoilCommand):
            i_ant, i_post = self._clamp(command.i_ant_A), self._clamp(command.i_post_A)
            command = dataclasses.replace(command, i_ant_A=i_ant, i_post_A=i_post)
        else:
            command = dataclasses.replace(command, current_A=self._clamp(command.current_A))
        await self.hal.command(command)

    def restart(self, since_seq: int) -> asyncio.Future[bool]:
        if self.supervisor.stopped_reason is not None:
            self.refused += 1
            refused: asyncio.Future[bool] = asyncio.get_running_loop().create_future()
            refused.set_result(False)
            return refused
        return self.hal.restart(since_seq)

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

    def impact_to_armed(self) -> list[ArmedTiming]:
        return self.hal.impact_to_armed()
