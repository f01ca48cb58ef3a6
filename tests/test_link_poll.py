"""The tick reads the link itself: in the loop's "sleep" wake the event loop (and so a
transport's reader) runs only after the tick, so what came while the loop's thread slept was
delivered a tick late, and an impact's t_s went out a tick late with it. A transport's
`poll()`, which the tick's drain calls, delivers it at once: shown here with no pass of the
event loop between the arrival and the poll, over a pty and over a python-can bus. And a
transport that must hear a frame at once (the direct backend's reflex) reads on a thread of
its own."""

from __future__ import annotations

import asyncio
import os
import select
import threading
import time
import tty
import uuid
from collections.abc import Callable

import can
import pytest

from firmware_sim import can_protocol as c
from firmware_sim import protocol as p
from hal.can import CanTransport
from hal.serial import SerialTransport


def _arrive_then_poll(
    transport: SerialTransport | CanTransport,
    send: Callable[[], object],
    arrived: Callable[[], object] = lambda: time.sleep(0.2),
) -> tuple[list, list]:
    """Open the transport, let `send()` put a frame on its wire, block this thread in
    `arrived()` (no event loop pass) until the frame has come, then poll: (what was delivered
    before the poll, after it)."""
    got: list[p.Message] = []

    async def scenario() -> list[p.Message]:
        transport.open(lambda msg, t_rx: got.append(msg), lambda why: None, time.monotonic_ns)
        try:
            send()
            arrived()  # as the loop's thread in clock_nanosleep
            before = list(got)
            transport.poll()
        finally:
            transport.close()
        return before

    before = asyncio.run(scenario())
    return before, got


def test_serial_bytes_that_came_while_the_loop_slept_are_read_at_the_tick() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    impact = p.Impact(1, 5_000_000, 1, -1, 28_000_000, 1.25, 1.0)  # (speeds: f32 on the wire)
    # (the bytes reach the port when the kernel's pty worker runs, and a clean-clone run once
    # found nothing at the poll after a fixed 0.2 s: the wait is for the port to be readable)
    readable: list[int] = []
    try:
        transport = SerialTransport(os.ttyname(slave))
        before, after = _arrive_then_poll(
            transport,
            lambda: os.write(master, p.encode(impact)),
            lambda: readable.extend(select.select([slave], [], [], 5.0)[0]),
        )
    finally:
        os.close(master)
        os.close(slave)
    assert readable == [slave], "the pty's bytes never came"
    assert before == [] and after == [impact]


def test_can_frames_that_came_while_the_loop_slept_are_decoded_at_the_tick() -> None:
    channel = f"poll-{uuid.uuid4().hex[:8]}"
    ack = p.Ack(1, 2, 3_000_000, 0)
    board = can.Bus(interface="virtual", channel=channel)

    def send() -> None:
        for can_id, data in c.to_frames(ack):
            board.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    try:
        before, after = _arrive_then_poll(CanTransport("virtual", channel), send)
    finally:
        board.shutdown()
    assert before == []
    # (its device time unwraps near device_now, here the host clock: CAN carries it wrapped)
    assert [(type(m), m.ref) for m in after] == [(p.Ack, 2)]


async def _passes_until(done: Callable[[], bool]) -> None:
    """Passes of the event loop, 5 ms apart, until done() (at most a second)."""
    for _ in range(200):
        await asyncio.sleep(0.005)
        if done():
            return


def test_a_reader_thread_tells_each_frame_as_it_comes_and_the_tick_reads_it_after() -> None:
    """With `heard` (the direct backend's reflex), the port is read by a thread of its own:
    a frame is told to `heard` on that thread while the loop's thread sleeps (no pass of the
    event loop), and the tick's poll then delivers it on the loop's thread at once, as without
    the thread; a frame the tick does not poll for is delivered at the loop's next pass;
    close() ends the thread."""
    master, slave = os.openpty()
    tty.setraw(slave)
    impacts = [p.Impact(k, 5_000_000 * k, 1, -1, 28_000_000, 1.25, 1.0) for k in (1, 2)]
    heard: list[tuple[p.Message, str]] = []
    got: list[tuple[p.Message, str]] = []

    def on_heard(msg: p.Message) -> None:
        heard.append((msg, threading.current_thread().name))

    transport = SerialTransport(os.ttyname(slave), heard=on_heard)

    async def scenario() -> tuple[list, list, threading.Thread]:
        here = threading.current_thread().name
        transport.open(
            lambda msg, t_rx: got.append((msg, here)), lambda why: None, time.monotonic_ns
        )
        assert transport._reader is not None
        thread = transport._reader[0]
        try:
            os.write(master, p.encode(impacts[0]))
            for _ in range(200):  # as the loop's thread in clock_nanosleep: no event loop pass
                if heard:
                    break
                time.sleep(0.005)
            before = list(got)
            transport.poll()  # the tick's drain
            at_tick = list(got)
            os.write(master, p.encode(impacts[1]))  # …and one the loop's pass delivers
            await _passes_until(lambda: len(got) == 2)
        finally:
            transport.close()
        return before, at_tick, thread

    try:
        before, at_tick, thread = asyncio.run(scenario())
    finally:
        os.close(master)
        os.close(slave)
    loop_thread = threading.main_thread().name
    assert heard == [(impacts[0], "serial-rx"), (impacts[1], "serial-rx")]
    assert before == [] and at_tick == [(impacts[0], loop_thread)]
    assert got == [(impacts[0], loop_thread), (impacts[1], loop_thread)]
    assert not thread.is_alive()


def test_a_reader_thread_whose_port_fails_reports_it_lost_on_the_loop_thread() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    lost: list[tuple[str, str]] = []
    transport = SerialTransport(os.ttyname(slave), heard=lambda msg: None)

    async def scenario() -> None:
        transport.open(
            lambda msg, t_rx: None,
            lambda why: lost.append((why, threading.current_thread().name)),
            time.monotonic_ns,
        )
        os.close(master)  # the far end gone: the slave reads EIO
        await _passes_until(lambda: bool(lost))
        transport.close()

    try:
        asyncio.run(scenario())
    finally:
        os.close(slave)
    assert len(lost) == 1 and lost[0][0].startswith("port failed")
    assert lost[0][1] == threading.main_thread().name


def test_a_reader_thread_refused_its_real_time_priority_says_so_as_the_port_lost(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A reader thread that cannot take SCHED_FIFO (no CAP_SYS_NICE, RLIMIT_RTPRIO 0) reads
    nothing and says why, on the loop's thread, not as a port failure."""
    master, slave = os.openpty()
    tty.setraw(slave)
    lost: list[str] = []
    transport = SerialTransport(os.ttyname(slave), heard=lambda msg: None, rt_priority=50)

    def no_fifo(*args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    async def scenario() -> None:
        transport.open(lambda msg, t_rx: None, lost.append, time.monotonic_ns)
        await _passes_until(lambda: bool(lost))
        transport.close()

    monkeypatch.setattr(os, "sched_setscheduler", no_fifo)
    try:
        asyncio.run(scenario())
    finally:
        os.close(master)
        os.close(slave)
    assert lost == [
        "reader failed: RuntimeError('SCHED_FIFO at priority 50 refused: "
        "[Errno 1] Operation not permitted')"
    ]
