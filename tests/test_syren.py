"""The SyRen 25 power stages (issue: the power supplies themselves), first part: the host's
packets (hal/syren.py) against the simulated stages' own decoder (firmware_sim/syren.py,
written from the datasheet without the host's code), the serial timeout, the 7-bit drive's
quantisation, the host's current loop on the simulated coils, and over ptys the sensor-only
board with the stages on one simulated bench, a host killed with SIGKILL."""

from __future__ import annotations

import asyncio
import math
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.hil import Board
from estimator.bench_coils import Bench
from estimator.params import HammerParams
from firmware_sim.coils import CoilParams, rl_step
from firmware_sim.syren import SyrenLine
from hal import syren as s
from hal.link import LinkSettings
from hal.serial import SerialHal
from hal.types import CurrentSamples

COIL = CoilParams.from_bench(Bench())
MS = 1_000_000
_PIPES: dict[str, Any] = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}


def _line() -> SyrenLine:
    line = SyrenLine(COIL)
    line.power_up(0)
    return line


def test_the_datasheets_example_packet() -> None:
    """Address 130, drive forward at 64: checksum 66 (the manual's Figure 7.1)."""
    assert s.packet(130, s.FORWARD, 64) == bytes((130, 0, 64, 66))
    assert s.checksum(135, 127, 127) == (135 + 127 + 127) & 0x7F


@pytest.mark.parametrize(
    ("args", "field"),
    [((127, 0, 0), "address"), ((128, 99, 0), "command"), ((128, 0, 128), "data")],
)
def test_a_packet_out_of_range_names_its_field(args: tuple[int, int, int], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        s.packet(*args)


def test_nothing_is_accepted_before_the_bauding_character() -> None:
    line = _line()
    assert line.feed(s.packet(128, s.DRIVE, 127), MS) == []
    assert line.duty(128) == 0.0 and line.ignored_bytes == 4
    out = line.feed(bytes((s.AUTOBAUD,)) + s.packet(128, s.DRIVE, 127), 2 * MS)
    assert [r["event"] for r in out] == ["drive"] and line.duty(128) == 1.0


def test_a_bad_checksum_another_address_and_a_broken_packet_are_ignored() -> None:
    line = _line()
    line.feed(bytes((s.AUTOBAUD,)), 0)
    bad = bytearray(s.packet(128, s.DRIVE, 100))
    bad[3] ^= 1
    assert line.feed(bytes(bad), MS) == [] and line.bad_checksums == 1
    assert line.feed(s.packet(130, s.DRIVE, 100), MS) == []  # not one of ours
    # an address byte mid-packet starts a new packet: the broken one is dropped
    out = line.feed(bytes((128, s.DRIVE)) + s.packet(129, s.DRIVE, 0), 2 * MS)
    assert [(r["address"], r["duty"]) for r in out] == [(129, -1.0)]
    assert line.duty(128) == 0.0


def test_the_7_bit_drive_steps_by_a_63rd_of_the_supply() -> None:
    for duty in np.linspace(-1.0, 1.0, 401):
        applied = s.applied_duty(s.drive_data(float(duty)))
        assert abs(applied - duty) <= 0.5 / 63 + 1e-12
    assert s.drive_data(0.0) == 64 and s.drive_data(1.0) == 127 and s.drive_data(-1.0) == 1
    line = _line()
    line.feed(bytes((s.AUTOBAUD,)), 0)
    for data in (0, 1, 64, 65, 127):  # the stage's reading of each byte is the host's
        line.feed(s.packet(128, s.DRIVE, data), MS)
        assert line.duty(128) == pytest.approx(s.applied_duty(data))
    assert line.supply_V * (s.applied_duty(65) - s.applied_duty(64)) == pytest.approx(25 / 63)


def test_the_serial_timeout_cuts_the_output_once_and_a_power_up_forgets_it() -> None:
    line = _line()
    line.feed(s.start_sequence(128, 0.1) + s.packet(128, s.DRIVE, 127), 0)
    assert line.advance(99 * MS) == []
    (cut,) = line.advance(150 * MS)
    assert cut["event"] == "serial_timeout" and cut["since_last_packet_s"] == pytest.approx(0.1)
    assert line.duty(128) == 0.0 and line.advance(500 * MS) == []
    # a packet within the timeout keeps it going
    line.feed(s.packet(128, s.DRIVE, 127), 600 * MS)
    line.feed(s.packet(128, s.DRIVE, 127), 690 * MS)
    assert line.advance(780 * MS) == [] and line.duty(128) == 1.0
    line.power_up(800 * MS)
    line.feed(bytes((s.AUTOBAUD,)) + s.packet(128, s.DRIVE, 127), 801 * MS)
    assert line.advance(2_000 * MS) == []  # no timeout until one is sent again


def test_the_timeout_rounds_up_to_100_ms_and_says_what_it_cannot_count() -> None:
    assert s.start_sequence(128, 0.25)[1:5] == s.packet(128, s.SERIAL_TIMEOUT, 3)
    assert s.start_sequence(128, 0.1)[1:5] == s.packet(128, s.SERIAL_TIMEOUT, 1)
    with pytest.raises(ValueError, match="timeout_s"):
        s.start_sequence(128, 0.05)


def test_the_coils_follow_the_applied_volts_exactly() -> None:
    """Full forward on the anterior stage from rest: the coupled RL pair's closed form."""
    line = _line()
    line.feed(bytes((s.AUTOBAUD,)) + s.packet(128, s.DRIVE, 127), 0)
    line.advance(20 * MS)
    expect = rl_step(COIL, np.zeros(2), np.array([25.0, 0.0]), 0.02)
    assert np.allclose(line.currents_A, expect, rtol=1e-12, atol=1e-12)
    # …which is the two modes' sum: a common and a differential time constant
    r, ll, m = COIL.resistance_ohm, COIL.inductance_H, COIL.mutual_H
    steady = 25.0 / r
    common = 0.5 * steady * (1 - math.exp(-r * 0.02 / (ll + m)))
    diff = 0.5 * steady * (1 - math.exp(-r * 0.02 / (ll - m)))
    assert line.currents_A[0] == pytest.approx(common + diff, rel=1e-12)
    assert line.currents_A[1] == pytest.approx(common - diff, rel=1e-12)


def test_the_hosts_current_loop_holds_15_A_through_the_7_bit_drive() -> None:
    """At 1 kHz, the measured current one period old: 15 A within 10 ms of the step, then
    held to its mean within 0.5 A, the ripple of the dither between drive steps ~ΔV·T/L."""
    line = _line()
    line.feed(bytes((s.AUTOBAUD,)), 0)
    loop = s.CurrentLoop(COIL.resistance_ohm, COIL.inductance_H, 25.0, 1e-3)
    currents = []
    for k in range(1, 200):
        measured = float(line.currents_A[0])
        data = s.drive_data(loop.duty(15.0, measured))
        line.feed(s.packet(128, s.DRIVE, data), k * MS)
        line.advance((k + 1) * MS)
        currents.append(float(line.currents_A[0]))
    i = np.array(currents)
    assert np.all(i[10:] > 13.5) and np.max(i) < 16.5
    held = i[50:]
    assert abs(np.mean(held) - 15.0) < 0.5
    ripple = np.max(held) - np.min(held)
    assert ripple < 2 * (25 / 63) * 1e-3 / COIL.inductance_H + 0.2


def test_the_loops_steady_duty_holds_a_coil_whose_resistance_is_off_the_model() -> None:
    """A coil 10 % more resistive than the loop's model: once the PI has settled on it (the
    exact RL step, no quantisation), the steady duty the trims' follower holds — I·R and the
    integrator's share — keeps it at the setpoint, where I·R alone would leave it at
    15/1.1 = 13.6 A."""
    r_model, ind = COIL.resistance_ohm, COIL.inductance_H
    r_coil = 1.1 * r_model
    loop = s.CurrentLoop(r_model, ind, 25.0, 1e-3, bandwidth_Hz=20.0)
    i = 0.0
    for _ in range(3000):  # 3 s: the integrator's time constant is ~0.1 s
        v = loop.duty(15.0, i) * 25.0
        i = v / r_coil + (i - v / r_coil) * math.exp(-r_coil * 1e-3 / ind)
    assert abs(i - 15.0) < 0.01
    assert abs(loop.steady_duty(15.0) * 25.0 / r_coil - 15.0) < 0.05  # its current, held


def test_the_current_loop_refuses_a_nonsense_constant() -> None:
    with pytest.raises(ValueError, match="supply_V"):
        s.CurrentLoop(0.16, 1.7e-3, 0.0, 1e-3)


# --- over ptys: the sensor-only board and the stages on one simulated bench ------------------

_HOST = """
import sys, time
from hal.syren import SyrenPort
stages = SyrenPort(sys.argv[1], timeout_s=0.1)
stages.connect()
print("driving", flush=True)
while True:  # the posterior stage's drive every millisecond, until killed
    stages.drive(129, 0.12)
    time.sleep(0.001)
"""


@pytest.mark.realtime
@pytest.mark.parametrize("syren_link", ["pty", "tcp"])
def test_a_host_killed_with_sigkill_leaves_the_stages_cutting_the_coils_within_their_timeout(
    tmp_path: Path, syren_link: str
) -> None:
    """`firmware_sim --serial-pty --power syren [--syren-link tcp]`: the board claims no coil
    outputs and reads the current the stages drive; a host driving the posterior stage (on
    the pty, or on `socket://` as pyserial opens it) is killed with SIGKILL; the stage's own
    timeout (100 ms, set at connect) cuts it, the coil current decays with the coils' L/R,
    and no host is needed for any of it."""
    board = Board.start("serial", workdir=tmp_path, power="syren", syren_link=syren_link)
    assert board.syren_port.startswith("socket://127.0.0.1:") == (syren_link == "tcp")
    host = None
    try:

        async def watch() -> tuple[np.ndarray, np.ndarray, frozenset[str], int]:
            nonlocal host
            hal = SerialHal(board.port, link=LinkSettings(link_timeout_s=2.0))
            info = await hal.open()
            host = subprocess.Popen([sys.executable, "-c", _HOST, board.syren_port], **_PIPES)
            assert host.stdout is not None and host.stdout.readline().strip() == "driving"
            events: list[object] = []
            killed_ns = 0
            for k in range(900):
                await asyncio.sleep(0.001)
                if k % 5 == 0:
                    await hal.heartbeat()
                events += hal.drain()
                if k == 400:
                    host.send_signal(signal.SIGKILL)
                    killed_ns = hal.now()
            await hal.close()
            batches = [e for e in events if isinstance(e, CurrentSamples)]
            times = np.concatenate([b.times_ns for b in batches])
            i_post = np.concatenate([b.i_post_A for b in batches])
            return times, i_post, info.capabilities, killed_ns

        times, i_post, caps, killed_ns = asyncio.run(watch())
        assert "current_samples" in caps and not caps & {"coil_command", "reflex_partial"}
        steady = s.applied_duty(s.drive_data(0.12)) * 25.0 / COIL.resistance_ohm  # V/R
        before = i_post[(times > killed_ns - 100 * MS) & (times < killed_ns)]
        assert before.size > 50 and np.all(np.abs(before - steady) < 0.05 * steady)
        # the cut: within the stage's timeout of its last packet (the kill), then L/R
        cut = board.wait_for(lambda d: d.get("event") == "serial_timeout", 10.0, "the cut")
        assert cut["address"] == 129 and 0.1 <= cut["since_last_packet_s"] < 0.105
        cut_ns = round(cut["t"] * 1e9)
        assert killed_ns - 20 * MS < cut_ns - 100 * MS < killed_ns + 5 * MS
        late = i_post[times > cut_ns + 60 * MS]  # six of the coils' 10 ms time constants
        assert late.size > 100 and np.all(np.abs(late) < 0.01 * steady)
    finally:
        if host is not None and host.poll() is None:
            host.kill()
        board.stop()


def test_a_sensor_only_board_refuses_coil_commands_by_name() -> None:
    from firmware_sim import protocol as p
    from firmware_sim.board import Board as FirmwareBoard
    from firmware_sim.board import Injection
    from firmware_sim.device import DeviceSettings

    board = FirmwareBoard(
        HammerParams(), DeviceSettings(), Injection(), lambda doc: None, sensor_only=True
    )
    board.handle(p.Hello(1, 3), 0)
    (nack,) = board.handle(p.SetReflex(2, 1, 28_000_000, 15_000), 0)
    assert isinstance(nack, p.Nack) and "sensor-only" in nack.detail
    (nack,) = board.handle(p.SetCurrents(3, 0, 15_000, 0), 0)
    assert isinstance(nack, p.Nack)
    (ack,) = board.handle(p.SetReflex(4, 0, 0, 0), 0)  # off is never refused
    assert isinstance(ack, p.Ack)


def test_the_port_sends_the_start_sequence_once_per_line_and_stops_every_stage_on_close() -> None:
    """SyrenPort over pyserial's loop:// (what is written comes back to be read): the bauding
    character once, then each stage's timeout, ramping off and stop; a drive; stop at close."""
    port = s.SyrenPort("loop://", timeout_s=0.3)
    port.connect()
    port.drive(128, 1.0)
    wire = port._serial.read(4096)
    assert wire.count(bytes((s.AUTOBAUD,))) == 1 and wire[0] == s.AUTOBAUD
    line = _line()
    records = line.feed(wire, MS)
    assert [(r["event"], r["address"]) for r in records] == [
        ("timeout_set", 128),
        ("timeout_set", 129),
        ("drive", 128),
    ]
    assert records[0]["timeout_s"] == pytest.approx(0.3) and line.duty(128) == 1.0
    serial_port = port._serial
    port.stop()
    line.feed(serial_port.read(4096), 2 * MS)
    assert line.duty(128) == 0.0 and line.duty(129) == 0.0
    port.close()
    assert port._serial is None
    with pytest.raises(ValueError, match="address"):
        s.SyrenPort("loop://", addresses=(128, 140))


def test_the_stages_tcp_line_takes_one_host_at_a_time() -> None:
    """`TcpLine` (`--syren-link tcp`): bytes from the host that connected; a second host
    takes the line over (the first one's bytes no longer reach the stages); a host that
    leaves leaves the line silent."""
    import contextlib
    import socket

    from firmware_sim.serial_board import TcpLine

    line = TcpLine()
    host, port = line.name.removeprefix("socket://").split(":")

    def read_all(n: int) -> bytes:
        got = b""
        for _ in range(50):  # (bounded: 50 reads of at most 20 ms)
            got += line.read(0.02)
            if len(got) >= n:
                break
        return got

    try:
        first = socket.create_connection((host, int(port)))
        first.sendall(b"\xaa\x80")
        assert read_all(2) == b"\xaa\x80"
        second = socket.create_connection((host, int(port)))
        assert read_all(0) == b""  # (its connection accepted)
        with contextlib.suppress(OSError):  # (the stages closed its connection)
            first.sendall(b"lost")
        second.sendall(b"\x81\x06")
        assert read_all(2) == b"\x81\x06"
        second.close()
        assert read_all(1) == b""
    finally:
        line.remove()


@pytest.mark.parametrize(
    "argv",
    [
        ["--serial-pty", "--syren-link", "tcp"],  # no stages to put on it
        ["--serial-pty", "--power", "syren", "--syren-link", "tcp", "--syren-symlink", "/tmp/x"],
    ],
)
def test_a_tcp_line_without_stages_or_with_a_symlink_is_refused_naming_it(argv: list[str]) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "firmware_sim", *argv], **_PIPES, timeout=60, check=False
    )
    assert proc.returncode == 2 and "--syren-link tcp" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
