"""The SyRen 25's packetized serial (Dimension Engineering; the thesis' power stages, §5.1),
sans-IO: the bytes a host sends, and the host's current loop that chooses them.

A packet is four bytes: the address (128–135, one per stage on a shared TX line), a command,
a 7-bit data byte and the checksum (address + command + data) & 0x7F. The bauding character
0xAA comes first after every power-up or reconnect; until it the stage accepts nothing. The
link is one-way: a stage never answers, so a host cannot know one is there (it learns from the
coil current it measures).

The drive is the 7-bit command (6): data 0 full reverse, 64 stop, 127 full forward, so a step
is V_supply/63 (0.40 V at 25 V: 2.5 A of steady current in a 0.16 Ω coil); the host's current
loop dithers between steps at its rate, and the coil's L/R (10 ms) smooths the ripple to
~ΔV·T/L (0.24 A at 1 kHz). The serial timeout (command 14, data × 100 ms, 0: none) cuts the
output when no packet came for that long; it does not persist across power-up, so it is sent
after every bauding character.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

AUTOBAUD = 0xAA
ADDRESSES = range(128, 136)
FORWARD, BACKWARD = 0, 1  # data 0–127: off to full
DRIVE = 6  # 7-bit drive: 0 full reverse, 64 stop, 127 full forward (7: a second channel)
SERIAL_TIMEOUT = 14  # data × 100 ms; 0 disables it
BAUD = 15  # 1: 2400, 2: 9600, 3: 19200, 4: 38400
RAMPING = 16  # 0: off
COMMANDS = (FORWARD, BACKWARD, DRIVE, 7, SERIAL_TIMEOUT, BAUD, RAMPING)
BAUDS = {1: 2400, 2: 9600, 3: 19200, 4: 38400}
STOP = 64
LINE_BAUD = 38400  # the fastest packetized rate: a packet (40 bits) in 1.04 ms
_NEAR_A = 1.0  # with a horizon, the PI acts within this of the setpoint
STEPS = 63  # drive steps either side of stop (reverse has one more: 0 is clipped to full)


def checksum(address: int, command: int, data: int) -> int:
    return (address + command + data) & 0x7F


def packet(address: int, command: int, data: int) -> bytes:
    """One packet; ValueError naming the field that is out of range."""
    if address not in ADDRESSES:
        raise ValueError(f"address = {address!r}: a SyRen answers to 128–135")
    if command not in COMMANDS:
        raise ValueError(f"command = {command!r}: choose one of {COMMANDS}")
    if not 0 <= data <= 127:
        raise ValueError(f"data = {data!r}: 7 bits, 0–127")
    return bytes((address, command, data, checksum(address, command, data)))


def drive_data(duty: float) -> int:
    """The 7-bit drive byte nearest a duty in [−1, 1] (of the supply voltage)."""
    if not math.isfinite(duty):
        raise ValueError(f"duty = {duty!r}: must be finite")
    return max(0, min(127, STOP + round(max(-1.0, min(1.0, duty)) * STEPS)))


def applied_duty(data: int) -> float:
    """The duty a stage applies for a 7-bit drive byte (0 and 1 both full reverse)."""
    return max(-1.0, (data - STOP) / STEPS)


def start_sequence(address: int, timeout_s: float) -> bytes:
    """What a host sends after every (re)connect: the bauding character, the serial timeout
    (rounded up to 100 ms: never shorter than asked), ramping off, and stop."""
    if not 0.1 <= timeout_s <= 12.7:
        raise ValueError(f"timeout_s = {timeout_s!r}: the stage counts 0.1–12.7 s")
    ticks = math.ceil(round(timeout_s * 10, 9))
    return (
        bytes((AUTOBAUD,))
        + packet(address, SERIAL_TIMEOUT, ticks)
        + packet(address, RAMPING, 0)
        + packet(address, DRIVE, STOP)
    )


@dataclass
class CurrentLoop:
    """The host's loop for one coil on a SyRen: the duty from a current setpoint and the
    measured current, every `period_s`. Feed-forward I·R/V (the steady duty; with
    `horizon_s`, the volts that bring the RL current from where it is to the setpoint in that
    time, V = R·(I − i·e)/(1 − e), e = exp(−R·h/L): the steady one as h grows), a PI on the
    error (Kp = L·ω_c, Ki = R·ω_c/10: the board's loop, firmware_sim.coils), the integrator
    held while the output is saturated (anti-windup). Units: A, Ω, H, V, s."""

    resistance_ohm: float
    inductance_H: float
    supply_V: float
    period_s: float
    bandwidth_Hz: float = 100.0
    horizon_s: float = 0.0
    integral_A_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("resistance_ohm", "inductance_H", "supply_V", "period_s", "bandwidth_Hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} = {value!r}: must be > 0")
        if not (math.isfinite(self.horizon_s) and self.horizon_s >= 0):
            raise ValueError(f"horizon_s = {self.horizon_s!r}: must be >= 0")

    def _gains(self) -> tuple[float, float]:
        """(Kp V/A, Ki V/(A·s))."""
        omega = 2.0 * math.pi * self.bandwidth_Hz
        return self.inductance_H * omega, self.resistance_ohm * omega / 10.0

    def duty(self, setpoint_A: float, measured_A: float) -> float:
        kp, ki = self._gains()
        error = setpoint_A - measured_A
        r = self.resistance_ohm
        if self.horizon_s > 0:
            e = math.exp(-r * self.horizon_s / self.inductance_H)
            feed = r * (setpoint_A - measured_A * e) / (1.0 - e)
        else:
            feed = setpoint_A * r
        if self.horizon_s > 0 and abs(error) > _NEAR_A:
            # far from the setpoint the feed-forward alone: a P term on a large error would
            # make a late tick overshoot (its volts held longer than the horizon allows for)
            return max(-1.0, min(1.0, feed / self.supply_V))
        volts = feed + kp * error + ki * self.integral_A_s
        duty = volts / self.supply_V
        if -1.0 < duty < 1.0 or (duty >= 1.0) != (error > 0):  # not pushing further out
            self.integral_A_s += error * self.period_s
        return max(-1.0, min(1.0, duty))

    def steady_duty(self, setpoint_A: float) -> float:
        """The duty that holds the setpoint once there: I·R and what the integrator learned
        of the coil (a resistance off the model's)."""
        ki = self._gains()[1]
        return (setpoint_A * self.resistance_ohm + ki * self.integral_A_s) / self.supply_V

    def reset(self) -> None:
        self.integral_A_s = 0.0


class SyrenPort:
    """SyRen stages on one serial line (pyserial: a device path or any of its URLs), one
    way: `connect` sends each stage's start sequence (the bauding character once, then each
    address's serial timeout, ramping off and stop), `drive` a duty to a stage, `stop` every
    stage. A stage never answers: `confirmed` stays False here, only the coil current a host
    measures can tell it is there."""

    def __init__(
        self, port: str, addresses: tuple[int, ...] = (128, 129), *, timeout_s: float = 0.1
    ) -> None:
        for address in addresses:
            packet(address, DRIVE, STOP)  # (a bad address is refused before the port opens)
        start_sequence(addresses[0], timeout_s)
        self.port, self.addresses, self.timeout_s = port, addresses, timeout_s
        self.baud = LINE_BAUD
        self.confirmed = False
        self._serial: Any = None

    def connect(self) -> None:
        import serial

        self._serial = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0)
        # the bauding character once for the line, then each stage's settings
        data = bytes((AUTOBAUD,)) + b"".join(
            start_sequence(a, self.timeout_s)[1:] for a in self.addresses
        )
        self._serial.write(data)

    def drive(self, address: int, duty: float) -> int:
        """The nearest 7-bit drive to `duty`; returns the byte sent."""
        data = drive_data(duty)
        self._serial.write(packet(address, DRIVE, data))
        return data

    def drive_many(self, drives: list[tuple[int, float]]) -> list[int]:
        """(address, duty) packets in one write: the UART sends them back to back, each
        applying a packet's time (40 bits) after the one before; returns the bytes sent."""
        data = [drive_data(duty) for _, duty in drives]
        self._serial.write(
            b"".join(packet(a, DRIVE, d) for (a, _), d in zip(drives, data, strict=True))
        )
        return data

    def stop(self) -> None:
        if self._serial is not None:
            self._serial.write(b"".join(packet(a, DRIVE, STOP) for a in self.addresses))

    def close(self) -> None:
        if self._serial is not None:
            try:
                self.stop()
            finally:
                self._serial.close()
                self._serial = None
