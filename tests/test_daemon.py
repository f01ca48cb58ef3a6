"""The daemon core on the simulated bench: the backend registry, the device watchdog, auto
against ideal (HIL, virtual time), config errors, and SIGTERM in a real-time run. (The HAL
contract that every backend passes: tests/test_hal_contract.py.)"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller import precompile
from controller.cli import main
from controller.config import DaemonConfig, LoopConfig, load_config
from controller.daemon import loop_clock
from controller.hil import in_process_realtime
from controller.loop import BenchLoop
from controller.simulation import default_t_s
from controller.strategies.online import AutoStrategy, FixedReflex, OpenLoop
from controller.supervisor import SafetyLimits, Supervisor
from controller.tune_sim import impacts_to_fraction
from controller.tuner import Tuner, TunerSettings
from estimator.params import HammerParams
from firmware_sim.device import DeviceSettings, SimDevice
from firmware_sim.plant import Start, simulate_exact
from firmware_sim.policies import OpenLoopSine, OpenLoopSquare, PartiallyClosedLoop
from hal.base import open_backend
from hal.clock import RealClock, VirtualClock, Wake, Wakeup
from hal.types import (
    CoilCommand,
    CurrentSamples,
    ImpactEvent,
    ReflexPolicy,
)

REPO = Path(__file__).resolve().parents[1]
PARAMS = HammerParams()


def _samples(t0_ms: int, i_ant: list[float], i_post: list[float]) -> CurrentSamples:
    """A batch of 1 kHz samples from t0_ms."""
    times = (t0_ms + np.arange(len(i_ant), dtype=np.int64)) * 1_000_000
    return CurrentSamples(times, np.array(i_ant, dtype=float), np.array(i_post, dtype=float))


def _hal(name: str, clock: VirtualClock, **settings: object) -> object:
    return open_backend(name, params=PARAMS, clock=clock, settings=DeviceSettings(**settings))


# --- the HAL contract itself: tests/test_hal_contract.py ----------------------------------


def test_open_backend_names_the_choices() -> None:
    with pytest.raises(ValueError, match="sim"):
        open_backend("usb-magic")


def test_device_watchdog_zeroes_the_coils_within_55_ms() -> None:
    device = SimDevice(PARAMS, DeviceSettings())
    device.set_reflex("partial", default_t_s(PARAMS), 15.0)
    last_hb = 0
    for k in range(1, 101):  # heartbeats every 10 ms for a second
        device.advance_to(k * 10_000_000)
        device.heartbeat()
        last_hb = k * 10_000_000
    device.advance_to(last_hb + 300_000_000)  # the host falls silent
    _, faults, (times, i_ant, i_post) = device.drain()
    trip = [f for f in faults if f.code == "watchdog_trip"]
    assert len(trip) == 1
    assert trip[0].t_ns - last_hb <= 55_000_000
    assert device.mode == "off"
    after = times >= trip[0].t_ns
    assert np.max(np.abs(i_post[~after])) > 1.0  # it was driving before the trip
    below = times[after & (np.abs(i_ant) < 0.1) & (np.abs(i_post) < 0.1)][0]
    assert below - trip[0].t_ns <= 5_000_000  # the driver pulls the current down at −25 V
    device.set_reflex("partial", 0.03, 15.0)  # ignored until the heartbeats resume
    assert device.mode == "off"


class _StalledFor:
    """The sim backend under a host that stalls over a span of device time: no heartbeats go
    out, and what the board reports meanwhile is read after it."""

    def __init__(self, hal: Any, from_ns: int, to_ns: int) -> None:
        self._hal, self._span, self._backlog = hal, (from_ns, to_ns), []
        self.impacts_ns: list[int] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._hal, name)

    def _stalled(self) -> bool:
        return bool(self._span[0] <= self._hal.now() < self._span[1])

    async def heartbeat(self) -> None:
        if not self._stalled():
            await self._hal.heartbeat()

    def drain(self) -> list[Any]:
        self._backlog += self._hal.drain()
        if self._stalled():
            return []
        events, self._backlog = self._backlog, []
        self.impacts_ns += [e.t_ns for e in events if isinstance(e, ImpactEvent)]
        return events


@pytest.mark.parametrize("strategy", ["partial", "ideal"])
def test_a_watchdog_trip_costs_the_run_a_pause_not_its_drive(strategy: str) -> None:
    """The board cuts the coils after 50 ms without a heartbeat and the run goes on: the
    reflex is armed again once the trip is reported (it stayed off, and the run stalled)."""

    async def go() -> tuple[dict[str, Any], list[int]]:
        clock = VirtualClock()
        hal = _StalledFor(_hal("sim", clock, seed=3), 2_000_000_000, 2_080_000_000)
        reflex = FixedReflex(strategy, default_t_s(PARAMS))
        loop = BenchLoop(clock, hal, reflex, Supervisor(SafetyLimits()))  # type: ignore[arg-type]
        summary = await loop.run(duration_s=5.0)
        return summary.as_json(), hal.impacts_ns

    doc, impacts_ns = asyncio.run(go())
    trips = [f for f in doc["faults"] if f["code"] == "watchdog_trip"]
    # the last heartbeat came within 5 ms before the stall
    assert len(trips) == 1 and 2.045 <= trips[0]["t"] <= 2.05, doc["faults"]
    assert doc["exit_reason"] == "duration"
    last_second = sum(t >= 4_000_000_000 for t in impacts_ns)
    # ~20 impacts a second at 15 A (fig. 4.3): driven again after the trip, not coasting
    assert last_second >= 15, impacts_ns


# --- auto against ideal on the same simulated bench (virtual time) -----------------------------


def _run(strategy: object, impacts: int) -> tuple[dict[str, object], list[float]]:
    async def go() -> tuple[dict[str, object], list[float]]:
        clock = VirtualClock()
        hal = _hal("sim", clock, seed=7)
        loop = BenchLoop(clock, hal, strategy, Supervisor(SafetyLimits()))  # type: ignore[arg-type]
        summary = await loop.run(impacts=impacts)
        return summary.as_json(), list(hal.device.true_speeds)  # type: ignore[attr-defined]

    return asyncio.run(go())


def test_auto_keeps_up_with_the_ideal_reflex() -> None:
    ideal_doc, ideal = _run(FixedReflex("ideal"), 300)
    beam = PARAMS.length - PARAMS.sphere_radius - 5e-4
    tuner = Tuner(PARAMS, default_t_s(PARAMS), TunerSettings(laser_x=beam))
    auto_doc, auto = _run(AutoStrategy(tuner), 300)
    v_ideal = float(np.mean(ideal[200:300]))
    n_ideal = impacts_to_fraction(ideal, v_ideal)
    n_auto = impacts_to_fraction(auto, v_ideal)
    assert n_ideal is not None and n_auto is not None
    assert n_auto <= n_ideal + 10
    assert float(np.mean(auto[99:300])) >= 0.99 * float(np.mean(ideal[99:300]))
    for doc in (ideal_doc, auto_doc):
        assert doc["coils_off_at_exit"] is True and doc["exit_reason"] == "impacts"
        assert doc["faults"] == []


# --- the open loop online, with time-tagged coil commands --------------------------------------


def _online_speeds(strategy: object, duration_s: float) -> np.ndarray:
    async def go() -> np.ndarray:
        clock = VirtualClock()
        hal = _hal("sim", clock)
        sup = Supervisor(SafetyLimits(stall_s=60.0))  # the open loop may sit out a while
        loop = BenchLoop(clock, hal, strategy, sup)  # type: ignore[arg-type]
        summary = await loop.run(duration_s=duration_s)
        assert summary.coils_off_at_exit and summary.t_s_final is None
        return np.array(hal.device.true_speeds)  # type: ignore[attr-defined]

    return asyncio.run(go())


def test_open_square_online_is_the_offline_square() -> None:
    """Edges sent ahead, time-tagged: the device switches at the waveform's own instants, not
    the loop's. At 7.8125 Hz every edge is a whole number of ns, so the first impact is the
    offline one to rounding; later ones drift from the 0.5 ns rounding of each impact time,
    amplified ~20× per impact (the open loop is chaotic)."""
    freq = 7.8125
    online = _online_speeds(OpenLoop("square", freq), 6.0)
    start = Start.rest_on_plate(PARAMS)
    ref = simulate_exact(PARAMS, OpenLoopSquare(freq), online.size, start=start)
    assert online.size >= 12
    rel = np.abs(online / ref.impact_speeds[: online.size] - 1.0)
    assert rel[0] < 1e-12 and rel[1] < 1e-7 and rel[2] < 1e-6


def test_open_sine_online_is_the_sampled_sine() -> None:
    """Held over each 1 ms tick at its mid-tick value: the first impacts are those of the
    continuous sine to the hold's error, (ωT)²/24 of the drive."""
    online = _online_speeds(OpenLoop("sine", 6.8), 3.0)
    ref = simulate_exact(PARAMS, OpenLoopSine(6.8), 2, start=Start.rest_on_plate(PARAMS))
    assert online.size >= 5
    assert np.abs(online[:2] / ref.impact_speeds - 1.0).max() < 2e-3


def test_the_device_carries_the_spin_through_impacts_in_the_rolling_model() -> None:
    """The board plans one cycle at a time; an impact reverses v but not ω, so each cycle
    must start with the slip the last one left (started rolling each cycle, its speeds were
    2.5× the continuous run's by the 26th impact)."""
    params = HammerParams(friction_model="rolling", mu_k=0.2)
    device = SimDevice(params, DeviceSettings())
    device.power_on(0)
    device.set_reflex("partial", 0.05, 15.0)
    for ms in range(1, 3001):
        device.advance_to(ms * 1_000_000)
        device.heartbeat()
    online = np.array(device.true_speeds)
    ref = simulate_exact(params, PartiallyClosedLoop(0.05), online.size)
    assert online.size >= 8
    assert np.abs(online / ref.impact_speeds - 1.0).max() < 1e-12


def test_a_time_tagged_coil_command_applies_at_its_device_time() -> None:
    device = SimDevice(PARAMS, DeviceSettings())
    device.power_on(0)
    device.set_currents(0.0, 15.0, at_ns=20_500_000)  # posterior on at 20.5 ms
    device.set_currents(15.0, 0.0, at_ns=40_000_000)  # then anterior from 40 ms
    device.advance_to(45_000_000)
    device.heartbeat()
    device.advance_to(60_000_000)
    _, _, (times, i_ant, i_post) = device.drain()
    assert np.all(i_post[times <= 20_000_000] == 0.0)
    assert 0.0 < i_post[times == 21_000_000][0] < 15.0  # rising along R/L from 20.5 ms
    assert np.all(i_post[(times >= 23_000_000) & (times < 40_000_000)] == 15.0)
    assert np.all(i_ant[times < 40_000_000] == 0.0) and i_ant[times == 50_000_000][0] == 15.0
    assert device.mode == "direct"
    with pytest.raises(ValueError, match="i_ant_A"):
        CoilCommand(-1.0, 0.0)


# --- config and flags ------------------------------------------------------------------------


def test_the_annotated_example_config_loads() -> None:
    cfg = load_config(REPO / "deploy" / "hammerd.toml", {})
    assert isinstance(cfg, DaemonConfig) and cfg.loop.strategy == "auto"
    assert cfg.robot.k == 50.0 and cfg.safety.watchdog_ms == 50.0
    assert cfg.sensors == DaemonConfig().sensors  # every [sensors] key, at its default
    assert cfg.position == DaemonConfig().position  # …and every [position] key


@pytest.mark.parametrize(
    ("toml", "flags", "needle"),
    [
        ("[loop]\nrate_hz = 0\n", [], "loop.rate_hz"),
        ("[loop]\nstrategy = 'fast'\n", [], "loop.strategy"),
        ("[safety]\ni_max_A = 40\n", [], "safety.i_max_A"),
        ("[loop]\nrat_hz = 1000\n", [], "loop.rat_hz: unknown key"),
        ("[loop]\nrate_hz = 5000\nspin_us = 100\n", [], "loop.spin_us = 100: must be under"),
        ("[loop]\nrealtime = true\n", ["--rate", "20000"], "loop.rt_spin_us = 40: must be"),
        ("[robot]\nk = -1\n", [], "robot.k"),
        ("[sensors]\nimpact_detector = 'ear'\n", [], "sensors.impact_detector"),
        ("[sensors]\nlaser_jitter_s = -1e-6\n", [], "sensors.laser_jitter_s"),
        ("[position]\naverage = 0\n", [], "position.average"),
        ("", ["--rate", "1e9"], "--rate"),
        ("", ["--strategy", "fast"], "--strategy"),
        ("[hal]\nbackend = 'serial'\n", [], "hal.port"),
        ("[hal]\nbackend = 'serial'\nport = '/dev/null'\n", [], "loop.clock = 'virtual'"),
        ("[hal]\nbackend = 'can'\ncan_interface = 'virtual'\n", [], "hal.can_channel"),
        ("[hal]\nbitrate = 5\n", [], "hal.bitrate"),
        ("[hal]\non_link_loss = 'pray'\n", [], "hal.on_link_loss"),
        ("", ["--can-log", "run.txt"], "hal.can_log"),
        ("", ["--hal", "serial", "--port", "/nonexistent/tty", "--clock", "real"], "/nonexistent"),
    ],
)
def test_bad_config_and_flags_exit_2_naming_the_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], toml: str, flags: list[str], needle: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    assert main(["run", "--config", str(path), "--clock", "virtual", "--impacts", "1", *flags]) == 2
    assert needle in capsys.readouterr().err


def test_missing_config_file(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--config", "/nonexistent/hammerd.toml"]) == 2
    assert "/nonexistent/hammerd.toml" in capsys.readouterr().err


def test_virtual_run_summary_contract(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["run", "--clock", "virtual", "--strategy", "ideal", "--impacts", "40", "--no-telemetry"]
    assert main([*args, "--summary-json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["impacts"] == 40 and doc["exit_reason"] == "impacts"
    assert set(doc["loop"]) >= {"rate_hz", "lateness_us", "overruns", "cpu_percent"}
    assert set(doc["loop"]["lateness_us"]) == {"p50", "p99", "p999", "max"}
    assert doc["coils_off_at_exit"] is True and doc["v_avg_last100"] > 0.5


def test_hammer_run_pauses_the_collector_over_its_imports_only() -> None:
    """No collection runs while `hammer run` imports the daemon and checks its config (they
    make what lives as long as the process: 180 passes over it were 54-80 ms of a warm start);
    after the freeze it collects again (the loop's own collection, a cold compile's garbage);
    a refused run leaves it on. In a child: the collector and the freeze are the process's."""
    code = """if True:
        import gc, json, sys
        from controller.cli import main

        seen = []  # per collection: (the daemon imported, the start-up frozen, generation)
        gc.callbacks.append(lambda phase, info: phase == "start" and seen.append(
            ("controller.daemon" in sys.modules, gc.get_freeze_count() > 0, info["generation"])))
        rc = main(["run", "--clock", "virtual", "--impacts", "20", "--no-telemetry"])
        on_after = gc.isenabled()
        refused = main(["run", "--clock", "virtual", "--impacts", "1", "--config", "/nonexistent"])
        print(json.dumps({"rc": rc, "refused": refused, "on_after": on_after,
                          "on_after_refusal": gc.isenabled(), "seen": seen}))
    """
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout.splitlines()[-1])
    assert doc["refused"] == 2 and doc["on_after_refusal"] and doc["rc"] == 0 and doc["on_after"]
    during_imports = [s for s in doc["seen"] if s[0] and not s[1]]
    assert during_imports == [], f"{len(during_imports)} collections while the imports were made"
    # (the loop's own collection is explicit, a full one: the young ones are the collector's)
    automatic_after = [s for s in doc["seen"] if s[1] and s[2] < 2]
    assert automatic_after, "no young collection after the start-up's freeze: the collector was off"


def test_sigterm_mid_run_exits_0_with_coils_off(tmp_path: Path, hammer_daemon: Any) -> None:
    summary = tmp_path / "summary.json"
    daemon = hammer_daemon(
        clock="real", strategy="auto", duration=60, telemetry=False, summary_json=summary
    )
    daemon.ready(timeout=60)
    time.sleep(3.0)
    daemon.signal(signal.SIGTERM)
    assert daemon.wait(timeout=30) == 0, daemon.tail()
    doc = json.loads(summary.read_text())
    assert doc["exit_reason"] == "signal SIGTERM"
    assert doc["coils_off_at_exit"] is True
    assert doc["impacts"] >= 5
    assert any(d.get("event") == "stop" for d in daemon.log())


# --- the supervisor ----------------------------------------------------------------------------


def test_i2t_trips_when_the_winding_would_overheat() -> None:
    """15 A on one coil against a 12 A rms limit, τ = 1 s: θ = 225·(1 − e^{−t}) passes 144
    at t = −ln(1 − 144/225) = 1.0217 s."""
    sup = Supervisor(SafetyLimits(i2t_limit_A=12.0, thermal_tau_s=1.0))
    for k in range(300):  # 1 kHz samples, ten to a batch
        sup.on_event(_samples(10 * k, [15.0] * 10, [0.0] * 10))
        if sup.stopped_reason:
            break
    assert sup.stopped_reason == "i2t"
    t_trip = sup.faults[0]["t"]
    assert t_trip == pytest.approx(-np.log(1 - 144 / 225), abs=2e-3)
    assert "anterior" in sup.faults[0]["detail"]
    # 10.6 A rms (15 A at half duty, as the reflex drives each coil) never trips a 15 A limit
    ok = Supervisor(SafetyLimits(thermal_tau_s=1.0))
    on = (np.arange(20_000) // 30) % 2 == 0
    for k in range(0, 20_000, 10):
        ant = np.where(on[k : k + 10], 15.0, 0.0)
        ok.on_event(_samples(k, list(ant), list(15.0 - ant)))
    assert ok.stopped_reason is None
    assert np.sqrt(ok.heat_A2[0]) == pytest.approx(15 / np.sqrt(2), rel=0.05)


def test_overcurrent_stall_and_estop_latch_until_rearm() -> None:
    sup = Supervisor(SafetyLimits())
    sup.on_event(_samples(0, [0.0] * 10, [15.0] * 5 + [16.0] + [15.0] * 4))
    assert sup.stopped_reason == "overcurrent"
    sup.rearm()
    assert sup.stopped_reason is None
    sup.estop(1_000_000)
    sup.check(2_000_000)
    assert sup.stopped_reason == "estop"  # latched: a later fault does not replace it
    sup.rearm()
    sup.on_event(ImpactEvent(3_000_000, 1, None, 0.03, None, None))
    sup.check(3_000_000 + 1_900_000_000)
    assert sup.stopped_reason is None
    sup.check(3_000_000 + 2_100_000_000)
    assert sup.stopped_reason == "stall"


def test_a_stalled_bench_is_stopped_with_the_coils_off(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Friction above the coil force: the sphere never leaves the plate."""
    cfg = tmp_path / "stuck.toml"
    cfg.write_text("[robot]\nfriction = 2e-3\n[loop]\nstrategy = 'ideal'\nclock = 'virtual'\n")
    args = [
        "run",
        "--config",
        str(cfg),
        "--duration",
        "10",
        "--summary-json",
        "-",
        "--no-telemetry",
    ]
    assert main(args) == 1
    doc = json.loads(capsys.readouterr().out)
    assert doc["exit_reason"] == "fault: stall"
    assert doc["coils_off_at_exit"] is True and doc["impacts"] == 0
    assert doc["faults"][0]["t"] == pytest.approx(2.0, abs=2e-3)


def test_too_many_late_ticks_stop_the_run() -> None:
    sup = Supervisor(SafetyLimits(max_overrun_share=0.2))
    for k in range(200):  # 200 late ticks within 0.2 s at 1 kHz: at the limit, not past it
        sup.on_overrun(k * 1_000_000, 1000.0)
    assert sup.stopped_reason is None
    sup.on_overrun(200 * 1_000_000, 1000.0)
    assert sup.stopped_reason == "overrun"


def test_the_start_before_the_first_tick_is_not_counted_as_lateness() -> None:
    """The ticks' grid starts once the loop is ready: the start's commands and `on_ready`
    (in real-time mode its mlockall, 4-5 ms on a daemon of 190 MB) used to make the first
    tick late by all of it, the max of every run's lateness and an overrun."""
    clock = RealClock(wake="sleep")
    hal = open_backend("sim", params=PARAMS, clock=clock, settings=DeviceSettings())
    strategy = FixedReflex("partial", default_t_s(PARAMS))
    loop = BenchLoop(clock, hal, strategy, Supervisor(SafetyLimits()), 1000.0)  # type: ignore[arg-type]
    try:
        summary = asyncio.run(
            asyncio.wait_for(
                loop.run(duration_s=0.2, on_ready=lambda: time.sleep(0.03)), timeout=30
            )
        )
    finally:
        clock.close()
    assert summary.exit_reason == "duration", summary
    assert summary.lateness_us["max"] < 20_000, summary.lateness_us  # (30,000 with the start)


_NO_COMPILE_IN_A_TICK = """
import asyncio, json, sys
from numba.core.registry import CPUDispatcher
from controller.loop import BenchLoop
from controller.strategies.online import AutoStrategy, FixedReflex, OpenLoop
from controller.supervisor import SafetyLimits, Supervisor
from controller.simulation import default_t_s
from controller.tuner import Tuner, TunerSettings
from estimator.params import HammerParams
from estimator.partial_loop import Plant
from firmware_sim.device import DeviceSettings
from firmware_sim.plant import laser_beam_x
from hal.clock import VirtualClock
from hal.sim import SimHal

def signatures():
    return {f"{m}.{n}": len(f.signatures) for m, mod in list(sys.modules.items())
            if m.split(".")[0] in ("estimator", "firmware_sim", "controller", "hal")
            for n, f in vars(mod).items() if isinstance(f, CPUDispatcher)}

class Sink:
    def impact(self, doc): pass
    def fault(self, doc): pass
    def state(self, doc): pass
    def samples(self, doc): pass
    def positions(self, doc): pass
    def loop_stats(self, doc): pass

p = HammerParams()
make = {
    "auto": lambda: AutoStrategy(Tuner(p, default_t_s(p), TunerSettings(laser_x=laser_beam_x(p)))),
    "partial": lambda: FixedReflex("partial", default_t_s(p)),
    "ideal": lambda: FixedReflex("ideal"),
    "open-square": lambda: OpenLoop("square", 7.8),
}[sys.argv[1]]
clock = VirtualClock()
# only auto restarts after a missed impact: the others stall on one, as they should
missed = 0.03 if sys.argv[1] == "auto" else 0.0
device = DeviceSettings(timing_noise_s=1e-5, lost_rate=0.03, miss_rate=missed, seed=3)
loop = BenchLoop(clock, SimHal(p, clock, device), make(), Supervisor(SafetyLimits()),
                 sink=Sink(), plant=Plant(p.k, p.force, p.length, p.mass))
ready = {}
summary = asyncio.run(loop.run(impacts=100, on_ready=lambda: ready.update(signatures())))
after = signatures()
grown = {k: n - ready.get(k, 0) for k, n in after.items() if n != ready.get(k, 0)}
print(json.dumps({"impacts": summary.impacts, "ready": len(ready), "why": summary.exit_reason,
                  "grown": grown}))
"""


@pytest.mark.parametrize("strategy", ["auto", "partial", "ideal", "open-square"])
def test_no_tick_compiles_or_loads_a_kernel(strategy: str) -> None:
    """A numba kernel first met inside a tick costs tens of ms (a cache load) to seconds (a
    compile): a starved heartbeat, a board's watchdog trip. In a fresh process the loop's
    warm-ups (strategy, supervisor, device, the impact records' estimate) leave the ticks
    none: 100 impacts with timing noise and lost records (and missed impacts for auto), with
    a telemetry sink, add no compiled signature to any dispatcher of ours. (The tuner's force
    fit was first met in the ticks: its warm-up from rest never had four laser-bracketed
    cycles.)"""
    out = subprocess.run(
        [sys.executable, "-c", _NO_COMPILE_IN_A_TICK, strategy],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    doc = json.loads(out.stdout.splitlines()[-1])
    assert doc["impacts"] == 100 and doc["ready"] > 0
    assert doc["grown"] == {}


def test_integer_commands_do_not_compile_the_sample_kernel_again() -> None:
    """A host may send 15 for 15.0 A: the device keeps floats, so its sample kernel meets
    the types its warm-up compiled (an int would compile another signature in a tick)."""
    from firmware_sim.coils import saturated_samples

    device = SimDevice(PARAMS, DeviceSettings())
    device.warm_up()
    device.power_on(0)
    known = len(saturated_samples.signatures)
    device.set_reflex("partial", 0.03, 15)
    device.advance_to(40_000_000)
    device.heartbeat()
    device.set_currents(0, 15)
    device.advance_to(80_000_000)
    assert len(saturated_samples.signatures) == known


# --- the real clock and the logs ---------------------------------------------------------------


@pytest.mark.parametrize("spin_ns", [0, 40_000])
@pytest.mark.parametrize("wake", ["sleep", "timerfd", "asyncio"])
def test_real_clock_never_wakes_early_on_or_off_its_grid(wake: Wake, spin_ns: int) -> None:
    """Deadlines on a 1 ms grid (the timer is armed once, periodic), then off it, then a jump
    over skipped ticks: every wake-up is at or after its deadline, spinning its last 40 µs
    (real-time mode's rt_spin_us) or not."""

    async def go() -> list[int]:
        clock = RealClock(wake=wake, spin_ns=spin_ns)
        try:
            base = clock.now_ns() + 2_000_000
            deadlines = [base + k * 1_000_000 for k in range(50)]
            deadlines += [deadlines[-1] + 1_333_333, deadlines[-1] + 2_000_000]
            deadlines += [deadlines[-1] + 7_000_000, deadlines[-1] + 8_000_000]
            early = []
            for due in deadlines:
                await clock.sleep_until(due)
                early.append(due - clock.now_ns())
            return early
        finally:
            clock.close()

    early = asyncio.run(asyncio.wait_for(go(), timeout=10))
    assert max(early) <= 0


def test_a_wakeup_is_set_once_taken_once_and_set_from_any_thread() -> None:
    wakeup = Wakeup()
    assert not wakeup.take()
    wakeup.set()
    wakeup.set()  # (twice: still one)
    assert wakeup.take() and not wakeup.take()
    threading.Timer(0.01, wakeup.set).start()
    t0 = time.monotonic()
    assert wakeup.take(5.0) and time.monotonic() - t0 < 2.5
    assert not wakeup.take(0.01)
    # armed while any source may set it (the loop then waits on it), each source once
    fit, link = object(), object()
    assert not wakeup.armed
    wakeup.arm(fit)
    wakeup.arm(fit)
    wakeup.arm(link)
    wakeup.disarm(fit)
    assert wakeup.armed
    wakeup.disarm(link)
    assert not wakeup.armed


def test_sleep_until_or_ends_when_another_thread_sets_its_wakeup_and_never_early_otherwise() -> (
    None
):
    """The "sleep" wake's blocking stretch (here all of it) ends as soon as another thread
    sets the wakeup, one set before is seen at once, and unset the deadline holds; the other
    wakes wait their whole time."""

    async def go(wake: Wake) -> list[tuple[bool, int]]:
        clock = RealClock(wake=wake, block_ns=100_000_000)
        wakeup = Wakeup()
        try:
            out = []
            due = clock.now_ns() + 60_000_000
            setter = threading.Timer(0.005, wakeup.set)
            setter.start()
            out.append((await clock.sleep_until_or(due, wakeup), due - clock.now_ns()))
            setter.join()
            wakeup.set()
            out.append((await clock.sleep_until_or(due, wakeup), due - clock.now_ns()))
            out.append((await clock.sleep_until_or(due, wakeup), due - clock.now_ns()))
            return out
        finally:
            clock.close()

    (woken, left_ns), (again, _), (unset, late_ns) = asyncio.run(asyncio.wait_for(go("sleep"), 10))
    assert woken and again and not unset
    assert left_ns > 20_000_000, f"woken {(60e6 - left_ns) / 1e6:.1f} ms in, set at 5 ms"
    assert late_ns <= 0
    for wake in ("timerfd", "asyncio"):
        assert [(w, left <= 0) for w, left in asyncio.run(go(wake))] == [(False, True)] * 3


class _CommandsHal:
    """As much of the HAL contract as a strategy's tick uses: the commands it sent."""

    def __init__(self) -> None:
        self.commands: list[ReflexPolicy] = []

    async def command(self, command: ReflexPolicy) -> None:
        self.commands.append(command)

    def now(self) -> int:
        return 0


def test_the_fit_in_flight_arms_the_wakeup_and_a_stale_set_is_dropped_at_the_next() -> None:
    """The strategy arms the loop's wakeup while a fit is in flight (the loop waits on it only
    then), sets it when the fit is done, and disarms it once the t_s is sent. A fit whose t_s a
    tick sent first leaves it set: the next fit's submission drops that, so the loop does not
    wake for a fit that is not done."""
    from concurrent.futures import Executor, Future

    class HandExecutor(Executor):  # fits done when the test says
        def __init__(self) -> None:
            self.futures: list[Future[Any]] = []

        def submit(self, fn: Any, /, *args: Any, **kwargs: Any) -> Future[Any]:
            self.futures.append(Future())
            self.futures[-1].result_value = fn(*args, **kwargs)  # type: ignore[attr-defined]
            return self.futures[-1]

        def finish(self) -> None:
            future = self.futures[-1]
            future.set_result(future.result_value)  # type: ignore[attr-defined]

    from firmware_sim.plant import laser_beam_x

    tuner = Tuner(PARAMS, default_t_s(PARAMS), TunerSettings(laser_x=laser_beam_x(PARAMS)))
    fits, wakeup, hal = HandExecutor(), Wakeup(), _CommandsHal()
    strategy = AutoStrategy(tuner, offload=fits, wakeup=wakeup)

    async def go() -> list[tuple[bool, bool | None]]:
        seen: list[tuple[bool, bool | None]] = []
        await strategy.start(hal)  # type: ignore[arg-type]
        for seq in (1, 2):
            event = ImpactEvent(seq * 50_000_000, seq, None, strategy.t_s, 1.2, None)
            await strategy.on_impact(hal, event)  # type: ignore[arg-type]
            seen.append((wakeup.armed, wakeup.take()))  # armed, and not set by the last fit
            fits.finish()  # (set now: this one a tick sends, its set left behind)
            await strategy.on_tick(hal, seq * 50_000_000 + 1_000_000)  # type: ignore[arg-type]
            seen.append((wakeup.armed, None))  # disarmed once sent
        return seen

    seen = asyncio.run(go())
    assert seen == [(True, False), (False, None), (True, False), (False, None)], seen
    assert [c.after_impact for c in hal.commands] == [None, 1, 2]


class _SpendingClock(VirtualClock):
    """Virtual time that the test moves on inside a tick (`spend`: the tick's own work), and
    that ends each sleep `woken_ns` before its deadline once, as a set wakeup would."""

    def __init__(self, woken_ns: int = 0) -> None:
        super().__init__()
        self.woken_ns = woken_ns
        self._woken: set[int] = set()

    def spend(self, ns: int) -> None:
        self._now += ns

    async def sleep_until_or(self, t_ns: int, wakeup: Wakeup) -> bool:
        if self.woken_ns and t_ns not in self._woken:
            self._woken.add(t_ns)
            self._now = max(self._now, t_ns - self.woken_ns)
            return True
        await self.sleep_until(t_ns)
        return False


class _ImpactsSeen(FixedReflex):
    def __init__(self, clock: VirtualClock) -> None:
        super().__init__("ideal")
        self.clock = clock
        self.seen: dict[int, int] = {}  # seq → the clock's time when the strategy got it

    async def on_impact(self, hal: Any, event: ImpactEvent) -> None:
        self.seen[event.seq] = self.clock.now_ns()


def _watched_sim_loop(
    clock: VirtualClock,
    strategy: Any,
    on_drain: Callable[[list[Any]], None],
    wakeup: Wakeup | None = None,
) -> BenchLoop:
    """A 1 kHz loop on the sim backend whose every drain's events go to on_drain first."""
    hal = open_backend("sim", params=PARAMS, clock=clock, settings=DeviceSettings())
    inner = hal.drain  # type: ignore[attr-defined]

    def drain() -> list[Any]:
        events: list[Any] = inner()
        on_drain(events)
        return events

    hal.drain = drain  # type: ignore[attr-defined]
    return BenchLoop(clock, hal, strategy, Supervisor(SafetyLimits()), 1000.0, wakeup=wakeup)  # type: ignore[arg-type]


def _impacts_handed_over(spent_ns: int) -> tuple[dict[int, int], dict[int, int]]:
    """A 1 kHz loop whose drains of an impact take spent_ns: (seq → the drain's tick time,
    seq → when the strategy got it)."""
    clock = _SpendingClock()
    drained: dict[int, int] = {}

    def on_drain(events: list[Any]) -> None:
        for e in events:
            if isinstance(e, ImpactEvent):
                drained[e.seq] = clock.now_ns()
                clock.spend(spent_ns)

    strategy = _ImpactsSeen(clock)
    asyncio.run(_watched_sim_loop(clock, strategy, on_drain).run(impacts=4))
    return drained, strategy.seen


def test_an_impact_late_in_its_tick_goes_to_the_strategy_at_the_next_one() -> None:
    """A fit handed to the worker with little of the period left still holds the GIL when the
    next tick wakes (real time: that tick 0.1-0.2 ms late after every impact on the sim
    backend); with less than 0.6 ms left the strategy gets the impact first thing in the next
    tick instead. In virtual time the whole period is left: nothing waits."""
    drained, seen = _impacts_handed_over(spent_ns=500_000)  # 0.5 ms left
    # (the run stops at the tick of its 4th impact: that one the strategy never gets)
    assert sorted(seen) == sorted(drained)[:-1] == [1, 2, 3], (drained, seen)
    for seq, at in seen.items():
        assert at == drained[seq] + 1_000_000, (seq, drained[seq], at)  # the next tick's start
    drained, seen = _impacts_handed_over(spent_ns=100_000)  # 0.9 ms left: at once
    assert sorted(seen) == sorted(drained) == [1, 2, 3, 4], (drained, seen)
    assert all(seen[seq] == at + 100_000 for seq, at in drained.items()), (drained, seen)


def test_a_strategy_switched_in_does_not_get_the_impacts_held_for_the_old_one() -> None:
    """They came under the old strategy's drive (a fit of them would tune the new one)."""
    clock = _SpendingClock()
    old, new = _ImpactsSeen(clock), _ImpactsSeen(clock)
    loop = _watched_sim_loop(clock, old, lambda events: None)
    loop._held.append(ImpactEvent(0, 1, None, 0.03, None, None))
    asyncio.run(loop._switch(new))
    asyncio.run(loop._hand_held_over())
    assert old.seen == {} and new.seen == {}


def test_woken_with_little_left_the_loop_leaves_it_to_the_tick() -> None:
    """Work done between ticks with less than 0.25 ms left ran past the deadline (a t_s and
    the device's re-plan for it); the tick does it instead."""

    def drains_per_tick(woken_ns: int) -> float:
        clock, count = _SpendingClock(woken_ns), [0]
        wakeup = Wakeup()
        wakeup.arm(clock)  # (some source may set it, all run)

        def on_drain(events: list[Any]) -> None:
            count[0] += 1

        loop = _watched_sim_loop(clock, FixedReflex("ideal"), on_drain, wakeup)
        asyncio.run(loop.run(duration_s=0.05))
        loop.lateness.percentiles_us()  # (all ticks binned: counted)
        return count[0] / loop.lateness.count

    assert drains_per_tick(500_000) == pytest.approx(2.0, abs=0.1)  # between, and the tick's
    assert drains_per_tick(100_000) == pytest.approx(1.0, abs=0.1)  # the tick's only


# a real-clock loop whose fit, in a worker thread, must land within one 20 ms period: run as
# the real-time tests run (a clean-clone run, at nice 10 beside a busy worker, saw two ticks pass)
@pytest.mark.realtime
def test_a_fit_done_between_ticks_is_sent_before_the_next_tick() -> None:
    """In real time the loop's thread blocks between ticks (the "sleep" wake). A fit the
    worker finishes meanwhile wakes it (the loop's `Wakeup`, given to the strategy), and its
    t_s goes out at once, before the next tick: it used to wait for that tick (a period, here
    20 ms)."""
    from concurrent.futures import ThreadPoolExecutor

    from firmware_sim.plant import laser_beam_x

    order: list[tuple[str, int | None]] = []  # ("tick"), ("impact", seq), ("t_s", its impact)

    class Watched:
        def __init__(self, inner: Any) -> None:
            self.inner = inner

        def __getattr__(self, name: str) -> Any:
            return getattr(self.inner, name)

        async def sleep_until_or(self, t_ns: int, wakeup: Wakeup) -> bool:  # the clock's
            woken: bool = await self.inner.sleep_until_or(t_ns, wakeup)
            if not woken:
                order.append(("tick", None))
            return woken

        def drain(self) -> list[Any]:  # the HAL's
            events: list[Any] = self.inner.drain()
            order.extend(("impact", e.seq) for e in events if isinstance(e, ImpactEvent))
            return events

        async def command(self, command: Any) -> None:
            if isinstance(command, ReflexPolicy) and command.after_impact is not None:
                order.append(("t_s", command.after_impact))
            await self.inner.command(command)

    real = RealClock(wake="sleep")
    fits, wakeup = ThreadPoolExecutor(1), Wakeup()
    tuner = Tuner(PARAMS, default_t_s(PARAMS), TunerSettings(laser_x=laser_beam_x(PARAMS)))
    hal = Watched(open_backend("sim", params=PARAMS, clock=real, settings=DeviceSettings()))
    strategy = AutoStrategy(tuner, offload=fits, wakeup=wakeup)
    sup = Supervisor(SafetyLimits())
    loop = BenchLoop(Watched(real), hal, strategy, sup, 50.0, wakeup=wakeup)  # type: ignore[arg-type]
    try:
        with in_process_realtime():  # (the fit's thread, started inside, inherits it)
            summary = asyncio.run(asyncio.wait_for(loop.run(impacts=5), timeout=30))
    finally:
        fits.shutdown()
        real.close()
    assert summary.impacts >= 5, summary
    for seq in range(1, 5):
        heard = order.index(("impact", seq))
        sent = order.index(("t_s", seq))
        assert ("tick", None) not in order[heard:sent], order[heard - 1 : sent + 1]


def _lateness_beside_a_busy_thread(switch_interval_s: float | None) -> float:
    """The median lateness (ns) of 200 ticks at 1 kHz on the real clock while another thread
    runs pure Python all the time (holding the GIL but at its switch points)."""
    stop = threading.Event()

    def busy() -> None:
        n = 0
        while not stop.is_set():
            n += 1

    async def ticks(clock: RealClock) -> list[int]:
        t0 = clock.now_ns() + 1_000_000
        late = []
        for n in range(200):
            due = t0 + n * 1_000_000
            await clock.sleep_until(due)
            late.append(clock.now_ns() - due)
        return late

    clock = RealClock(wake="sleep", switch_interval_s=switch_interval_s)
    worker = threading.Thread(target=busy)
    worker.start()
    try:
        late = asyncio.run(asyncio.wait_for(ticks(clock), timeout=20))
    finally:
        stop.set()
        worker.join(timeout=5)
        clock.close()
    return float(np.median(late))


def test_a_thread_holding_the_gil_hands_it_to_the_waking_loop_within_the_switch_interval() -> None:
    """A real-time loop's clock takes the interpreter's switch interval down to
    `rt_switch_interval_us` (0.1 ms) while it runs: a thread busy in Python when the loop
    wakes gives up the GIL within that, not within Python's 5 ms (five periods); the clock
    gives the interval back when it closes. A normal-mode loop's clock leaves it."""
    before = sys.getswitchinterval()
    realtime = loop_clock(LoopConfig(realtime=True))
    assert sys.getswitchinterval() == pytest.approx(1e-4)
    realtime.close()
    assert sys.getswitchinterval() == before
    normal = loop_clock(LoopConfig())
    assert isinstance(normal, RealClock) and sys.getswitchinterval() == before
    normal.close()
    # the spin before each tick: rt_spin_us in real-time mode, spin_us otherwise
    assert (realtime.spin_ns, normal.spin_ns) == (40_000, 0)
    for cfg, spin_ns in (
        (LoopConfig(realtime=True, rt_spin_us=5, spin_us=300), 5_000),
        (LoopConfig(spin_us=300), 300_000),
    ):
        clock = loop_clock(cfg)
        assert isinstance(clock, RealClock) and clock.spin_ns == spin_ns
        clock.close()
    assert isinstance(loop_clock(LoopConfig(clock="virtual")), VirtualClock)

    default_ns = _lateness_beside_a_busy_thread(5e-3)  # Python's own
    ours_ns = _lateness_beside_a_busy_thread(1e-4)
    # measured here: 3.2 ms at the default, 0.18 ms at 0.1 ms
    assert ours_ns <= 1e6, f"median lateness {ours_ns / 1e3:.0f} µs beside a busy thread"
    assert 4 * ours_ns < default_ns, (ours_ns, default_ns)


def test_a_blocking_clock_still_gives_the_event_loop_its_turn() -> None:
    """wake = "sleep" blocks the thread up to each deadline. Between ticks the event loop
    still runs what other threads hand it (Zenoh commands, the tuner's answers) and its own
    timers; at a slow rate the clock waits on asyncio for all but the last block_ns, so
    the loop is not held for a whole period."""

    async def ticking(clock: RealClock, period_ns: int, ticks: int) -> None:
        t0 = clock.now_ns()
        for n in range(1, ticks + 1):
            await clock.sleep_until(t0 + n * period_ns)

    async def go() -> tuple[list[int], list[int]]:
        loop = asyncio.get_running_loop()
        handed: list[int] = []  # ns from call_soon_threadsafe to the callback

        def hand_over() -> None:
            for _ in range(40):
                sent = time.monotonic_ns()
                loop.call_soon_threadsafe(lambda s=sent: handed.append(time.monotonic_ns() - s))
                time.sleep(0.0037)

        clock = RealClock(wake="sleep")
        try:
            helper = threading.Thread(target=hand_over)
            helper.start()
            await ticking(clock, 1_000_000, 200)  # 1 kHz, 0.2 s
            helper.join(timeout=5)
            timer_late: list[int] = []  # ns a 10 ms asyncio timer fires late
            slow = asyncio.ensure_future(ticking(clock, 100_000_000, 3))  # 10 Hz, 0.3 s
            while not slow.done() and len(timer_late) < 100:
                due = time.monotonic_ns() + 10_000_000
                await asyncio.sleep(0.01)
                timer_late.append(time.monotonic_ns() - due)
            await slow
            return handed, timer_late
        finally:
            clock.close()

    handed, timer_late = asyncio.run(asyncio.wait_for(go(), timeout=20))
    assert len(handed) == 40
    # within a 1 ms period or so (the machine's descheduling shows in the tail, not here)
    assert float(np.median(handed)) <= 1.5e6
    # 10 ms timers keep firing through 0.3 s of 100 ms ticks (about 25 of them; 3 if each
    # tick held the loop for its period), late by the last 2 ms block and asyncio's rounding
    assert len(timer_late) >= 15 and float(np.median(timer_late)) <= 5e6


def test_logs_are_readable_lines_on_a_terminal_and_json_otherwise() -> None:
    import pty

    args = [
        sys.executable,
        "-m",
        "controller.cli",
        "run",
        "--clock",
        "virtual",
        "--no-telemetry",
        "--strategy",
        "ideal",
        "--impacts",
        "3",
    ]
    piped = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert piped.returncode == 0
    first = json.loads(piped.stderr.splitlines()[0])
    assert first["event"] == "start" and first["strategy"] == "ideal"
    leader, follower = pty.openpty()
    try:
        proc = subprocess.run(
            args, cwd=REPO, stdout=subprocess.DEVNULL, stderr=follower, timeout=120
        )
        os.close(follower)
        chunks = []
        while True:  # bounded: the child has exited, the pty holds what it wrote
            try:
                chunk = os.read(leader, 65536)
            except OSError:
                break
            if not chunk:
                break
            chunks.append(chunk)
    finally:
        os.close(leader)
    assert proc.returncode == 0
    text = b"".join(chunks).decode()
    assert "start" in text and "ready" in text and "strategy=ideal" in text
    assert not text.lstrip().startswith("{")


def test_commands_pass_the_supervisor_clamped_and_refused_while_stopped() -> None:
    from controller.supervisor import GuardedHal

    async def go() -> None:
        clock = VirtualClock()
        hal = _hal("sim", clock)
        sup = Supervisor(SafetyLimits(i_max_A=10.0))
        guarded = GuardedHal(hal, sup)  # type: ignore[arg-type]
        await guarded.open()
        await guarded.command(ReflexPolicy("partial", 0.03, 15.0))
        assert hal.device.current_A == 10.0  # type: ignore[attr-defined]
        assert [f["code"] for f in sup.faults] == ["clamp"] and sup.stopped_reason is None
        await guarded.command(CoilCommand(12.0, 0.0))
        assert hal.device._direct == (10.0, 0.0)  # type: ignore[attr-defined]
        sup.estop(clock.now_ns())
        await guarded.command(ReflexPolicy("off"))
        await guarded.command(ReflexPolicy("ideal"))  # refused: the e-stop holds
        assert not await guarded.restart(0)
        assert guarded.coils_off and guarded.refused == 2
        sup.rearm()
        await guarded.command(ReflexPolicy("ideal"))
        assert not guarded.coils_off

    asyncio.run(go())


def test_a_virtual_run_is_the_same_run_for_the_same_seed() -> None:
    def once(seed: int) -> tuple[list[float], list[float]]:
        async def go() -> tuple[list[float], list[float]]:
            clock = VirtualClock()
            hal = _hal("sim", clock, seed=seed, timing_noise_s=50e-6, lost_rate=0.05)
            beam = PARAMS.length - PARAMS.sphere_radius - 5e-4
            tuner = Tuner(PARAMS, default_t_s(PARAMS), TunerSettings(laser_x=beam))
            loop = BenchLoop(clock, hal, AutoStrategy(tuner), Supervisor(SafetyLimits()))  # type: ignore[arg-type]
            summary = await loop.run(impacts=60)
            return summary.speeds, list(hal.device.true_speeds)  # type: ignore[attr-defined]

        return asyncio.run(go())

    a, b, c = once(3), once(3), once(4)
    assert a == b
    assert a != c


def test_an_offloaded_fit_is_sent_at_the_first_tick_that_finds_it_done() -> None:
    """In real time the tuner's fit runs in a worker while the loop's thread sleeps in
    clock_nanosleep (the "sleep" wake: no event-loop pass before the next tick). An asyncio
    future of that fit was marked done only by such a pass, after that tick: each t_s went
    out a tick late (2.0 ms from the fit's start). A concurrent future is done when the fit
    is, and the next tick sends its t_s, naming the impact it came from."""
    from concurrent.futures import ThreadPoolExecutor

    from firmware_sim.plant import laser_beam_x

    p = HammerParams()
    tuner = Tuner(p, default_t_s(p), TunerSettings(laser_x=laser_beam_x(p)))
    fits = ThreadPoolExecutor(1)
    strategy = AutoStrategy(tuner, offload=fits)
    hal = _CommandsHal()

    async def ticks() -> list[ReflexPolicy]:
        await strategy.start(hal)  # type: ignore[arg-type]
        event = ImpactEvent(1_000_000_000, 1, None, strategy.t_s, 1.2, None)
        await strategy.on_impact(hal, event)  # type: ignore[arg-type]
        fits.submit(lambda: None).result(timeout=10)  # one worker: the fit is done before it
        time.sleep(0.005)  # the thread blocked as in the sleep wake: no pass of the loop
        await strategy.on_tick(hal, 1_001_000_000)  # type: ignore[arg-type]
        return hal.commands

    commands = asyncio.run(ticks())
    fits.shutdown()
    assert [c.after_impact for c in commands] == [None, 1], commands
    assert commands[1].t_s == strategy.t_s


# it keeps both cores compiling for ~15 s: never beside a real-time board (their group)
@pytest.mark.xdist_group("realtime")
def test_a_daemon_on_an_empty_cache_precompiles_first_and_leaves_nothing_to_compile(
    tmp_path: Path,
) -> None:
    """A daemon started on an empty numba cache runs `python -m controller.precompile` (what
    `make setup` runs: the groups side by side) before its warm-ups, and says so; then a
    daemon's own warm-ups (its loop's, and its sim device's with the default microphone, the
    board's) find every cached kernel there (numba's own hit/miss counts), and the next start
    finds the stamp current and compiles nothing ahead."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    argv = [sys.executable, "-m", "controller.cli", "run", "--clock", "virtual"]
    argv += ["--impacts", "1", "--no-telemetry"]
    run = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    events = [json.loads(line) for line in run.stderr.splitlines() if line.startswith("{")]
    first = [e for e in events if e["event"] in ("precompile", "precompiled")]
    assert [e["event"] for e in first] == ["precompile", "precompiled"], run.stderr
    assert first[0]["reason"] == f"no precompiled kernels in {tmp_path}"
    assert precompile.stale(precompile.stamp_path(env)) is None
    probe = """
import json, sys
from numba.core.registry import CPUDispatcher
from controller.config import DaemonConfig
from controller.daemon import compose_loop
from hal.clock import VirtualClock
loop = compose_loop(DaemonConfig(telemetry={"enabled": False}), VirtualClock(), None)
loop._warm_up()
loop.hal.hal.device.warm_up()
hits = misses = 0
for name, module in list(sys.modules.items()):
    if name.split(".")[0] not in ("estimator", "firmware_sim", "controller", "hal"):
        continue
    for f in vars(module).values():
        if isinstance(f, CPUDispatcher) and f._cache.__class__.__name__ != "NullCache":
            hits += sum(f.stats.cache_hits.values())
            misses += sum(f.stats.cache_misses.values())
print(json.dumps({"hits": hits, "misses": misses}))
"""
    run = subprocess.run(
        [sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr
    counts = json.loads(run.stdout.strip().splitlines()[-1])
    assert counts["hits"] >= 5 and counts["misses"] == 0, counts
    again = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and '"precompile"' not in again.stderr, again.stderr


# (its compile ahead starts both cores for a moment: not beside a real-time board)
@pytest.mark.xdist_group("realtime")
def test_sigterm_while_compiling_ahead_ends_at_once_with_a_summary_and_no_compiler_left(
    tmp_path: Path,
) -> None:
    """A stop in the compile ahead of an empty cache is a stop like any other: within a
    second exit 0 with the summary (`signal SIGTERM`, no impacts), and the precompile and its
    workers killed with it, none left compiling into the cache."""
    from controller.hil import Process

    cache = tmp_path / "numba"
    argv = [sys.executable, "-m", "controller.cli", "run", "--clock", "real", "--duration", "60"]
    argv += ["--no-telemetry", "--summary-json", "-"]
    daemon = Process("daemon", argv, json_from="stderr", env={"NUMBA_CACHE_DIR": str(cache)})
    try:
        daemon.wait_for(lambda d: d.get("event") == "precompile", 60.0, "the precompile record")
        time.sleep(0.5)  # (its workers compiling)
        t0 = time.monotonic()
        daemon.signal(signal.SIGTERM)
        code = daemon.wait(10.0)
        stopped_s = time.monotonic() - t0
    finally:
        daemon.stop()
    doc = json.loads("\n".join(daemon.lines("stdout")))
    assert code == 0 and stopped_s < 1.0, (code, stopped_s, daemon.tail())
    assert doc["exit_reason"] == "signal SIGTERM" and doc["impacts"] == 0

    def compilers() -> list[int]:
        found = []
        for environ in Path("/proc").glob("[0-9]*/environ"):
            with contextlib.suppress(OSError):
                if f"NUMBA_CACHE_DIR={cache}".encode() in environ.read_bytes():
                    found.append(int(environ.parent.name))
        return found

    deadline = time.monotonic() + 2.0  # (SIGKILL'd: gone once the kernel has reaped them)
    while compilers() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert compilers() == []
    assert not (cache / precompile.STAMP).exists()


def test_a_compile_ahead_that_cannot_start_or_fails_is_logged_and_the_run_goes_on(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The daemon's compile ahead never stops a start: a process that cannot be started, or
    one that fails, is a `precompile failed` warning with why (the warm-ups then compile what
    is missing); a current stamp starts nothing at all."""
    from controller import daemon

    class Log:
        def __init__(self) -> None:
            self.records: list[tuple[str, str, dict[str, Any]]] = []

        def info(self, event: str, **kw: Any) -> None:
            self.records.append(("info", event, kw))

        def warning(self, event: str, **kw: Any) -> None:
            self.records.append(("warning", event, kw))

    def ahead() -> list[tuple[str, str, dict[str, Any]]]:
        log = Log()
        asyncio.run(daemon.compile_ahead(log))  # type: ignore[arg-type]
        return log.records

    monkeypatch.setattr(precompile, "stale", lambda: None)
    assert ahead() == []
    monkeypatch.setattr(precompile, "stale", lambda: "no precompiled kernels in /nowhere")
    monkeypatch.setattr(sys, "executable", "/no/such/python")
    (_, first, _), (level, event, kw) = ahead()
    assert first == "precompile" and (level, event) == ("warning", "precompile failed")
    assert "/no/such/python" in kw["detail"]
    monkeypatch.setattr(sys, "executable", "/bin/sh")  # `sh -m controller.precompile`: no file
    records = ahead()
    assert [(lv, ev) for lv, ev, _ in records] == [
        ("info", "precompile"),
        ("warning", "precompile failed"),
    ]
    assert records[1][2]["code"] != 0 and "controller.precompile" in records[1][2]["detail"]


def test_the_precompile_stamp_is_stale_when_a_source_file_or_the_stamp_changes(
    tmp_path: Path,
) -> None:
    """`stale` compares the stamp with what the kernels would now be compiled from: missing,
    then current once written, stale when a source file's size or mtime moves, as numba's own
    index would see it (and not for a file outside the packages)."""
    package = tmp_path / "src" / "kernels"
    (package / "sub").mkdir(parents=True)
    (package / "a.py").write_text("x = 1\n")
    (package / "sub" / "b.py").write_text("y = 2\n")
    (tmp_path / "src" / "other.py").write_text("z = 3\n")

    def now() -> str:
        return precompile.compiled_from(tmp_path / "src", ("kernels",))

    stamp = tmp_path / "cache" / precompile.STAMP
    assert precompile.stale(stamp, now()) == f"no precompiled kernels in {stamp.parent}"
    stamp.parent.mkdir()
    stamp.write_text(now())
    assert precompile.stale(stamp, now()) is None
    (tmp_path / "src" / "other.py").write_text("z = 4  # (not a kernel's source)\n")
    assert precompile.stale(stamp, now()) is None
    b = package / "sub" / "b.py"
    b.write_text("y = 20\n")  # one byte more
    assert "changed" in str(precompile.stale(stamp, now()))
    stamp.write_text(now())
    st = b.stat()
    os.utime(b, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))  # touched, same size
    assert "changed" in str(precompile.stale(stamp, now()))
    assert "sub/b.py" in now() and "__pycache__" not in now()
