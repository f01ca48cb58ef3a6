"""CiA 402 drives in current mode on a CAN bus, simulated: one `canopen` LocalNode per coil
(the object dictionary of cia402_drive.eds), the drive's state machine, its own current loop
and the coupled RL pair of the bench behind the two drives.

What a drive does, as CiA 301 / 402 say (the host's side, hal/cia402.py, shares none of this):
- NMT: boot-up, then pre-operational (SDO only); PDOs only when operational. A drive that
  leaves operational while its output is enabled faults (0x8100: it can no longer be told).
- The state machine from the controlword (0x6040) into the statusword (0x6041): shutdown →
  ready to switch on, switch on → switched on, enable operation → operation enabled, disable
  voltage / quick stop, fault reset on bit 7's rising edge. Only in operation enabled does the
  current follow the target.
- Modes (0x6060): 4 profile torque (a target applies as its RPDO lands), 10 cyclic
  synchronous torque (at the next SYNC); anything else is refused (SDO abort 0x06090030).
  "Torque" is the coil current in per mille of the rated current 0x6075 (15 A), capped by
  the max torque 0x6072.
- RPDO 1 (0x200 + id): controlword, target torque; TPDO 1 (0x180 + id) on every SYNC:
  statusword, torque actual value.
- Heartbeats: its own (0x1017, canopen's producer) and the host's, consumed (0x1016 sub 1:
  producer node in bits 16–23, time in ms in bits 0–15; watched from the first heartbeat
  after it is set). A heartbeat that stops faults the drive (EMCY 0x8130) and its coil is
  driven to 0 A; so does an overcurrent (|i| > 105 % of rated, EMCY 0x2310). A fault stays
  until a fault reset: a restarted host does not re-energise a coil by reconnecting.

The current loop is firmware_sim.coils' PI (its default gains, 20 kHz, noise-free) on both
coils at once (they are coupled), compiled (`pid_pair_advance`). Frames are stamped with the
device time they arrive (the bus's thread) and applied at that time by `run_to`.
"""

from __future__ import annotations

import struct
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
from canopen import SdoAbortedError

from firmware_sim.board import Board
from firmware_sim.coils import CoilParams, pid_pair_advance
from firmware_sim.shell import BoardShell, StagesSide

EDS = Path(__file__).with_name("cia402_drive.eds")
NS = 1_000_000_000
SYNC_ID = 0x80
PROFILE_TORQUE, CYCLIC_TORQUE = 4, 10
EMCY_OVERCURRENT, EMCY_HEARTBEAT, EMCY_COMMUNICATION = 0x2310, 0x8130, 0x8100
RATED_A = 15.0  # 0x6075 (and 0x6076): 1 per mille = 15 mA
OVERCURRENT = 1.05  # of rated
_OFF_A = 0.05  # a faulted drive's coil below this: off (logged as coil_off)…
_OFF_STEP_NS = 100_000  # …found to this
_ABORT_RANGE = 0x06090030  # SDO abort: value range of parameter exceeded

# statusword per state (bits 0–3, 5, 6); bit 4 voltage enabled and bit 9 remote are added
STATUSWORD = {
    "switch_on_disabled": 0x0040,
    "ready_to_switch_on": 0x0021,
    "switched_on": 0x0023,
    "operation_enabled": 0x0027,
    "quick_stop_active": 0x0007,
    "fault": 0x0008,
}
_ENERGISED = ("ready_to_switch_on", "switched_on", "operation_enabled", "quick_stop_active")


def next_state(state: str, control: int) -> str:
    """CiA 402's transition for a controlword (device control commands, bits 0–3 and 7;
    a fault reset's edge is the caller's)."""
    if state == "fault":
        return state
    if not control & 0x2:  # disable voltage: transitions 7, 9, 10, 12
        return "switch_on_disabled"
    if not control & 0x4:  # quick stop: 11, or 7 and 10
        return "quick_stop_active" if state == "operation_enabled" else "switch_on_disabled"
    if not control & 0x1:  # shutdown: 2, 6, 8
        return "ready_to_switch_on" if state != "quick_stop_active" else state
    if not control & 0x8:  # switch on (3) / disable operation (5)
        if state in ("ready_to_switch_on", "operation_enabled"):
            return "switched_on"
        return state
    # switch on and enable operation: 3 + 4, 4, 16
    if state in ("ready_to_switch_on", "switched_on", "quick_stop_active"):
        return "operation_enabled"
    return state


@dataclass
class _Axis:
    """One drive's state (its coil: `coil`, 0 anterior, 1 posterior)."""

    node: canopen.LocalNode
    node_id: int
    coil: int
    state: str = "switch_on_disabled"
    control: int = 0
    mode: int = 0
    target_permille: int = 0
    pending_permille: int | None = None  # cyclic synchronous: from the next SYNC
    max_permille: int = 1000
    error_code: int = 0
    error_register: int = 0
    heartbeat_from: int = 0  # 0x1016: the producer it watches (0: none)…
    heartbeat_ns: int = 0  # …and how long it waits
    heard_ns: int | None = None  # the producer's last heartbeat (None: not watching yet)
    tpdos: int = 0
    off_told: bool = True  # after a fault: the log said its coil reached 0 A

    @property
    def statusword(self) -> int:
        voltage = 0x0010 if self.state in _ENERGISED else 0
        return STATUSWORD[self.state] | voltage | 0x0200

    @property
    def setpoint_A(self) -> float:
        if self.state != "operation_enabled":
            return 0.0
        permille = max(-self.max_permille, min(self.max_permille, self.target_permille))
        return permille * RATED_A / 1000.0


class Cia402Drives:
    """Two drives on `network` (node ids: the anterior coil's, then the posterior's), their
    coils the bench's coupled pair. `clock`: device ns (the frames' stamps); `run_to` applies
    what came and moves the coils on, in the board's thread."""

    def __init__(
        self,
        network: canopen.Network,
        coil: CoilParams,
        clock: Callable[[], int],
        node_ids: tuple[int, int] = (10, 11),
    ) -> None:
        if len(set(node_ids)) != 2 or any(not 1 <= n <= 127 for n in node_ids):
            raise ValueError(f"node_ids = {node_ids!r}: two distinct ids in 1–127")
        self.network, self.coil, self._clock = network, coil, clock
        self._packed = coil.packed()
        self.currents_A = np.zeros(2)
        self._integral, self._volts = np.zeros(2), np.zeros(2)
        self._phase_s = pid_pair_advance(  # (compiled or loaded now, not at the first frame)
            self._packed,
            coil.pid_rate_Hz,
            self.currents_A,
            self._integral,
            self._volts,
            np.zeros(2),
            0.0,
            0.0,
        )
        self.now_ns = 0
        self._lock = threading.Lock()  # the axes: the bus's thread reads them for SDO
        self._inbox: deque[tuple[int, str, int, Any]] = deque()  # (rx ns, kind, node, value)
        self.axes: dict[int, _Axis] = {}
        self._watched: set[int] = set()  # the heartbeat producers subscribed to
        for k, node_id in enumerate(node_ids):
            node = canopen.LocalNode(node_id, str(EDS))
            axis = _Axis(node, node_id, k)
            node.add_read_callback(self._reader(axis))  # type: ignore[no-untyped-call]
            node.add_write_callback(self._writer(axis))  # type: ignore[no-untyped-call]
            network.add_node(node)
            network.subscribe(0x200 + node_id, self._stamped("rpdo", node_id))
            self.axes[node_id] = axis
        network.subscribe(SYNC_ID, self._stamped("sync", 0))

    def power_up(self) -> None:
        """Boot-up messages, then pre-operational."""
        for axis in self.axes.values():
            axis.node.nmt.state = "INITIALISING"
            axis.node.nmt.state = "PRE-OPERATIONAL"

    # --- the bus's thread: stamp, and answer SDO from the axes ----------------------------------

    def _stamped(self, kind: str, node_id: int) -> Callable[[int, bytearray, float], None]:
        def on_frame(can_id: int, data: bytearray, timestamp: float) -> None:
            self._inbox.append((self._clock(), kind, node_id, bytes(data)))

        return on_frame

    def _reader(self, axis: _Axis) -> Callable[..., int | None]:
        def read(index: int, subindex: int, od: Any) -> int | None:
            with self._lock:
                live = {
                    0x6041: axis.statusword,
                    0x6061: axis.mode,
                    0x6077: self._actual_permille(axis),
                    0x6078: self._actual_permille(axis),
                    0x603F: axis.error_code,
                    0x1001: axis.error_register,
                }
            return live.get(index)

        return read

    def _writer(self, axis: _Axis) -> Callable[..., None]:
        def write(index: int, subindex: int, od: Any, data: bytes) -> None:
            value = od.decode_raw(data)
            if index == 0x6060 and value not in (PROFILE_TORQUE, CYCLIC_TORQUE):
                raise SdoAbortedError(_ABORT_RANGE)  # (the drive has no other mode)
            if index == 0x6072 and not 0 <= value <= 1000:
                raise SdoAbortedError(_ABORT_RANGE)
            if index == 0x1016 and subindex == 1:
                producer = (value >> 16) & 0xFF
                if producer and not 1 <= producer <= 127:
                    raise SdoAbortedError(_ABORT_RANGE)
                if producer and producer not in self._watched:
                    self._watched.add(producer)
                    self.network.subscribe(0x700 + producer, self._stamped("heartbeat", producer))
            if index in (0x6040, 0x6060, 0x6071, 0x6072, 0x1016):
                self._inbox.append((self._clock(), f"sdo{index:04X}", axis.node_id, value))

        return write

    # --- the board's thread -----------------------------------------------------------------------

    def run_to(self, t_ns: int) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        while self._inbox and self._inbox[0][0] <= t_ns:
            rx_ns, kind, node_id, value = self._inbox.popleft()
            out += self._advance(rx_ns)
            with self._lock:
                out += self._apply(kind, node_id, value, max(rx_ns, self.now_ns))
        return out + self._advance(t_ns)

    def _apply(self, kind: str, node_id: int, value: Any, t_ns: int) -> list[dict[str, Any]]:
        if kind == "heartbeat":
            for axis in self.axes.values():
                if axis.heartbeat_from == node_id and axis.heartbeat_ns:
                    axis.heard_ns = t_ns
            return []
        if kind == "sync":
            return self._sync()
        axis = self.axes[node_id]
        if kind == "rpdo":
            if axis.node.nmt.state != "OPERATIONAL" or len(value) < 4:
                return []
            control, target = struct.unpack_from("<Hh", value)
            return self._target(axis, target) + self._control(axis, control, t_ns)
        if kind == "sdo6040":
            return self._control(axis, value, t_ns)
        if kind == "sdo6071":
            return self._target(axis, value)
        if kind == "sdo6060":
            axis.mode = value
        elif kind == "sdo6072":
            axis.max_permille = value
        elif kind == "sdo1016":
            axis.heartbeat_from, axis.heartbeat_ns = (
                (value >> 16) & 0xFF,
                (value & 0xFFFF) * 1_000_000,
            )
            axis.heard_ns = None  # watched from its first heartbeat on
        return []

    def _target(self, axis: _Axis, permille: int) -> list[dict[str, Any]]:
        if axis.mode == CYCLIC_TORQUE:
            axis.pending_permille = permille
        else:
            axis.target_permille = permille
        return []

    def _control(self, axis: _Axis, control: int, t_ns: int) -> list[dict[str, Any]]:
        before, rising = axis.state, control & 0x80 and not axis.control & 0x80
        axis.control = control
        if axis.state == "fault":
            if not rising:
                return []
            axis.state, axis.error_code, axis.error_register = "switch_on_disabled", 0, 0
            axis.node.emcy.reset()
        else:
            axis.state = next_state(axis.state, control)
        if axis.state == before:
            return []
        return [{"event": "drive_state", "node": axis.node_id, "state": axis.state, "t": t_ns / NS}]

    def _sync(self) -> list[dict[str, Any]]:
        for node_id, axis in self.axes.items():
            if axis.node.nmt.state != "OPERATIONAL":
                continue
            if axis.pending_permille is not None:
                axis.target_permille, axis.pending_permille = axis.pending_permille, None
            data = struct.pack("<Hh", axis.statusword, self._actual_permille(axis))
            self.network.send_message(0x180 + node_id, data)
            axis.tpdos += 1
        return []

    def _actual_permille(self, axis: _Axis) -> int:
        return round(float(self.currents_A[axis.coil]) / RATED_A * 1000.0)

    def _advance(self, t_ns: int) -> list[dict[str, Any]]:
        """The coils to t_ns, each consumer heartbeat's deadline (and the NMT state, and the
        current's limit) checked on the way."""
        out: list[dict[str, Any]] = []
        while self.now_ns < t_ns:
            with self._lock:
                deadlines = [
                    a.heard_ns + a.heartbeat_ns
                    for a in self.axes.values()
                    if a.heard_ns is not None and a.heartbeat_ns and a.state != "fault"
                ]
                if any(a.state == "fault" and not a.off_told for a in self.axes.values()):
                    # a faulted coil's fall in short steps: its coil_off is stamped when it
                    # crossed, not when this thread next came round (6.4 ms late once, in CI)
                    deadlines.append(self.now_ns + _OFF_STEP_NS)
                step_to = min([t_ns, *[d for d in deadlines if d > self.now_ns]])
                setpoints = np.array([0.0, 0.0])
                for axis in self.axes.values():
                    setpoints[axis.coil] = axis.setpoint_A
            self._phase_s = pid_pair_advance(
                self._packed,
                self.coil.pid_rate_Hz,
                self.currents_A,
                self._integral,
                self._volts,
                setpoints,
                self._phase_s,
                (step_to - self.now_ns) / NS,
            )
            self.now_ns = step_to
            with self._lock:
                out += self._watch(self.now_ns)
        return out

    def _watch(self, t_ns: int) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        for node_id, axis in self.axes.items():
            if axis.state == "fault":
                if not axis.off_told and abs(self.currents_A[axis.coil]) < _OFF_A:
                    axis.off_told = True
                    out.append({"event": "coil_off", "node": node_id, "t": t_ns / NS})
                continue
            if axis.heard_ns is not None and axis.heartbeat_ns:
                since = t_ns - axis.heard_ns
                if since >= axis.heartbeat_ns:
                    out.append(
                        {
                            "event": "heartbeat_timeout",
                            "node": node_id,
                            "producer": axis.heartbeat_from,
                            "since_last_heartbeat_s": since / NS,
                            "t": t_ns / NS,
                        }
                    )
                    out += self._fault(axis, EMCY_HEARTBEAT, 0x11, t_ns)
                    continue
            if abs(self.currents_A[axis.coil]) > OVERCURRENT * RATED_A:
                out += self._fault(axis, EMCY_OVERCURRENT, 0x03, t_ns)
            elif axis.state == "operation_enabled" and axis.node.nmt.state != "OPERATIONAL":
                out += self._fault(axis, EMCY_COMMUNICATION, 0x11, t_ns)
        return out

    def _fault(self, axis: _Axis, code: int, register: int, t_ns: int) -> list[dict[str, Any]]:
        """The output off (its loop drives the coil to 0 A), EMCY out, until a fault reset."""
        axis.state, axis.error_code, axis.error_register = "fault", code, register
        axis.heard_ns, axis.off_told = None, False
        axis.node.emcy.send(code, register)
        return [
            {
                "event": "fault",
                "node": axis.node_id,
                "code": f"0x{code:04X}",
                "current_A": float(self.currents_A[axis.coil]),
                "t": t_ns / NS,
            }
        ]


class Cia402Side(StagesSide):
    """The two drives beside a sensor-only board, on a bus of their own (the shell's
    SideLink): their coils' currents to its device."""

    def __init__(self, drives: Cia402Drives, board: Board, channel: str) -> None:
        super().__init__(board)
        self.drives, self.channel = drives, channel

    def run_to(self, t_ns: int) -> list[dict[str, Any]]:
        return self.drives.run_to(t_ns)

    @property
    def currents_A(self) -> tuple[float, float]:
        return float(self.drives.currents_A[0]), float(self.drives.currents_A[1])

    def close(self) -> None:
        for axis in self.drives.axes.values():
            axis.node.nmt.stop_heartbeat()  # type: ignore[no-untyped-call]
        self.drives.network.disconnect()


def cia402_stages(
    shell: BoardShell,
    interface: str,
    channel: str,
    bitrate: int = 1_000_000,
    node_ids: tuple[int, int] = (10, 11),
) -> tuple[Cia402Side, str]:
    """Two drives on a bus of their own beside the shell's (sensor-only) board, driving its
    coils, and the bus's channel (`hammer_tcp`: served here, port 0 picks a free one);
    OSError if the bus cannot be had."""
    from estimator.bench_coils import Bench

    extra: dict[str, Any] = {"serve": True} if interface == "hammer_tcp" else {}
    try:
        bus = can.Bus(interface=interface, channel=channel, bitrate=bitrate, **extra)
    except (can.CanError, ValueError, ImportError) as err:
        raise OSError(f"the drives' bus {interface}:{channel}: {err}") from None
    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = 0.05  # (its thread ends within this at close)
    network.connect()
    drives = Cia402Drives(network, CoilParams.from_bench(Bench()), shell.device_ns, node_ids)
    drives.power_up()
    # (hammer_tcp names the port it bound; other interfaces' channel_info is prose)
    served = str(bus.channel_info) if interface == "hammer_tcp" else channel
    side = Cia402Side(drives, shell.board, served)
    shell.side = side
    return side, side.channel
