"""Validated configuration: the `[robot]` section shared by the analysis commands and the daemon."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from estimator.params import HammerParams

# field name → the command-line flag that sets it
ROBOT_FLAGS: dict[str, str] = {
    "k": "--k",
    "e": "--e",
    "force": "--force",
    "length": "--length",
    "mass": "--mass",
    "sphere_radius": "--sphere-radius",
    "friction": "--friction",
    "mu_k": "--mu-k",
    "friction_model": "--friction-model",
}

_DEFAULTS = HammerParams()


class ConfigError(ValueError):
    """A bad configuration value; the message names the field or flag."""


class RobotConfig(BaseModel):
    """Physical parameters (SI). Defaults: the thesis values (§4.1)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    k: Annotated[float, Field(gt=0, description="spring constant, N/m")] = _DEFAULTS.k
    e: Annotated[float, Field(ge=0, lt=1, description="coefficient of restitution")] = _DEFAULTS.e
    force: Annotated[float, Field(gt=0, description="|F_mag|, N")] = _DEFAULTS.force
    length: Annotated[float, Field(gt=0, description="free length L, m")] = _DEFAULTS.length
    mass: Annotated[float, Field(gt=0, description="sphere mass, kg")] = _DEFAULTS.mass
    sphere_radius: Annotated[float, Field(gt=0, description="sphere radius, m")] = (
        _DEFAULTS.sphere_radius
    )
    friction: Annotated[float, Field(ge=0, description="Coulomb friction, N")] = _DEFAULTS.friction
    mu_k: Annotated[float, Field(ge=0, description="rolling model μ_k")] = _DEFAULTS.mu_k
    friction_model: Literal["coulomb", "rolling"] = "coulomb"

    @field_validator("k", "e", "force", "length", "mass", "sphere_radius", "friction", "mu_k")
    @classmethod
    def _finite(cls, value: float) -> float:
        if not math.isfinite(value):
            raise ValueError("must be a finite number")
        return value

    def params(self) -> HammerParams:
        return HammerParams(
            k=self.k,
            e=self.e,
            force=self.force,
            length=self.length,
            mass=self.mass,
            sphere_radius=self.sphere_radius,
            friction=self.friction,
            mu_k=self.mu_k,
        )


def _describe(err: ValidationError, where: dict[str, str]) -> str:
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"])
    name = where.get(str(first["loc"][0]), loc) if first["loc"] else loc
    value = first.get("input")
    msg = first["msg"]
    if first["type"] == "extra_forbidden":
        return f"{name}: unknown key (allowed: {', '.join(RobotConfig.model_fields)})"
    return f"{name} = {value!r}: {msg}"


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


def robot_config(params_file: Path | None, overrides: dict[str, Any]) -> RobotConfig:
    """[robot] from the TOML file (if any), then the flags that were given on top."""
    values: dict[str, Any] = {}
    where: dict[str, str] = {}
    if params_file is not None:
        doc = read_toml(params_file)
        robot = doc.get("robot", {})
        if not isinstance(robot, dict):
            raise ConfigError(f"{params_file}: [robot] must be a table")
        values.update(robot)
        where.update({key: f"{params_file}: robot.{key}" for key in robot})
    for key, value in overrides.items():
        if value is not None:
            values[key] = value
            where[key] = ROBOT_FLAGS.get(key, key)
    try:
        return RobotConfig(**values)
    except ValidationError as err:
        raise ConfigError(_describe(err, where)) from None
