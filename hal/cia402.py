"""CiA 402 drives in current (profile torque) mode over CANopen, the host's side (the `canopen`
package: its SDO client, NMT, the network's listeners), one drive per coil, and their stage
thread (`DriveLoop`) for the direct backend.

At connect (`Cia402Port.connect`, blocking: SDO): all nodes pre-operational; each drive
checked by what it says it is (0x1000 device type profile 402, 0x6502 profile torque, its
PDO 1 mappings as this driver sends and reads them — refused by name otherwise); mode 4,
max torque capped at I_max, its heartbeat producer (0x1017) and its consumer of the host's
(0x1016: the dead-man — a host that stops for `timeout_s` faults the drive, whose loop
drives the coil to 0 A); a fault reset if it is in fault; NMT start; then shutdown → switch
on → enable operation, each confirmed in the statusword (the host beating while it waits:
on a slow bus the enable outlasts the dead-man it has just armed).

Running: RPDO 1 (controlword, target ‰ of the rated current) when a setpoint changes (and
every 20 ms), SYNC every tick, the host's heartbeat every 20 ms — all from the stage thread,
so that the drives' dead-man watches the thread that drives them. TPDO 1 (statusword,
current) comes back on each SYNC; an EMCY, a statusword in fault or a drive's heartbeat
that stops is a fault (`faults()`), which the backend reports as `power_stage_trip`.

Unlike a SyRen the drive runs the current loop itself: a switch is one frame per coil, and
the coil turns over as fast as its supply allows (L·ΔI/V: 1 ms for 15 A at 25 V).
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable

import can
import canopen
from canopen import SdoAbortedError, SdoCommunicationError

from estimator.bench_coils import I_MAX_A, Bench, CoilCircuit
from hal.direct import ReflexThread

NS = 1_000_000_000
SYNC_ID = 0x80
SHUTDOWN, SWITCH_ON, ENABLE_OPERATION, FAULT_RESET = 0x0006, 0x0007, 0x000F, 0x0080
PROFILE_TORQUE = 4
RPDO1_MAP = (0x60400010, 0x60710010)  # controlword, target torque
TPDO1_MAP = (0x60410010, 0x60770010)  # statusword, torque actual value
_STATES = (  # CiA 402 statusword: (mask, value, state)
    (0x4F, 0x00, "not_ready_to_switch_on"),
    (0x4F, 0x40, "switch_on_disabled"),
    (0x6F, 0x21, "ready_to_switch_on"),
    (0x6F, 0x23, "switched_on"),
    (0x6F, 0x27, "operation_enabled"),
    (0x6F, 0x07, "quick_stop_active"),
    (0x4F, 0x0F, "fault_reaction_active"),
    (0x4F, 0x08, "fault"),
)
_KEEPALIVE_NS = 20_000_000  # an unchanged target again, and the host's heartbeat, this often
_STATE_WAIT_S = 1.0  # a state change confirmed within this


def drive_state(statusword: int) -> str:
    """The CiA 402 state a statusword shows."""
    for mask, value, state in _STATES:
        if statusword & mask == value:
            return state
    return f"unknown (0x{statusword:04X})"


class Cia402Port:
    """Two CiA 402 drives (node ids: the anterior coil's, the posterior's) on one bus."""

    def __init__(
        self,
        interface: str,
        channel: str,
        node_ids: tuple[int, int] = (10, 11),
        *,
        host_node_id: int = 1,
        bitrate: int = 1_000_000,
        timeout_s: float = 0.1,
        heartbeat_s: float = 0.02,
    ) -> None:
        self.interface, self.channel, self.bitrate = interface, channel, bitrate
        self.node_ids, self.host_node_id = node_ids, host_node_id
        self.timeout_s, self.heartbeat_s = timeout_s, heartbeat_s
        self.port = f"{interface}:{channel}"
        self._network: canopen.Network | None = None
        self._nodes: list[canopen.RemoteNode] = []
        self._permille_per_A = {n: 1000.0 / I_MAX_A for n in node_ids}  # (each its rating)
        self._lock = threading.Lock()  # what the bus's thread reports, read by the event loop
        self._faults: list[str] = []
        self._heard: dict[int, float] = {}  # node → its last heartbeat, monotonic s
        self.statuswords: dict[int, int] = {}  # node → its last TPDO's statusword…
        self.actual_mA: dict[int, int] = {}  # …and current
        self.tpdos = self.emcys = 0
        self._silent: set[int] = set()  # drives already reported silent…
        self._faulted: set[int] = set()  # …and in fault
        self._beat_ns = 0  # the host's last heartbeat, monotonic

    # --- connect ------------------------------------------------------------------------------

    def connect(self) -> None:
        """Configure and enable both drives; OSError naming the drive and what is wrong."""
        self._faulted.clear()  # (a connect resets the drives' faults)
        self._silent.clear()
        network = canopen.Network()
        network.NOTIFIER_CYCLE = 0.05  # (its thread ends within this at close)
        try:
            network.connect(interface=self.interface, channel=self.channel, bitrate=self.bitrate)
        except (can.CanError, OSError, ValueError) as err:
            raise OSError(f"CiA 402 drives on {self.port}: {err}") from None
        self._network = network
        try:
            od = canopen.ObjectDictionary()  # type: ignore[no-untyped-call]
            self._nodes = [network.add_node(canopen.RemoteNode(n, od)) for n in self.node_ids]
            network.nmt.send_command(0x80)  # all pre-operational: SDO, no PDO
            for node_id, node in zip(self.node_ids, self._nodes, strict=True):
                self._configure(node_id, node)
                network.subscribe(0x180 + node_id, self._on_tpdo)
                network.subscribe(0x80 + node_id, self._on_emcy)
                network.subscribe(0x700 + node_id, self._on_heartbeat)
            network.nmt.send_command(0x01)  # all operational: PDOs
            self.heartbeat()  # (the drives watch from the first one)
            for node_id, node in zip(self.node_ids, self._nodes, strict=True):
                self._enable(node_id, node)
        except (SdoAbortedError, SdoCommunicationError, can.CanError) as err:
            self.close()
            raise OSError(f"CiA 402 drives on {self.port}: {err}") from None
        except OSError:
            self.close()
            raise

    def _configure(self, node_id: int, node: canopen.RemoteNode) -> None:
        name = f"CiA 402 drive {node_id} on {self.port}"
        try:
            device_type = self._u(node, 0x1000, 0, 4)
        except SdoCommunicationError:
            raise OSError(f"{name}: no answer (is the node id right, the drive powered?)") from None
        if device_type & 0xFFFF != 402:
            raise OSError(f"{name}: device type 0x{device_type:08X} is not a CiA 402 drive")
        if not self._u(node, 0x6502, 0, 4) & 0x8:
            raise OSError(f"{name}: no profile torque mode (0x6502 bit 3)")
        rated_mA, rated_torque = self._u(node, 0x6075, 0, 4), self._u(node, 0x6076, 0, 4)
        if rated_mA == 0 or rated_torque != rated_mA:
            raise OSError(
                f"{name}: rated current 0x6075 = {rated_mA} mA, rated torque 0x6076 = "
                f"{rated_torque}: a coil drive has torque = current (set them equal)"
            )
        self._permille_per_A[node_id] = 1e6 / rated_mA
        for comm, mapping, expected, cob in (
            (0x1400, 0x1600, RPDO1_MAP, 0x200),
            (0x1800, 0x1A00, TPDO1_MAP, 0x180),
        ):
            cob_id = self._u(node, comm, 1, 4)
            mapped = tuple(
                self._u(node, mapping, k, 4) for k in range(1, self._u(node, mapping, 0, 1) + 1)
            )
            if cob_id & 0x800007FF != cob + node_id or mapped != expected:
                raise OSError(
                    f"{name}: PDO 0x{mapping:04X} maps {[hex(m) for m in mapped]} on COB-ID "
                    f"0x{cob_id:X}; this driver needs {[hex(m) for m in expected]} on "
                    f"0x{cob + node_id:X}"
                )
        if self._u(node, 0x1800, 2, 1) != 1:
            raise OSError(f"{name}: TPDO 1 must be sent on every SYNC (0x1800 sub 2 = 1)")
        node.sdo.download(0x6060, 0, struct.pack("<b", PROFILE_TORQUE))
        max_permille = min(1000, round(I_MAX_A * self._permille_per_A[node_id]))
        node.sdo.download(0x6072, 0, struct.pack("<H", max_permille))
        node.sdo.download(0x1017, 0, struct.pack("<H", round(self.heartbeat_s * 1000)))
        consumer = (self.host_node_id << 16) | round(self.timeout_s * 1000)
        node.sdo.download(0x1016, 1, struct.pack("<I", consumer))
        if drive_state(self._u(node, 0x6041, 0, 2)) == "fault":
            node.sdo.download(0x6040, 0, struct.pack("<H", 0))
            node.sdo.download(0x6040, 0, struct.pack("<H", FAULT_RESET))
            self._wait_state(node_id, node, "switch_on_disabled")

    def _enable(self, node_id: int, node: canopen.RemoteNode) -> None:
        for control, state in (
            (SHUTDOWN, "ready_to_switch_on"),
            (SWITCH_ON, "switched_on"),
            (ENABLE_OPERATION, "operation_enabled"),
        ):
            node.sdo.download(0x6040, 0, struct.pack("<H", control))
            self._wait_state(node_id, node, state)
        self._heard.setdefault(node_id, time.monotonic())

    def _wait_state(self, node_id: int, node: canopen.RemoteNode, state: str) -> None:
        deadline = time.monotonic() + _STATE_WAIT_S
        while True:
            self.beat_if_due()  # (on a slow bus these waits outlast the dead-man just armed)
            shown = drive_state(self._u(node, 0x6041, 0, 2))
            if shown == state:
                return
            if time.monotonic() > deadline:
                raise OSError(
                    f"CiA 402 drive {node_id} on {self.port}: still {shown} after "
                    f"{_STATE_WAIT_S} s (wanted {state})"
                )
            time.sleep(0.002)

    @staticmethod
    def _u(node: canopen.RemoteNode, index: int, subindex: int, size: int) -> int:
        data = node.sdo.upload(index, subindex)
        return int.from_bytes(data[:size].ljust(size, b"\0"), "little")

    # --- the bus's thread ---------------------------------------------------------------------

    def _on_tpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        node = can_id - 0x180
        if len(data) < 4:
            return
        statusword, permille = struct.unpack_from("<Hh", data)
        with self._lock:
            self.tpdos += 1
            self.statuswords[node] = statusword
            self.actual_mA[node] = round(permille / self._permille_per_A[node] * 1000)
            if drive_state(statusword) == "fault" and node not in self._faulted:
                self._faulted.add(node)  # (once, and not after its EMCY said why)
                self._faults.append(f"drive {node}: in fault (statusword 0x{statusword:04X})")

    def _on_emcy(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) < 3:
            return
        code, register = struct.unpack_from("<HB", data)
        if code == 0:
            return  # (error reset)
        with self._lock:
            self.emcys += 1
            self._faulted.add(can_id - 0x80)
            self._faults.append(
                f"drive {can_id - 0x80}: EMCY 0x{code:04X} "
                f"({canopen.emcy.EmcyError(code, register, b'', timestamp).get_desc()})"
            )

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            self._heard[can_id - 0x700] = time.monotonic()

    # --- running ------------------------------------------------------------------------------

    def drive(self, currents_A: tuple[float, float], control: int = ENABLE_OPERATION) -> None:
        """RPDO 1 to each drive: its coil's current (A) as the target."""
        network = self._need()
        for node_id, current in zip(self.node_ids, currents_A, strict=True):
            permille = round(current * self._permille_per_A[node_id])
            permille = max(-32768, min(32767, permille))
            network.send_message(0x200 + node_id, struct.pack("<Hh", control, permille))

    def sync(self) -> None:
        self._need().send_message(SYNC_ID, b"")

    def heartbeat(self) -> None:
        self._need().send_message(0x700 + self.host_node_id, b"\x05")  # operational
        self._beat_ns = time.monotonic_ns()

    def beat_if_due(self) -> None:
        """The host's heartbeat, if 20 ms have passed since the last: the connect's waits
        and the stage thread's ticks both keep the drives' dead-man fed through this."""
        if time.monotonic_ns() - self._beat_ns >= _KEEPALIVE_NS:
            self.heartbeat()

    def faults(self) -> list[str]:
        """What went wrong since the last call: EMCYs, a drive in fault, a silent drive."""
        now = time.monotonic()
        with self._lock:
            out, self._faults = self._faults, []
            for node_id, heard in self._heard.items():
                silent = now - heard > max(self.timeout_s, 3 * self.heartbeat_s)
                if silent and node_id not in self._silent:
                    self._silent.add(node_id)
                    out.append(f"drive {node_id}: no heartbeat for {now - heard:.3f} s")
        return out

    def stop(self) -> None:
        """Both coils to 0 A, the drives back to ready to switch on (energised, no current)."""
        if self._network is not None and self._network.bus is not None:
            self.drive((0.0, 0.0), SHUTDOWN)

    def close(self) -> None:
        """A clean stop: each drive shut down (0 A) and seen so, its watch on the host's
        heartbeat lifted, the nodes pre-operational — so that the drives do not fault 100 ms
        later for a host that left on purpose. A drive that does not answer is left to its
        dead-man."""
        network = self._network
        if network is None:
            return
        try:  # (connected until the end: the waits below beat through it)
            if network.bus is not None:
                for node_id in self.node_ids:
                    network.send_message(0x200 + node_id, struct.pack("<Hh", SHUTDOWN, 0))
                for node_id, node in zip(self.node_ids, self._nodes, strict=True):
                    node.sdo.download(0x6040, 0, struct.pack("<H", SHUTDOWN))
                    self._wait_state(node_id, node, "ready_to_switch_on")
                    node.sdo.download(0x1016, 1, struct.pack("<I", 0))
                network.nmt.send_command(0x80)
        except (can.CanError, RuntimeError, OSError, SdoAbortedError, SdoCommunicationError):
            pass  # (the drives' dead-man takes it from here)
        finally:
            self._network = None
            network.disconnect()

    def _need(self) -> canopen.Network:
        if self._network is None:
            raise OSError(f"CiA 402 drives on {self.port}: not connected")
        return self._network


class DriveLoop(ReflexThread):
    """The stage thread for two CiA 402 drives: each tick the plan's setpoints as targets (a
    frame per drive when they change, again every 20 ms), a SYNC, and every 20 ms the host's
    heartbeat. The anterior switch is sent half a turnover early (L·I/2V), so that the
    coils' crossing, not its start, falls on t_s."""

    def __init__(
        self,
        port: Cia402Port,
        *,
        supply_V: float,
        period_s: float,
        now_ns: Callable[[], int],
        rt_priority: int | None = None,
        circuit: CoilCircuit | None = None,
    ) -> None:
        super().__init__(period_s, now_ns, rt_priority)
        self.port = port
        # (the self-inductance alone: the mutual one would take another half second to start)
        inductance = circuit.self_inductance_H if circuit else Bench().self_inductance()
        self.lead_ns = round(inductance * I_MAX_A / (2.0 * supply_V) * NS)
        self._sent: tuple[float, float] | None = None
        self._sent_ns = 0

    def tick(self, now_ns: int) -> None:
        plan = self.current_plan()
        self._time_tick(now_ns)
        self.samples.clear()  # (the drives run the current loop: the host needs no samples)
        setpoints = self._setpoints(plan, now_ns)
        if self._sent is None or setpoints != self._sent or now_ns - self._sent_ns > _KEEPALIVE_NS:
            self.switches += self._sent is not None and self._is_switch(setpoints, self._sent)
            self.port.drive(setpoints)
            self._sent, self._sent_ns = setpoints, now_ns
            self.packets += 2
        self.port.sync()
        self.port.beat_if_due()

    def safe_stop(self) -> None:
        self.port.stop()

    def faults(self) -> list[str]:
        return self.port.faults()

    def counters(self) -> dict[str, int]:
        port = self.port
        return {
            "drive_tpdos": port.tpdos,
            "drive_emcys": port.emcys,
            **{f"drive_{n}_statusword": w for n, w in port.statuswords.items()},
            **{f"drive_{n}_current_mA": i for n, i in port.actual_mA.items()},
        }
