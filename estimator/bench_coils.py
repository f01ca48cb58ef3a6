"""The desktop bench of thesis §5.1 (Table 5.1): two coaxial coils and the force they put
on the sphere along their axis."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from estimator.magnetics import (
    MS_STEEL_A_PER_M,
    ThickCoil,
    axial_force_on_sphere,
    coil_mutual_inductance,
    coil_self_inductance,
)

Array = npt.NDArray[np.float64]
Energised = Literal["anterior", "posterior", "both-same", "both-opposite"]

# Table 5.1
R_IN_M = 0.0127
R_OUT_M = 0.0458
LENGTH_M = 0.065
WIRE_AREA_M2 = 5.26e-6  # 10 AWG
DRIVER_V = 25.0  # Syren 25
I_MAX_A = 15.0
RHO_CU_OHM_M = 1.724e-8  # annealed copper at 20 °C (IACS)
TURNS = 265  # Table 5.1; with the mean turn length it gives the tabulated 0.16 Ω


def coil_resistance(turns: float, r_in: float, r_out: float, wire_area: float) -> float:
    """DC resistance from the wire gauge and the mean turn length, Ω."""
    return RHO_CU_OHM_M * turns * math.pi * (r_in + r_out) / wire_area


@dataclass(frozen=True)
class CoilCircuit:
    """The coil pair as a circuit: each coil's resistance and self-inductance and their
    mutual inductance, Ω, H, H (a `Bench`'s takes a second to integrate: compute it once)."""

    resistance_ohm: float
    self_inductance_H: float
    mutual_H: float


@dataclass(frozen=True)
class Bench:
    """Two Table 5.1 coils, `gap` m face to face, centred on z = 0 (posterior at −z)."""

    gap: float = 0.05
    turns: float = TURNS

    def __post_init__(self) -> None:
        if not self.gap > 0:
            raise ValueError(f"gap = {self.gap!r} m: must be > 0")

    @property
    def posterior(self) -> ThickCoil:
        return ThickCoil(R_IN_M, R_OUT_M, LENGTH_M, self.turns, -(self.gap + LENGTH_M) / 2)

    @property
    def anterior(self) -> ThickCoil:
        return ThickCoil(R_IN_M, R_OUT_M, LENGTH_M, self.turns, (self.gap + LENGTH_M) / 2)

    @property
    def resistance(self) -> float:
        return coil_resistance(self.turns, R_IN_M, R_OUT_M, WIRE_AREA_M2)

    def self_inductance(self, n: int = 48) -> float:
        return coil_self_inductance(self.posterior, n)

    def mutual_inductance(self, n: int = 16) -> float:
        return coil_mutual_inductance(self.posterior, self.anterior, n)

    def circuit(self) -> CoilCircuit:
        return CoilCircuit(self.resistance, self.self_inductance(), self.mutual_inductance())

    def axis_field(self, i_ant: float, i_post: float, z: npt.ArrayLike) -> tuple[Array, Array]:
        """B_z and dB_z/dz on the axis (closed form), T and T/m."""
        ba, ga = self.anterior.axis_field(i_ant, z)
        bp, gp = self.posterior.axis_field(i_post, z)
        return ba + bp, ga + gp

    def currents(self, energised: Energised, current: float) -> tuple[float, float]:
        """(I_anterior, I_posterior) for a named energising pattern."""
        return {
            "anterior": (current, 0.0),
            "posterior": (0.0, current),
            "both-same": (current, current),
            "both-opposite": (current, -current),
        }[energised]

    def force(
        self,
        z: npt.ArrayLike,
        i_ant: float,
        i_post: float,
        radius: float = 0.0025,
        mu_r: float = 1000.0,
        ms: float = MS_STEEL_A_PER_M,
    ) -> tuple[Array, npt.NDArray[np.bool_]]:
        """Axial force (N, + toward the anterior coil) on the sphere at z, and saturation."""
        b, g = self.axis_field(i_ant, i_post, z)
        return axial_force_on_sphere(b, g, radius, mu_r, ms)


def rise_time(
    resistance: float, inductance: float, target: float = I_MAX_A, volts: float = DRIVER_V
) -> float:
    """From 0 A to within 1 % of the target at the full driver voltage, s: the current loop
    saturates the driver until then (i = V/R·(1 − e^{−tR/L}))."""
    final = volts / resistance
    if 0.99 * target >= final:
        return math.inf
    return -inductance / resistance * math.log(1.0 - 0.99 * target / final)


def coil_pair_step(
    resistance_ohm: float,
    inductance_H: float,
    mutual_H: float,
    currents_A: Array,
    volts_V: Array,
    dt: float,
) -> Array:
    """The coil pair's currents after dt s at constant volts, exactly ([L M; M L]·di/dt =
    V − R·i): the common and the differential modes i_a ± i_p decay with L ± M."""
    steady = np.asarray(volts_V, np.float64) / resistance_ohm
    dev = np.asarray(currents_A, np.float64) - steady
    common, diff = 0.5 * (dev[0] + dev[1]), 0.5 * (dev[0] - dev[1])
    common *= math.exp(-resistance_ohm * dt / (inductance_H + mutual_H))
    diff *= math.exp(-resistance_ohm * dt / (inductance_H - mutual_H))
    out: Array = steady + np.array([common + diff, common - diff])
    return out
