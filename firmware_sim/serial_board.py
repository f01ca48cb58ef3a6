"""The board on the far end of a pty: real time, frames over the pty master, JSON log lines.

The pty's slave side is what a host opens (`/dev/pts/N`, or the stable symlink). The board
keeps the slave open itself, so a host that closes or dies leaves the board running and the
next host finds the same port; it sets the line raw so no byte is translated. Writes never
block: with no host reading, frames that do not fit are dropped and counted.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import socket
import sys
import threading
import tty
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from estimator.params import HammerParams
from firmware_sim import protocol as p
from firmware_sim.board import Board, Injection
from firmware_sim.device import DeviceSettings
from firmware_sim.shell import BoardShell, StagesSide, in_thread
from firmware_sim.syren import SyrenLine


class PtyLink:
    def __init__(self, symlink: Path | None) -> None:
        self.symlink = symlink
        self.master = self.slave = -1
        self.name = ""

    def open(self) -> str:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.name = os.ttyname(self.slave)
        if self.symlink is not None:
            tmp = self.symlink.with_name(self.symlink.name + ".new")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(self.name)
            tmp.replace(self.symlink)  # atomic: a host never finds the name missing or stale
        return self.name

    def close(self) -> None:
        for fd in (self.master, self.slave):
            if fd >= 0:
                os.close(fd)
        self.master = self.slave = -1

    def read(self, timeout_s: float) -> bytes:
        """What the host wrote within timeout_s (b"": nothing)."""
        if not select.select([self.master], [], [], timeout_s)[0]:
            return b""
        try:
            return os.read(self.master, 4096)
        except BlockingIOError:
            return b""
        except OSError as err:  # EIO: no slave open (cannot happen while we hold it)
            if err.errno != errno.EIO:
                raise
            return b""

    def remove(self) -> None:
        self.close()
        if self.symlink is not None:
            with contextlib.suppress(FileNotFoundError):
                self.symlink.unlink()


class TcpLine:
    """A serial line on a loopback TCP port instead of a pty (pyserial's `socket://` on the
    host), read as `PtyLink.read` is: one host at a time, a new connection taking the line
    over. A pty hands each write to its reader through a kernel worker of the normal policy,
    which real-time load holds back (measured beside a pty under two FIFO loads: its p99
    0.7–0.9 ms, TCP's 0.05–0.06 ms); a UART's bytes do not wait so."""

    def __init__(self) -> None:
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.name = f"socket://127.0.0.1:{self._listener.getsockname()[1]}"
        self._conn: socket.socket | None = None

    def read(self, timeout_s: float) -> bytes:
        """What came within timeout_s (b"": nothing, or the host connected or left)."""
        ready = [self._listener] + ([self._conn] if self._conn is not None else [])
        readable = select.select(ready, [], [], timeout_s)[0]
        if self._listener in readable:
            conn, _ = self._listener.accept()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self._conn is not None:
                self._conn.close()
            self._conn = conn
            return b""
        if self._conn is None or self._conn not in readable:
            return b""
        try:
            data = self._conn.recv(4096)
        except OSError:
            data = b""
        if not data:  # the host left: its line is silent
            self._conn.close()
            self._conn = None
        return data

    def remove(self) -> None:
        """The port closed (as `PtyLink.remove` takes the pty and its name away)."""
        if self._conn is not None:
            self._conn.close()
        self._listener.close()


class SerialBoard(BoardShell):
    """The board on the master side of `link`: COBS frames, bytes corrupted and dropped at
    the injected rates (both directions); a disconnect closes the pty and opens a new one."""

    def __init__(self, board: Board, link: PtyLink) -> None:
        super().__init__(board)
        self.link = link
        self.decoder = p.FrameDecoder()

    def receive(self, timeout_s: float) -> list[p.Message]:
        data = self.link.read(timeout_s)
        return self.decoder.feed(self._mangle(data)) if data else []

    def transmit(self, messages: list[p.Message]) -> None:
        data = self._mangle(b"".join(p.encode(m) for m in messages))
        try:
            sent = os.write(self.link.master, data)
        except BlockingIOError:
            sent = 0
        self.tx_dropped += len(data) - sent

    def link_down(self) -> None:
        self.link.close()

    def link_up(self) -> None:
        self.emit({"event": "port", "port": self.link.open(), "t": self.device_ns() / 1e9})

    def stats(self) -> dict[str, object]:
        return {"tx_dropped_bytes": self.tx_dropped, "rx_errors": self.decoder.errors}

    def _mangle(self, data: bytes) -> bytes:
        inj = self.board.injection
        if not data or (inj.corrupt_rate <= 0 and inj.drop_rate <= 0):
            return data
        raw = np.frombuffer(data, dtype=np.uint8).copy()
        if inj.corrupt_rate > 0:
            hit = self.rng.random(raw.size) < inj.corrupt_rate
            raw[hit] ^= (1 << self.rng.integers(0, 8, int(hit.sum()))).astype(np.uint8)
        if inj.drop_rate > 0:
            raw = raw[self.rng.random(raw.size) >= inj.drop_rate]
        return raw.tobytes()


class SyrenStages(StagesSide):
    """SyRen stages on their own line (a pty, or a loopback TCP port: `TcpLine`), one-way as
    on the bench: nothing back. A reader thread stamps the bytes with the device time they
    arrive, so they apply then however late the board's loop comes round (a stage on the
    bench acts on a packet as it lands)."""

    def __init__(
        self,
        line: SyrenLine,
        link: TcpLine | PtyLink,
        board: Board,
        clock: Callable[[], int],
        rt_priority: int | None = None,
    ) -> None:
        super().__init__(board)
        self.line, self.link, self._clock = line, link, clock
        self._rt_priority = rt_priority
        self._inbox: deque[tuple[int, bytes]] = deque()
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read, name="syren-rx", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        if self._rt_priority is not None:  # the stamps as prompt as the board's own loop
            with contextlib.suppress(PermissionError):  # (the board's start says why)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self._rt_priority))
        while not self._stop.is_set():
            try:
                chunk = self.link.read(0.05)
            except OSError:  # closed under us
                return
            if chunk:
                self._inbox.append((self._clock(), chunk))

    def run_to(self, t_ns: int) -> list[dict[str, Any]]:
        records: list[dict[str, Any]] = []
        while self._inbox and self._inbox[0][0] <= t_ns:
            rx_ns, chunk = self._inbox.popleft()
            records += self.line.feed(chunk, rx_ns)
        return records + self.line.advance(t_ns)

    @property
    def currents_A(self) -> tuple[float, float]:
        return float(self.line.currents_A[0]), float(self.line.currents_A[1])

    def close(self) -> None:
        self._stop.set()
        self._reader.join(timeout=1.0)
        self.link.remove()


WIRE_BAUD = 38400  # the SyRen's fastest packetized rate: a packet in 1.04 ms


def syren_stages(
    shell: SerialBoard,
    symlink: Path | None = None,
    rt_priority: int | None = None,
    link_kind: str = "pty",
) -> SyrenStages:
    """Two SyRen stages on a line of their own (`link_kind` "pty", or "tcp": a loopback port)
    beside the shell's (sensor-only) board, driving its coils; OSError if the pty, the port or
    the symlink cannot be made."""
    from estimator.bench_coils import Bench
    from firmware_sim.coils import CoilParams

    link: TcpLine | PtyLink
    if link_kind == "tcp":
        link = TcpLine()
    else:
        link = PtyLink(symlink)
        link.open()
    # the stages' reader stamps bytes as it gets the GIL: within 0.1 ms, not the 5 ms
    # default in which the board's loop would hold it
    sys.setswitchinterval(min(sys.getswitchinterval(), 1e-4))
    line = SyrenLine(CoilParams.from_bench(Bench()), baud=WIRE_BAUD)
    line.power_up(0)
    side = SyrenStages(line, link, shell.board, shell.device_ns, rt_priority)
    shell.side = side
    return side


@contextmanager
def board_thread(
    params: HammerParams,
    settings: DeviceSettings | None = None,
    injection: Injection | None = None,
    log: list[dict[str, Any]] | None = None,
    power: bool | str = False,
) -> Iterator[SerialBoard]:
    """A board on a fresh pty, run by a thread of this process (tests, benchmarks); with
    `power`, sensor-only, and its stages: True or "syren", SyRen stages on a second pty
    (`shell.side.link.name`); "cia402", CiA 402 drives on a python-can `virtual` bus of this
    process (`shell.side.channel`)."""
    if power not in (False, True, "syren", "cia402"):
        raise ValueError(f"power = {power!r}: False, True/'syren' or 'cia402'")
    settings = settings or DeviceSettings()
    records = log if log is not None else []
    board = Board.warmed_up(params, settings, injection or Injection(), records.append, bool(power))
    with contextlib.ExitStack() as stack:  # (closed in reverse: the stages, then the pty)
        link = PtyLink(None)
        link.open()
        stack.callback(link.remove)
        shell = SerialBoard(board, link)
        if power == "cia402":
            import uuid

            from firmware_sim.cia402 import cia402_stages

            drives, _ = cia402_stages(shell, "virtual", f"drives-{uuid.uuid4().hex[:8]}")
            stack.callback(drives.close)
        elif power:
            stack.callback(syren_stages(shell).close)  # (its line too)
        with in_thread(shell):
            yield shell
