"""Sensing from signals (issue 20): the microphone stream and the beams' edges synthesised
from the exact trajectory, the board's detectors on them, and `hammer cor` on drop
recordings it did not make by hand. References: scipy.signal's Butterworth design, the
device's own exact impact times and speeds, the known e of a synthetic drop."""

from __future__ import annotations

import json
import math
import re
import wave
from pathlib import Path

import numpy as np
import pytest
import scipy.signal

from controller.cli.app import dispatch
from controller.config import ConfigError, load_config
from estimator.params import HammerParams
from estimator.restitution import NoBounces, fit_bounces
from firmware_sim.detectors import (
    OnsetDetector,
    _onsets,
    butter_bandpass_sos,
    match_detections,
)
from firmware_sim.device import DeviceSettings, SimDevice
from firmware_sim.microphone import _RING_MODES, Microphone
from firmware_sim.sensors import (
    Receivers,
    SensorSettings,
    beam_positions,
    max_spring_compression,
    receiver_delay_s,
)

PARAMS = HammerParams()
NS = 1_000_000_000


@pytest.mark.parametrize(
    ("order", "band", "rate"),
    [(1, (2e3, 14e3), 48e3), (2, (2e3, 14e3), 48e3), (3, (500, 3e3), 44.1e3), (4, (100, 200), 8e3)],
)
def test_the_band_pass_is_scipys_butterworth(
    order: int, band: tuple[float, float], rate: float
) -> None:
    ours = butter_bandpass_sos(order, band, rate)
    ref = scipy.signal.butter(order, band, "bandpass", fs=rate, output="sos")
    _, h_ours = scipy.signal.sosfreqz(ours, 4096, fs=rate)
    _, h_ref = scipy.signal.sosfreqz(ref, 4096, fs=rate)
    assert np.max(np.abs(h_ours - h_ref)) < 1e-12
    # and the detector's kernel runs those sections as scipy's sosfilt does (same end state)
    x = np.random.default_rng(1).standard_normal(2000)
    zi = np.zeros((ours.shape[0], 2))
    state = np.array([0.0, -1.0, 0.0, 0.0])
    _onsets(x, ours, zi, 0, state, 0.5, 0.5, 1e9, 1e9, 10**9, 0)
    _, zf = scipy.signal.sosfilt(ours, x, zi=np.zeros((ours.shape[0], 2)))
    assert np.allclose(zi, zf, rtol=1e-10, atol=1e-13)


def _impacts_stream(n_impacts: int) -> tuple[np.ndarray, Microphone, float]:
    mic = Microphone(SensorSettings())
    times = 0.2 + 0.06 * np.arange(n_impacts)
    for t in times:
        mic.impact(float(t), 1.3)
        mic.coil_switch(float(t) + 1e-4)
        mic.spring_contact(float(t) + 0.02, 1.2)
    return times, mic, mic.rate


def test_onsets_are_the_same_in_chunks_of_any_length() -> None:
    times, mic, rate = _impacts_stream(12)
    n = int((times[-1] + 0.05) * rate)
    whole = OnsetDetector(rate).feed(mic.samples(0, n))
    chunked = OnsetDetector(rate)
    rng = np.random.default_rng(3)
    found, k = [], 0
    while k < n:
        step = int(rng.integers(1, 3000))
        found += chunked.feed(mic.samples(k, min(n, k + step))).tolist()
        k += step
    assert found == whole.tolist()
    latencies, misses, false = match_detections(times, whole / rate, 5e-3)
    assert misses == 0 and false == 0  # the clicks and the switch bursts stay under
    assert 0 < float(np.max(latencies)) < 2e-4


def test_feeding_to_the_first_onset_leaves_the_detector_as_feeding_only_up_to_it() -> None:
    times, mic, rate = _impacts_stream(6)
    n = int((times[-1] + 0.05) * rate)
    x = mic.samples(0, n)
    whole = OnsetDetector(rate).feed(x).tolist()
    # the board's way: a look from where the last ended, stopped at its first onset
    first, found, k = OnsetDetector(rate), [], 0
    while k < n:
        onset = first.feed_to_first(x[k:])
        if onset is None:
            assert first.next_n == n
            break
        found.append(onset)
        assert first.next_n == onset + 1
        # the same state as a detector fed exactly up to the onset's sample
        upto = OnsetDetector(rate)
        upto.feed(x[: onset + 1])
        assert np.array_equal(first._zi, upto._zi)
        assert np.array_equal(first._state, upto._state)
        k = first.next_n
    assert found == whole and len(found) == 6


def test_a_span_of_the_stream_comes_out_the_same_when_made_again() -> None:
    _, mic, _ = _impacts_stream(3)
    assert np.array_equal(mic.samples(10_000, 20_000), mic.samples(10_000, 20_000))
    # cut anywhere, the same to rounding (the rings' phasors restart from a closed form)
    whole, tail = mic.samples(10_000, 20_000)[5000:], mic.samples(15_000, 20_000)
    assert np.max(np.abs(whole - tail)) < 1e-13
    # and a ring is what its closed form says
    lone = Microphone(SensorSettings(noise_rms=0.0, hum=0.0))
    lone.impact(0.01, 1.0)
    tau = np.arange(480, 960) / 48_000 - 0.01
    ring = sum(a * np.exp(-tau / d) * np.sin(2 * np.pi * f * tau) for f, a, d in _RING_MODES)
    assert np.max(np.abs(lone.samples(480, 960) - 0.3 * ring)) < 1e-12
    # a coil switch's burst: its noise under its decay, cut with the ring's span (48 ms)
    lone = Microphone(SensorSettings(noise_rms=0.0, hum=0.0))
    assert not np.any(lone.samples(0, 960))  # (silence heard before the switch is added)
    lone.coil_switch(0.01)
    k = np.arange(480, 3360)
    tau = k / 48_000 - 0.01
    bursts = np.random.default_rng((SensorSettings().seed, 0)).standard_normal((2, 4096))[1]
    burst = np.where(tau <= 6 * 8e-3, 0.01 * np.exp(-tau / 3e-4) * bursts[k], 0.0)
    heard = lone.samples(480, 3360)
    assert np.max(np.abs(heard - burst)) < 1e-15
    assert np.count_nonzero(heard) == np.count_nonzero(burst) == 2305  # (e^-160 of it at the end)
    lone.forget_after(0.005)  # and gone once forgotten
    assert not np.any(lone.samples(480, 3360))


def test_beam_geometry_that_breaks_the_thesis_rules_is_refused_with_the_rule(
    tmp_path: Path,
) -> None:
    r = PARAMS.sphere_radius
    with pytest.raises(ValueError, match=r"L_s > 2·r_s"):
        beam_positions(PARAMS, SensorSettings(l_s_m=2 * r))
    s_c = max_spring_compression(PARAMS)
    assert 0 < s_c < PARAMS.length
    with pytest.raises(ValueError, match=r"L_b > 2·r_s − S_c"):
        beam_positions(PARAMS, SensorSettings(l_b_m=2 * r - s_c - 1e-5))
    # just inside that rule, the beam is over the spring, where the plant has no beams
    with pytest.raises(ValueError, match="inside the tube's free length"):
        beam_positions(PARAMS, SensorSettings(l_b_m=2 * r - s_c + 1e-5))
    x_ant, x_post = beam_positions(PARAMS, SensorSettings(l_b_m=r + 1e-4))
    assert x_post == pytest.approx(1e-4) and x_ant == pytest.approx(PARAMS.length - 3e-3)
    bad = tmp_path / "bad.toml"
    bad.write_text("[sensors]\nl_s_m = 0.004\n")
    with pytest.raises(ConfigError, match=r"bad.toml: l_s_m = 0.004: .*L_s > 2·r_s"):
        load_config(bad, {}, {})
    exact = tmp_path / "exact.toml"  # the exact path has no beams to check
    exact.write_text('[sensors]\nl_s_m = 0.004\nimpact_detector = "exact"\n')
    assert load_config(exact, {}, {}).sensors.impact_detector == "exact"


def _device_run(detector: str, seconds: float, **sensors: float) -> tuple[SimDevice, list]:
    device = SimDevice(
        PARAMS, DeviceSettings(sensors=SensorSettings(impact_detector=detector, **sensors))
    )  # type: ignore[arg-type]
    device.power_on(0)
    device.set_reflex("partial", 0.0285, 15.0)
    impacts, faults = [], []
    for k in range(1, round(seconds * 1000) + 1):
        if k % 10 == 0:
            device.heartbeat()
        device.advance_to(k * 1_000_000)
        i, f, _ = device.drain()
        impacts += i
        faults += f
    assert not [f for f in faults if f.code != "detectors_disagree"]
    return device, impacts


@pytest.mark.parametrize("detector", ["microphone", "laser", "both"])
def test_every_impact_is_detected_once_and_late_by_the_detectors_latency(detector: str) -> None:
    device, impacts = _device_run(detector, 8.0)
    true = np.array(device.true_impact_ns) / NS
    reported = np.array([i.t_ns for i in impacts]) / NS
    latencies, misses, false = match_detections(true[1:], reported, 5e-3)
    # the first impact from rest is slow: the laser's double interruption is wide (below)
    assert misses == 0 and false <= 1, (misses, false)
    assert {i.detector for i in impacts[1:]} <= {"microphone", "laser"}
    if detector == "microphone":
        assert float(np.percentile(latencies, 99)) < 2e-4
    if detector == "laser":  # the re-block: (L_s − 2 r_s)/(e·v) after the impact, ~0.4 ms
        assert 2e-4 < float(np.median(latencies)) < 1e-3
    speeds = [i.true_speed for i in impacts[-50:]]
    assert all(1.3 < v < 1.45 for v in speeds)


@pytest.mark.parametrize("jitter_s", [2e-6, 2e-5])
def test_laser_speeds_agree_with_the_true_speed_at_the_beam_within_the_jitters_bound(
    jitter_s: float,
) -> None:
    _, impacts = _device_run("microphone", 5.0, laser_jitter_s=jitter_s)
    x_ant, _ = beam_positions(PARAMS, SensorSettings())
    a = PARAMS.force / PARAMS.mass  # the anterior pull at 15 A, no friction
    errors, bounds = [], []
    for i in impacts[5:]:
        assert i.v_pre is not None and i.t_i_pre is not None
        assert i.v_pre == pytest.approx(2 * PARAMS.sphere_radius / i.t_i_pre, rel=1e-12)
        # the mean speed over the interruption against v at the beam's centre, which the
        # impact speed gives back through the constant pull: under an acceleration a the two
        # differ by at most (a·t_i)²/(8 v)
        v_beam = math.sqrt(i.true_speed**2 - 2 * a * (PARAMS.length - x_ant))
        errors.append(abs(i.v_pre - v_beam))
        kinematic = (a * i.t_i_pre) ** 2 / (8 * v_beam)
        bounds.append(v_beam * 2 * jitter_s / (i.t_i_pre - 2 * jitter_s) + kinematic)
    assert all(e <= b for e, b in zip(errors, bounds, strict=True))
    # the bound is not loose: the errors use a good part of it
    assert max(e / b for e, b in zip(errors, bounds, strict=True)) > 0.3


@pytest.mark.parametrize("jitter_s", [0.0, 2e-6, 3.7e-5])
def test_the_receivers_batched_jitter_is_the_generators_uniforms_one_by_one(
    jitter_s: float,
) -> None:
    """Over three batches' worth of edges, each time the same float as `rng.uniform(-j, j)`
    drawn one edge at a time, and within ±j of the true time plus the receiver's delay."""
    sensors = SensorSettings(laser_jitter_s=jitter_s)
    receivers = Receivers(sensors, np.random.default_rng(7))
    one_by_one, delay = np.random.default_rng(7), receiver_delay_s(sensors)
    true = np.cumsum(np.random.default_rng(8).uniform(1e-4, 1e-2, 3 * Receivers._BATCH + 5))
    for t in true.tolist():
        jitter = one_by_one.uniform(-jitter_s, jitter_s) if jitter_s else 0.0
        got = receivers.measured(t)
        assert got == t + delay + jitter
        assert t + delay - jitter_s <= got <= t + delay + jitter_s  # (rounding is monotonic)


def test_the_posterior_beam_times_the_spring_contact() -> None:
    """t_spring: the first posterior interruption after an impact is the way in; the sphere
    goes on at 2 r_s/t_i over the L_b − 2 r_s left. Against the plant's own contact time, once
    the hammer runs (> 1 m/s): off by the edges' jitter (2 µs, the clear edge's, and the t_i's
    scaled by (L_b − 2 r_s)/2 r_s) and the receiver's delay (0.3 µs); the estimate is first
    order in the pull's speeding-up, ~a·t_i·d/(2 v²) (< 1 µs there; 68 µs at 0.4 m/s)."""
    device, impacts = _device_run("microphone", 5.0)
    true = np.array(device.true_spring_s)
    timed = [i for i in impacts if i.t_spring is not None]
    assert len(timed) >= len(impacts) - 3 and true.size >= len(timed)
    running = [i for i in timed if i.v_post_prev is not None and i.v_post_prev > 1.0]
    assert len(running) > len(timed) // 2
    errors = [float(np.min(np.abs(true - i.t_spring))) for i in running]
    assert max(errors) < 5e-6, max(errors)
    for i in timed:  # the contact is between the previous impact and this one
        assert i.t_ns / NS - 0.2 < i.t_spring < i.t_ns / NS
    # a beam over the spring's reach (L_b < 2 r_s) sees no interruption end before contact
    _, over = _device_run("microphone", 2.0, l_b_m=2 * PARAMS.sphere_radius - 1e-4)
    assert all(i.t_spring is None for i in over)


def test_a_knock_on_the_table_is_heard_as_impacts() -> None:
    """The host's `Inject knock` (protocol.INJECTIONS) reaches the board's microphone."""
    from firmware_sim.board import Board, Injection
    from firmware_sim.protocol import INJECTIONS

    settings = DeviceSettings(sensors=SensorSettings(impact_detector="microphone"))
    logged: list[dict[str, object]] = []
    board = Board(PARAMS, settings, Injection(), logged.append)
    device = board.device
    device.power_on(0)
    assert "knock" in INJECTIONS
    for k in range(1, 201):
        if k == 100:
            board.inject("knock", 0.5, device.now_ns)
        device.heartbeat()
        device.advance_to(k * 1_000_000)
    impacts, _, _ = device.drain()
    assert len(impacts) == 5 and all(math.isnan(i.true_speed) for i in impacts)
    times = np.array([i.t_ns for i in impacts]) / NS
    assert np.allclose(np.diff(times), 0.02, atol=2e-4) and 0.099 <= times[0] < 0.0992
    assert logged == [{"event": "inject", "kind": "knock", "value": 0.5, "t": 0.099}]


# --- hammer cor ----------------------------------------------------------------------------


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = dispatch(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("e", [0.6, 0.75, 0.9])
@pytest.mark.parametrize("noise", [0.3, 1.0, 2.0])
def test_cor_finds_e_of_a_simulated_drop_within_1_percent(
    e: float, noise: float, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    wav = tmp_path / "drop.wav"
    argv = ["cor", "--simulate", "--e", str(e), "--height", "0.1", "--noise", str(noise)]
    code, out, _ = _cli([*argv, "--out", str(wav), "--seed", "4", "--json"], capsys)
    assert code == 0
    truth = json.loads(out)
    code, out, err = _cli(["cor", str(wav), "--height", "0.1", "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert set(doc) >= {"e", "e_ci95", "bounce_times_s", "used", "rejected", "height_m"}
    assert doc["e"] == pytest.approx(e, rel=0.01)
    lo, hi = doc["e_ci95"]
    assert lo <= e <= hi and hi - lo < 0.02
    assert doc["e_height"] == pytest.approx(e, rel=0.01)
    assert len(doc["used"]) >= 4
    # the bounces it used are true bounces, to the detector's latency
    true = np.array(truth["bounce_times_s"])
    assert all(np.min(np.abs(true - t)) < 3e-4 for t in doc["used"])


def test_cor_draws_the_bounces_it_used(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    wav, png = tmp_path / "drop.wav", tmp_path / "drop.png"
    argv = ["cor", "--simulate", "--e", "0.85", "--height", "0.05", "--out", str(wav)]
    assert _cli(argv, capsys)[0] == 0
    code, out, err = _cli(["cor", str(wav), "--plot", str(png)], capsys)
    assert code == 0, err
    assert re.search(r"^e\s+0\.85\d\d  \(95 %: 0\.8\d+ – 0\.8\d+\)$", out, re.M), out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_cor_reads_24_bit_float_and_a_chosen_channel(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from scipy.io import wavfile

    from firmware_sim.microphone import drop_recording

    audio, _, _ = drop_recording(0.8, 0.1, SensorSettings(), g=9.80665)
    audio = audio / np.max(np.abs(audio))
    stereo = np.stack([np.zeros_like(audio), audio], axis=1).astype(np.float32)
    wavfile.write(tmp_path / "f.wav", 48_000, stereo)
    code, out, err = _cli(["cor", str(tmp_path / "f.wav"), "--channel", "1", "--json"], capsys)
    assert code == 0, err and json.loads(out)["e"] == pytest.approx(0.8, rel=0.01)
    code, _, err = _cli(["cor", str(tmp_path / "f.wav"), "--channel", "2"], capsys)
    assert code == 2 and "--channel 2" in err and "2 channel(s)" in err
    pcm24 = np.round(audio * (2**23 - 1)).astype("<i4")
    raw = b"".join(int(x).to_bytes(3, "little", signed=True) for x in pcm24)
    with wave.open(str(tmp_path / "p24.wav"), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(3)
        w.setframerate(48_000)
        w.writeframes(raw)
    code, out, err = _cli(["cor", str(tmp_path / "p24.wav"), "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["e"] == pytest.approx(0.8, rel=0.01)


def test_cor_says_what_is_wrong_with_a_file_that_is_not_a_drop(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = tmp_path / "notes.wav"
    text.write_text("not audio at all\n")
    code, _, err = _cli(["cor", str(text)], capsys)
    assert code == 2 and "not a WAV recording" in err and "Traceback" not in err
    empty = tmp_path / "empty.wav"
    with wave.open(str(empty), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(48_000)
    code, _, err = _cli(["cor", str(empty)], capsys)
    assert code == 2 and "no samples" in err
    quiet = tmp_path / "quiet.wav"
    noise = np.random.default_rng(0).normal(0, 0.01, 48_000)
    with wave.open(str(quiet), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(48_000)
        w.writeframes((noise * 32767).astype("<i2").tobytes())
    code, _, err = _cli(["cor", str(quiet)], capsys)
    assert code == 2 and "bounce" in err
    code, _, err = _cli(["cor", str(tmp_path / "absent.wav")], capsys)
    assert code == 2 and "no such file" in err
    code, _, err = _cli(["cor", "--simulate", "--height", "0.1"], capsys)
    assert code == 2 and "--out" in err


def test_the_fit_rejects_a_spurious_onset_and_a_missed_bounce() -> None:
    times = list(np.concatenate(([0.0], np.cumsum(0.1 * 0.8 ** np.arange(10)))))
    times.insert(4, times[3] + 0.004)  # a knock inside a flight
    fit = fit_bounces(np.array(times))
    assert fit.e == pytest.approx(0.8, rel=1e-9)
    assert fit.rejected == (pytest.approx(times[4]),)
    with pytest.raises(NoBounces, match="at least 4"):
        fit_bounces(np.array([0.0, 0.1, 0.18]))


# --- the auto tuner on what the detectors report (virtual time, the daemon's loop) ----------


def _auto_run(detector: str, seed: int, impacts: int = 300, knock_at: int | None = None) -> dict:
    import asyncio

    from controller.config import DaemonConfig
    from controller.daemon import compose_loop
    from hal.clock import VirtualClock

    cfg = DaemonConfig(
        loop={"clock": "virtual", "seed": seed, "strategy": "auto"},
        telemetry={"enabled": False},
        sensors={"impact_detector": detector},
    )

    async def go() -> dict:
        clock = VirtualClock()
        loop = compose_loop(cfg, clock, None)
        if knock_at is not None:  # a knock on the table: 5 onsets in 100 ms
            inner = loop.strategy.on_impact

            async def on_impact(hal: object, event: object) -> None:
                if event.seq == knock_at:  # type: ignore[attr-defined]
                    loop.hal.hal.device.knock(0.5)  # type: ignore[attr-defined]
                await inner(hal, event)  # type: ignore[arg-type]

            loop.strategy.on_impact = on_impact  # type: ignore[method-assign]
        doc = (await loop.run(impacts=impacts)).as_json()
        doc["true_impacts"] = len(loop.hal.hal.device.true_speeds)  # type: ignore[attr-defined]
        return doc

    return asyncio.run(go())


def test_the_auto_tuner_on_the_microphone_reaches_99_percent_of_the_exact_run() -> None:
    ratios = []
    for seed in range(5):
        exact = _auto_run("exact", seed)
        heard = _auto_run("microphone", seed)
        for doc in (exact, heard):
            assert doc["exit_reason"] == "impacts" and doc["faults"] == [], doc["faults"]
        ratios.append(heard["v_avg_last100"] / exact["v_avg_last100"])
    assert min(ratios) >= 0.99, ratios


def test_the_auto_tuner_recovers_from_a_knock_without_a_safety_stop() -> None:
    calm = _auto_run("microphone", 0, impacts=300)
    knocked = _auto_run("microphone", 0, impacts=300, knock_at=150)
    assert knocked["exit_reason"] == "impacts"
    # the knock was heard: some of the 300 records are its onsets, not impacts (of its five
    # bursts, those that fall in an impact's refractory time or its ring are not heard apart)
    assert 1 <= calm["true_impacts"] - knocked["true_impacts"] <= 5
    assert [f for f in knocked["faults"] if f["code"] != "detectors_disagree"] == []
    assert knocked["v_avg_last100"] >= 0.99 * calm["v_avg_last100"]
