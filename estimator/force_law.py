"""The bench force law along the tube, F(x, I_ant, I_post), and its inverse.

The robot lies on the bench axis with its plate toward the anterior coil; tube position x
(the plant's coordinate, plate at x = L) sits at bench z = position + x − L/2, so the middle
of the free region is at `position` (0: the system centre). The on-axis field of each thick
coil is closed form (the check of the quadrature in `magnetics`), so the law needs no table:
it is exact for a point dipole on the axis, and the scalar path uses `math` only because the
numeric plant calls it once per right-hand-side evaluation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np
import numpy.typing as npt
from numba.extending import register_jitable

from estimator.bench_coils import I_MAX_A, Bench
from estimator.magnetics import MS_STEEL_A_PER_M, MU0, ThickCoil, effective_susceptibility

Array = npt.NDArray[np.float64]
Coil = Literal["anterior", "posterior"]
CoilConstants = tuple[float, float, float, float, float]


def coil_constants(coil: ThickCoil) -> CoilConstants:
    """(z of the winding's start face, length, r_in, r_out, μ0·N/(2·len·(r_out − r_in)))."""
    c = float(MU0) * coil.turns / (2.0 * coil.length * (coil.r_out - coil.r_in))
    start = coil.z_center - 0.5 * coil.length
    return float(start), float(coil.length), float(coil.r_in), float(coil.r_out), float(c)


@register_jitable  # plain Python here, compiled inline in the numba kernels
def unit_axis_field(constants: CoilConstants, z: float) -> tuple[float, float]:
    """B_z and dB_z/dz of one coil per ampere at axial z, T/A and T/(m·A) (closed form)."""
    start, length, r1, r2, c = constants
    b = db = 0.0
    for u, sign in ((z - start, 1.0), (z - start - length, -1.0)):
        s2 = math.sqrt(r2 * r2 + u * u)
        s1 = math.sqrt(r1 * r1 + u * u)
        log = math.log((r2 + s2) / (r1 + s1))
        b += sign * u * log
        db += sign * (log + u * u * (1.0 / (s2 * (r2 + s2)) - 1.0 / (s1 * (r1 + s1))))
    return c * b, c * db


@register_jitable  # plain Python here, compiled inline in the numba kernels
def axial_force_point(
    ant: CoilConstants,
    post: CoilConstants,
    moment_per_tesla: float,
    moment_sat: float,
    z: float,
    i_ant: float,
    i_post: float,
) -> float:
    """F_z (N) on the sphere at axial z from both coils (eq. 3.12, moment as corrected in
    errata 3.10/3.11 in docs/closed_form.md; saturated beyond moment_sat)."""
    ba, ga = unit_axis_field(ant, z)
    bp, gp = unit_axis_field(post, z)
    b = i_ant * ba + i_post * bp
    moment = moment_per_tesla * b
    if abs(moment) >= moment_sat:
        moment = math.copysign(moment_sat, b)
    return moment * (i_ant * ga + i_post * gp)


@dataclass(frozen=True)
class CurrentForForce:
    """The inverse of the force law at one position."""

    coil: Coil
    current_A: float  # ≥ 0, in `coil`
    force_N: float  # what that current gives (the wanted force unless limited)
    limited: bool  # the wanted force needs more than the coil limit


@dataclass(frozen=True)
class BenchForceLaw:
    """Axial force on the sphere (N, + toward the plate) from the two bench coils."""

    bench: Bench
    length: float  # free length L of the tube, m
    position: float = 0.0  # bench z of the middle of the free region, m
    sphere_radius: float = 0.0025
    mu_r: float = 1000.0
    ms: float = MS_STEEL_A_PER_M
    i_max: float = I_MAX_A

    def __post_init__(self) -> None:
        for name in ("length", "sphere_radius", "ms", "i_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} = {value!r}: must be a finite number > 0")
        if not (math.isfinite(self.mu_r) and self.mu_r >= 1):
            raise ValueError(f"mu_r = {self.mu_r!r}: must be >= 1")
        if not math.isfinite(self.position):
            raise ValueError(f"position = {self.position!r}: must be finite")

    @cached_property
    def point_constants(self) -> tuple[CoilConstants, CoilConstants, float, float]:
        """The arguments of `axial_force_point` after z and the currents."""
        volume = 4.0 / 3.0 * math.pi * self.sphere_radius**3
        return (
            coil_constants(self.bench.anterior),
            coil_constants(self.bench.posterior),
            effective_susceptibility(self.mu_r) * volume / float(MU0),  # moment per tesla
            self.ms * volume,  # saturated moment
        )

    def bench_z(self, x: npt.ArrayLike) -> Array:
        """Bench z (m) of tube position x (m)."""
        return self.position + np.asarray(x, dtype=np.float64) - 0.5 * self.length

    def force(self, x: npt.ArrayLike, i_ant: npt.ArrayLike, i_post: npt.ArrayLike) -> Array:
        """F(x, I_ant, I_post), N, vectorised (eq. 3.12 with the corrected moment)."""
        z = self.bench_z(x)
        ba, ga = self.bench.anterior.axis_field(1.0, z)
        bp, gp = self.bench.posterior.axis_field(1.0, z)
        ia = np.asarray(i_ant, dtype=np.float64)
        ip = np.asarray(i_post, dtype=np.float64)
        b, g = ia * ba + ip * bp, ia * ga + ip * gp
        volume = 4.0 / 3.0 * math.pi * self.sphere_radius**3
        m_lin = effective_susceptibility(self.mu_r) * b / MU0  # eq. 3.11 as corrected
        m = np.where(np.abs(m_lin) >= self.ms, np.sign(b) * self.ms, m_lin)
        out: Array = m * volume * g
        return out

    def force_scalar(self, x: float, i_ant: float, i_post: float) -> float:
        """`force` for one point without numpy: the numeric plant's inner loop."""
        z = self.position + x - 0.5 * self.length
        return axial_force_point(*self.point_constants, z, i_ant, i_post)

    def current_for_force(self, force: float, x: float) -> CurrentForForce:
        """The coil and current (≤ i_max) that give `force` N at tube position x.

        Either coil pulls the sphere toward itself whatever the current's sign, so the sign of
        the wanted force picks the coil; past the limit the result is i_max, flagged.
        """
        if not math.isfinite(force):
            raise ValueError(f"force = {force!r}: must be finite")
        coil: Coil = "anterior" if force >= 0.0 else "posterior"

        def achieved(current: float) -> float:
            if coil == "anterior":
                return self.force_scalar(x, current, 0.0)
            return self.force_scalar(x, 0.0, current)

        at_limit = achieved(self.i_max)
        if force == 0.0:
            return CurrentForForce(coil, 0.0, 0.0, False)
        if abs(at_limit) < abs(force) or at_limit * force <= 0.0:
            # the coil cannot give this force here (or pushes the wrong way beyond its centre)
            return CurrentForForce(coil, self.i_max, at_limit, True)
        # |F| grows monotonically with |I|: ∝ I² induced, ∝ |I| once saturated
        from scipy.optimize import brentq  # (here: the daemon's start does without scipy)

        current = brentq(lambda i: achieved(i) - force, 0.0, self.i_max, xtol=1e-13, rtol=1e-15)
        return CurrentForForce(coil, float(current), achieved(float(current)), False)


def scaled_constant_force(
    force_at_i_max: float, current: float, i_max: float, moment: Literal["induced", "saturated"]
) -> float:
    """The plant's constant F_mag at another current: (I/I_max)² for an induced moment (bench,
    F ∝ B·∇B), linear for a saturated one (MRI, F = m_s·∇B)."""
    if not (math.isfinite(current) and current >= 0.0):
        raise ValueError(f"current = {current!r} A: must be a finite number >= 0")
    ratio = current / i_max
    return force_at_i_max * (ratio * ratio if moment == "induced" else ratio)
