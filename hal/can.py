"""Backend `can`: the board on a CAN bus (python-can), frames of firmware_sim/can_protocol.py,
described in firmware_sim/hammer.dbc. A python-can Notifier's thread queues received frames
(stamped as they arrive) and wakes the event loop's thread, which decodes them in its next pass
or at the tick's drain, whichever comes first (in the "sleep" wake the pass comes after the
tick); an impact's last frame also sets the loop's `wakeup`, if given, so that the loop drains
it between ticks, not up to a period later. Error frames and bus errors are counted; a failing
bus is a lost link. With `log_path` every frame in both directions goes to a python-can
logger (.blf, .asc, …, by suffix) for replay."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from firmware_sim import can_protocol as cp
from firmware_sim import protocol as p
from hal.base import register
from hal.clock import Wakeup
from hal.link import Deliver, LinkHal, LinkSettings, Lost

_IMPACT_LAST = cp.ID["ImpactSense"]  # an impact's third and last frame


class CanTransport:
    seq_mask = 0xFF
    counts_frames = False  # the bus acknowledges every frame itself

    def __init__(
        self,
        interface: str,
        channel: str,
        bitrate: int = 500_000,
        log_path: Path | None = None,
        wakeup: Wakeup | None = None,
    ) -> None:
        self.interface, self.channel, self.bitrate = interface, channel, bitrate
        self.wakeup = wakeup
        self.name = f"CAN {interface}:{channel}"
        self.log_path = log_path
        self.decoder = cp.CanDecoder()
        self.error_frames = self.bus_errors = 0
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._logger: can.Listener | None = None
        self._deliver: Deliver | None = None
        self._lost: Lost | None = None
        self._device_now: Callable[[], int] = time.monotonic_ns
        self._loop: asyncio.AbstractEventLoop | None = None
        self._inbox: deque[tuple[int, can.Message]] = deque()  # (t_rx, frame) from the thread
        self._failing = False  # the thread has reported a bus error since the open

    def open(self, deliver: Deliver, lost: Lost, device_now: Callable[[], int]) -> None:
        self.close()
        self.decoder.new_session()  # the hello that follows restarts the board's impact count
        try:
            bus = can.Bus(interface=self.interface, channel=self.channel, bitrate=self.bitrate)
        except (can.CanError, OSError, ValueError) as err:
            raise ConnectionError(str(err)) from None
        self._deliver, self._lost, self._device_now = deliver, lost, device_now
        if self.log_path is not None and self._logger is None:  # one capture across reconnects
            self._logger = can.Logger(str(self.log_path))
        self._loop = asyncio.get_running_loop()
        self._inbox.clear()
        self._failing = False
        listeners: list[Any] = [self._queue]  # (not the logger: a notifier stops those)
        self._bus = bus
        self._notifier = can.Notifier(bus, listeners, timeout=0.05)  # its own thread
        self._notifier.add_listener(_ErrorListener(self))
        if self.wakeup is not None:
            self.wakeup.arm(self)

    def send(self, msg: p.Message) -> None:
        bus = self._bus
        if bus is None:
            raise ConnectionError("not open")
        for can_id, data in cp.to_frames(msg):
            frame = can.Message(
                arbitration_id=can_id, data=data, is_extended_id=False, timestamp=time.time()
            )
            try:
                bus.send(frame)
            except can.CanError as err:
                self.bus_errors += 1
                raise ConnectionError(str(err)) from None
            if self._logger is not None:
                self._logger(frame)

    def close(self) -> None:
        if self.wakeup is not None:
            self.wakeup.disarm(self)
        notifier, self._notifier = self._notifier, None
        bus, self._bus = self._bus, None
        if notifier is not None:
            with contextlib.suppress(Exception):
                notifier.stop(timeout=0.2)
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.shutdown()

    def finish(self) -> None:
        """The capture's last frames to disk (at the end of the run)."""
        logger, self._logger = self._logger, None
        if logger is not None:
            logger.stop()

    def counters(self) -> dict[str, int]:
        return {
            "frames": self.decoder.frames,
            "bad_frames": sum(self.decoder.errors.values()),
            "error_frames": self.error_frames,
            "bus_errors": self.bus_errors,
        }

    def _queue(self, frame: can.Message) -> None:
        """(The notifier's thread.)"""
        self._inbox.append((time.monotonic_ns(), frame))
        if frame.arbitration_id == _IMPACT_LAST and self.wakeup is not None:
            self.wakeup.set()
        loop = self._loop
        if loop is not None and len(self._inbox) == 1:  # one wake-up for a burst
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(self.poll)

    def poll(self) -> None:
        inbox = self._inbox
        while inbox:
            t_rx, frame = inbox.popleft()
            self._on_frame(frame, t_rx)

    def _on_frame(self, frame: can.Message, t_rx: int) -> None:
        if self._logger is not None:
            self._logger(frame)
        if frame.is_error_frame:
            self.error_frames += 1
            return
        msg = self.decoder.decode(frame.arbitration_id, frame.data, self._device_now())
        if msg is not None and self._deliver is not None:
            self._deliver(msg, t_rx)

    def on_bus_error(self, exc: Exception) -> None:
        """(The notifier's thread, which goes on reading a failed bus until the link closes
        it: the link learns of the first error on the loop's thread, the rest wait.)"""
        loop = self._loop
        if loop is not None and not self._failing:
            self._failing = True
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._bus_failed, exc)
        time.sleep(0.01)  # not a spin on a bus that raises at once

    def _bus_failed(self, exc: Exception) -> None:
        if self._bus is None:
            return  # closed meanwhile (its reader's errors after a lost link: one is enough)
        self.bus_errors += 1
        if self._lost is not None:
            self._lost(f"bus failed: {exc}")


class _ErrorListener(can.Listener):
    """A bus that raises in the Notifier's reader is a lost link."""

    def __init__(self, transport: CanTransport) -> None:
        self.transport = transport

    def on_message_received(self, msg: can.Message) -> None:
        pass

    def on_error(self, exc: Exception) -> None:
        self.transport.on_bus_error(exc)


@register("can")
class CanHal(LinkHal):
    """The board on CAN: python-can `interface` and `channel` (e.g. socketcan can0; virtual;
    hammer_tcp 127.0.0.1:PORT between processes on one machine)."""

    def __init__(
        self,
        interface: str,
        channel: str,
        bitrate: int = 500_000,
        link: LinkSettings | None = None,
        log_path: Path | None = None,
        wakeup: Wakeup | None = None,
    ) -> None:
        self.can = CanTransport(interface, channel, bitrate, log_path, wakeup)
        super().__init__(self.can, link)

    async def close(self) -> None:
        await super().close()
        self.can.finish()
