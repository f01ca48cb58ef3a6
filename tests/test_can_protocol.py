"""The CAN framing of the board protocol against its DBC (cantools decodes what we encode and
we decode what cantools encodes), round trips within the cuts it makes (µs, u8 sequence
numbers), wrap-around of the µs counts, and fuzzed frames."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import os
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st

from estimator.params import HammerParams
from firmware_sim import can_protocol as c
from firmware_sim import protocol as p
from firmware_sim.can_board import CanBoard, can_board_thread
from firmware_sim.device import DeviceSettings
from hal.can import CanHal, CanTransport
from hal.clock import Wakeup
from hal.link import LinkSettings
from hal.types import CurrentSamples, Event, ImpactEvent, ReflexPolicy

DBC = cantools.database.load_file(Path(c.__file__).with_name("hammer.dbc"))
NOW_NS = 5_000 * 10**9  # the receiver's estimate of device time in these tests
u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
near_ns = st.integers(NOW_NS - 10**9, NOW_NS + 10**9).map(lambda t: t - t % 1000)
speed = st.one_of(st.just(math.nan), st.integers(0, 65_534).map(lambda x: x / 1e3))
t_i = st.one_of(st.just(0), st.integers(1, 2**20 - 2).map(lambda u: u * 1000))  # 0: none

MESSAGES = st.one_of(
    st.builds(p.Hello, u8, u8),
    st.builds(p.Heartbeat, u8),
    st.builds(p.SetReflex, u8, st.just(1), st.integers(1, 2**24 - 1).map(lambda u: u * 1000), u16),
    st.builds(p.SetReflex, u8, st.sampled_from([0, 2]), st.just(0), u16),
    st.builds(p.SetCurrents, u8, u16, u16, st.one_of(st.just(0), near_ns)),
    st.builds(p.Restart, u8, st.integers(0, 2**32 - 1)),
    st.builds(p.Inject, u8, st.integers(0, len(p.INJECTIONS) - 1), st.floats(0, 1e6, width=32)),
    st.builds(p.Ack, u8, u8, near_ns, u8),
    st.builds(p.Nack, u8, u8, st.integers(0, len(p.NACK_CODES) - 1), st.just("")),
    st.builds(p.Fault, st.just(0), near_ns, st.integers(0, len(p.FAULT_CODES) - 1), st.just("")),
    st.builds(
        p.Impact,
        u8,
        near_ns,
        u8,
        st.one_of(st.just(-1), st.integers(0, 10**6).map(lambda u: u * 1000)),
        st.integers(0, 2**24 - 1).map(lambda u: u * 1000),
        speed,
        speed,
        st.integers(0, len(p.DETECTORS) - 1),
        t_i,
        t_i,
    ).flatmap(  # the spring contact: none, or up to 655 ms before the impact, in 10 µs
        lambda m: st.one_of(st.just(0), st.integers(1, 65_534)).map(
            lambda k: dataclasses.replace(m, t_spring_ns=m.t_ns - k * 10_000 if k else 0)
        )
    ),
)


def _decode_all(frames: list[c.Frame]) -> list[p.Message]:
    decoder = c.CanDecoder()
    out = [decoder.decode(i, d, NOW_NS) for i, d in frames]
    assert decoder.errors == {}
    return [m for m in out if m is not None]


def _equal(a: p.Message, b: p.Message) -> bool:
    for name in a.__dataclass_fields__:
        if name == "seq":
            continue  # the sender's frame counter: not on CAN (the bus has its own)
        x, y = getattr(a, name), getattr(b, name)
        if not (x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y))):
            return False
    return True


@given(MESSAGES)
def test_every_message_round_trips_through_its_frames(msg: p.Message) -> None:
    (back,) = _decode_all(c.to_frames(msg))
    assert type(back) is type(msg) and _equal(msg, back), (msg, back)


@given(MESSAGES)
def test_cantools_decodes_what_we_encode_with_the_dbc(msg: p.Message) -> None:
    for can_id, data in c.to_frames(msg):
        frame = DBC.get_message_by_frame_id(can_id)
        assert frame.name == c.FRAMES[can_id][0] and frame.length == len(data)
        values = DBC.decode_message(can_id, data, decode_choices=False, scaling=False)
        assert c.FRAMES[can_id][1].pack(*_ours(frame.name, values)) == data


def _ours(name: str, v: dict[str, int | float]) -> tuple[int | float, ...]:
    """The DBC's signals in the order and split of our struct formats."""

    def split(x: int | float) -> tuple[int, int]:
        return int(x) & 0xFFFF, int(x) >> 16

    table = {
        "Fault": lambda: (v["t_us"], v["code"]),
        "ImpactTime": lambda: (v["t_us"], v["dt_us"]),
        "ImpactInfo": lambda: (v["impact_seq"], *split(v["t_s_us"]), v["v_pre"], v["v_post_prev"]),
        "ImpactSense": lambda: (
            int(v["detector"])
            | int(v["t_i_pre_us"]) << 8
            | int(v["t_i_post_us"]) << 28
            | int(v["spring_before_us"]) << 48,
        ),
        "Ack": lambda: (v["ref"], v["flags"], v["device_us"]),
        "Nack": lambda: (v["ref"], v["code"]),
        "HelloReply": lambda: (v["ref"], v["version"], v["capabilities"], v["i_max"]),
        "Sample": lambda: (v["t_us"], v["i_ant"], v["i_post"]),
        "Hello": lambda: (v["seq"], v["version"]),
        "Heartbeat": lambda: (v["seq"],),
        "SetReflex": lambda: (v["seq"], v["mode"], *split(v["t_s_us"]), v["current"]),
        "SetCurrents": lambda: (v["seq"], v["i_ant"], v["i_post"], *split(v["at_us"])),
        "Restart": lambda: (v["seq"], v["since_seq"]),
        "Inject": lambda: (v["seq"], v["kind"], v["value"]),
    }
    return tuple(table[name]())


def test_physical_values_in_the_dbc_are_the_messages_units() -> None:
    t_ns = NOW_NS + 123_456_000
    impact = p.Impact(
        3, t_ns, 77, 250_000_000, 30_500_000, 1.234, 0.987, 1, 3_601_000, 0, t_ns - 31_250_000
    )
    time_frame, info_frame, sense_frame = c.to_frames(impact)
    sense = DBC.decode_message(*sense_frame)
    assert sense["detector"] == "microphone" and sense["t_i_pre_us"] == 3_601
    assert sense["t_i_post_us"] == 0xFFFFF  # none
    assert sense["spring_before_us"] == 31_250
    info = DBC.decode_message(*info_frame)
    assert info["v_pre"] == pytest.approx(1.234) and info["v_post_prev"] == pytest.approx(0.987)
    assert info["t_s_us"] == 30_500 and info["impact_seq"] == 77
    assert DBC.decode_message(*time_frame)["dt_us"] == 250_000
    sample = c.to_frames(p.Samples(0, NOW_NS, 1_000_000, (15_000,), (-250,)))[0]
    decoded = DBC.decode_message(*sample)
    assert decoded["i_ant"] == pytest.approx(15.0) and decoded["i_post"] == pytest.approx(-0.25)
    reflex = DBC.decode_message(*c.to_frames(p.SetReflex(1, 1, 30_000_000, 15_000))[0])
    assert reflex["mode"] == "partial" and reflex["current"] == pytest.approx(15.0)
    # and the other way: a frame cantools built decodes to our message
    data = DBC.encode_message("SetCurrents", {"seq": 9, "i_ant": 12.5, "i_post": 0.0, "at_us": 0})
    msg = c.CanDecoder().decode(c.ID["SetCurrents"], data, NOW_NS)
    assert msg == p.SetCurrents(9, 12_500, 0, 0)


@pytest.mark.parametrize("offset_s", [-2.0, -0.001, 0.0, 0.001, 2.0])
def test_wrapped_microseconds_unwrap_to_the_nearest_device_time(offset_s: float) -> None:
    for now_ns in (10**9, 4_294 * 10**9, 4_295 * 10**9 + 10**6, 3 * 2**32 * 1000 + 5):
        t_ns = max(now_ns + round(offset_s * 1e9), 0) // 1000 * 1000
        assert c.unwrap_us(c._us(t_ns), now_ns) == t_ns
    # the 24-bit time tag of SetCurrents: 16.7 s either side
    t_ns = NOW_NS + 3_000_000_000
    assert c.unwrap_us(c._us(t_ns) % (1 << 24), NOW_NS, bits=24) == t_ns // 1000 * 1000


@given(st.one_of(st.sampled_from(sorted(c.FRAMES)), st.integers(0, 0x7FF)), st.binary(max_size=8))
def test_random_frames_never_escape_the_decoder(can_id: int, data: bytes) -> None:
    decoder = c.CanDecoder()
    for _ in range(2):  # twice: an ImpactTime then anything
        msg = decoder.decode(can_id, data, NOW_NS)
        assert msg is None or isinstance(msg, p.Message)


def test_an_impact_part_without_the_one_before_is_counted_not_guessed() -> None:
    decoder = c.CanDecoder()
    _, info, sense = c.to_frames(p.Impact(1, NOW_NS, 1, -1, 0, math.nan, math.nan))
    assert decoder.decode(*info, NOW_NS) is None
    assert decoder.errors == {"length": 1}
    assert decoder.decode(*sense, NOW_NS) is None  # nor the sense frame without its info
    assert decoder.errors == {"length": 2}


def test_impact_counts_past_255_come_out_whole() -> None:
    """The frame carries the count's low byte; the host's Restart needs the full count."""
    decoder = c.CanDecoder()
    seen = []
    for k in range(1, 900, 7):  # gaps (lost records) of up to 254 are fine
        out = [
            decoder.decode(i, d, NOW_NS)
            for i, d in c.to_frames(p.Impact(0, NOW_NS, k, 1_000_000, 0, math.nan, math.nan))
        ]
        assert out[:2] == [None, None] and isinstance(out[2], p.Impact)
        seen.append(out[2].impact_seq)
    assert seen == list(range(1, 900, 7))


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_a_run_captured_by_python_can_replays_through_the_decoder(
    suffix: str, tmp_path: Path
) -> None:
    """A CAN session to an in-process board on the virtual bus, every frame in both directions
    written by python-can's logger; the capture read back with can.LogReader decodes to the
    impacts and samples the host received, and to the host's own commands."""
    capture = tmp_path / f"run{suffix}"

    async def session(board: CanBoard) -> tuple[list[Event], int]:
        # the board is a thread of this busy test process: a generous link timeout (and
        # watchdog, below), so that the capture under test is of one driven session
        link = LinkSettings(link_timeout_s=2.0)
        hal = CanHal("virtual", f"capture-{suffix}", link=link, log_path=capture)
        await hal.open()
        await hal.command(ReflexPolicy("partial", 0.03))
        events: list[Event] = []
        for k in range(1200):
            await asyncio.sleep(0.001)
            if k % 10 == 0:
                await hal.heartbeat()
            events += hal.drain()
        await hal.close()
        counts = hal.counters()
        assert counts["reconnects"] == 0, events
        return events + hal.drain(), counts["retransmits"]  # with what came before the close

    patient = DeviceSettings(watchdog_ns=500_000_000)
    with can_board_thread(HammerParams(), "virtual", f"capture-{suffix}", patient) as board:
        events, retransmits = asyncio.run(session(board))
    replayed = c.replay((m.arbitration_id, m.data) for m in can.LogReader(str(capture)))
    live = [(e.seq, e.t_ns, e.dt_ns) for e in events if isinstance(e, ImpactEvent)]
    again = [(m.impact_seq, m.t_ns, m.dt_ns) for m in replayed if isinstance(m, p.Impact)]
    assert len(live) >= 3 and again == live
    n_samples = sum(e.times_ns.size for e in events if isinstance(e, CurrentSamples))
    assert sum(isinstance(m, p.Samples) for m in replayed) == n_samples
    commands = [m for m in replayed if isinstance(m, p.SetReflex)]
    # a retransmit is the same frame again (same seq: CI's busy host once sent partial twice)
    sent = {m.seq: m.mode for m in commands}
    assert list(sent.values()) == [1, 0]  # partial, then off at close
    assert len(commands) - len(sent) <= retransmits
    first_command = next(k for k, m in enumerate(replayed) if isinstance(m, p.SetReflex))
    assert any(isinstance(m, p.Hello) for m in replayed[:first_command])  # (retransmitted
    assert any(isinstance(m, p.HelloReply) for m in replayed[:first_command])  # when late)


def test_an_impacts_last_frame_wakes_the_loop_and_the_samples_do_not() -> None:
    """The Notifier's thread sets the loop's `Wakeup` when an impact's last frame arrives, so
    that the loop drains the impact between ticks, not up to a period later; a sample frame
    (a thousand a second) or an impact's first frames alone leave it asleep."""
    wakeup = Wakeup()
    channel = f"wake-{os.getpid()}"
    transport = CanTransport("virtual", channel, wakeup=wakeup)
    peer = can.Bus(interface="virtual", channel=channel)
    got: list[p.Message] = []

    def send(frames: list[c.Frame]) -> None:
        for can_id, data in frames:
            peer.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    async def go() -> tuple[bool, bool, bool]:
        transport.open(lambda msg, _: got.append(msg), lambda _: None, lambda: NOW_NS)
        assert wakeup.armed  # (the loop waits on it while the link is open)
        try:
            send(c.to_frames(p.Samples(0, NOW_NS, 1_000_000, (1500,), (-20,))))
            after_sample = wakeup.take(0.3)
            impact = c.to_frames(p.Impact(0, NOW_NS, 1, -1, 30_000_000))
            send(impact[:-1])
            before_last = wakeup.take(0.3)
            send(impact[-1:])
            woken = wakeup.take(5.0)
            transport.poll()  # (what the tick's drain does)
            return after_sample, before_last, woken
        finally:
            transport.close()

    try:
        after_sample, before_last, woken = asyncio.run(go())
    finally:
        peer.shutdown()
    assert (after_sample, before_last, woken) == (False, False, True)
    assert not wakeup.armed
    assert [type(m).__name__ for m in got] == ["Samples", "Impact"]
