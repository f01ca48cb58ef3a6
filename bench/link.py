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
import time
import tty
from pathlib import Path
from typing import Any

import numpy as np

from firmware_sim import protocol as p
from hal.serial import SerialHal
from hal.types import ReflexPolicy

REPO = Path(__file__).resolve().parents[1]


def _valid_frames(rng: random.Random, n: int) -> list[bytes]:
    msgs: list[p.Message] = [
        p.Heartbeat(1), p.Ack(2, 3, 123_456_789, 1), p.SetReflex(4, 1, 30_000_000, 15_000),
        p.Impact(5, 987_654_321, 12, 250_000_000, 30_000_000, 1.3, 0.9),
        p.Samples(6, 10_000_000, 1_000_000, tuple(range(10)), tuple(range(10, 20))),
        p.Fault(7, 5, 1, "watchdog"), p.Nack(8, 9, 2, "tripped"),
    ]  # fmt: skip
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
        "name": "fuzz_frames", "value": 1.0 / per_frame_s, "unit": "frames/s",
        "frames": n, "decoded": decoded, "rejected": rejected, "exceptions": escaped,
        "stream_frames_per_s": n / stream_s, "stream_exceptions": stream_escaped,
        "stream_errors": decoder.errors, "goal": "exceptions == 0 over >= 1e6 frames",
    }  # fmt: skip


class _TimedSerialHal(SerialHal):
    """Notes each event frame's device time and host receipt time."""

    def __init__(self, port: str) -> None:
        super().__init__(port)
        self.receipts: list[tuple[str, int, int]] = []

    def _on_message(self, msg: p.Message, t_rx: int) -> None:
        if isinstance(msg, p.Impact):
            self.receipts.append(("impact", msg.t_ns, t_rx))
        elif isinstance(msg, p.Samples):  # sent once its last sample is taken
            last = msg.t0_ns + msg.period_ns * (len(msg.i_ant_mA) - 1)
            self.receipts.append(("samples", last, t_rx))
        super()._on_message(msg, t_rx)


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


def serial_latency(seconds: float = 10.0, commands: int = 1000) -> dict[str, Any]:
    """A firmware_sim process on a pty, the partial reflex for `seconds`, then `commands`
    reflex commands one after the other, each awaited until its ack."""
    with tempfile.TemporaryDirectory() as tmp:
        link = Path(tmp) / "board"
        board = subprocess.Popen(
            [sys.executable, "-m", "firmware_sim", "--serial-pty", "--symlink", str(link)],
            cwd=REPO, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
        )  # fmt: skip
        try:
            assert board.stdout is not None
            first = json.loads(board.stdout.readline())
            return asyncio.run(_measure(str(link), first["t0_monotonic_ns"], seconds, commands))
        finally:
            board.terminate()
            board.wait(10)


async def _measure(port: str, t0_board_ns: int, seconds: float, commands: int) -> dict[str, Any]:
    hal = _TimedSerialHal(port)
    await hal.open()
    await hal.command(ReflexPolicy("partial", 0.0305))
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        await asyncio.sleep(0.01)
        await hal.heartbeat()
        hal.drain()
    round_trips = []
    for _ in range(commands):
        t = time.monotonic_ns()
        await hal.command(ReflexPolicy("partial", 0.0305))
        round_trips.append(time.monotonic_ns() - t)
        await hal.heartbeat()
    await hal.close()
    late: dict[str, list[int]] = {"impact": [], "samples": []}
    for kind, t_dev, t_rx in hal.receipts:
        late[kind].append(t_rx - (t0_board_ns + t_dev))
    return {
        "name": "serial_latency", "value": _pcts(late["impact"]).get("p99_us"), "unit": "us",
        "event_to_host": {k: _pcts(v) for k, v in late.items()},
        "command_to_ack": _pcts(round_trips), "pty_floor_round_trip": _pty_floor(),
        "link": hal.counters(),
        "detail": f"over a pty to a firmware_sim process; cpus {os.cpu_count()}",
    }  # fmt: skip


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
