"""SyRen 25 stages on one serial line, simulated: the bytes decoded as the datasheet says,
and each stage's duty × supply voltage applied to its coil (the bench's coupled RL pair of
firmware_sim.coils: [L M; M L]·di/dt = V − R·i, propagated exactly between changes).

Decoding (the format: hal/syren.py): nothing is accepted before the bauding character
0xAA; after it a byte ≥ 128 starts a packet, three bytes ≤ 127 complete it, a byte ≥ 128 in
between starts over; a bad checksum or another address is ignored. The serial timeout, once
set, cuts a stage's output when no packet of its own came for that long (reported once, as
`serial_timeout`); a power-up forgets the bauding and the timeout.

With `baud`, the line carries bytes as a UART does: ten bits each (start, 8 data, stop), one
after another, so a byte counts from when its stop bit lands — a packet at 38400 baud takes
1.04 ms, and bytes written together go out back to back (what a host can time by: the second
of two packets applies 1.04 ms after the first, however the host is scheduled). Without it
every byte applies when fed (the decoder's own tests).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_sim.coils import CoilParams, rl_step

NS = 1_000_000_000
# the datasheet's, written out here: the board side shares no code with the host's driver
# (hal/syren.py), so each checks the other
AUTOBAUD = 0xAA
ADDRESSES = range(128, 136)
FORWARD, BACKWARD, DRIVE, SERIAL_TIMEOUT = 0, 1, 6, 14


@dataclass
class _Stage:
    address: int
    duty: float = 0.0
    timeout_ns: int = 0  # 0: none
    last_packet_ns: int = 0
    cut: bool = False  # the timeout cut the output (until the next drive)
    packets: int = 0


@dataclass
class SyrenLine:
    """Stages at `addresses` sharing one TX line, each driving one coil of the pair (the
    first address the anterior coil, the second the posterior). Times: device ns."""

    coil: CoilParams
    supply_V: float = 25.0
    addresses: tuple[int, ...] = (128, 129)
    baud: int | None = None  # None: each byte applies when fed
    currents_A: np.ndarray = field(default_factory=lambda: np.zeros(2))
    bauded: bool = False
    now_ns: int = 0
    bad_checksums: int = 0
    ignored_bytes: int = 0
    _stages: dict[int, _Stage] = field(default_factory=dict)
    _partial: list[int] = field(default_factory=list)
    _wire: deque[tuple[int, int]] = field(default_factory=deque)  # (its stop bit, ns; byte)
    _wire_free_ns: int = 0

    def __post_init__(self) -> None:
        if len(self.addresses) != 2 or any(a not in ADDRESSES for a in self.addresses):
            raise ValueError(f"addresses = {self.addresses!r}: two of 128–135, one per coil")
        self._stages = {a: _Stage(a) for a in self.addresses}

    def power_up(self, t_ns: int) -> None:
        """The stages come up: stopped, waiting for the bauding character, no timeout."""
        self.advance(t_ns)
        self._wire.clear()
        self.bauded = False
        self._partial.clear()
        self._stages = {a: _Stage(a) for a in self.addresses}

    def feed(self, data: bytes, t_ns: int) -> list[dict[str, Any]]:
        """Bytes onto the line at t_ns; what the stages did up to t_ns (a record per change of
        drive or setting): with `baud`, a byte counts once its ten bits are through."""
        if self.baud is None:
            out = self.advance(t_ns)
            for byte in data:
                out += self._byte(byte, t_ns)
            return out
        byte_ns = round(10 * NS / self.baud)
        done = max(t_ns, self._wire_free_ns)
        for byte in data:
            done += byte_ns
            self._wire.append((done, byte))
        self._wire_free_ns = done
        return self.advance(t_ns)

    def _byte(self, byte: int, t_ns: int) -> list[dict[str, Any]]:
        if not self.bauded:
            if byte == AUTOBAUD:
                self.bauded = True
            else:
                self.ignored_bytes += 1
            return []
        if byte >= 128:
            if self._partial:
                self.ignored_bytes += len(self._partial)
            self._partial = [byte]
            return []
        if not self._partial:
            self.ignored_bytes += 1
            return []
        self._partial.append(byte)
        if len(self._partial) < 4:
            return []
        address, command, value, check = self._partial
        self._partial = []
        if check != (address + command + value) & 0x7F:
            self.bad_checksums += 1
            return []
        if address not in self._stages:
            return []
        record = self._apply(self._stages[address], command, value, t_ns)
        return [] if record is None else [record]

    def _apply(self, stage: _Stage, command: int, value: int, t_ns: int) -> dict[str, Any] | None:
        stage.last_packet_ns = t_ns
        stage.packets += 1
        if command in (FORWARD, BACKWARD, DRIVE):
            if command == DRIVE:
                duty = max(-1.0, (value - 64) / 63)  # 64 stop, 127 full forward, 0 full reverse
            else:
                duty = (1.0 if command == FORWARD else -1.0) * value / 127.0
            changed = duty != stage.duty or stage.cut
            stage.duty, stage.cut = duty, False
            if not changed:  # (a host resends its drive every tick: the log says what changed)
                return None
            return {
                "event": "drive",
                "address": stage.address,
                "duty": duty,
                "volts": duty * self.supply_V,
                "t": t_ns / NS,
            }
        if command == SERIAL_TIMEOUT:
            stage.timeout_ns = value * 100_000_000
            return {"event": "timeout_set", "address": stage.address, "timeout_s": value / 10}
        return None  # baud, ramping: nothing this model changes

    def advance(self, t_ns: int) -> list[dict[str, Any]]:
        """The coils to t_ns, the bytes whose bits are through by then decoded at their
        times, each stage's timeout checked on the way (at its own time)."""
        out: list[dict[str, Any]] = []
        while self._wire and self._wire[0][0] <= t_ns:
            done, byte = self._wire.popleft()
            out += self._run_to(done)
            out += self._byte(byte, done)
        return out + self._run_to(t_ns)

    def _run_to(self, t_ns: int) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        while self.now_ns < t_ns:
            deadlines = [d for d in map(_deadline_ns, self._stages.values()) if d is not None]
            step_to = min([t_ns, *[d for d in deadlines if d > self.now_ns]])
            self._propagate((step_to - self.now_ns) / NS)
            self.now_ns = step_to
            for st in self._stages.values():
                deadline = _deadline_ns(st)
                if deadline is None or self.now_ns < deadline:
                    continue
                st.duty, st.cut = 0.0, True
                out.append(
                    {
                        "event": "serial_timeout",
                        "address": st.address,
                        "since_last_packet_s": (self.now_ns - st.last_packet_ns) / NS,
                        "t": self.now_ns / NS,
                    }
                )
        return out

    def _propagate(self, dt: float) -> None:
        if dt > 0.0:
            volts = np.array([self._stages[a].duty * self.supply_V for a in self.addresses])
            self.currents_A = rl_step(self.coil, self.currents_A, volts, dt)

    def duty(self, address: int) -> float:
        return self._stages[address].duty


def _deadline_ns(stage: _Stage) -> int | None:
    """When the stage's timeout cuts its output (None: no timeout, or nothing to cut)."""
    if not stage.timeout_ns or stage.cut or stage.duty == 0.0:
        return None
    return stage.last_packet_ns + stage.timeout_ns
