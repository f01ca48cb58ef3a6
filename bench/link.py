"""The serial link's benchmarks: decoder fuzzing, and latency over a pty to a firmware_sim
process (device event → host receipt, host command → device ack)."""

from __future__ import annotations

import asyncio
import json
import os
import random
import select
import subprocess
import sys
import tempfile
import threading
import time
import tty
from pathlib import Path
from typing import Any

import can
import numpy as np

from firmware_sim import protocol as p
from hal.can import CanHal
from hal.link import LinkHal
from hal.serial import SerialHal
from hal.types import ImpactEvent, ReflexPolicy

REPO = Path(__file__).resolve().parents[1]


def _valid_frames(rng: random.Random, n: int) -> list[bytes]:
    msgs: list[p.Message] = [
        p.Heartbeat(1),
        p.Ack(2, 3, 123_456_789, 1),
        p.SetReflex(4, 1, 30_000_000, 15_000),
        p.Impact(5, 987_654_321, 12, 250_000_000, 30_000_000, 1.3, 0.9),
        p.Samples(6, 10_000_000, 1_000_000, tuple(range(10)), tuple(range(10, 20))),
        p.Fault(7, 5, 1, "watchdog"),
        p.Nack(8, 9, 2, "tripped"),
    ]
    return [p.encode(msgs[rng.randrange(len(msgs))])[:-1] for _ in range(n)]


def fuzz_frames(n: int = 1_000_000, seed: int = 1) -> dict[str, Any]:
    """n frames through decode_frame: half random bytes, half valid frames with 1–4 random
    mutations (flip, insert, delete, replace); then the same bytes as one stream through
    FrameDecoder. Counts what escaped other than ProtocolError (goal 0)."""
    rng = random.Random(seed)
    frames: list[bytes] = []
    for frame in _valid_frames(rng, n // 2):
        b = bytearray(frame)
        for _ in range(rng.randint(1, 4)):
            k = rng.randrange(len(b))
            op = rng.randrange(4)
            if op == 0:
                b[k] ^= 1 << rng.randrange(8)
            elif op == 1:
                b.insert(k, rng.randrange(256))
            elif op == 2 and len(b) > 1:
                del b[k]
            else:
                b[k] = rng.randrange(256)
        frames.append(bytes(b))
    frames += [rng.randbytes(rng.randrange(0, 80)) for _ in range(n - len(frames))]
    decoded = rejected = escaped = 0
    t0 = time.perf_counter()
    for frame in frames:
        try:
            p.decode_frame(frame)
            decoded += 1
        except p.ProtocolError:
            rejected += 1
        except Exception:  # what the goal counts
            escaped += 1
    per_frame_s = (time.perf_counter() - t0) / n
    decoder = p.FrameDecoder()
    stream = b"\x00".join(frames)
    t0 = time.perf_counter()
    stream_escaped = 0
    for k in range(0, len(stream), 4096):
        try:
            decoder.feed(stream[k : k + 4096])
        except Exception:
            stream_escaped += 1
    stream_s = time.perf_counter() - t0
    return {
        "name": "fuzz_frames",
        "value": 1.0 / per_frame_s,
        "unit": "frames/s",
        "frames": n,
        "decoded": decoded,
        "rejected": rejected,
        "exceptions": escaped,
        "stream_frames_per_s": n / stream_s,
        "stream_exceptions": stream_escaped,
        "stream_errors": decoder.errors,
        "goal": "exceptions == 0 over >= 1e6 frames",
    }


def _timed(hal: LinkHal) -> list[tuple[str, int, int]]:
    """Notes each event message's device time and host receipt time, as it arrives."""
    receipts: list[tuple[str, int, int]] = []
    deliver = hal._on_message

    def note(msg: p.Message, t_rx: int) -> None:
        if isinstance(msg, p.Impact):
            receipts.append(("impact", msg.t_ns, t_rx))
        elif isinstance(msg, p.Samples):  # a batch goes out when its tenth sample is taken
            last = msg.t0_ns + msg.period_ns * (len(msg.i_ant_mA) - 1)
            if (last + msg.period_ns) % 10_000_000 == 0:  # (on CAN: the frame of that sample)
                receipts.append(("samples", last, t_rx))
        deliver(msg, t_rx)

    hal._on_message = note  # type: ignore[method-assign]
    return receipts


def _pcts(values_ns: list[int]) -> dict[str, float]:
    us = np.array(values_ns, dtype=np.float64) / 1e3
    if us.size == 0:
        return {"n": 0}
    p50, p99 = np.percentile(us, [50, 99])
    return {
        "n": int(us.size),
        "p50_us": float(p50),
        "p99_us": float(p99),
        "max_us": float(us.max()),
    }


def _board(*args: str) -> tuple[subprocess.Popen[str], dict[str, Any]]:
    board = subprocess.Popen(
        [sys.executable, "-m", "firmware_sim", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        text=True,
    )
    assert board.stdout is not None
    return board, json.loads(board.stdout.readline())


def serial_latency(seconds: float = 10.0, commands: int = 1000) -> dict[str, Any]:
    """A firmware_sim process on a pty, the partial reflex for `seconds` (a new t_s after
    every impact, as auto sends), then `commands` reflex commands one after the other, each
    awaited until its ack."""
    with tempfile.TemporaryDirectory() as tmp:
        board, first = _board("--serial-pty", "--symlink", str(Path(tmp) / "board"))
        try:
            hal = SerialHal(first["port"])
            doc = asyncio.run(_measure(hal, first["t0_monotonic_ns"], seconds, commands))
        finally:
            board.terminate()
            board.wait(10)
    return {
        "name": "serial_latency",
        "value": doc["event_to_host"]["impact"].get("p99_us"),
        "unit": "us",
        **doc,
        "pty_floor_round_trip": _pty_floor(),
        "detail": f"over a pty to a firmware_sim process; cpus {os.cpu_count()}",
    }


def can_link(seconds: float = 10.0, commands: int = 1000, bitrate: int = 500_000) -> dict[str, Any]:
    """The same over CAN (hammer_tcp on loopback) to a firmware_sim process, and the bus
    load: every frame on the bus counted by a third node, at (47 + 8·dlc) bits plus
    worst-case stuffing, over `seconds` at `bitrate`."""
    board, first = _board("--can-interface", "hammer_tcp", "--can-channel", "127.0.0.1:0")
    channel = first["can_channel"]
    frames: list[int] = []
    done = threading.Event()

    def listen() -> None:
        monitor = can.Bus(interface="hammer_tcp", channel=channel)
        while not done.is_set():
            msg = monitor.recv(0.05)
            if msg is not None and started.is_set():
                frames.append(msg.dlc)
        monitor.shutdown()

    started = threading.Event()
    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    try:
        hal = CanHal("hammer_tcp", channel, bitrate)
        doc = asyncio.run(_measure(hal, first["t0_monotonic_ns"], seconds, commands, started))
    finally:
        done.set()
        listener.join(5)
        board.terminate()
        board.wait(10)
    dlc = np.array(frames, dtype=np.int64)
    bits = 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4  # stuffing: one bit per four, at worst
    return {
        "name": "can_link",
        "value": float(bits.sum() / seconds / bitrate * 100.0),
        "unit": "% bus load",
        "bitrate": bitrate,
        "frames_per_s": dlc.size / seconds,
        **doc,
        "detail": "python-can hammer_tcp on loopback to a firmware_sim process",
    }


async def _measure(
    hal: LinkHal,
    t0_board_ns: int,
    seconds: float,
    commands: int,
    started: threading.Event | None = None,
) -> dict[str, Any]:
    receipts = _timed(hal)
    await hal.open()
    await hal.command(ReflexPolicy("partial", 0.0305))
    if started is not None:
        started.set()
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        await asyncio.sleep(0.01)
        await hal.heartbeat()
        for event in hal.drain():
            if isinstance(event, ImpactEvent):
                await hal.command(ReflexPolicy("partial", 0.0305))
    if started is not None:
        started.clear()
    round_trips = []
    unanswered = 0
    for _ in range(commands):
        # hal.command returns once sent (commands are pipelined): the round trip is the ack's
        msg = hal._command_message(ReflexPolicy("partial", 0.0305))
        t = time.monotonic_ns()
        reply = await hal._transact(msg)
        if reply is None:
            unanswered += 1
        else:
            round_trips.append(time.monotonic_ns() - t)
        await hal.heartbeat()
    await hal.close()
    late: dict[str, list[int]] = {"impact": [], "samples": []}
    for kind, t_dev, t_rx in receipts:
        late[kind].append(t_rx - (t0_board_ns + t_dev))
    return {
        "event_to_host": {k: _pcts(v) for k, v in late.items()},
        "command_to_ack": {**_pcts(round_trips), "unanswered": unanswered},
        "link": hal.counters(),
    }


_ECHO = """
import os, sys
master = int(sys.argv[1])
try:
    while data := os.read(master, 64):
        os.write(master, data)
except OSError:  # EIO: the other side closed
    pass
"""


def _pty_floor(n: int = 1000) -> dict[str, float]:
    """One byte there and back over a raw pty between two processes doing nothing else: what
    the kernel and two Python wake-ups cost before any protocol work."""
    master, slave = os.openpty()
    tty.setraw(slave)
    echo = subprocess.Popen([sys.executable, "-c", _ECHO, str(master)], pass_fds=(master,))
    os.close(master)
    try:
        trips = []
        for _ in range(n):
            t = time.monotonic_ns()
            os.write(slave, b"x")
            select.select([slave], [], [], 1.0)
            os.read(slave, 64)
            trips.append(time.monotonic_ns() - t)
    finally:
        os.close(slave)
        echo.wait(10)
    return _pcts(trips)
