"""The HAL's boundary types: what a device reports and what the host commands.

Times are device time in integer nanoseconds, stamped at the sensor edge; speeds m/s,
currents A. Frozen dataclasses: events are records, never edited.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

ReflexMode = Literal["off", "partial", "ideal"]


@dataclass(frozen=True)
class DeviceInfo:
    name: str
    protocol_version: int
    capabilities: frozenset[str]  # "reflex_partial", "reflex_ideal", "laser", "current_samples",
    # "position" (firmware_sim.protocol.CAPABILITIES)
    i_max_A: float
    power_stage: str | None = None  # the stages the host drives itself ("syren"); None: the board's


@dataclass(frozen=True)
class ImpactEvent:
    """A detected impact. dt_ns: since the previous detected one (None: first after a start);
    t_s: the switching time the reflex used in the cycle that ended here."""

    t_ns: int
    seq: int
    dt_ns: int | None
    t_s: float
    v_pre: float | None  # laser speed at the beam before the impact
    v_post_prev: float | None  # laser speed at the beam after the previous impact
    detector: str = "exact"  # what fired: "exact", "microphone", "laser"
    t_i_pre: float | None = None  # the anterior beam's interruption before the impact, s
    t_i_post: float | None = None  # …after the previous impact, s (v = 2·r_s / t_i)
    t_spring_ns: int | None = None  # the spring contact since the previous impact (device
    # time, from the posterior beam; None: not seen)


@dataclass(frozen=True, eq=False)
class CurrentSamples:
    """A batch of Hall-sensor readings of both coil currents (the board sends them in
    batches, every 10 ms at 1 kHz); times in device ns, oldest first."""

    times_ns: npt.NDArray[np.int64]
    i_ant_A: npt.NDArray[np.float64]
    i_post_A: npt.NDArray[np.float64]

    @property
    def t_ns(self) -> int:
        return int(self.times_ns[0])


@dataclass(frozen=True, eq=False)
class PositionSamples:
    """A batch of the board's position fixes from its Hall-probe row (capability
    `position`): device ns, the plant's x in m (NaN: no fix), and whether each fix is a clear
    minimum inside the probes' span."""

    times_ns: npt.NDArray[np.int64]
    z_m: npt.NDArray[np.float64]
    good: npt.NDArray[np.bool_]

    @property
    def t_ns(self) -> int:
        return int(self.times_ns[0])


@dataclass(frozen=True)
class FaultEvent:
    t_ns: int
    code: str  # "watchdog_trip", "overcurrent", "link_lost", …
    detail: str


Event = ImpactEvent | CurrentSamples | PositionSamples | FaultEvent


@dataclass(frozen=True)
class ArmedTiming:
    """An impact edge to the device's ack of the t_s computed from it (the t_s armed), ns,
    and the first two of its three parts: the edge to the host's receipt of the impact (the
    device's report and the link), the receipt to the command's send (the host: its tick and
    the tuner); the rest is the command's way to the device and its execution there."""

    total_ns: int
    report_ns: int
    host_ns: int

    @property
    def to_device_ns(self) -> int:
        return self.total_ns - self.report_ns - self.host_ns


@dataclass(frozen=True)
class ReflexPolicy:
    """The device's own switching at its sensor edges: `partial` (posterior at the impact
    edge, anterior t_s later), `ideal` (posterior at the impact edge, anterior at the velocity
    reversal), or `off` (coils off)."""

    mode: ReflexMode
    t_s: float = 0.0
    current_A: float = 15.0
    # the impact (its seq) whose record this t_s was computed from: a link times the impact
    # edge to the device's ack of it (the t_s armed), and counts cycles it came too late for
    after_impact: int | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("off", "partial", "ideal"):
            raise ValueError(f"mode = {self.mode!r}: choose off, partial or ideal")
        if self.mode == "partial" and not (math.isfinite(self.t_s) and self.t_s > 0):
            raise ValueError(f"t_s = {self.t_s!r}: must be > 0 s for the partial reflex")
        if not (math.isfinite(self.current_A) and self.current_A >= 0):
            raise ValueError(f"current_A = {self.current_A!r}: must be >= 0")


@dataclass(frozen=True)
class CoilCommand:
    """Coil currents set by the host (the open-loop strategies): now (at_ns None) or at a
    device time, so that a waveform's edges do not carry the host's latency. Each coil pulls
    the sphere toward itself with F_mag·(i/I_max)² (the induced moment of the thesis model)."""

    i_ant_A: float
    i_post_A: float
    at_ns: int | None = None

    def __post_init__(self) -> None:
        for name in ("i_ant_A", "i_post_A"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} = {value!r}: must be a finite current >= 0 A")
        if self.at_ns is not None and self.at_ns < 0:
            raise ValueError(f"at_ns = {self.at_ns!r}: must be a device time >= 0")


Command = ReflexPolicy | CoilCommand
