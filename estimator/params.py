"""Physical parameters of the hammer (SI units), with the thesis values as defaults."""

from __future__ import annotations

import math
from dataclasses import dataclass

STANDARD_GRAVITY_M_PER_S2 = 9.80665


@dataclass(frozen=True)
class HammerParams:
    """The sphere, spring and plate of thesis ch. 4 (defaults: §4.1, Fig. 4.1).

    k: spring constant, N/m; e: coefficient of restitution at the plate;
    force: |F_mag|, N; length: free length L, m; mass: sphere mass m_s, kg;
    sphere_radius: r_s, m; friction: Coulomb friction magnitude, N;
    mu_k: kinetic (= static) friction coefficient of the rolling model (thesis §5.5.1).
    """

    k: float = 50.0
    e: float = 0.9
    force: float = 1.5e-3
    length: float = 0.03
    mass: float = 5.58e-4
    sphere_radius: float = 0.0025
    friction: float = 0.0
    mu_k: float = 0.2

    def __post_init__(self) -> None:
        checks = (
            ("k", self.k > 0, "must be > 0 N/m"),
            ("e", 0.0 <= self.e < 1.0, "must be in [0, 1)"),
            ("force", self.force > 0, "must be > 0 N"),
            ("length", self.length > 0, "must be > 0 m"),
            ("mass", self.mass > 0, "must be > 0 kg"),
            ("sphere_radius", self.sphere_radius > 0, "must be > 0 m"),
            ("friction", self.friction >= 0, "must be >= 0 N"),
            ("mu_k", self.mu_k >= 0, "must be >= 0"),
        )
        for name, ok, why in checks:
            value = getattr(self, name)
            if not (ok and math.isfinite(value)):
                raise ValueError(f"{name} = {value!r}: {why}")

    @property
    def acceleration(self) -> float:
        """a = F_mag / m_s, m/s² (eq. 4.16)."""
        return self.force / self.mass

    @property
    def omega(self) -> float:
        """Natural angular frequency of the spring-mass system, rad/s (eq. 4.8)."""
        return math.sqrt(self.k / self.mass)

    @property
    def rolling_friction(self) -> float:
        """Kinetic friction force μ_k·m·g of the rolling/sliding model, N (thesis §5.5.1)."""
        return self.mu_k * self.mass * STANDARD_GRAVITY_M_PER_S2
