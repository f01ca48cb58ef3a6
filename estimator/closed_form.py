"""Closed forms of the ideal closed loop (thesis §4.1), derived from first principles.

Coordinates: x = 0 free end of the spring, x = L the plate; a = F/m. Every function takes
numbers or numpy arrays and broadcasts. With Coulomb friction f the ideal loop keeps the
force along the motion, so friction always opposes it: every phase sees F − f in place of
F (pass `friction`), which keeps these forms exact with friction too.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import numpy.typing as npt

from estimator.params import HammerParams

FloatOrArray = float | npt.NDArray[np.float64]


def _out(value: Any) -> FloatOrArray:
    return cast(FloatOrArray, value)


def _eff(force: float, friction: float) -> float:
    if friction >= force:
        raise ValueError(f"friction = {friction!r} N: must be below the force {force!r} N")
    return force - friction


def omega(k: float, m: float) -> float:
    """Natural frequency of the spring-mass system, rad/s."""
    return float(np.sqrt(k / m))  # eq. 4.8


def v_res(
    k: float, e: float, force: float, length: float, m: float, friction: float = 0.0
) -> float:
    """Resonant impact speed of the ideal closed loop, m/s."""
    f = _eff(force, friction)
    kl = k * length
    root = np.sqrt((2.0 - 2.0 * e**4) * kl * f + (1.0 + e**2) ** 2 * f**2)
    return float(
        2.0 * np.sqrt(f * ((e**2 + 1.0) * f - kl * (e**2 - 1.0) + root) / (k * m)) / (1.0 - e**2)
    )  # eq. 4.1


def spring_entry_speed(
    v_post: FloatOrArray, force: float, length: float, m: float, friction: float = 0.0
) -> FloatOrArray:
    """Speed on reaching the spring (x = 0) after leaving the plate at v_post, m/s."""
    a = _eff(force, friction) / m
    return _out(np.sqrt(np.square(v_post) + 2.0 * a * length))


def t_pos1(
    v_post: FloatOrArray, force: float, length: float, m: float, friction: float = 0.0
) -> FloatOrArray:
    """Plate to spring, s: (√(v²+2aL) − v)/a with v = e·v_res at resonance."""
    v1 = spring_entry_speed(v_post, force, length, m, friction)
    # eq. 4.3 as corrected (docs/closed_form.md errata: the − e·v is outside the root); written as
    # 2L/(v1 + v) to avoid the cancellation of v1 − v when v² ≫ 2aL
    return _out(2.0 * length / (v1 + np.asarray(v_post)))


def t_pos2(
    v_post: FloatOrArray, k: float, force: float, length: float, m: float, friction: float = 0.0
) -> FloatOrArray:
    """Spring entry to maximum compression, s."""
    f = _eff(force, friction)
    w = np.sqrt(k / m)
    v1 = spring_entry_speed(v_post, force, length, m, friction)
    return _out((np.pi - np.arctan(k * v1 / (w * f))) / w)  # eq. 4.4


def x_cs(
    v_post: FloatOrArray, k: float, force: float, length: float, m: float, friction: float = 0.0
) -> FloatOrArray:
    """Maximum spring compression after leaving the plate at v_post, m."""
    f = _eff(force, friction)
    v1sq = np.square(v_post) + 2.0 * f * length / m
    return _out((np.sqrt(k * m * v1sq + f**2) + f) / k)  # eq. 4.7 (e·v_res → v_post)


def t_ant1(
    compression: FloatOrArray, k: float, force: float, m: float, friction: float = 0.0
) -> FloatOrArray:
    """Maximum compression back to the spring's free end, s."""
    f = _eff(force, friction)
    w = np.sqrt(k / m)
    return _out(np.arccos(f / (f + k * np.asarray(compression))) / w)  # eq. 4.5


def spring_exit_speed(
    compression: FloatOrArray, k: float, force: float, m: float, friction: float = 0.0
) -> FloatOrArray:
    """Speed leaving the spring after a release from rest at this compression, m/s."""
    f = _eff(force, friction)
    c = np.asarray(compression)
    return _out(np.sqrt((k * c * c + 2.0 * f * c) / m))  # eq. 4.39 form


def t_ant2(
    v_impact: FloatOrArray, force: float, length: float, m: float, friction: float = 0.0
) -> FloatOrArray:
    """Spring to plate, s, given the speed at the plate."""
    a = _eff(force, friction) / m
    v = np.asarray(v_impact)
    # eq. 4.6, as 2L/(v + √(v² − 2aL)) to avoid cancellation
    return _out(2.0 * length / (v + np.sqrt(v * v - 2.0 * a * length)))


def next_impact_speed(
    v_impact: FloatOrArray,
    k: float,
    e: float,
    force: float,
    length: float,
    m: float,
    friction: float = 0.0,
) -> FloatOrArray:
    """Impact-to-impact map of the ideal closed loop: v_{n+1}(v_n), m/s (v_0 = 0: start at rest)."""
    f = _eff(force, friction)
    c = x_cs(e * np.asarray(v_impact), k, force, length, m, friction)
    v2sq = (k * c * c + 2.0 * f * c) / m
    return _out(np.sqrt(v2sq + 2.0 * f * length / m))


def t_res(
    k: float, e: float, force: float, length: float, m: float, friction: float = 0.0
) -> float:
    """Time between impacts at resonance, s (eq. 4.2)."""
    v = v_res(k, e, force, length, m, friction)
    c = x_cs(e * v, k, force, length, m, friction)
    return float(
        t_pos1(e * v, force, length, m, friction)
        + t_pos2(e * v, k, force, length, m, friction)
        + t_ant1(c, k, force, m, friction)
        + t_ant2(v, force, length, m, friction)
    )  # eq. 4.2


def ideal_switch_time(
    k: float, e: float, force: float, length: float, m: float, friction: float = 0.0
) -> float:
    """t_s of the ideal loop at resonance: impact to maximum compression, s (t_pos1 + t_pos2)."""
    v = e * v_res(k, e, force, length, m, friction)
    return float(t_pos1(v, force, length, m, friction) + t_pos2(v, k, force, length, m, friction))


def default_t_s(params: HammerParams) -> float:
    """t_s of the ideal closed loop at resonance (impact → maximum compression), s."""
    friction = params.friction if params.friction < params.force else 0.0
    return ideal_switch_time(params.k, params.e, params.force, params.length, params.mass, friction)
