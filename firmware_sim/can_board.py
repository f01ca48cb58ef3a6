"""The board on a CAN bus (python-can): frames of firmware_sim/can_protocol.py. A corrupted
frame is what the bus makes of one, an error frame; dropped frames are gone; a disconnect is
a bus-off: nothing sent or heard for that long."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import can

from estimator.params import HammerParams
from firmware_sim import can_protocol as cp
from firmware_sim import protocol as p
from firmware_sim.board import Board, Injection
from firmware_sim.device import DeviceSettings
from firmware_sim.shell import BoardShell, in_thread


class CanBoard(BoardShell):
    def __init__(self, board: Board, bus: can.BusABC) -> None:
        super().__init__(board)
        board.host_seq_mask = 0xFF  # a CAN frame carries the low byte
        self.bus = bus
        self.decoder = cp.CanDecoder()
        self.error_frames = 0

    def receive(self, timeout_s: float) -> list[p.Message]:
        out: list[p.Message] = []
        frame = self.bus.recv(timeout_s)
        while frame is not None:
            if frame.is_error_frame:
                self.error_frames += 1
            elif self.rng.random() >= self.board.injection.drop_rate:
                msg = self.decoder.decode(frame.arbitration_id, frame.data, self.device_ns())
                if msg is not None:
                    out.append(msg)
            frame = self.bus.recv(0.0)
        return out

    def transmit(self, messages: list[p.Message]) -> None:
        inj = self.board.injection
        for msg in messages:
            for can_id, data in cp.to_frames(msg):
                if inj.drop_rate > 0 and self.rng.random() < inj.drop_rate:
                    continue
                # corrupt_rate is per byte, as on the serial link: a frame of n bytes is hit
                # with 1 − (1 − rate)^n
                hit = 1.0 - (1.0 - inj.corrupt_rate) ** len(data)
                corrupt = inj.corrupt_rate > 0 and self.rng.random() < hit
                frame = (
                    can.Message(is_error_frame=True, arbitration_id=can_id)
                    if corrupt  # the receivers' CRC check fails: the bus signals an error frame
                    else can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
                )
                try:
                    self.bus.send(frame)
                except can.CanError:
                    self.tx_dropped += 1

    def link_down(self) -> None:
        """Bus-off: the node stays on the bus, silent (the shell sees to that)."""

    def link_up(self) -> None:
        """Back from bus-off."""

    def stats(self) -> dict[str, object]:
        return {
            "tx_dropped_frames": self.tx_dropped,
            "rx_errors": self.decoder.errors,
            "error_frames": self.error_frames,
        }


@contextmanager
def can_board_thread(
    params: HammerParams,
    interface: str,
    channel: str,
    settings: DeviceSettings | None = None,
    log: list[dict[str, Any]] | None = None,
) -> Iterator[CanBoard]:
    """A board on a python-can bus, run by a thread of this process (tests, benchmarks). On
    `hammer_tcp` the board serves the bus (channel port 0: a free one, `bus.channel_info`)."""
    settings = settings or DeviceSettings()
    records = log if log is not None else []
    board = Board.warmed_up(params, settings, Injection(), records.append)
    extra: dict[str, Any] = {"serve": True} if interface == "hammer_tcp" else {}
    bus = can.Bus(interface=interface, channel=channel, **extra)
    shell = CanBoard(board, bus)
    try:
        with in_thread(shell):
            yield shell
    finally:
        bus.shutdown()
