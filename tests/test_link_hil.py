"""HIL over real links: `hammer run --hal serial` on a pty and `hammer run --hal can` on a bus
between processes (python-can interface hammer_tcp, loopback), each against a separate
firmware_sim process. The same tests on both links.

The board keeps running across host sessions; a killed daemon leaves it to its watchdog; a
killed board is a lost link; injected faults are reported and never leave a coil on."""

from __future__ import annotations

import asyncio
import functools
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from controller.config import load_config
from controller.daemon import run_daemon
from controller.hil import Board, Daemon
from estimator.params import HammerParams
from firmware_sim.device import DeviceSettings
from firmware_sim.protocol import Message
from firmware_sim.serial_board import SerialBoard, board_thread
from hal.link import LinkSettings
from hal.serial import SerialHal
from hal.types import FaultEvent, ReflexPolicy

LINKS = ["serial", "can"]


@pytest.fixture(scope="module", params=LINKS)
def board(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Board]:
    """One board per link for the module's host sessions, as a powered bench keeps its board
    (the HIL kit's Board, which the `hammer_board` fixture makes per test)."""
    b = Board.start(request.param, workdir=tmp_path_factory.mktemp("board"))
    try:
        yield b
    finally:
        b.stop()


@functools.cache
def _in_process_auto_300() -> dict[str, Any]:
    """`hammer run --hal sim --clock virtual --strategy auto --impacts 300 --seed 0`, in this
    process (the same code as the command; the plant is compiled once per test worker)."""
    cfg = load_config(
        None, {"hal": "sim", "clock": "virtual", "strategy": "auto", "seed": 0, "telemetry": False}
    )
    return asyncio.run(run_daemon(cfg, duration_s=None, impacts=300))


def test_auto_over_the_link_reaches_the_in_process_run_over_300_impacts(
    board: Board, hammer_daemon: Any
) -> None:
    mark = len(board.docs())
    host = hammer_daemon(board=board, strategy="auto", telemetry=False, impacts=300)
    sim = _in_process_auto_300()  # meanwhile
    rc, remote = host.finish(timeout=300)
    assert rc == 0, remote
    assert remote["exit_reason"] == sim["exit_reason"] == "impacts"
    assert remote["impacts"] >= 300 and remote["coils_off_at_exit"]
    ratio = remote["v_avg_last100"] / sim["v_avg_last100"]
    assert ratio >= 0.97, (remote["v_avg_last100"], sim["v_avg_last100"])
    link = remote["link"]
    assert link["bad_frames"] == link["frames_lost"] == 0 and link["frames"] > 3000
    # each impact's t_s timed from its edge to the board's ack (the last may be in flight)
    armed = remote["impact_to_armed"]
    assert remote["impacts"] - 2 <= armed["n"] <= remote["impacts"], armed
    assert set(armed["parts_p50_ms"]) == {"report", "host", "to_device"}
    board.wait_for(lambda d: d.get("event") == "mode" and d["mode"] == "off", 5.0, after=mark)


def test_the_t_s_armed_after_an_impact_is_timed_and_a_late_one_counted_stale() -> None:
    """The link times each impact edge to the device's ack of the t_s computed from it (both
    device times), and counts the cycles it came too late for: those whose switch was due by
    then on the old t_s or the new one, the device's own rule for re-planning (device.py)."""
    from firmware_sim import protocol as p
    from hal.link import LinkHal

    class Wire:  # the transport as far as sending goes
        name, seq_mask, counts_frames = "serial port test", 0xFFFF, False

        def __init__(self) -> None:
            self.sent: list[p.Message] = []

        def send(self, msg: p.Message) -> None:
            self.sent.append(msg)

        def counters(self) -> dict[str, int]:
            return {}

    t_s_old_ns = 28_000_000
    cases = [  # impact seq, ack after the edge (ms), the new t_s (s), stale?
        (1, 3.0, 0.029, False),
        (2, 29.0, 0.030, True),  # switched on the old t_s (28 ms) before the new one came
        (3, 28.5, 0.027, True),  # the new t_s had passed when it came: a late switch
        (4, 27.9, 0.029, False),  # just in time for both
    ]

    async def scenario() -> LinkHal:
        wire = Wire()
        hal = LinkHal(wire)  # type: ignore[arg-type]
        hal._up = True
        for seq, ack_ms, t_s_new, _ in cases:
            edge_ns = seq * 1_000_000_000
            hal._on_message(p.Impact(100 + seq, edge_ns, seq, -1, t_s_old_ns), edge_ns)
            await hal.command(ReflexPolicy("partial", t_s_new, after_impact=seq))
            ack = p.Ack(200 + seq, wire.sent[-1].seq, edge_ns + round(ack_ms * 1e6), 0)
            hal._on_message(ack, edge_ns + 10_000_000)
        await hal.command(ReflexPolicy("partial", 0.03))  # from no impact: not timed
        hal._on_message(p.Ack(300, wire.sent[-1].seq, 9_000_000_000, 0), 9_000_000_000)
        await hal.command(ReflexPolicy("partial", 0.03, after_impact=99))  # unknown: neither
        hal._on_message(p.Ack(301, wire.sent[-1].seq, 9_500_000_000, 0), 9_500_000_000)
        return hal

    hal = asyncio.run(scenario())
    totals_ms = [t.total_ns / 1e6 for t in hal.impact_to_armed()]
    assert totals_ms == [ack_ms for _, ack_ms, _, _ in cases]
    stale = sum(is_stale for *_, is_stale in cases)
    assert hal.counters()["stale_t_s_cycles"] == stale == 2


def test_a_killed_daemon_leaves_the_board_to_its_watchdog_and_ready(
    board: Board, hammer_daemon: Any
) -> None:
    mark = len(board.docs())
    daemon = hammer_daemon(board=board, strategy="partial", telemetry=False, duration=60)
    board.wait_for(lambda d: d.get("mode") == "partial", 60.0, after=mark)
    time.sleep(0.5)
    killed = len(board.docs())
    daemon.kill()  # SIGKILL: no goodbye, no coils-off command
    trip = board.wait_for(lambda d: d.get("event") == "watchdog_trip", 5.0, after=killed)
    assert trip["since_heartbeat_s"] <= 0.055
    board.wait_for(lambda d: d.get("mode") == "off", 1.0, after=killed)
    # a new host session finds the board ready
    rc, doc = hammer_daemon(board=board, strategy="partial", telemetry=False, impacts=10).finish(
        timeout=120
    )
    assert rc == 0 and doc["exit_reason"] == "impacts" and doc["impacts"] >= 10


def _config(tmp_path: Path, on_link_loss: str) -> str:
    path = tmp_path / f"{on_link_loss}.toml"
    path.write_text(f'[hal]\nlink_timeout_s = 0.1\non_link_loss = "{on_link_loss}"\n')
    return str(path)


@pytest.mark.parametrize("link", LINKS)
def test_a_killed_board_is_a_lost_link_the_daemon_stops_or_waits(
    link: str, tmp_path: Path, hammer_board: Any, hammer_daemon: Any
) -> None:
    boards = {m: hammer_board(link, ready=False) for m in ("stop", "wait")}  # side by side
    daemons: dict[str, Daemon] = {}
    for mode, b in boards.items():
        b.ready()
        daemons[mode] = hammer_daemon(
            board=b,
            strategy="partial",
            duration=60,
            telemetry=False,
            config=_config(tmp_path, mode),
        )
    kill_s = {}
    for mode, b in boards.items():
        b.wait_for(lambda d: d.get("mode") == "partial", 60.0)
        time.sleep(0.3)
        kill_ns = time.monotonic_ns()
        b.kill()
        kill_s[mode] = b.device_s(kill_ns)
    rc, doc = daemons["stop"].finish(timeout=30)
    assert rc == 1 and doc["exit_reason"] == "fault: link_lost"
    lost = next(f for f in doc["faults"] if f["code"] == "link_lost")
    assert 0 <= lost["t"] - kill_s["stop"] <= 2 * 0.1  # within 2× link_timeout_s
    assert doc["coils_off_at_exit"]  # the board is beyond its own watchdog by then
    waiting = daemons["wait"]
    time.sleep(1.0)
    assert waiting.running  # still there, for the board to come back
    waiting.signal(signal.SIGTERM)
    rc, doc = waiting.finish(timeout=30)
    assert rc == 0 and doc["exit_reason"] == "signal SIGTERM"
    lost = next(f for f in doc["faults"] if f["code"] == "link_lost")
    assert 0 <= lost["t"] - kill_s["wait"] <= 2 * 0.1
    assert doc["link"]["reconnects"] == 0


def test_injected_faults_are_reported_and_no_coil_is_left_on(
    board: Board, tmp_path: Path, hammer_daemon: Any
) -> None:
    mark = len(board.docs())
    daemon = hammer_daemon(
        board=board,
        strategy="auto",
        telemetry=False,
        duration=120,
        config=_config(tmp_path, "wait"),
    )
    board.wait_for(lambda d: d.get("mode") == "partial", 60.0, after=mark)
    phases = [  # (injections, seconds): each phase ends with the daemon still running
        ({"corrupt_rate": 2e-3, "drop_rate": 1e-3, "delay_ms": 3.0}, 3.0),
        ({"corrupt_rate": 0.0, "drop_rate": 0.0, "delay_ms": 0.0}, 1.0),
        ({"stuck_laser": 1.0, "miss_rate": 0.2}, 3.0),
        ({"stuck_laser": 0.0, "miss_rate": 0.0}, 1.0),
    ]
    for injections, seconds in phases:
        for name, value in injections.items():
            board.inject(name, value)
        time.sleep(seconds)
        assert daemon.running, daemon.tail()
    back = len(board.docs())
    board.inject("disconnect_s", 0.5)  # the port goes away (CAN: bus-off) and comes back
    if board.link == "serial":
        board.wait_for(lambda d: d.get("event") == "port", 5.0, after=back)
    board.wait_for(lambda d: d.get("event") == "host_hello", 10.0, after=back)
    board.wait_for(lambda d: d.get("mode") == "partial", 10.0, after=back)  # driving again
    time.sleep(1.0)
    board.inject("power_trip", 1.0)
    rc, doc = daemon.finish(timeout=30)
    codes = [f["code"] for f in doc["faults"]]
    for code in ("laser_stuck", "link_lost", "link_restored", "power_stage_trip"):
        assert code in codes, codes
    assert rc == 1 and doc["exit_reason"] == "fault: power_stage_trip"
    link = doc["link"]
    assert link["bad_frames"] + link.get("error_frames", 0) > 0 and link["reconnects"] == 1
    assert doc["coils_off_at_exit"]
    tail = [d for d in board.docs()[mark:] if d.get("event") == "mode"]
    assert tail[-1]["mode"] == "off"


def test_a_silent_link_is_lost_after_link_timeout_and_comes_back() -> None:
    """The port stays open but nothing arrives (every byte dropped): link_lost after
    link_timeout_s, not before; when bytes flow again the driver reconnects."""

    rx_ns: list[int] = []  # when the driver read each frame: its timeout runs from the last
    lost: list[tuple[int, int]] = []  # (when link_lost was seen, the last frame read before), ns

    async def go(board: SerialBoard) -> list[tuple[float, FaultEvent]]:
        hal = SerialHal(board.link.name, link=LinkSettings(link_timeout_s=0.1))
        deliver = hal._on_message

        def read(msg: Message, t_rx: int) -> None:
            rx_ns.append(t_rx)
            deliver(msg, t_rx)

        hal._on_message = read  # type: ignore[method-assign]
        await hal.open()
        await hal.command(ReflexPolicy("partial", 0.03))
        seen: list[tuple[float, FaultEvent]] = []
        silent_at = 0.0
        for k in range(1500):  # 1.5 s at 1 kHz
            await asyncio.sleep(0.001)
            if k % 10 == 0:
                await hal.heartbeat()
            if k == 300:
                board.board.inject("drop_rate", 1.0, board.device_ns())
                silent_at = time.monotonic()
            if k == 700:
                board.board.inject("drop_rate", 0.0, board.device_ns())
            for e in hal.drain():
                if isinstance(e, FaultEvent):
                    seen.append((time.monotonic() - silent_at, e))
                    if e.code == "link_lost":
                        lost.append((time.monotonic_ns(), rx_ns[-1]))
        await hal.close()
        assert hal.counters()["reconnects"] == 1
        return seen

    patient = DeviceSettings(watchdog_ns=500_000_000)  # a thread of this busy process: the
    with board_thread(HammerParams(), patient) as board:  # watchdog is not what is tested here
        seen = asyncio.run(go(board))
    codes = [e.code for _, e in seen]
    assert codes[:2] == ["link_lost", "link_restored"], codes
    assert 0 < seen[0][0] <= 2 * 0.1, seen[0][0]  # lost after the bytes stopped, and in time
    # …and not before the timeout: it runs from the last frame read, which a busy machine may
    # have read more than one ack period (10 ms) before the drop began
    lost_ns, last_rx_ns = lost[0]
    assert 0.1 < (lost_ns - last_rx_ns) / 1e9 <= 2 * 0.1, (lost_ns - last_rx_ns) / 1e9
