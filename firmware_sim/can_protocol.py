"""The board protocol on classic CAN (8 data bytes, 11-bit ids): the same messages as the
serial link (firmware_sim.protocol), framed for a bus. Sans-IO: (id, data) in, messages out.
Every frame is described in firmware_sim/hammer.dbc (tests check the two agree).

Why classic CAN and not CAN FD: every controller and adapter speaks it, and the budget fits
(docs/protocol.md): one current sample per frame at 1 kHz is the bulk of the load. What does
not fit eight bytes is cut to fit: device time is a wrapping u32 of µs (71.6 minutes), which
the receiver unwraps to the value nearest its own estimate of device time; sequence numbers
are u8 (impact counts too: the receiver keeps the full count); an impact takes three frames
(its time, the rest, then its sensing); fault and nack texts are left out.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field

from firmware_sim import protocol as p

US = 1000  # ns
WRAP_US = 1 << 32
NONE_U32 = 0xFFFFFFFF
NONE_U16 = 0xFFFF
NONE_U20 = 0xFFFFF
SPRING_UNIT_NS = 10_000

# id: (name, struct format); lower ids win the bus: faults first, then impacts
FRAMES: dict[int, tuple[str, struct.Struct]] = {
    0x080: ("Fault", struct.Struct("<IB")),
    0x0A0: ("ImpactTime", struct.Struct("<II")),
    0x0A1: ("ImpactInfo", struct.Struct("<BHBHH")),  # seq, t_s_us low 16, high 8, v_pre, v_post
    # detector u8, t_i_pre_us u20, t_i_post_us u20, the spring contact before the impact in
    # 10 µs u16 (bit fields, in the DBC)
    0x0A2: ("ImpactSense", struct.Struct("<Q")),
    0x0C0: ("Ack", struct.Struct("<BBI")),
    0x0C1: ("Nack", struct.Struct("<BB")),
    0x0C2: ("HelloReply", struct.Struct("<BBHH")),
    0x0E0: ("Sample", struct.Struct("<Ihh")),
    0x100: ("Hello", struct.Struct("<BB")),
    0x101: ("Heartbeat", struct.Struct("<B")),
    0x102: ("SetReflex", struct.Struct("<BBHBH")),  # seq, mode, t_s_us low 16, high 8, mA
    0x103: ("SetCurrents", struct.Struct("<BHHHB")),  # seq, mA, mA, at_us low 16, high 8
    0x104: ("Restart", struct.Struct("<BI")),
    0x105: ("Inject", struct.Struct("<BBf")),
}
ID = {name: can_id for can_id, (name, _) in FRAMES.items()}
Frame = tuple[int, bytes]


def _us(t_ns: int) -> int:
    return (t_ns // US) % WRAP_US


def _mm_s(v: float) -> int:
    return NONE_U16 if math.isnan(v) else max(0, min(NONE_U16 - 1, round(v * 1e3)))


def _sense_bits(msg: p.Impact) -> int:
    """ImpactSense's bit fields: a t_i as 20-bit µs (none, 0, or over a second: 0xFFFFF),
    the spring contact as 16 bits of 10 µs before the impact (none or over 655 ms: 0xFFFF)."""
    t_i = [min(t // US, NONE_U20) if t > 0 else NONE_U20 for t in (msg.t_i_pre_ns, msg.t_i_post_ns)]
    before = (msg.t_ns - msg.t_spring_ns) // SPRING_UNIT_NS if msg.t_spring_ns else NONE_U16
    before = NONE_U16 if not 0 <= before < NONE_U16 else before
    return msg.detector | t_i[0] << 8 | t_i[1] << 28 | before << 48


def _pack(name: str, *values: object) -> Frame:
    can_id = ID[name]
    try:
        return can_id, FRAMES[can_id][1].pack(*values)
    except struct.error as err:
        raise p.ProtocolError("value", f"{name}: {err}") from None


def to_frames(msg: p.Message) -> list[Frame]:
    """The CAN frames of one message (sequence numbers cut to u8, times to wrapping µs)."""
    s = msg.seq & 0xFF
    if isinstance(msg, p.Hello):
        return [_pack("Hello", s, msg.host_version)]
    if isinstance(msg, p.Heartbeat):
        return [_pack("Heartbeat", s)]
    if isinstance(msg, p.SetReflex):
        t = msg.t_s_ns // US
        return [_pack("SetReflex", s, msg.mode, t & 0xFFFF, t >> 16, msg.current_mA)]
    if isinstance(msg, p.SetCurrents):
        at = 0 if msg.at_ns == 0 else max(_us(msg.at_ns) % (1 << 24), 1)  # 0 means now
        return [_pack("SetCurrents", s, msg.i_ant_mA, msg.i_post_mA, at & 0xFFFF, at >> 16)]
    if isinstance(msg, p.Restart):
        return [_pack("Restart", s, msg.since_seq)]
    if isinstance(msg, p.Inject):
        return [_pack("Inject", s, msg.kind, msg.value)]
    if isinstance(msg, p.HelloReply):
        return [
            _pack(
                "HelloReply", msg.ref & 0xFF, msg.version, msg.capabilities & 0xFFFF, msg.i_max_mA
            )
        ]
    if isinstance(msg, p.Ack):
        return [_pack("Ack", msg.ref & 0xFF, msg.flags, _us(msg.device_ns))]
    if isinstance(msg, p.Nack):
        return [_pack("Nack", msg.ref & 0xFF, msg.code)]
    if isinstance(msg, p.Fault):
        return [_pack("Fault", _us(msg.t_ns), msg.code)]
    if isinstance(msg, p.Impact):
        dt = NONE_U32 if msg.dt_ns < 0 else min(msg.dt_ns // US, NONE_U32 - 1)
        t_s = min(msg.t_s_ns // US, (1 << 24) - 1)
        return [
            _pack("ImpactTime", _us(msg.t_ns), dt),
            _pack(
                "ImpactInfo",
                msg.impact_seq & 0xFF,
                t_s & 0xFFFF,
                t_s >> 16,
                _mm_s(msg.v_pre),
                _mm_s(msg.v_post_prev),
            ),
            _pack("ImpactSense", _sense_bits(msg)),
        ]
    if isinstance(msg, p.Samples):
        return [
            _pack("Sample", _us(msg.t0_ns + k * msg.period_ns), a, b)
            for k, (a, b) in enumerate(zip(msg.i_ant_mA, msg.i_post_mA, strict=True))
        ]
    raise p.ProtocolError("type", f"{type(msg).__name__} has no CAN frame")


def unwrap_us(wrapped: int, near_ns: int, bits: int = 32) -> int:
    """The device time (ns) whose wrapped µs count is `wrapped`, nearest to near_ns (< 0: no
    estimate yet, the count taken as it is)."""
    if near_ns < 0:
        return wrapped * US
    span = 1 << bits
    near_us = near_ns // US
    base = near_us - (near_us % span)
    candidates = (base - span + wrapped, base + wrapped, base + span + wrapped)
    return max(0, min(candidates, key=lambda c: abs(c - near_us))) * US


def replay(frames: Iterable[tuple[int, bytes | bytearray]]) -> list[p.Message]:
    """The messages of a capture, in order (both directions); device time is unwrapped
    against the latest time decoded so far (the first count taken as it is)."""
    decoder = CanDecoder()
    latest = -1
    out = []
    for can_id, data in frames:
        msg = decoder.decode(can_id, data, latest)
        if msg is None:
            continue
        out.append(msg)
        if isinstance(msg, p.Impact | p.Fault):
            latest = msg.t_ns
        elif isinstance(msg, p.Ack):
            latest = msg.device_ns
        elif isinstance(msg, p.Samples):
            latest = msg.t0_ns
    return out


@dataclass
class CanDecoder:
    """Frames in, messages out. `now_ns` is the receiver's estimate of device time (the host:
    its offset-corrected clock; the board: its own), for unwrapping the µs counts. Bad frames
    are counted by reason and skipped; `decode` never raises."""

    errors: dict[str, int] = field(default_factory=dict)
    frames: int = 0
    _impact_time: tuple[int, int] | None = None  # (t_ns, dt_ns) waiting for its ImpactInfo
    _impact_info: p.Impact | None = None  # …and then for its ImpactSense
    _impact_seq: int = 0  # the last impact's full count (the frame carries its low byte)

    def new_session(self) -> None:
        """The board's impact count starts again (after a hello); the frame counts stay."""
        self._impact_time, self._impact_info, self._impact_seq = None, None, 0

    def decode(self, can_id: int, data: bytes | bytearray, now_ns: int) -> p.Message | None:
        try:
            msg = self._decode(can_id, bytes(data), now_ns)
        except p.ProtocolError as err:
            self.errors[err.reason] = self.errors.get(err.reason, 0) + 1
            return None
        self.frames += 1
        return msg

    def _decode(self, can_id: int, data: bytes, now_ns: int) -> p.Message | None:
        entry = FRAMES.get(can_id)
        if entry is None:
            raise p.ProtocolError("type", f"CAN id {can_id:#05x}")
        name, fmt = entry
        if len(data) != fmt.size:
            raise p.ProtocolError("length", f"{name}: {len(data)} bytes, {fmt.size} expected")
        v = fmt.unpack(data)
        if name == "ImpactTime":
            t_ns = unwrap_us(v[0], now_ns)
            self._impact_time = (t_ns, -1 if v[1] == NONE_U32 else v[1] * US)
            return None
        if name == "ImpactInfo":
            if self._impact_time is None:
                raise p.ProtocolError("length", "ImpactInfo without its ImpactTime")
            (t_ns, dt_ns), self._impact_time = self._impact_time, None
            low, t_lo, t_hi, v_pre, v_post = v
            seq = self._impact_seq = self._impact_seq + ((low - self._impact_seq) & 0xFF)
            pre, post = (math.nan if x == NONE_U16 else x / 1e3 for x in (v_pre, v_post))
            self._impact_info = p.Impact(low, t_ns, seq, dt_ns, (t_lo | t_hi << 16) * US, pre, post)
            return None
        if name == "ImpactSense":
            if self._impact_info is None:
                raise p.ProtocolError("length", "ImpactSense without its ImpactInfo")
            info, self._impact_info = self._impact_info, None
            (bits,) = v
            pre, post = ((bits >> shift) & NONE_U20 for shift in (8, 28))
            before = bits >> 48
            return dataclasses.replace(
                info,
                detector=bits & 0xFF,
                t_i_pre_ns=0 if pre == NONE_U20 else pre * US,
                t_i_post_ns=0 if post == NONE_U20 else post * US,
                t_spring_ns=0 if before == NONE_U16 else info.t_ns - before * SPRING_UNIT_NS,
            ).checked()
        return self._message(name, v, now_ns)

    def _message(self, name: str, v: tuple[int, ...], now_ns: int) -> p.Message:
        msg: p.Message
        if name == "Hello":
            msg = p.Hello(v[0], v[1])
        elif name == "Heartbeat":
            msg = p.Heartbeat(v[0])
        elif name == "SetReflex":
            msg = p.SetReflex(v[0], v[1], (v[2] | v[3] << 16) * US, v[4])
        elif name == "SetCurrents":
            at = v[3] | v[4] << 16
            at_ns = 0 if at == 0 else unwrap_us(at, now_ns, bits=24)
            msg = p.SetCurrents(v[0], v[1], v[2], at_ns)
        elif name == "Restart":
            msg = p.Restart(v[0], v[1])
        elif name == "Inject":
            msg = p.Inject(v[0], v[1], v[2])
        elif name == "HelloReply":
            msg = p.HelloReply(v[0], v[0], v[1], v[2], v[3], now_ns)
        elif name == "Ack":
            msg = p.Ack(v[0], v[0], unwrap_us(v[2], now_ns), v[1])
        elif name == "Nack":
            msg = p.Nack(v[0], v[0], v[1])
        elif name == "Fault":
            msg = p.Fault(0, unwrap_us(v[0], now_ns), v[1], "")
        else:  # Sample
            msg = p.Samples(0, unwrap_us(v[0], now_ns), 1_000_000, (v[1],), (v[2],))
        return msg.checked()  # the same value checks as the serial decoder
