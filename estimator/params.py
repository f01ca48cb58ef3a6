"""Physical parameters of the hammer (SI units), with the thesis values as defaults, and the
one validation of the `[robot]` section that the daemon, the analysis commands and the
simulated board all use."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Literal, get_args

STANDARD_GRAVITY_M_PER_S2 = 9.80665
MS_STEEL_A_PER_M = 1.6e6  # saturation magnetisation of bearing steel, μ0·Ms ≈ 2.0 T (docs)
OPEN_LOOP_FREQ_HZ = 7.8  # the open loops' default drive: the square wave's peak (Fig. 4.3)

FrictionModel = Literal["coulomb", "rolling"]
FRICTION_MODELS: tuple[str, ...] = get_args(FrictionModel)


_NO_VALUE = object()


class ParamsError(ValueError):
    """A bad `[robot]` value: `key` names it, `why` says what it must be (`value`: what it
    was, when there was one). str(): "k = -1.0: must be > 0 N/m"."""

    def __init__(self, key: str, why: str, value: object = _NO_VALUE) -> None:
        self.key, self.why, self.value = key, why, value
        super().__init__(self.named(key))

    def named(self, name: str) -> str:
        """The message with the key called `name` (a flag, or file: section.key)."""
        if self.value is _NO_VALUE:
            return f"{name}: {self.why}"
        return f"{name} = {self.value!r}: {self.why}"


@dataclass(frozen=True)
class HammerParams:
    """The sphere, spring and plate of thesis ch. 4 (defaults: §4.1, Fig. 4.1).

    k: spring constant, N/m; e: coefficient of restitution at the plate;
    force: |F_mag|, N; length: free length L, m; mass: sphere mass m_s, kg;
    sphere_radius: r_s, m; friction: Coulomb friction magnitude, N;
    mu_k: kinetic (= static) friction coefficient of the rolling model (thesis §5.5.1);
    friction_model: "coulomb" (`friction`) or "rolling" (the §5.5.1 rolling/sliding model).
    """

    k: float = 50.0
    e: float = 0.9
    force: float = 1.5e-3
    length: float = 0.03
    mass: float = 5.58e-4
    sphere_radius: float = 0.0025
    friction: float = 0.0
    mu_k: float = 0.2
    friction_model: FrictionModel = "coulomb"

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
                raise ParamsError(name, why, value)
        if not self.sphere_radius < self.length:
            raise ParamsError(
                "sphere_radius",
                f"must be below length = {self.length!r} m (the sphere must fit the free "
                "length, and a laser beam between the plate and the spring)",
                self.sphere_radius,
            )
        if self.friction_model not in FRICTION_MODELS:
            choices = " or ".join(FRICTION_MODELS)
            raise ParamsError("friction_model", f"choose {choices}", self.friction_model)

    @classmethod
    def from_mapping(cls, values: Mapping[str, object]) -> HammerParams:
        """The `[robot]` section (a TOML table, flags): every key known, every number a real
        number (not a bool, not a string), every bound checked; a ParamsError names the key."""
        allowed = ROBOT_KEYS
        for key in values:
            if key not in allowed:
                raise ParamsError(str(key), f"unknown key (allowed: {', '.join(allowed)})")
        checked: dict[str, object] = {}
        for key, value in values.items():
            if key == "friction_model":
                if not isinstance(value, str):
                    raise ParamsError(key, "must be a string", value)
            elif isinstance(value, bool) or not isinstance(value, int | float):
                raise ParamsError(key, "must be a number", value)
            else:
                try:
                    value = float(value)
                except OverflowError:
                    raise ParamsError(key, f"a {len(str(value))}-digit number, too large") from None
            checked[key] = value
        return cls(**checked)  # type: ignore[arg-type]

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


ROBOT_KEYS: tuple[str, ...] = tuple(f.name for f in fields(HammerParams))
