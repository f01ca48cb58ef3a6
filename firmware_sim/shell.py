"""The board's real-time loop, common to its transports (serial_board.py, can_board.py): device
time from the monotonic clock, host messages handled as they come, the device stepped to each
of its events, the injected faults that belong to the link (delay, disconnect), and control
lines on stdin (`{"inject": NAME, "value": X}`)."""

from __future__ import annotations

import json
import math
import os
import select
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, Protocol

import numpy as np

from firmware_sim import protocol as p
from firmware_sim.board import Board

_MAX_IDLE_S = 0.005  # look at the link and stdin at least this often


class SideLink(Protocol):
    """Another port of the simulated bench the shell serves beside the board's (the power
    stages a host drives directly)."""

    def poll(self, now_ns: int) -> None:
        """What came in up to now, and the bench brought to now."""

    def next_wakeup_ns(self, now_ns: int) -> int:
        """Look again by then."""

    def close(self) -> None:
        """Stop what it runs of its own."""


_SAMPLE_NS = 1_000_000  # the Hall sensors sample the coils' currents every ms…
_PUSH_NS = 250_000  # …and the pull on the sphere follows them on this grid…
_PUSH_A = 1e-3  # …when they moved by more than this


class StagesSide(ABC):
    """Power stages beside a sensor-only board (a SideLink): what reached them applied at its
    time, and on the way their coils' currents to the board's device — every 0.25 ms the pull
    on the sphere (the force held between: held a ms, it lagged the current by 0.5 ms on
    average, a share of a switch's 1–3 ms; it costs the board 2–5 % more of a core), every
    ms the Hall sensors' sample. What the stages did goes to the log."""

    def __init__(self, board: Board) -> None:
        self.board = board
        self._pushed = (math.inf, math.inf)  # (nothing pushed yet: the first always goes)
        self._next_push_ns = 0

    @abstractmethod
    def run_to(self, t_ns: int) -> list[dict[str, Any]]:
        """What reached the stages by t_ns applied at its times, their coils brought to t_ns;
        the log records of what they did."""

    @property
    @abstractmethod
    def currents_A(self) -> tuple[float, float]:
        """The coils' currents now (anterior, posterior), A, signed."""

    def poll(self, now_ns: int) -> None:
        records: list[dict[str, Any]] = []
        times: list[int] = []
        ants: list[float] = []
        posts: list[float] = []
        device = self.board.device
        while self._next_push_ns <= now_ns:
            push_ns = self._next_push_ns
            records += self.run_to(push_ns)
            i_ant, i_post = self.currents_A
            if push_ns % _SAMPLE_NS == 0:
                times.append(push_ns)
                ants.append(i_ant)
                posts.append(i_post)
            if any(
                abs(a - b) > _PUSH_A for a, b in zip((i_ant, i_post), self._pushed, strict=True)
            ):
                self._pushed = (i_ant, i_post)
                device.advance_to(push_ns)
                device.drive_externally(i_ant, i_post)
            self._next_push_ns += _PUSH_NS
        if times:
            device.advance_to(times[-1])
            device.sense_currents(times, ants, posts)
        records += self.run_to(now_ns)
        for record in records:
            self.board.log(record)

    def next_wakeup_ns(self, now_ns: int) -> int:
        return max(now_ns, self._next_push_ns)

    @abstractmethod
    def close(self) -> None:
        """Stop what it runs of its own."""


class BoardShell(ABC):
    """Runs `board` until `stop()` returns True; subclasses move the frames."""

    def __init__(self, board: Board) -> None:
        self.board, self.emit = board, board.log
        self.rng = np.random.default_rng(board.device.settings.seed + 1)  # the injections' own
        self.t0 = time.monotonic_ns()
        self.tx_dropped = 0  # frames (CAN) or bytes (serial) that found no way out
        self._delayed: deque[tuple[int, list[p.Message]]] = deque()
        self._down_until_ns = 0
        self._stdin: int | None = None
        self._control: list[tuple[str, float]] = []
        self.side: SideLink | None = None

    def device_ns(self) -> int:
        return time.monotonic_ns() - self.t0

    # --- what a transport provides ------------------------------------------------------------

    @abstractmethod
    def receive(self, timeout_s: float) -> list[p.Message]:
        """Wait up to timeout_s for host messages."""

    @abstractmethod
    def transmit(self, messages: list[p.Message]) -> None:
        """Send to the host (never blocks: what finds no way out is counted)."""

    @abstractmethod
    def link_down(self) -> None:
        """The injected disconnect begins (the shell sends and hears nothing until link_up)."""

    @abstractmethod
    def link_up(self) -> None:
        """…and ends."""

    def stats(self) -> dict[str, object]:
        return {}

    # --- the loop ------------------------------------------------------------------------------

    def run(self, stop: Callable[[], bool], stdin_fd: int | None = None) -> None:
        board = self.board
        self._stdin = stdin_fd
        board.device.power_on(0)
        while not stop():
            now = self.device_ns()
            self._poll_control(now)
            if self._down_until_ns and now >= self._down_until_ns:
                self._down_until_ns = 0
                self.link_up()
            wake = board.next_wakeup_ns()
            if self._delayed:
                wake = min(wake, self._delayed[0][0])
            if self.side is not None:
                wake = min(wake, self.side.next_wakeup_ns(now))
            timeout = min(max(wake - now, 0) / 1e9, _MAX_IDLE_S)
            if self._down_until_ns:
                time.sleep(timeout)
            else:
                messages = self.receive(timeout)
                if messages and self.side is not None:  # the bench to now before the host's
                    self.side.poll(self.device_ns())  # messages move the device on
                for msg in messages:
                    now = self.device_ns()
                    self.send(board.handle(msg, now), now)
            now = self.device_ns()
            if self.side is not None:
                self.side.poll(now)
            self.send(board.step(now), now)
            self._flush_delayed(now)
        board.device.coils_off()

    def send(self, messages: list[p.Message], now: int) -> None:
        if not messages:
            return
        delay_ns = round(self.board.injection.delay_ms * 1e6)
        if delay_ns > 0:
            self._delayed.append((now + delay_ns, messages))
        elif not self._down_until_ns:
            self.transmit(messages)

    def _flush_delayed(self, now: int) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            messages = self._delayed.popleft()[1]
            if not self._down_until_ns:
                self.transmit(messages)

    # --- control lines on stdin -------------------------------------------------------------

    def _poll_control(self, now: int) -> None:
        fd = self._stdin
        if fd is not None and select.select([fd], [], [], 0)[0]:
            data = os.read(fd, 4096)
            if not data:
                self._stdin = None  # end of file: no more control lines
            for line in data.decode(errors="replace").splitlines():
                try:
                    doc = json.loads(line)
                    name, value = str(doc["inject"]), float(doc.get("value", 1.0))
                    if name not in p.INJECTIONS:
                        raise KeyError(name)
                except (ValueError, KeyError, TypeError) as err:
                    self.emit({"event": "bad_control", "line": line, "error": str(err)})
                    continue
                self._control.append((name, value))
        while self._control:
            self.board.inject(*self._control.pop(0), now)
        inj = self.board.injection
        if inj.disconnect_s > 0 and not self._down_until_ns:
            self.emit({"event": "disconnect", "for_s": inj.disconnect_s, "t": now / 1e9})
            self._down_until_ns = now + round(inj.disconnect_s * 1e9)
            inj.disconnect_s = 0.0
            self.link_down()


@contextmanager
def in_thread(shell: BoardShell) -> Iterator[None]:
    """`shell` runs in a thread of this process meanwhile (tests, benchmarks)."""
    done = threading.Event()
    thread = threading.Thread(target=shell.run, args=(done.is_set,), daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join(5.0)
