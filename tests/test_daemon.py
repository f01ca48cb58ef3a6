"""The daemon core on the simulated bench: the HAL contract, the device watchdog, auto
against ideal (HIL, virtual time), config errors, and SIGTERM in a real-time run."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from controller.cli import main
from controller.daemon import DaemonConfig, load_config
from controller.loop import AutoStrategy, BenchLoop, FixedReflex, SafetyLimits, Supervisor
from controller.simulation import default_t_s
from controller.tune_sim import impacts_to_fraction
from controller.tuner import Tuner, TunerSettings
from estimator.params import HammerParams
from firmware_sim.device import DeviceSettings, SimDevice
from hal.base import open_backend
from hal.clock import VirtualClock
from hal.types import CurrentSample, ImpactEvent, ReflexPolicy

REPO = Path(__file__).resolve().parents[1]
PARAMS = HammerParams()
BACKENDS = ["sim"]


def _hal(name: str, clock: VirtualClock, **settings: object) -> object:
    return open_backend(name, params=PARAMS, clock=clock, settings=DeviceSettings(**settings))


# --- the HAL contract (every backend) ---------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_hal_contract(backend: str) -> None:
    async def go() -> None:
        clock = VirtualClock()
        hal = _hal(backend, clock)
        info = await hal.open()  # type: ignore[attr-defined]
        assert info.protocol_version >= 1 and "reflex_partial" in info.capabilities
        await hal.command(ReflexPolicy("partial", default_t_s(PARAMS)))  # type: ignore[attr-defined]
        events = []
        for k in range(1, 1500):
            await clock.sleep_until(k * 1_000_000)
            await hal.heartbeat()  # type: ignore[attr-defined]
            events += hal.drain()  # type: ignore[attr-defined]
        times = [e.t_ns for e in events]
        assert times == sorted(times)  # device-time order
        impacts = [e for e in events if isinstance(e, ImpactEvent)]
        assert len(impacts) >= 4 and [e.seq for e in impacts] == list(range(1, len(impacts) + 1))
        assert all(e.dt_ns is not None and e.dt_ns > 0 for e in impacts)
        samples = [e for e in events if isinstance(e, CurrentSample)]
        assert max(abs(s.i_post_A) for s in samples) == pytest.approx(15.0, rel=1e-6)
        assert hal.now() == clock.now_ns()  # type: ignore[attr-defined]
        await hal.close()  # type: ignore[attr-defined]
        assert hal.coils_off  # type: ignore[attr-defined]
        # and off means off: no force, the currents decay, the sphere only loses energy
        n_before = len(hal.device.true_speeds)  # type: ignore[attr-defined]
        later = []
        for k in range(1500, 2000):
            await clock.sleep_until(k * 1_000_000)
            await hal.heartbeat()  # type: ignore[attr-defined]
            later += hal.drain()  # type: ignore[attr-defined]
        tail = [e for e in later if isinstance(e, CurrentSample)][-100:]
        assert all(abs(s.i_ant_A) < 0.1 and abs(s.i_post_A) < 0.1 for s in tail)
        coasting = hal.device.true_speeds[n_before - 1 :]  # type: ignore[attr-defined]
        assert np.all(np.diff(coasting) < 0)  # each bounce slower by e: nothing drives it

    asyncio.run(go())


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
    _, faults, samples = device.drain()
    trip = [f for f in faults if f.code == "watchdog_trip"]
    assert len(trip) == 1
    assert trip[0].t_ns - last_hb <= 55_000_000
    assert device.mode == "off"
    after = [s for s in samples if s[0] >= trip[0].t_ns]
    below = next(t for t, a, p in after if abs(a) < 0.1 and abs(p) < 0.1)
    assert below - trip[0].t_ns <= 5_000_000  # the driver pulls the current down at −25 V
    device.set_reflex("partial", 0.03, 15.0)  # ignored until the heartbeats resume
    assert device.mode == "off"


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


# --- config and flags ------------------------------------------------------------------------


def test_the_annotated_example_config_loads() -> None:
    cfg = load_config(REPO / "deploy" / "hammerd.toml", {})
    assert isinstance(cfg, DaemonConfig) and cfg.loop.strategy == "auto"
    assert cfg.robot.k == 50.0 and cfg.safety.watchdog_ms == 50.0


@pytest.mark.parametrize(
    ("toml", "flags", "needle"),
    [
        ("[loop]\nrate_hz = 0\n", [], "loop.rate_hz"),
        ("[loop]\nstrategy = 'fast'\n", [], "loop.strategy"),
        ("[safety]\ni_max_A = 40\n", [], "safety.i_max_A"),
        ("[loop]\nrat_hz = 1000\n", [], "loop.rat_hz: unknown key"),
        ("[robot]\nk = -1\n", [], "robot.k"),
        ("", ["--rate", "1e9"], "--rate"),
        ("", ["--strategy", "fast"], "--strategy"),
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
    args = ["run", "--clock", "virtual", "--strategy", "ideal", "--impacts", "40"]
    assert main([*args, "--summary-json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["impacts"] == 40 and doc["exit_reason"] == "impacts"
    assert set(doc["loop"]) >= {"rate_hz", "lateness_us", "overruns", "cpu_percent"}
    assert set(doc["loop"]["lateness_us"]) == {"p50", "p99", "p999", "max"}
    assert doc["coils_off_at_exit"] is True and doc["v_avg_last100"] > 0.5


def test_sigterm_mid_run_exits_0_with_coils_off(tmp_path: Path) -> None:
    summary = tmp_path / "summary.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "controller.cli", "run", "--clock", "real", "--strategy", "auto",
         "--duration", "60", "--summary-json", str(summary)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        started = False
        while time.monotonic() < deadline and not started:  # wait for the loop to run
            line = proc.stderr.readline() if proc.stderr else ""
            started = '"event": "ready"' in line
        assert started
        time.sleep(3.0)
        os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    doc = json.loads(summary.read_text())
    assert doc["exit_reason"] == "signal SIGTERM"
    assert doc["coils_off_at_exit"] is True
    assert doc["impacts"] >= 5
    assert '"event": "stop"' in err


# --- the supervisor ----------------------------------------------------------------------------


def test_i2t_trips_when_the_winding_would_overheat() -> None:
    """15 A on one coil against a 12 A rms limit, τ = 1 s: θ = 225·(1 − e^{−t}) passes 144
    at t = −ln(1 − 144/225) = 1.0217 s."""
    sup = Supervisor(SafetyLimits(i2t_limit_A=12.0, thermal_tau_s=1.0))
    for k in range(3000):  # 1 kHz samples
        sup.on_event(CurrentSample(k * 1_000_000, 15.0, 0.0))
        if sup.stopped_reason:
            break
    assert sup.stopped_reason == "i2t"
    t_trip = sup.faults[0]["t"]
    assert t_trip == pytest.approx(-np.log(1 - 144 / 225), abs=2e-3)
    assert "anterior" in sup.faults[0]["detail"]
    # 10.6 A rms (15 A at half duty, as the reflex drives each coil) never trips a 15 A limit
    ok = Supervisor(SafetyLimits(thermal_tau_s=1.0))
    for k in range(20_000):
        on = (k // 30) % 2 == 0
        ok.on_event(CurrentSample(k * 1_000_000, 15.0 if on else 0.0, 0.0 if on else 15.0))
    assert ok.stopped_reason is None
    assert np.sqrt(ok.heat_A2[0]) == pytest.approx(15 / np.sqrt(2), rel=0.05)


def test_overcurrent_stall_and_estop_latch_until_rearm() -> None:
    sup = Supervisor(SafetyLimits())
    sup.on_event(CurrentSample(0, 0.0, 16.0))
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
    args = ["run", "--config", str(cfg), "--duration", "10", "--summary-json", "-"]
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
