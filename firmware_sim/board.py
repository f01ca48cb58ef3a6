"""The board's firmware on top of the simulated device: commands in, events out, in messages.

No ports here (the shells in firmware_sim.serial_board own them): `handle` answers one host
message, `step` brings the device to a time and returns what it reports. Device time is ns
since the board powered on. The board keeps running across host sessions: a Hello starts a
new one (coils off, watchdog fed, a power-stage trip cleared).
"""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from estimator.bench_coils import I_MAX_A
from estimator.params import HammerParams
from firmware_sim import protocol as p
from firmware_sim.device import DeviceSettings, SimDevice

Log = Callable[[dict[str, Any]], None]
# host sequence numbers within which a command seen again is a retransmission: the host
# retries within ~80 ms, while heartbeats (every 5 ms) and a few commands go by
RETRANSMIT_WINDOW = 32
_COIL_OUTPUTS = frozenset({"reflex_partial", "reflex_ideal", "coil_command", "timed_command"})
_NO_WATCHDOG_NS = 2**62


@dataclass
class Injection:
    """What firmware_sim is told to do wrong (flags, or Inject over the link)."""

    corrupt_rate: float = 0.0  # per byte, both directions: one bit flipped
    drop_rate: float = 0.0  # per byte, both directions
    delay_ms: float = 0.0  # every frame to the host held this long
    disconnect_s: float = 0.0  # the port goes away for this long (once, when set)
    stuck_laser: bool = False  # the beam reads blocked: no laser speeds
    miss_rate: float = 0.0  # impacts the microphone misses
    power_trip: bool = False  # the power stage trips (once, when set)

    def set(self, name: str, value: float) -> None:
        current = getattr(self, name)
        setattr(self, name, bool(value) if isinstance(current, bool) else float(value))


class Board:
    def __init__(
        self,
        params: HammerParams,
        settings: DeviceSettings,
        injection: Injection,
        log: Log,
        sensor_only: bool = False,
    ) -> None:
        # sensor-only: the power stages are driven by the host directly (their own dead-men
        # cut them), so the board has no coil outputs and its watchdog nothing to zero
        self.sensor_only = sensor_only
        if sensor_only:
            settings = dataclasses.replace(settings, watchdog_ns=_NO_WATCHDOG_NS)
        self.device = SimDevice(params, settings)
        self.device.sensed_externally = sensor_only
        self.injection = injection
        self.log = log
        self.power_tripped = False
        self._seq = 0
        self.host_seq_mask = 0xFFFF  # the host's sequence numbers wrap here (CAN: 0xFF)
        # the replies to the host's recent commands, to answer a retransmission again
        self._answered: OrderedDict[tuple[int, int], list[p.Message]] = OrderedDict()
        self._newest_host_seq: int | None = None
        self._laser_flagged = False
        self._mode = "off"

    @property
    def capabilities(self) -> frozenset[str]:
        """What this board has: everything, and the probe row's positions when it has one."""
        position = self.device.settings.position.enabled
        out = frozenset(c for c in p.CAPABILITIES if c != "position" or position)
        return out - _COIL_OUTPUTS if self.sensor_only else out

    @classmethod
    def warmed_up(
        cls,
        params: HammerParams,
        settings: DeviceSettings,
        injection: Injection,
        log: Log,
        sensor_only: bool = False,
    ) -> Board:
        """A board whose plant is compiled: ready before any host can reach it."""
        board = cls(params, settings, injection, log, sensor_only)
        board.device.warm_up()
        return board

    def inject(self, name: str, value: float, t_ns: int) -> None:
        """Fault injection: one of protocol.INJECTIONS from now on."""
        if name == "knock":  # an event, not a setting
            self.device.knock(value)
        else:
            self.injection.set(name, value)
        if name == "miss_rate":
            self.device.settings = dataclasses.replace(self.device.settings, miss_rate=value)
        self.log({"event": "inject", "kind": name, "value": value, "t": t_ns / 1e9})

    def next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFF
        return self._seq

    # --- host messages ------------------------------------------------------------------------

    def handle(self, msg: p.Message, t_ns: int) -> list[p.Message]:
        """The replies to one host message. A command seen again within the last
        RETRANSMIT_WINDOW sequence numbers is answered again, not executed again: the host
        retransmits when an ack is lost, and other commands may have come in between (it
        pipelines them). A hello begins a new session and forgets the old one's answers."""
        key = (msg.TYPE, msg.seq)
        mask = self.host_seq_mask
        newest = self._newest_host_seq
        if newest is None or 0 < (msg.seq - newest) & mask <= mask // 2:
            self._newest_host_seq = msg.seq
        recent = newest is not None and (newest - msg.seq) & mask < RETRANSMIT_WINDOW
        if isinstance(msg, p.Hello):
            self._answered.clear()
        elif recent and key in self._answered:
            return self._answered[key]
        self.device.advance_to(t_ns)
        replies = self._execute(msg, t_ns)
        if not isinstance(msg, p.Heartbeat | p.Hello):
            self._answered[key] = replies
            while len(self._answered) > 2 * RETRANSMIT_WINDOW:
                self._answered.popitem(last=False)
        return replies

    def _execute(self, msg: p.Message, t_ns: int) -> list[p.Message]:
        dev = self.device
        if isinstance(msg, p.Hello):
            dev.coils_off()
            dev.heartbeat()
            dev.new_session()  # (CAN carries the count's low byte: both ends start from 0)
            self.power_tripped = False
            self.log({"event": "host_hello", "t": t_ns / 1e9, "host_version": msg.host_version})
            caps = sum(1 << i for i, c in enumerate(p.CAPABILITIES) if c in self.capabilities)
            i_max_mA = round(I_MAX_A * 1e3)
            reply = p.HelloReply(self.next_seq(), msg.seq, p.PROTOCOL_VERSION, caps, i_max_mA, t_ns)
            return [reply]
        if isinstance(msg, p.Heartbeat):
            dev.heartbeat()
            return [self._ack(msg, t_ns)]
        if isinstance(msg, p.Inject):
            self.inject(p.INJECTIONS[msg.kind], msg.value, t_ns)
            return [self._ack(msg, t_ns)]
        if not isinstance(msg, p.SetReflex | p.SetCurrents | p.Restart):
            return [self._nack(msg, "unknown_command", type(msg).__name__)]
        off = isinstance(msg, p.SetReflex) and msg.mode == 0
        if self.sensor_only:
            if off:
                return [self._ack(msg, t_ns)]
            detail = "sensor-only board: the host drives the power stages"
            return [self._nack(msg, "unknown_command", detail)]
        if not off and (dev.tripped or self.power_tripped):
            why = "power stage tripped" if self.power_tripped else "watchdog tripped"
            return [self._nack(msg, "tripped", why)]
        result = False
        if isinstance(msg, p.SetReflex):
            if off:
                dev.coils_off()
            else:
                dev.set_reflex(p.MODES[msg.mode], msg.t_s_ns / 1e9, msg.current_mA / 1e3)
        elif isinstance(msg, p.SetCurrents):
            at = msg.at_ns if msg.at_ns > 0 else None
            dev.set_currents(msg.i_ant_mA / 1e3, msg.i_post_mA / 1e3, at)
        else:
            result = dev.restart(msg.since_seq)
        self._note_mode(t_ns)
        return [self._ack(msg, t_ns, result)]

    def _ack(self, msg: p.Message, t_ns: int, result: bool = False) -> p.Ack:
        flags = (1 if self.device.mode == "off" else 0) | (2 if result else 0)
        return p.Ack(self.next_seq(), msg.seq, t_ns, flags)

    def _nack(self, msg: p.Message, code: str, detail: str) -> p.Nack:
        return p.Nack(self.next_seq(), msg.seq, p.NACK_CODES.index(code), detail)

    def _note_mode(self, t_ns: int) -> None:
        if self.device.mode != self._mode:
            self._mode = self.device.mode
            self.log({"event": "mode", "mode": self._mode, "t": t_ns / 1e9})

    # --- device time ----------------------------------------------------------------------------

    def next_wakeup_ns(self) -> int:
        """Nothing happens on the device before this (device ns)."""
        return self.device.quiet_until_ns

    def step(self, t_ns: int) -> list[p.Message]:
        """The device to t_ns; the impacts, faults and sample batches it reports."""
        dev = self.device
        out: list[p.Message] = []
        if self.injection.power_trip:
            self.injection.power_trip = False
            dev.advance_to(t_ns)
            dev.coils_off()
            self.power_tripped = True
            out.append(self._fault(t_ns, "power_stage_trip", "power stage overtemperature"))
            self.log({"event": "power_stage_trip", "t": t_ns / 1e9})
        due = dev.quiet_until_ns
        # an event due: advance to it alone and report it before the work that follows it
        dev.advance_to(due if dev.now_ns < due <= t_ns else t_ns)
        impacts, faults, (times, i_ant, i_post) = dev.drain()
        for f in faults:
            if f.code == "watchdog_trip":  # the silence as the board's loop measured it
                since = (t_ns - dev.tripped_on_heartbeat_ns) / 1e9
                self.log(
                    {
                        "event": "watchdog_trip",
                        "since_heartbeat_s": since,
                        "t": f.t_ns / 1e9,
                        "t_detected": t_ns / 1e9,
                    }
                )
            code = f.code if f.code in p.FAULT_CODES else "other"
            out.append(self._fault(f.t_ns, code, f.detail))
        stuck = self.injection.stuck_laser
        if stuck and impacts and not self._laser_flagged:
            out.append(self._fault(t_ns, "laser_stuck", "the laser beam never clears"))
        self._laser_flagged = stuck and (self._laser_flagged or bool(impacts))
        for i in impacts:
            v_pre = math.nan if stuck or i.v_pre is None else i.v_pre
            v_post = math.nan if stuck or i.v_post_prev is None else i.v_post_prev
            out.append(
                p.Impact(
                    self.next_seq(),
                    i.t_ns,
                    i.seq & 0xFFFFFFFF,
                    -1 if i.dt_ns is None else i.dt_ns,
                    round(i.t_s * 1e9),
                    v_pre,
                    v_post,
                    p.DETECTORS.index(i.detector),
                    0 if stuck or i.t_i_pre is None else round(i.t_i_pre * 1e9),
                    0 if stuck or i.t_i_post is None else round(i.t_i_post * 1e9),
                    0 if i.t_spring is None else round(i.t_spring * 1e9),
                )
            )
        for k in range(0, times.size, p.SAMPLES_PER_FRAME):
            chunk = slice(k, k + p.SAMPLES_PER_FRAME)
            out.append(
                p.Samples(
                    self.next_seq(),
                    int(times[k]),
                    1_000_000,
                    tuple(_mA(i_ant[chunk])),
                    tuple(_mA(i_post[chunk])),
                )
            )
        fixes = dev.drain_positions()
        if fixes is not None:
            out += _position_frames(self.next_seq, fixes.t_ns, fixes.z_m, fixes.good)
        self._note_mode(t_ns)
        return out

    def _fault(self, t_ns: int, code: str, detail: str) -> p.Fault:
        return p.Fault(self.next_seq(), t_ns, p.FAULT_CODES.index(code), detail)


def _position_frames(
    next_seq: Callable[[], int], t_ns: Any, z_m: Any, good: Any
) -> list[p.Message]:
    """Fixes as PositionSamples frames: up to SAMPLES_PER_FRAME evenly spaced ones each (a
    gap in the ticks starts a new frame)."""
    out: list[p.Message] = []
    times = t_ns.tolist()
    z = [p.NO_FIX_NM if math.isnan(v) else round(v * 1e9) for v in z_m.tolist()]
    flags = good.tolist()
    k = 0
    while k < len(times):
        period = times[k + 1] - times[k] if k + 1 < len(times) else 1_000_000
        end = k + 1
        while end < len(times) and end - k < p.SAMPLES_PER_FRAME:
            if times[end] - times[end - 1] != period:
                break
            end += 1
        mask = sum(1 << i for i, g in enumerate(flags[k:end]) if g)
        out.append(p.PositionSamples(next_seq(), times[k], period, mask, tuple(z[k:end])))
        k = end
    return out


def _mA(currents: Any) -> list[int]:
    return [max(-32768, min(32767, round(i * 1e3))) for i in currents.tolist()]
