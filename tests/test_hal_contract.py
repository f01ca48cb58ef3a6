"""One contract for every HAL backend (python-can's back-to-back tests; ros2_control's mock
hardware passing the real hardware's tests): the in-process `sim`, `serial` to a board on a
pty, `can` to a board on python-can's `virtual` bus and on `hammer_tcp` (loopback TCP),
`direct` (the host's own reflex and current loops driving SyRen stages on a pty, a
sensor-only board on another) and `direct-cia402` (the host's reflex driving CiA 402 drives
on a `virtual` bus, their own current loops). Each test runs the same assertions on all six;
the board behind the link is firmware_sim's, in a thread of this process, so the device's
own state can be checked against what the host saw. Where `direct` differs it is by its
physics, named in `Bench`: its currents are the stages' response to the host's commands
(within 0.5 A of the setpoint on the SyRen, 0.1 A on a drive's own loop, a few ms to get
there), not a regulated board's step.
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from controller.hil import in_process_realtime
from controller.simulation import default_t_s
from estimator.params import HammerParams
from firmware_sim.can_board import can_board_thread
from firmware_sim.device import DeviceSettings, SimDevice
from firmware_sim.position import PositionSettings
from firmware_sim.sensors import SensorSettings, max_spring_compression
from firmware_sim.serial_board import board_thread
from firmware_sim.shell import StagesSide
from hal.base import open_backend
from hal.can import CanHal
from hal.clock import Clock, RealClock, VirtualClock
from hal.link import LinkSettings
from hal.serial import SerialHal
from hal.types import (
    CoilCommand,
    CurrentSamples,
    Event,
    FaultEvent,
    ImpactEvent,
    PositionSamples,
    ReflexPolicy,
)

PARAMS = HammerParams()
# the board in a thread of this process, in real time: one such test at a time (conftest.py)
BACKENDS = [
    "sim",
    *(
        pytest.param(b, marks=pytest.mark.realtime)
        for b in ("serial", "can-virtual", "can-hammer_tcp", "direct", "direct-cia402")
    ),
]
# the boards are threads of this (busy) test process: a watchdog that a starved thread does
# not trip by accident (the trip itself is tested below, on purpose, with this same value)
WATCHDOG_NS = 300_000_000


@dataclass
class Bench:
    """A backend with the board behind it: the device model itself (to see what the plant
    did), its clock, and a way to let device time pass with the host looking."""

    hal: Any
    clock: Clock
    device: SimDevice
    device_now: Callable[[], int]
    current_tol_A: float = 1e-6  # of a steady current against its setpoint…
    settle_ns: int = 3_000_000  # …this long after the command's time
    first_sample_ns: int = 1_000_000  # the first sample to show a command's change
    # the power stages beside a sensor-only board (the direct backends): their coils' currents
    # are the truth the board hears on its push grid
    stages: StagesSide | None = None

    async def run_for(self, seconds: float, heartbeats: bool = True) -> list[Event]:
        events: list[Event] = []
        t0 = self.clock.now_ns()
        for k in range(1, round(seconds * 1000)):
            await self.clock.sleep_until(t0 + k * 1_000_000)
            if heartbeats and k % 10 == 1:  # (from its first ms: a short call beats too)
                await self.hal.heartbeat()
            events += self.hal.drain()
        return events


@contextmanager
def bench(
    backend: str, detector: str = "exact", position: PositionSettings | None = None
) -> Iterator[Bench]:
    sensors = SensorSettings(impact_detector=detector)  # type: ignore[arg-type]
    settings = DeviceSettings(
        watchdog_ns=WATCHDOG_NS, sensors=sensors, position=position or PositionSettings()
    )
    if backend == "sim":
        virtual = VirtualClock()
        hal: Any = open_backend("sim", params=PARAMS, clock=virtual, settings=settings)
        yield Bench(hal, virtual, hal.device, virtual.now_ns)
        return
    # (the board, its links and the host are threads of this process: where the session may,
    # all of them under SCHED_FIFO, as the kit runs a board, or the other tests' load is
    # in every delay measured here: a CiA 402 command's first sample 3.2 ms late, in CI)
    with in_process_realtime():
        clock = RealClock()
        link = LinkSettings(link_timeout_s=2.0)  # not what is tested here: tests/test_link_hil.py
        try:
            if backend == "serial":
                with board_thread(PARAMS, settings) as shell:
                    hal = SerialHal(shell.link.name, link=link)
                    yield Bench(hal, clock, shell.board.device, shell.device_ns)
            elif backend == "direct":
                from hal.direct import DirectHal

                with board_thread(PARAMS, settings, power=True) as shell:
                    assert shell.side is not None
                    # (the board is a thread of this process: the stage thread waits on its GIL,
                    # so the volts are made safe for a longer hold than a bench PC's 4 ms)
                    hal = DirectHal(shell.link.name, shell.side.link.name, hold_s=0.008, link=link)
                    device = shell.board.device
                    # (a change goes down the SyRen's line, a packet of 1.04 ms, before it acts)
                    yield Bench(
                        hal, clock, device, shell.device_ns, 0.5, 30_000_000, 4_000_000, shell.side
                    )
            elif backend == "direct-cia402":
                from hal.direct import DirectHal

                with board_thread(PARAMS, settings, power="cia402") as shell:
                    assert shell.side is not None
                    hal = DirectHal(
                        shell.link.name,
                        kind="cia402",
                        power_interface="virtual",
                        power_channel=shell.side.channel,  # type: ignore[attr-defined]
                        link=link,
                    )
                    # (the drive's own loop: within 0.1 A; the target and a SYNC written at the
                    # command's time, a frame's delivery, then up to a sample period until a
                    # sample shows the coil turning: 0.4-1.7 ms under SCHED_FIFO)
                    device = shell.board.device
                    yield Bench(
                        hal, clock, device, shell.device_ns, 0.1, 10_000_000, 3_000_000, shell.side
                    )
            elif backend == "can-virtual":
                channel = f"contract-{os.getpid()}"
                with can_board_thread(PARAMS, "virtual", channel, settings) as can_shell:
                    hal = CanHal("virtual", channel, link=link)
                    yield Bench(hal, clock, can_shell.board.device, can_shell.device_ns)
            else:
                with can_board_thread(PARAMS, "hammer_tcp", "127.0.0.1:0", settings) as can_shell:
                    hal = CanHal("hammer_tcp", can_shell.bus.channel_info, link=link)
                    yield Bench(hal, clock, can_shell.board.device, can_shell.device_ns)
        finally:
            clock.close()


def run(
    backend: str,
    test: Callable[[Bench], Any],
    detector: str = "exact",
    position: PositionSettings | None = None,
) -> None:
    """`test` against the backend, which is closed whatever happens."""

    async def closing(b: Bench) -> None:
        try:
            await test(b)
        finally:
            await b.hal.close()  # again, or for the first time if an assertion failed

    with bench(backend, detector, position) as b:
        asyncio.run(closing(b))


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_partial_reflex_reports_impacts_and_samples_in_device_time(backend: str) -> None:
    async def go(b: Bench) -> None:
        hal = b.hal
        info = await hal.open()
        assert info.protocol_version >= 1 and "reflex_partial" in info.capabilities
        await hal.command(ReflexPolicy("partial", default_t_s(PARAMS)))
        events = await b.run_for(1.5)
        for kind in (ImpactEvent, CurrentSamples):  # each kind in device-time order
            times = [e.t_ns for e in events if isinstance(e, kind)]
            assert times == sorted(times)
        impacts = [e for e in events if isinstance(e, ImpactEvent)]
        faults = [e for e in events if isinstance(e, FaultEvent)]
        assert len(impacts) >= 4, faults
        assert [e.seq for e in impacts] == list(range(1, len(impacts) + 1))
        assert all(e.dt_ns is not None and e.dt_ns > 0 for e in impacts)
        # the host's impact times are the device's own, to the link's resolution (CAN frames
        # carry whole microseconds, the serial frames and the in-process device nanoseconds)
        resolution_ns = 1000 if backend.startswith("can") else 1
        true_ns = np.array(b.device.true_impact_ns[: len(impacts)])
        assert np.all(np.abs(np.array([e.t_ns for e in impacts]) - true_ns) < resolution_ns)
        batches = [e for e in events if isinstance(e, CurrentSamples)]
        i_post = np.concatenate([s.i_post_A for s in batches])
        assert np.max(np.abs(i_post)) == pytest.approx(15.0, abs=max(b.current_tol_A, 1e-5))
        sample_times = np.concatenate([s.times_ns for s in batches])
        assert np.all(np.diff(sample_times) == 1_000_000)  # 1 kHz, none lost or repeated
        assert abs(hal.now() - b.device_now()) <= 2_000_000  # the host knows device time

    run(backend, go)


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_board_reports_what_its_microphone_heard_with_the_lasers_t_i(backend: str) -> None:
    """The detectors run on the board behind every backend: each impact the host gets is the
    microphone's onset, a few tens of µs after the plant's impact, with the anterior beam's
    interruption times behind its speeds."""

    async def go(b: Bench) -> None:
        await b.hal.open()
        await b.hal.command(ReflexPolicy("partial", default_t_s(PARAMS)))
        events = await b.run_for(2.0)
        impacts = [e for e in events if isinstance(e, ImpactEvent)]
        assert len(impacts) >= 5 and {e.detector for e in impacts} == {"microphone"}
        true_ns = np.array(b.device.true_impact_ns[: len(impacts)])
        late_ns = np.array([e.t_ns for e in impacts]) - true_ns
        # (the first, slow from rest, rings quietly and crosses the threshold later)
        assert 0 < late_ns[0] < 1_000_000 and np.all((late_ns[1:] > 0) & (late_ns[1:] < 200_000))
        # (direct: the stages' first cycles from rest ramp slowly, too weak to cross the
        # beams both ways or to reach the spring, which the beam's estimate assumes: the
        # speeds and contacts from the fourth impact on)
        settled = impacts[3:] if backend.startswith("direct") else impacts
        # every one but the first, from rest (a sensor-only board once dropped the beam's
        # edges that it had logged ahead past a detection: 1–6 of ~12 impacts a run)
        crossed = settled if backend.startswith("direct") else impacts[1:]
        timed = [e for e in crossed if e.t_i_pre is not None]
        assert timed == crossed, [e.seq for e in crossed if e.t_i_pre is None]
        for e in timed:  # CAN carries t_i in µs and speeds in mm/s
            assert e.v_pre == pytest.approx(2 * PARAMS.sphere_radius / e.t_i_pre, abs=2e-3)
        # the spring contact from the posterior beam, to the device's own (CAN: 10 µs)
        springs = np.array(b.device.true_spring_s)
        sprung = [e for e in settled if e.t_spring_ns is not None]
        assert len(sprung) >= len(settled) - 3
        # (direct: the first weak cycles' estimates assume a contact they may not make: the
        # last five, settled)
        for e in sprung[-5:] if backend.startswith("direct") else sprung:
            assert e.t_ns - 200_000_000 < e.t_spring_ns < e.t_ns
            assert np.min(np.abs(springs - e.t_spring_ns / 1e9)) < 1e-3

    run(backend, go, detector="microphone")


# the CAN protocol carries no positions: the board refuses a probe row there (test_position.py)
# and `direct` runs no ideal loop (the host sees no reversal)
POSITION_BACKENDS = [
    b for b in BACKENDS if str(getattr(b, "values", [b])[0]).startswith(("sim", "serial"))
]


@pytest.mark.parametrize("backend", POSITION_BACKENDS)
def test_a_board_with_a_probe_row_reports_positions_and_switches_the_ideal_loop_on_them(
    backend: str,
) -> None:
    """Noise-free probes: the fixes arrive at 1 kHz without a gap, the sphere turns round
    where the plant says (S_c, the spring's compression at resonance), and the board's
    switch comes at most two 10 kHz ticks and the solve's latency after the plant's
    reversal."""

    async def go(b: Bench) -> None:
        info = await b.hal.open()
        assert "position" in info.capabilities
        await b.hal.command(ReflexPolicy("ideal"))
        events = await b.run_for(2.5)
        batches = [e for e in events if isinstance(e, PositionSamples)]
        times = np.concatenate([e.times_ns for e in batches])
        assert np.all(np.diff(times) == 1_000_000)  # 1 kHz, none lost or repeated
        z = np.concatenate([e.z_m for e in batches])
        good = np.concatenate([e.good for e in batches])
        assert good.sum() > 300 and np.all(np.abs(z[good]) < 0.010)
        late = good & (times > times[-1] - 1_000_000_000)  # the last second: at resonance
        s_c = max_spring_compression(PARAMS)
        # a 1 ms sample is at most 0.5 ms from the reversal: ½·a·t² ≈ 50 µm above it
        assert -s_c - 2e-6 <= np.min(z[late]) <= -s_c + 60e-6
        # the lowest fix may be the first tick past the reversal, and the next must rise 0.1 µm
        # above it: at most two ticks, then the 50 µs solve
        delays = np.array(b.device.position_delays_s)
        assert delays.size >= 20 and np.all((delays > 50e-6) & (delays <= 250e-6 + 1e-9))
        assert [e for e in events if isinstance(e, FaultEvent)] == []

    run(backend, go, position=PositionSettings(enabled=True))


@pytest.mark.parametrize("backend", BACKENDS)
def test_close_leaves_both_coils_off_and_the_sphere_coasting(backend: str) -> None:
    async def go(b: Bench) -> None:
        await b.hal.open()
        await b.hal.command(ReflexPolicy("partial", default_t_s(PARAMS)))
        await b.run_for(1.2)
        # closed right after an impact the host heard, so that the sphere leaves the rod at
        # e·v with no drive after it (closed at any phase, a clean-clone run once found it at
        # 0.05 m/s: one bounce in 2 s); bounded: 1 s, several cycles
        for _ in range(100):
            if any(isinstance(e, ImpactEvent) for e in await b.run_for(0.01)):
                break
        else:
            raise AssertionError("no impact in the second before the close")

        def impacts() -> list[tuple[int, float]]:
            """The device's impacts so far: (time ns, speed m/s)."""
            times, speeds = list(b.device.true_impact_ns), list(b.device.true_speeds)
            n = min(len(times), len(speeds))  # (the board's thread appends to both meanwhile)
            return list(zip(times[:n], speeds[:n], strict=True))

        before = impacts()[-3:]  # (for the message)
        closed_ns = b.device_now()  # (read after the close, a stall would hide bounces)
        await b.hal.close()
        assert b.hal.coils_off

        def coasting() -> list[float]:
            """The impacts' speeds since the close."""
            return [v for t, v in impacts() if t > closed_ns]

        # (coasting bounces come 80-160 ms apart at 0.4-1.0 m/s, further apart the slower the
        # sphere: a weak direct cycle once left it at 0.27 m/s, and two came in 0.5 s. The
        # stages' currents below are read no sooner than 0.5 s, as before the wait: the sensor
        # board hears a decaying coil only once it has moved 1 mA, and a read that came 0.4 s
        # or more after the close found 1.06 mA)
        await b.run_for(0.5, heartbeats=False)
        for _ in range(15):
            if len(coasting()) >= 3:
                break
            await b.run_for(0.1, heartbeats=False)
        assert b.device.mode == ("direct" if backend.startswith("direct") else "off")  # (at 0 A)
        if backend.startswith("direct"):
            assert b.stages is not None
            # the stages' own coils: off (SyRen ~1e-19 A, the CiA 402 drives' loop ~2e-5 A)
            assert np.max(np.abs(b.stages.currents_A)) < 1e-3, b.stages.currents_A
            # what the sensor board last heard of them lags by up to the push grid's step: a
            # hold's mean goes out only once it moved more than moved_A (1.01 mA heard once,
            # in a clean-clone run; the drives' own current is ~0.02 mA by then)
            heard_A = np.max(np.abs(b.device.stage_currents_A))
            assert heard_A <= b.stages.grid.moved_A + 1e-3, b.device.stage_currents_A
        # from the impact that ended the cycle the close cut short: each bounce slower
        speeds = coasting()
        assert len(speeds) >= 3 and np.all(np.diff(speeds) < 0), (speeds, closed_ns, before)

    run(backend, go)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_time_tagged_coil_command_applies_at_its_device_time(backend: str) -> None:
    async def go(b: Bench) -> None:
        await b.hal.open()
        on_ns = b.hal.now() + 30_500_000  # well ahead of any link's delay
        await b.hal.command(CoilCommand(0.0, 15.0, on_ns))
        events = await b.run_for(0.1)
        batches = [e for e in events if isinstance(e, CurrentSamples)]
        times = np.concatenate([s.times_ns for s in batches])
        i_post = np.concatenate([s.i_post_A for s in batches])
        assert np.all(i_post[times < on_ns] == 0.0)  # nothing before its time
        rising = times[(times > on_ns) & (i_post > 0.0)]
        assert rising.size and rising[0] - on_ns <= b.first_sample_ns, b.hal.counters()  # 1st after
        steady = i_post[times >= on_ns + b.settle_ns]
        assert steady.size and np.all(np.abs(steady - 15.0) <= max(b.current_tol_A, 1e-5))
        assert b.device.mode == "direct"

    run(backend, go)


@pytest.mark.parametrize("backend", BACKENDS)
def test_restart_starts_a_cycle_only_if_no_impact_came(backend: str) -> None:
    async def go(b: Bench) -> None:
        await b.hal.open()
        await b.hal.command(ReflexPolicy("partial", default_t_s(PARAMS)))
        events = await b.run_for(0.6)
        impacts = [e for e in events if isinstance(e, ImpactEvent)]
        assert impacts
        last = impacts[-1].seq
        assert not await b.hal.restart(last - 1)  # the device has seen one since: left alone
        assert await b.hal.restart(b.device.seq)  # none since the newest: a cycle starts now

    run(backend, go)


# (direct: the sensor-only board has no watchdog; the stages' own dead-man, tests/test_direct.py)
@pytest.mark.parametrize(
    "backend", [b for b in BACKENDS if not str(getattr(b, "values", [b])[0]).startswith("direct")]
)
def test_a_silent_host_trips_the_device_watchdog_and_the_host_hears_of_it(backend: str) -> None:
    async def go(b: Bench) -> None:
        await b.hal.open()
        await b.hal.command(ReflexPolicy("partial", default_t_s(PARAMS)))
        await b.run_for(0.2)
        events = await b.run_for(WATCHDOG_NS / 1e9 + 0.3, heartbeats=False)
        trips = [e for e in events if isinstance(e, FaultEvent) and e.code == "watchdog_trip"]
        assert len(trips) == 1, events
        assert b.device.mode == "off" and b.device.tripped
        # …and a command is refused until the host is heard from again
        await b.hal.command(ReflexPolicy("partial", 0.03))
        assert b.device.mode == "off"

    run(backend, go)
