"""The board on the far end of a pty: real time, frames over the pty master, JSON log lines.

The pty's slave side is what a host opens (`/dev/pts/N`, or the stable symlink). The board
keeps the slave open itself, so a host that closes or dies leaves the board running and the
next host finds the same port; it sets the line raw so no byte is translated. Writes never
block: with no host reading, frames that do not fit are dropped and counted.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import select
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from estimator.params import HammerParams
from firmware_sim import protocol as p
from firmware_sim.board import Board, Injection, Log
from firmware_sim.device import DeviceSettings

_MAX_IDLE_S = 0.005  # look at the port and stdin at least this often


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

    def remove(self) -> None:
        self.close()
        if self.symlink is not None:
            with contextlib.suppress(FileNotFoundError):
                self.symlink.unlink()


class SerialBoard:
    """Runs `board` against `link` until `stop()` returns True."""

    def __init__(self, board: Board, link: PtyLink, seed: int, emit: Log) -> None:
        self.board, self.link, self.emit = board, link, emit
        self.rng = np.random.default_rng(seed + 1)
        self.decoder = p.FrameDecoder()
        self.t0 = time.monotonic_ns()
        self.tx_dropped = 0
        self._delayed: deque[tuple[int, bytes]] = deque()
        self._down_until_ns = 0
        self.control: list[tuple[str, float]] = []  # injections from stdin, applied in the loop

    def device_ns(self) -> int:
        return time.monotonic_ns() - self.t0

    def run(self, stop: Callable[[], bool], stdin_fd: int | None = None) -> None:
        board, link = self.board, self.link
        board.device.power_on(0)
        while not stop():
            now = self.device_ns()
            self._apply_control(now)
            if self._down_until_ns and now >= self._down_until_ns:
                self._down_until_ns = 0
                self.emit({"event": "port", "port": link.open(), "t": now / 1e9})
            wake = board.next_wakeup_ns()
            if self._delayed:
                wake = min(wake, self._delayed[0][0])
            timeout = min(max(wake - now, 0) / 1e9, _MAX_IDLE_S)
            fds = [fd for fd in (link.master, stdin_fd) if fd is not None and fd >= 0]
            readable, _, _ = select.select(fds, [], [], timeout)
            if link.master in readable:
                self._receive()
            if stdin_fd is not None and stdin_fd in readable and not self._read_control(stdin_fd):
                stdin_fd = None  # end of file: no more control lines
            now = self.device_ns()
            self._send(board.step(now), now)
            self._flush_delayed(now)
        board.device.coils_off()

    # --- bytes in and out ---------------------------------------------------------------------

    def _receive(self) -> None:
        try:
            data = os.read(self.link.master, 4096)
        except BlockingIOError:
            return
        except OSError as err:  # EIO: no slave open (cannot happen while we hold it)
            if err.errno != errno.EIO:
                raise
            return
        for msg in self.decoder.feed(self._mangle(data)):
            now = self.device_ns()
            self._send(self.board.handle(msg, now), now)

    def _send(self, messages: list[p.Message], now: int) -> None:
        if not messages:
            return
        data = self._mangle(b"".join(p.encode(m) for m in messages))
        delay_ns = round(self.board.injection.delay_ms * 1e6)
        if delay_ns > 0:
            self._delayed.append((now + delay_ns, data))
        else:
            self._write(data)

    def _flush_delayed(self, now: int) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            self._write(self._delayed.popleft()[1])

    def _write(self, data: bytes) -> None:
        if self.link.master < 0:
            self.tx_dropped += len(data)
            return
        try:
            sent = os.write(self.link.master, data)
        except BlockingIOError:
            sent = 0
        self.tx_dropped += len(data) - sent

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

    # --- injections that need the shell ----------------------------------------------------

    def _read_control(self, fd: int) -> bool:
        data = os.read(fd, 4096)
        if not data:
            return False
        for line in data.decode(errors="replace").splitlines():
            try:
                doc = json.loads(line)
                name, value = str(doc["inject"]), float(doc.get("value", 1.0))
                if name not in p.INJECTIONS:
                    raise KeyError(name)
            except (ValueError, KeyError, TypeError) as err:
                self.emit({"event": "bad_control", "line": line, "error": str(err)})
                continue
            self.control.append((name, value))
        return True

    def _apply_control(self, now: int) -> None:
        while self.control:
            self.board.inject(*self.control.pop(0), now)
        inj: Injection = self.board.injection
        if inj.disconnect_s > 0 and self.link.master >= 0:
            self.emit({"event": "disconnect", "for_s": inj.disconnect_s, "t": now / 1e9})
            self.link.close()
            self._down_until_ns = now + round(inj.disconnect_s * 1e9)
            inj.disconnect_s = 0.0


@contextmanager
def board_thread(
    params: HammerParams,
    settings: DeviceSettings | None = None,
    injection: Injection | None = None,
    log: list[dict[str, Any]] | None = None,
) -> Iterator[SerialBoard]:
    """A board on a fresh pty, run by a thread of this process (tests, benchmarks)."""
    settings = settings or DeviceSettings()
    records = log if log is not None else []
    board = Board(params, settings, injection or Injection(), records.append)
    board.device.warm_up()
    link = PtyLink(None)
    link.open()
    shell = SerialBoard(board, link, settings.seed, records.append)
    done = threading.Event()
    thread = threading.Thread(target=shell.run, args=(done.is_set,), daemon=True)
    thread.start()
    try:
        yield shell
    finally:
        done.set()
        thread.join(5.0)
        link.remove()
