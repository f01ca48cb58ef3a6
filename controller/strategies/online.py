"""Online: the daemon's strategies (thesis ch. 4 made to run on a bench). Each is driven by
the loop (controller/loop.py) through the guarded HAL: `start` when the drive begins,
`on_impact` for every impact event, `on_tick` every tick. `ideal` and `partial` arm the
device's reflex and leave the switching to it; `auto` re-arms the partial reflex with the
tuner's t_s after every impact; the open loops drive the coils from the host, time-tagged.
A strategy whose `on_tick` awaits another thread's work is given the loop's `Wakeup`: that
thread sets it when done, and the loop runs `on_tick` at once, between ticks.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal, Protocol

from controller.config import DaemonConfig
from controller.tuner import ImpactRecord, Tuner, TunerSettings
from estimator.bench_coils import I_MAX_A
from estimator.closed_form import default_t_s
from estimator.force_law import scaled_constant_force
from estimator.params import HammerParams
from estimator.partial_loop import Plant
from firmware_sim.plant import laser_beam_x
from firmware_sim.realtime import leave_realtime
from hal.base import Hal
from hal.clock import Wakeup
from hal.types import CoilCommand, ImpactEvent, ReflexPolicy

NS = 1_000_000_000


class Strategy(Protocol):
    name: str
    current_A: float  # the drive's current, A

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
        self.current_A = current_A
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
    zero-order hold without the half-period delay); each coil's current is I·√|F/F_mag| (I·|F/F_mag|
    for a saturated moment, whose force is linear in the current)."""

    def __init__(
        self,
        kind: str,
        freq_hz: float,
        current_A: float = 15.0,
        period_ns: int = 1_000_000,
        lookahead_ns: int = 10_000_000,
        force_scaling: Literal["induced", "saturated"] = "induced",
    ) -> None:
        if kind not in ("square", "sine"):
            raise ValueError(f"open loop kind = {kind!r}: choose square or sine")
        if not (math.isfinite(freq_hz) and 0 < freq_hz <= 1000):
            raise ValueError(f"freq_hz = {freq_hz!r}: must be in (0, 1000] Hz")
        self.name = f"open-{kind}"
        self.kind, self.freq_hz, self.current_A = kind, freq_hz, current_A
        self.period_ns, self.lookahead_ns = period_ns, lookahead_ns
        self.force_scaling = force_scaling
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
        ant, post = max(level, 0.0), max(-level, 0.0)
        if self.force_scaling == "induced":  # F ∝ I²: the current for the share of F_mag
            ant, post = math.sqrt(ant), math.sqrt(post)
        return CoilCommand(i * ant, i * post, at)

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
    """The partial reflex with t_s from the tuner after every impact record. An impact
    overdue by the tuner's deadline asks the device to restart its cycle; only if it did (it
    saw no impact either) does the tuner start again from rest, its t_s sent right after
    (the device re-plans a switch still ahead). If the device had seen the impact, the record
    was lost on the way: the device's cycle and t_s are left as they are.

    offload: an executor that runs the tuner (its identification is a least-squares fit) in
    a worker thread, so that a slow fit never holds up a tick. The fit's end sets `wakeup`
    (the loop's), which wakes the loop between ticks to send its t_s; without one, or if the
    tick comes first, the tick finds it done. Either is well before t_s. None in virtual time,
    where the run must be deterministic. (A concurrent future, not asyncio's: that one is
    marked done only by a pass of the event loop, which the "sleep" wake makes after the tick,
    so every t_s waited one tick more.)"""

    name = "auto"

    def __init__(
        self,
        tuner: Tuner,
        current_A: float = 15.0,
        offload: Executor | None = None,
        wakeup: Wakeup | None = None,
    ) -> None:
        self.tuner = tuner
        self.current_A = current_A
        self.offload = offload
        self.wakeup = wakeup
        self._last_ns = 0
        self._last_seq = 0
        self._pending: Future[float] | None = None
        self._pending_seq = 0  # the impact whose record the pending fit is of
        self._queued: list[ImpactRecord] = []
        self._restart: asyncio.Future[bool] | None = None  # asked, answer not yet handled
        self.lost_records = 0  # overdue impacts the device had seen (their records lost)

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
        if self.offload is None:
            t_s = self.tuner.on_impact(rec)
            await hal.command(ReflexPolicy("partial", t_s, self.current_A, after_impact=rec.seq))
            return
        self._queued.append(rec)
        await self._pump(hal, self.offload)

    async def _pump(self, hal: Hal, fits: Executor) -> None:
        if self._pending is not None and self._pending.done():
            t_s = self._pending.result()
            self._pending = None
            if self.wakeup is not None:
                self.wakeup.disarm(self)
            after = self._pending_seq
            await hal.command(ReflexPolicy("partial", t_s, self.current_A, after_impact=after))
        if self._pending is None and self._queued:
            rec = self._queued.pop(0)
            self._pending_seq = rec.seq
            self._pending = fits.submit(self.tuner.on_impact, rec)
            wakeup = self.wakeup
            if wakeup is not None:  # its t_s out at once, not at the next tick
                wakeup.take()  # (a set left by the last fit, sent at a tick)
                wakeup.arm(self)
                self._pending.add_done_callback(lambda _: wakeup.set())  # (the worker's thread)

    async def on_tick(self, hal: Hal, now_ns: int) -> None:
        if self.offload is not None:
            await self._pump(hal, self.offload)
        overdue = now_ns - self._last_ns > self.tuner.deadline_s() * NS
        if self._restart is None and self._pending is None and overdue:
            self._restart = hal.restart(self._last_seq)
        if self._restart is not None and self._restart.done():  # in process: at once
            restarted = self._restart.result()
            self._restart = None
            if restarted:
                await hal.command(ReflexPolicy("partial", self.tuner.on_missed(), self.current_A))
            else:
                self.lost_records += 1
            self._last_ns = now_ns


@dataclass(frozen=True)
class Drive:
    """What the operator set of the drive (`cmd/current`, `cmd/freq`): the coil current of
    the reflex and the open loops, A, and the open loops' frequency, Hz."""

    current_A: float
    freq_hz: float


def nominal_params(cfg: DaemonConfig, current_A: float) -> HammerParams:
    """The robot as the model sees it at `current_A`: F_mag by the coil law of `[coils]`
    (scaled from 15 A, `induced` or `saturated`; for the `bench` law, the constant force
    that stands for the Table 5.1 force at the middle of the tube)."""
    params = cfg.robot
    if cfg.coils.force_law == "bench":
        from controller.simulation import BenchDrive

        return BenchDrive(current_A=current_A).equivalent_params(params)
    force = scaled_constant_force(params.force, current_A, I_MAX_A, cfg.coils.force_scaling)
    return dataclasses.replace(params, force=force)


class DaemonStrategies:
    """The daemon's strategies by their config names, made for the drive in force; `wakeup`:
    the loop's, for a strategy that awaits another thread's work."""

    def __init__(self, cfg: DaemonConfig, wakeup: Wakeup | None = None) -> None:
        self.cfg = cfg
        self.wakeup = wakeup

    def drive(self) -> Drive:
        """The drive of the config."""
        return Drive(self.cfg.coils.current_A, self.cfg.loop.freq_hz)

    def plant(self, current_A: float) -> Plant:
        """The estimator's plant at `current_A`."""
        return Plant.from_params(nominal_params(self.cfg, current_A), capped=True)

    def strategy(self, name: str, t_s: float | None, drive: Drive) -> Strategy:
        """The strategy `name` with t_s (None: the config's, else the ideal loop's at this
        current)."""
        cfg = self.cfg
        params = nominal_params(cfg, drive.current_A)
        if t_s is None:
            t_s = cfg.loop.t_s if cfg.loop.t_s is not None else default_t_s(params)
        if name == "auto":
            beam = laser_beam_x(params) if cfg.sensors.laser else None
            tuner = Tuner(params, t_s, TunerSettings(laser_x=beam))
            # in real time a fit runs in a worker thread at the normal policy (the loop's may be
            # SCHED_FIFO); in virtual time the run is deterministic
            fits = None
            if cfg.loop.clock == "real":
                fits = ThreadPoolExecutor(1, "tuner-fit", initializer=leave_realtime)
            return AutoStrategy(tuner, drive.current_A, offload=fits, wakeup=self.wakeup)
        if name in ("open-square", "open-sine"):
            return OpenLoop(
                name.removeprefix("open-"),
                drive.freq_hz,
                drive.current_A,
                period_ns=round(1e9 / cfg.loop.rate_hz),
                force_scaling=cfg.coils.force_scaling,
            )
        if name in ("ideal", "partial"):
            return FixedReflex(name, t_s, drive.current_A)
        raise ValueError(
            f"strategy = {name!r}: choose ideal, partial, auto, open-square or open-sine"
        )
