"""CiA 402 drives over CANopen (issue: the power supplies themselves), the second kind of power
stage: the simulated drive (firmware_sim/cia402.py) against canopen's own SDO client reading
our EDS and against CiA 402's state table, its current loop against the board's coil driver,
its dead-man (the host's heartbeat, consumed), the host's driver (hal/cia402.py) refusing
drives it cannot drive by name, and the daemon on the simulated bench over a pty and
`hammer_tcp`, killed with SIGKILL."""

from __future__ import annotations

import signal
import struct
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import canopen
import numpy as np
import pytest

from controller.hil import Board, Daemon
from estimator.bench_coils import Bench
from firmware_sim.cia402 import EDS, Cia402Drives, next_state
from firmware_sim.coils import CoilDriver, CoilParams, pid_pair_advance
from hal.cia402 import Cia402Port, drive_state

COIL = CoilParams.from_bench(Bench(), noise_A=0.0)
MS = 1_000_000


class _Clock:
    """The drives' device time, moved by the test (the frames are stamped with it)."""

    def __init__(self) -> None:
        self.ns = 0

    def __call__(self) -> int:
        return self.ns


def _bus() -> str:
    return f"cia402-{uuid.uuid4().hex[:8]}"


@contextmanager
def _drives(
    clock: Callable[[], int] | None = None, stepped: bool = False, period_s: float = 0.0002
) -> Iterator[tuple[Cia402Drives, str, list[dict[str, Any]]]]:
    """Two simulated drives on a fresh `virtual` bus; unless `stepped`, a thread runs them
    on the monotonic clock (as the board's loop does), coming round every `period_s`."""
    channel = _bus()
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.05
    network.connect(interface="virtual", channel=channel)
    t0 = time.monotonic_ns()
    drives = Cia402Drives(network, COIL, clock or (lambda: time.monotonic_ns() - t0))
    drives.power_up()
    log: list[dict[str, Any]] = []
    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            log.extend(drives.run_to(time.monotonic_ns() - t0))
            time.sleep(period_s)

    thread = threading.Thread(target=run, daemon=True)
    if not stepped:
        thread.start()
    try:
        yield drives, channel, log
    finally:
        stop.set()
        if not stepped:
            thread.join(2.0)
        network.disconnect()


@contextmanager
def _client(channel: str, node_id: int = 10) -> Iterator[tuple[canopen.Network, Any]]:
    """canopen's own remote node on our EDS: an SDO client that is not the host's driver."""
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.05
    network.connect(interface="virtual", channel=channel)
    node = network.add_node(canopen.RemoteNode(node_id, str(EDS)))
    try:
        yield network, node
    finally:
        network.disconnect()


def _dead_man(log: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The drives' log lines of a heartbeat timeout or a fault."""
    return [r for r in log if r.get("event") in ("heartbeat_timeout", "fault")]


def _until(predicate: Callable[[], bool], timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.001)
    return predicate()


# --- the drive's current loop -------------------------------------------------------------------


def test_the_drives_compiled_current_loop_is_the_boards_coil_driver_without_noise() -> None:
    """`pid_pair_advance` (compiled, one call per span) against `CoilDriver.step` (the board's
    loop in Python, tick by tick) through a switch and back, in uneven spans."""
    reference = CoilDriver(COIL, np.random.default_rng(0))
    currents, integral, volts = np.zeros(2), np.zeros(2), np.zeros(2)
    phase = 0.0
    spans = [3.7e-5, 1e-3, 2.2e-4, 5e-3, 1.3e-4] * 6
    for k, dt in enumerate(spans):
        setpoints = (15.0, 0.0) if (k // 5) % 2 == 0 else (0.0, 15.0)
        reference.command(*setpoints)
        reference.step(dt)
        phase = pid_pair_advance(
            COIL.packed(),
            COIL.pid_rate_Hz,
            currents,
            integral,
            volts,
            np.array(setpoints),
            phase,
            dt,
        )
        np.testing.assert_allclose(currents, reference.currents_A, rtol=0, atol=1e-9)
    assert abs(currents[1] - 15.0) < 0.05  # (it got there)


# --- the state machine, over SDO, as canopen's client sees it -----------------------------------


@pytest.mark.parametrize(
    ("state", "control", "after"),
    [
        ("switch_on_disabled", 0x06, "ready_to_switch_on"),  # 2
        ("ready_to_switch_on", 0x07, "switched_on"),  # 3
        ("switched_on", 0x0F, "operation_enabled"),  # 4
        ("operation_enabled", 0x07, "switched_on"),  # 5
        ("switched_on", 0x06, "ready_to_switch_on"),  # 6
        ("ready_to_switch_on", 0x00, "switch_on_disabled"),  # 7
        ("operation_enabled", 0x06, "ready_to_switch_on"),  # 8
        ("operation_enabled", 0x00, "switch_on_disabled"),  # 9
        ("switched_on", 0x00, "switch_on_disabled"),  # 10
        ("operation_enabled", 0x02, "quick_stop_active"),  # 11
        ("quick_stop_active", 0x00, "switch_on_disabled"),  # 12
        ("quick_stop_active", 0x0F, "operation_enabled"),  # 16
        ("switch_on_disabled", 0x0F, "switch_on_disabled"),  # no transition
        ("fault", 0x0F, "fault"),  # only a reset's edge leaves it
    ],
)
def test_the_controlword_moves_the_drive_as_cia_402s_table_says(
    state: str, control: int, after: str
) -> None:
    assert next_state(state, control) == after


def test_canopens_client_on_our_eds_walks_a_drive_to_operation_enabled() -> None:
    with _drives() as (drives, channel, log), _client(channel) as (network, node):
        assert node.sdo[0x1000].raw & 0xFFFF == 402
        assert node.sdo[0x6041].raw == 0x0240  # switch on disabled, remote
        with pytest.raises(canopen.SdoAbortedError) as refused:
            node.sdo[0x6060].raw = 1  # profile position: not a coil drive's
        assert refused.value.code == 0x06090030
        node.sdo[0x6060].raw = 4
        network.nmt.send_command(0x01)
        for control, shown in ((0x06, 0x0231), (0x07, 0x0233), (0x0F, 0x0237)):
            node.sdo[0x6040].raw = control
            assert _until(lambda shown=shown: node.sdo[0x6041].raw == shown), hex(
                node.sdo[0x6041].raw
            )
        assert node.sdo[0x6061].raw == 4
        node.sdo[0x6071].raw = 1000  # ‰ of 15 A
        assert _until(lambda: abs(node.sdo[0x6077].raw - 1000) <= 2)
        assert abs(drives.currents_A[0] - 15.0) < 0.05 and abs(drives.currents_A[1]) < 0.5
    states = [r["state"] for r in log if r.get("event") == "drive_state" and r["node"] == 10]
    assert states == ["ready_to_switch_on", "switched_on", "operation_enabled"]


def test_a_profile_torque_target_applies_as_its_rpdo_lands_and_a_cyclic_one_at_the_sync() -> None:
    """On the drives' own clock: the RPDO's current from the device time it arrived (the coil
    then as the board's coil driver has it after the same time), a SYNC's TPDO saying so; in
    cyclic synchronous mode the same target waits for the next SYNC."""
    clock = _Clock()
    with (
        _drives(clock, stepped=True) as (drives, channel, _log),
        _client(channel) as (
            network,
            node,
        ),
    ):
        tpdos: list[bytes] = []
        network.subscribe(0x18A, lambda _id, data, _t: tpdos.append(bytes(data)))

        def settle(t_ns: int) -> None:
            clock.ns = t_ns
            assert _until(lambda: not drives._inbox or drives._inbox[-1][0] <= t_ns)
            time.sleep(0.01)  # (a frame on its way is stamped with this time too)
            drives.run_to(t_ns)

        network.nmt.send_command(0x01)
        node.sdo[0x6060].raw = 4
        for control in (0x06, 0x07, 0x0F):
            node.sdo[0x6040].raw = control
        settle(1 * MS)
        assert drive_state(node.sdo[0x6041].raw) == "operation_enabled"
        network.send_message(0x20A, struct.pack("<Hh", 0x0F, 1000))
        settle(10 * MS)  # landed at 10 ms (stamped)
        drives.run_to(12 * MS)
        reference = CoilDriver(COIL, np.random.default_rng(0))
        reference.command(15.0, 0.0)
        reference.step(2e-3)
        # (the loop's tick phase differs by < 50 µs of the 20 kHz grid)
        assert abs(drives.currents_A[0] - reference.currents_A[0]) < 0.8
        network.send_message(0x80, b"")
        settle(13 * MS)
        assert _until(lambda: len(tpdos) >= 1)
        status, permille = struct.unpack("<Hh", tpdos[-1][:4])
        assert drive_state(status) == "operation_enabled" and abs(permille - 1000) <= 2

        node.sdo[0x6060].raw = 10  # cyclic synchronous torque
        settle(14 * MS)
        network.send_message(0x20A, struct.pack("<Hh", 0x0F, 0))
        settle(15 * MS)
        drives.run_to(25 * MS)
        assert drives.currents_A[0] > 14.9  # the target waits for the SYNC
        network.send_message(0x80, b"")
        settle(26 * MS)
        drives.run_to(30 * MS)
        assert abs(drives.currents_A[0]) < 0.1


def test_a_faulted_coils_fall_is_stamped_when_it_crosses_not_when_the_drives_come_round() -> None:
    """A drive at 15 A leaves operational (NMT pre-operational: a fault), and the drives'
    thread next comes round 20 ms later: its `coil_off` is stamped within 2 ms of the fault,
    when the current fell below 0.05 A, not at the 20 ms (the step it took then)."""
    clock = _Clock()
    with (
        _drives(clock, stepped=True) as (drives, channel, _log),
        _client(channel) as (
            network,
            node,
        ),
    ):
        log: list[dict[str, Any]] = []

        def settle(t_ns: int) -> None:
            clock.ns = t_ns
            assert _until(lambda: not drives._inbox or drives._inbox[-1][0] <= t_ns)
            time.sleep(0.01)  # (a frame on its way is stamped with this time too)
            log.extend(drives.run_to(t_ns))

        network.nmt.send_command(0x01)
        node.sdo[0x6060].raw = 4
        for control in (0x06, 0x07, 0x0F):
            node.sdo[0x6040].raw = control
        settle(1 * MS)
        network.send_message(0x20A, struct.pack("<Hh", 0x0F, 1000))
        settle(10 * MS)
        log.extend(drives.run_to(20 * MS))
        assert drives.currents_A[0] > 14.9
        network.nmt.send_command(0x80)
        settle(21 * MS)
        log.extend(drives.run_to(41 * MS))  # (the thread 20 ms late)
        fault = next(r for r in log if r.get("event") == "fault" and r["node"] == 10)
        off = next(r for r in log if r.get("event") == "coil_off" and r["node"] == 10)
        assert 0 < off["t"] - fault["t"] < 2e-3, (fault, off)


# --- the dead-man -------------------------------------------------------------------------------


def test_a_host_whose_heartbeat_stops_faults_the_drives_and_their_coils_go_to_zero() -> None:
    """The host's driver connects (consumer heartbeat 100 ms), drives 15 A and 10 A, then
    falls silent: 100 ms after its last heartbeat each drive faults with EMCY 0x8130, which
    the host hears; the coils reach 0 A within 2 ms of the fault; a fault reset at the next
    connect clears it, and the coils stay at 0 A until driven."""
    with _drives() as (drives, channel, log):
        port = Cia402Port("virtual", channel, timeout_s=0.1)
        port.connect()
        try:
            beat = -1.0
            for _ in range(60):
                port.drive((15.0, 10.0))
                port.sync()
                if time.monotonic() - beat >= 0.02:  # by the clock, as a host beats: five
                    port.heartbeat()  # in each 100 ms however slowly this loop comes round
                    beat = time.monotonic()
                time.sleep(0.002)
            early = _dead_man(log)
            assert not early, early
            assert abs(drives.currents_A[0] - 15.0) < 0.1
            assert abs(drives.currents_A[1] - 10.0) < 0.1
            assert _until(lambda: len([r for r in log if r.get("event") == "coil_off"]) == 2)
            faults: list[str] = []  # (the EMCYs reach the host on its bus's thread, after)

            def both_heard() -> bool:
                faults.extend(port.faults())
                return len({f.split(":")[0] for f in faults if "EMCY 0x8130" in f}) == 2

            _until(both_heard)
        finally:
            port.close()
        timeouts = [r for r in log if r.get("event") == "heartbeat_timeout"]
        assert sorted(r["node"] for r in timeouts) == [10, 11]
        for r in timeouts:
            assert r["producer"] == 1 and 0.1 <= r["since_last_heartbeat_s"] < 0.102
        fault_t = {r["node"]: r["t"] for r in log if r.get("event") == "fault"}
        for r in log:
            if r.get("event") == "coil_off":
                assert 0 < r["t"] - fault_t[r["node"]] < 2e-3
        assert any("EMCY 0x8130" in f and f.startswith("drive 10") for f in faults), faults
        assert any("EMCY 0x8130" in f and f.startswith("drive 11") for f in faults), faults

        again = Cia402Port("virtual", channel, timeout_s=0.1)
        again.connect()  # (resets the faults, enables)
        try:
            time.sleep(0.05)
            assert np.all(np.abs(drives.currents_A) < 0.05)
            assert [a.state for a in drives.axes.values()] == ["operation_enabled"] * 2
        finally:
            again.close()


def test_a_connect_slower_than_the_dead_man_beats_while_it_waits_and_faults_nothing() -> None:
    """The drives come round every 30 ms (a slow bus, a busy machine), so the enable's six
    confirmed state changes take longer than the 100 ms consumer timeout that the connect has
    already armed: the host beats while it waits, and no drive faults."""
    with _drives(period_s=0.03) as (drives, channel, log):
        port = Cia402Port("virtual", channel, timeout_s=0.1)
        began = time.monotonic()
        port.connect()
        try:
            took = time.monotonic() - began
            assert took > 0.1, took  # (what is tested: a connect longer than the timeout)
            time.sleep(0.05)  # (a timeout would be logged by the drives' next round)
            assert [a.state for a in drives.axes.values()] == ["operation_enabled"] * 2
            assert not _dead_man(log)
        finally:
            port.close()


def test_a_clean_close_that_must_beat_lifts_the_watch_and_faults_nothing() -> None:
    """A close that must beat (the stage thread, the other beat, has stopped; the drives come
    round every 30 ms): it beats on while it shuts the drives down, then lifts their watch, so
    that no drive faults 100 ms after a host that left on purpose. (A clean-clone run's daemon
    on CiA 402 left both drives timing out: the close's first beat found the port already
    marked closed, and the rest of the close was skipped.)"""
    with _drives(period_s=0.03) as (drives, channel, log):
        port = Cia402Port("virtual", channel, timeout_s=0.1)
        port.connect()
        time.sleep(0.025)  # (what is tested: no beat since, so one is due in the close's waits)
        port.close()
        time.sleep(0.3)  # past the drives' 100 ms watch, had it not been lifted
        assert not _dead_man(log), log
        assert [a.state for a in drives.axes.values()] == ["ready_to_switch_on"] * 2


# --- the host refuses what it cannot drive ------------------------------------------------------


@pytest.mark.parametrize(
    ("index", "subindex", "value", "named"),
    [
        (0x1000, 0, 0x00020191, "not a CiA 402 drive"),
        (0x6502, 0, 0x00000001, "no profile torque mode"),
        (0x1600, 2, 0x60720010, "PDO 0x1600 maps"),
        (0x1800, 2, 255, "every SYNC"),
        (0x6076, 0, 1000, "rated torque"),
    ],
)
def test_the_host_refuses_a_drive_it_cannot_drive_by_name(
    index: int, subindex: int, value: int, named: str
) -> None:
    with _drives() as (drives, channel, _log):
        od = drives.axes[11].node.object_dictionary[index]
        entry = od if subindex == 0 and not hasattr(od, "subindices") else od[subindex]
        drives.axes[11].node.data_store.setdefault(index, {})[subindex] = entry.encode_raw(value)
        port = Cia402Port("virtual", channel)
        with pytest.raises(OSError, match=named) as refused:
            port.connect()
        assert "drive 11" in str(refused.value)


def test_a_drive_that_does_not_answer_is_named() -> None:
    with _drives() as (_, channel, _log):
        port = Cia402Port("virtual", channel, node_ids=(10, 12))
        with pytest.raises(OSError, match=r"drive 12 .*no answer"):
            port.connect()


# --- the daemon on the simulated bench ----------------------------------------------------------


@pytest.mark.realtime
def test_the_daemon_drives_cia402_drives_and_a_sigkill_leaves_them_to_their_heartbeat(
    tmp_path: Path,
) -> None:
    """`hammer run --hal direct --power-kind cia402`: the sensor-only board on a pty, the two
    drives on `hammer_tcp`, the auto strategy: impacts near the board reflex's speed (1.39 m/s;
    0.965–0.970 of it measured over 10 s: README), no fault, the drives confirmed; then
    SIGKILL: each drive faults 100 ms after the host's last heartbeat and its coil is at 0 A
    2 ms later."""
    board = Board.start("serial", workdir=tmp_path, power="cia402")
    daemon = None
    try:
        daemon = Daemon(board=board, duration=60, strategy="auto", telemetry=True)
        daemon.ready()
        time.sleep(4.0)
        status = daemon.cmd("status")
        daemon.signal(signal.SIGKILL)
        daemon.wait(10)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            offs = [d for d in board.events() if d.get("event") == "coil_off"]
            if len(offs) == 2:
                break
            time.sleep(0.02)
        events = board.events()
    finally:
        if daemon is not None:
            daemon.stop()  # (its telemetry's session too: its threads hold the exit)
        board.stop()
    assert status["power_stage"] == "cia402" and status["confirmed"] is True, status
    assert status["faults"] == [] and status["stopped_reason"] is None, status
    assert status["impacts"] > 40 and status["v_last"] > 1.2, status
    link = status["link"]  # a TPDO from each drive on every SYNC, one SYNC a tick
    assert link["drive_tpdos"] >= 1.5 * link["stage_ticks"] and link["drive_emcys"] == 0, link
    assert {link["drive_10_statusword"] & 0x6F, link["drive_11_statusword"] & 0x6F} == {0x27}
    # the drives' own currents: one at 15 A, the other at 0 (turning over, they cross at 7.5)
    assert max(link["drive_10_current_mA"], link["drive_11_current_mA"]) > 7_000, link
    timeouts = {d["node"]: d for d in events if d.get("event") == "heartbeat_timeout"}
    offs = {d["node"]: d for d in events if d.get("event") == "coil_off"}
    assert set(timeouts) == {10, 11} == set(offs), events[-10:]
    for node, timeout in timeouts.items():
        assert 0.1 <= timeout["since_last_heartbeat_s"] < 0.11
        last_heartbeat_s = timeout["t"] - timeout["since_last_heartbeat_s"]
        assert offs[node]["t"] - last_heartbeat_s < 0.112
