"""The wire protocol's codecs: every message round-trips; random, mutated and chopped bytes
never get anything past the decoders but the documented ProtocolError (or a counted skip)."""

from __future__ import annotations

import binascii
import contextlib
import math
import random

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_sim import protocol as p

u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
u64 = st.integers(0, 2**64 - 1)
f32 = st.floats(width=32)
text = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=16)
mA = st.lists(st.integers(-32768, 32767), min_size=1, max_size=p.SAMPLES_PER_FRAME)

MESSAGES = st.one_of(
    st.builds(p.Hello, u16, st.integers(0, 255)),
    st.builds(p.Heartbeat, u16),
    st.builds(p.SetReflex, u16, st.sampled_from([0, 2]), u32, u16),
    st.builds(p.SetReflex, u16, st.just(1), st.integers(1, 0xFFFFFFFF), u16),
    st.builds(p.SetCurrents, u16, u16, u16, u64),
    st.builds(p.Restart, u16, u32),
    st.builds(p.Inject, u16, st.integers(0, len(p.INJECTIONS) - 1), st.floats(0, 1e6, width=32)),
    st.builds(p.HelloReply, u16, u16, st.integers(0, 255), u32, u16, u64),
    st.builds(p.Ack, u16, u16, u64, st.integers(0, 255)),
    st.builds(p.Nack, u16, u16, st.integers(0, len(p.NACK_CODES) - 1), text),
    st.builds(p.Impact, u16, u64, u32, st.integers(-1, 2**63 - 1), u32, f32, f32),
    mA.flatmap(
        lambda a: st.builds(
            p.Samples,
            u16,
            u64,
            st.integers(1, 0xFFFFFFFF),
            st.just(tuple(a)),
            st.lists(st.integers(-32768, 32767), min_size=len(a), max_size=len(a)).map(tuple),
        )
    ),
    st.builds(p.Fault, u16, u64, st.integers(0, len(p.FAULT_CODES) - 1), text),
)


def _same(a: p.Message, b: p.Message) -> bool:
    """Equal field by field, NaN equal to NaN (the floats drawn are float32 already)."""
    if type(a) is not type(b):
        return False
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if not (x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y))):
            return False
    return True


@given(MESSAGES)
def test_every_message_round_trips_through_one_frame(msg: p.Message) -> None:
    frame = p.encode(msg)
    assert frame.endswith(b"\x00") and frame.count(0) == 1  # one delimiter, nothing else zero
    back = p.decode_frame(frame[:-1])
    assert _same(msg, back), (msg, back)


@given(st.lists(MESSAGES, min_size=1, max_size=8), st.integers(1, 17))
def test_a_stream_decodes_the_same_in_any_chunking(msgs: list[p.Message], chunk: int) -> None:
    data = b"".join(p.encode(m) for m in msgs)
    decoder = p.FrameDecoder()
    out = []
    for k in range(0, len(data), chunk):
        out += decoder.feed(data[k : k + chunk])
    assert len(out) == len(msgs) and all(_same(a, b) for a, b in zip(msgs, out, strict=True))
    assert decoder.errors == {}


@given(st.binary(max_size=400))
def test_random_bytes_raise_only_the_protocol_error(data: bytes) -> None:
    try:
        p.decode_frame(data)
    except p.ProtocolError as err:
        assert err.reason in ("cobs", "crc", "length", "type", "value")
    decoder = p.FrameDecoder()
    decoder.feed(data)  # never raises
    decoder.feed(b"\x00")


@given(MESSAGES, st.data())
def test_mutated_frames_are_rejected_or_decode_to_a_message(
    msg: p.Message, data: st.DataObject
) -> None:
    frame = bytearray(p.encode(msg)[:-1])
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["flip", "insert", "delete", "replace"]))
        k = data.draw(st.integers(0, max(len(frame) - 1, 0)))
        if op == "flip" and frame:
            frame[k] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "insert":
            frame.insert(k, data.draw(st.integers(0, 255)))
        elif op == "delete" and len(frame) > 1:
            del frame[k]
        elif frame:
            frame[k] = data.draw(st.integers(0, 255))
    with contextlib.suppress(p.ProtocolError):
        assert isinstance(p.decode_frame(bytes(frame)), p.Message)


def test_every_single_bit_error_in_a_frame_body_is_caught_by_the_crc() -> None:
    msg = p.Impact(7, 123_456_789, 42, 250_000_000, 30_500_000, 1.25, 0.9)
    body = p.encode(msg)
    raw = bytearray(p.cobs.decode(body[:-1]))
    for bit in range(8 * len(raw)):
        bad = bytearray(raw)
        bad[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(p.ProtocolError, match="crc"):
            p.decode_frame(p.cobs.encode(bytes(bad)))


def test_the_crc_is_crc16_ccitt_false() -> None:
    assert p.crc16(b"123456789") == 0x29B1  # the catalogue's check value
    assert p.crc16(b"123456789") == binascii.crc_hqx(b"123456789", 0xFFFF)


def test_the_decoder_resynchronises_after_garbage_and_counts_it() -> None:
    rng = random.Random(3)
    good = [p.Heartbeat(k) for k in range(50)]
    stream = bytearray()
    corrupted = 0
    for m in good:
        frame = bytearray(p.encode(m))
        if m.seq % 5 == 0:  # a flipped bit inside every fifth frame
            frame[rng.randrange(len(frame) - 1)] ^= 0x10
            corrupted += 1
        stream += frame + bytes(rng.randrange(1, 256) for _ in range(rng.randrange(0, 9)))
        stream += b"\x00"  # noise ends at a delimiter, as a line does after a glitch
    decoder = p.FrameDecoder()
    out = decoder.feed(bytes(stream))
    assert [m.seq for m in out] == [m.seq for m in good if m.seq % 5]
    assert sum(decoder.errors.values()) >= corrupted  # noise frames count too
    assert decoder.frames == len(out)


def test_an_endless_frame_is_dropped_not_buffered() -> None:
    decoder = p.FrameDecoder()
    decoder.feed(b"\x01" * 10_000)
    assert decoder.errors.get("length", 0) >= 1
    assert decoder.feed(p.encode(p.Heartbeat(9))) == [p.Heartbeat(9)]


def test_values_out_of_range_are_refused_on_both_sides() -> None:
    with pytest.raises(p.ProtocolError, match="value"):
        p.encode(p.SetCurrents(1, -5, 0, 0))
    bad_mode = p.cobs.encode(_body(p.SetReflex.TYPE, b"\x07" + bytes(6)))
    with pytest.raises(p.ProtocolError, match="mode 7"):
        p.decode_frame(bad_mode)
    with pytest.raises(p.ProtocolError, match="type"):
        p.decode_frame(p.cobs.encode(_body(0x7F, b"")))


def _body(kind: int, payload: bytes) -> bytes:
    body = p._HEADER.pack(kind, 1) + payload
    return body + p._CRC.pack(p.crc16(body))


def test_a_reply_received_again_is_a_repeat_not_a_wrapped_gap() -> None:
    """The board answers a retransmitted command with the reply frames it sent the first
    time, their own seq included. The host counts such a frame as a repeat; it counted it as
    65,535 lost frames (seen once in a clean-clone HIL run under load)."""
    from hal.link import LinkHal, frames_missed

    assert frames_missed(7, 8, 0xFFFF) == 0
    assert frames_missed(7, 10, 0xFFFF) == 2
    assert frames_missed(0xFFFF, 0, 0xFFFF) == 0  # the u16 wraps
    assert frames_missed(0xFFFE, 1, 0xFFFF) == 2
    assert frames_missed(8, 8, 0xFFFF) is None  # the same frame again
    assert frames_missed(8, 5, 0xFF) is None  # an older one

    class Pty:  # the transport as far as counting goes
        name, seq_mask, counts_frames = "serial port test", 0xFFFF, True

        def counters(self) -> dict[str, int]:
            return {}

    hal = LinkHal(Pty())  # type: ignore[arg-type]
    acks = [p.Ack(seq, ref, 1_000 * seq) for seq, ref in ((41, 3), (42, 4), (42, 4), (45, 5))]
    for k, ack in enumerate(acks):
        hal._on_message(ack, 10_000 * k)
    assert hal.counters()["repeats"] == 1
    assert hal.counters()["frames_lost"] == 2  # 43 and 44
