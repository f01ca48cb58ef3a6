"""Backend `serial`: the bench board over USB serial (pyserial): COBS frames with a CRC-16
(docs/protocol.md). Bytes arrive through the event loop's reader callback and are decoded as
they come; any chunking, any garbage between frames."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable

import serial

from firmware_sim import protocol as p
from hal.base import register
from hal.link import Deliver, LinkHal, LinkSettings, Lost


class SerialTransport:
    seq_mask = 0xFFFF
    counts_frames = True

    def __init__(self, port: str, baud: int = 115200) -> None:
        self.port, self.baud = port, baud
        self.name = f"serial port {port}"
        self.decoder = p.FrameDecoder()
        self._ser: serial.Serial | None = None
        self._deliver: Deliver | None = None
        self._lost: Lost | None = None

    def open(self, deliver: Deliver, lost: Lost, device_now: Callable[[], int]) -> None:
        self.close()
        ser = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0, write_timeout=0.1)
        ser.reset_input_buffer()  # what the board sent while no host listened
        self.decoder.reset()
        self._ser, self._deliver, self._lost = ser, deliver, lost
        asyncio.get_running_loop().add_reader(ser.fileno(), self._on_readable)

    def send(self, msg: p.Message) -> None:
        if self._ser is None:
            raise ConnectionError("not open")
        try:
            self._ser.write(p.encode(msg))
        except serial.SerialException as err:
            raise ConnectionError(str(err)) from None

    def close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(ser.fileno())
            with contextlib.suppress(Exception):
                ser.close()

    def counters(self) -> dict[str, int]:
        return {
            "frames": self.decoder.frames,
            "crc_errors": self.decoder.crc_errors,
            "bad_frames": sum(self.decoder.errors.values()),
        }

    def poll(self) -> None:
        ser = self._ser
        try:
            waiting = ser is not None and ser.in_waiting > 0
        except (serial.SerialException, OSError):
            waiting = True  # the read reports it
        if waiting:
            self._on_readable()

    def _on_readable(self) -> None:
        ser = self._ser
        if ser is None:
            return
        try:
            data = ser.read(max(ser.in_waiting, 1))
        except (serial.SerialException, OSError) as err:
            assert self._lost is not None
            self._lost(f"port failed: {err}")
            return
        t_rx = time.monotonic_ns()
        assert self._deliver is not None
        for msg in self.decoder.feed(data):
            self._deliver(msg, t_rx)


@register("serial")
class SerialHal(LinkHal):
    """The board over USB serial at `port` (a path, or a pyserial URL)."""

    def __init__(self, port: str, baud: int = 115200, link: LinkSettings | None = None) -> None:
        super().__init__(SerialTransport(port, baud), link)
