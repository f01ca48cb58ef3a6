"""One cycle of the partially closed loop in closed form (thesis §4.2.1, eqs. 4.9–4.54).

The cycle starts just after an impact: x = L, moving posterior at v0 = v0+ ≥ 0, force
posterior; at t_s the force turns anterior and stays so until the next impact. Δt is the
time to that impact. Derived phase by phase from first principles (the printed forms are
cross-checks; ERRATA lists where they are garbled), with Coulomb friction f < F built in:
the acceleration is a1 = (F − f)/m when the force is along the motion and a2 = (F + f)/m
against it; on the spring each phase is a harmonic arc about its own equilibrium. With
f = 0 both are a = F/m and the seven cases of eq. 4.9 come out.

Cases (eq. 4.9): 1 turns back before the spring (t_s < t_c1); 2 switch before the spring,
still reaches it (t_c1 ≤ t_s ≤ t_c2); 3 switch during compression; 4 at maximum compression
(t_s = t_c3); 5 during the rebound; 6 after leaving the spring; 7 no switch before the
impact (t_s ≥ t_c5: Δt = t_c5). With friction two more things can happen that have no
bounded closed form (the sphere rings down inside the spring, or turns back before the
plate, under the posterior force): such (t_s, v0) get case 0 and NaN, and t_c4 / t_c5 are
NaN (absent) when the sphere never leaves the spring / never reaches the plate under the
posterior force. All functions broadcast over numpy arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Plant:
    """k N/m, force |F_mag| N, length L m, mass m kg, friction (Coulomb) N."""

    k: float
    force: float
    length: float
    mass: float
    friction: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.friction < self.force:
            raise ValueError(
                f"friction = {self.friction!r} N: must be in [0, force = {self.force!r} N)"
            )

    @property
    def omega(self) -> float:
        return float(np.sqrt(self.k / self.mass))  # eq. 4.15

    @property
    def a_along(self) -> float:
        """a1: force along the motion, friction against it, m/s²."""
        return (self.force - self.friction) / self.mass

    @property
    def a_against(self) -> float:
        """a2: force and friction both against the motion, m/s²."""
        return (self.force + self.friction) / self.mass


@dataclass(frozen=True)
class Thresholds:
    """t_c1…t_c5 (s, NaN where absent) and the states they divide, for each v0."""

    t_c1: Array
    t_c2: Array
    t_c3: Array
    t_c4: Array
    t_c5: Array
    v_spring: Array  # speed on reaching the spring, m/s
    x_cs: Array  # maximum compression under the posterior force, m
    rebounds: npt.NDArray[np.bool_]  # the spring pushes the sphere back under the posterior force
    v_exit: Array  # speed leaving the spring under the posterior force (NaN: never), m/s
    v_return: Array  # impact speed with no switch at all (NaN: never reaches the plate), m/s
    t_end: Array  # end of the closed-form region for t_s: t_c5, or where the sphere turns


@dataclass(frozen=True)
class Cycle:
    """Δt (s), impact speed at its end (m/s) and case (1–7; 0 beyond closed form)."""

    dt: Array
    v_impact: Array
    case: npt.NDArray[np.int64]


def _flight(d: Array, v: Array, acc: float) -> tuple[Array, Array]:
    """Time and final speed over distance d, starting at speed v, speeding up at acc."""
    v_end = np.sqrt(v * v + 2.0 * acc * d)
    return 2.0 * d / (v + v_end), v_end


def thresholds(v0: npt.ArrayLike, p: Plant) -> Thresholds:
    """Switching-time thresholds for post-impact speeds v0 (m/s)."""
    v0 = np.asarray(v0, dtype=np.float64)
    k, F, f, L, m, w = p.k, p.force, p.friction, p.length, p.mass, p.omega
    a1, a2 = p.a_along, p.a_against
    # t_c1: the turning point after the switch lies exactly on the spring's free end;
    # a1(a1+a2)t² + 2v0(a1+a2)t + v0² − 2a2L = 0, written without cancellation
    # (eq. 4.10 as corrected in ERRATA when f = 0; exists only if v0² < 2·a2·L)
    s = a1 + a2
    disc = v0 * v0 * s * s - a1 * s * (v0 * v0 - 2.0 * a2 * L)
    with np.errstate(invalid="ignore"):
        t_c1 = np.where(
            v0 * v0 < 2.0 * a2 * L, (2.0 * a2 * L - v0 * v0) / (v0 * s + np.sqrt(disc)), np.nan
        )
    t_c2, v1 = _flight(np.full_like(v0, L), v0, a1)  # eq. 4.11
    fe = F - f  # compression under the posterior force: equilibrium at −(F − f)/k
    t_c3 = t_c2 + (np.pi - np.arctan(k * v1 / (w * fe))) / w  # eq. 4.12
    x_cs = (np.sqrt(fe * fe + k * m * v1 * v1) + fe) / k  # eq. 4.7 with v = v0
    fr = F + f  # rebound under the posterior force: equilibrium at −(F + f)/k
    rebounds = k * x_cs - F > f
    # energy: F's work cancels over in-and-out, friction takes f per metre each way, so
    # the exit and return speeds carry no cancellation (exactly v1 and v0 when f = 0)
    v_exit_sq = v1 * v1 - 4.0 * f * x_cs / m
    v_ret_sq = v0 * v0 - 4.0 * f * (L + x_cs) / m
    exits = v_exit_sq >= 0.0
    reaches = v_ret_sq >= 0.0
    with np.errstate(invalid="ignore", divide="ignore"):
        v_exit = np.where(exits, np.sqrt(np.maximum(v_exit_sq, 0.0)), np.nan)
        # rebound arc about −(F + f)/k: ωτ = π − atan(k·v_exit/(ω(F + f))); arctan, not
        # arccos, keeps a nearly tangent exit accurate
        t_out = (np.pi - np.arctan(k * v_exit / (w * fr))) / w
        t_c4 = np.where(exits, t_c3 + t_out, np.nan)  # eq. 4.13 when f = 0
        # under the posterior force after leaving the spring: back to the plate, or turn
        v_ret = np.where(reaches, np.sqrt(np.maximum(v_ret_sq, 0.0)), np.nan)
        t_c5 = np.where(reaches, t_c4 + 2.0 * L / (v_exit + v_ret), np.nan)  # eq. 4.14 when f = 0
        t_turn = np.where(exits, t_c4 + v_exit / a2, np.where(rebounds, t_c3 + np.pi / w, np.inf))
    t_end = np.where(np.isnan(t_c5), t_turn, t_c5)
    return Thresholds(t_c1, t_c2, t_c3, t_c4, t_c5, v1, x_cs, rebounds, v_exit, v_ret, t_end)


def _rebound_from_rest(y: Array, p: Plant) -> tuple[Array, Array]:
    """From rest at compression y, force anterior: time to leave the spring, exit speed."""
    fe = p.force - p.friction
    v = np.sqrt((p.k * y * y + 2.0 * fe * y) / p.mass)  # eq. 4.39
    # eq. 4.35 / 4.5 is acos(F/(k·y + F))/ω; the same angle as atan(k·v/(ωF)) keeps its
    # accuracy for small y, where acos near 1 loses half the digits
    t = np.arctan(p.k * v / (p.omega * fe)) / p.omega
    return t, v


def _to_plate_from_spring(v: Array, p: Plant) -> tuple[Array, Array]:
    return _flight(np.full_like(v, p.length), v, p.a_along)  # eqs. 4.20, 4.26, 4.36, 4.42


def _case1(ts: Array, v0: Array, p: Plant) -> tuple[Array, Array]:
    # eq. 4.17: stop at x_min > 0 under the anterior force, then fly from rest to the plate
    a1, a2 = p.a_along, p.a_against
    vs = v0 + a1 * ts
    drop = v0 * ts + 0.5 * a1 * ts * ts + vs * vs / (2.0 * a2)  # L − x_min
    return ts + vs / a2 + np.sqrt(2.0 * drop / a1), np.sqrt(2.0 * a1 * drop)


def _case2(ts: Array, v0: Array, p: Plant) -> tuple[Array, Array]:
    # eqs. 4.18–4.22 (4.19–4.21 as corrected in ERRATA)
    a1, a2 = p.a_along, p.a_against
    x_s = p.length - v0 * ts - 0.5 * a1 * ts * ts
    vs = v0 + a1 * ts
    vc = np.sqrt(np.maximum(vs * vs - 2.0 * a2 * x_s, 0.0))  # v_2,1a: speed at the spring
    t_in = 2.0 * x_s / (vs + vc)  # t_2,1a
    fc = p.force + p.friction  # compressing against the anterior force
    y = p.mass * vc * vc / (np.sqrt(fc * fc + p.k * p.mass * vc * vc) + fc)
    t_comp = np.arctan(p.k * vc / (p.omega * fc)) / p.omega  # half of eq. 4.19's when f = 0
    t_reb, v_out = _rebound_from_rest(y, p)
    t_fly, v_imp = _to_plate_from_spring(v_out, p)
    return ts + t_in + t_comp + t_reb + t_fly, v_imp


def _in_compression(tau: Array, v1: Array, p: Plant) -> tuple[Array, Array]:
    """(x, v) τ after reaching the spring at speed v1 under the posterior force."""
    w = p.omega
    u0 = (p.force - p.friction) / p.k
    c, s = np.cos(w * tau), np.sin(w * tau)
    return -u0 + u0 * c - (v1 / w) * s, -u0 * w * s - v1 * c  # eqs. 4.28–4.29 in x, v


def _case3(ts: Array, th: Thresholds, p: Plant) -> tuple[Array, Array]:
    # switch while compressing: go on compressing against F + f, then rebound with F − f
    # (eq. 4.25 is wrong in print, ERRATA; the energy form below replaces 4.25–4.32)
    x, v = _in_compression(ts - th.t_c2, th.v_spring, p)
    w, k, fc = p.omega, p.k, p.force + p.friction
    theta0 = np.arctan2(-v / w, x - fc / k)  # in (π/2, π]: the turn is at θ = π
    # compression y by energy about the new equilibrium (no difference of near-equals):
    # k·y² + 2·fc·y = m·v² + k·x² − 2·fc·x
    rhs = p.mass * v * v + k * x * x - 2.0 * fc * x
    y = rhs / (np.sqrt(fc * fc + k * rhs) + fc)
    t_reb, v_out = _rebound_from_rest(y, p)
    t_fly, v_imp = _to_plate_from_spring(v_out, p)
    return ts + (np.pi - theta0) / w + t_reb + t_fly, v_imp


def _case4(ts: Array, th: Thresholds, p: Plant) -> tuple[Array, Array]:
    t_reb, v_out = _rebound_from_rest(th.x_cs, p)  # eqs. 4.34–4.39
    t_fly, v_imp = _to_plate_from_spring(v_out, p)
    return ts + t_reb + t_fly, v_imp


def _case5(ts: Array, th: Thresholds, p: Plant) -> tuple[Array, Array]:
    # switch during the rebound: from the state under the posterior force, leave the spring
    # with F − f (replaces eqs. 4.40–4.47: the same arc, by angle instead of arctan forms)
    w, k = p.omega, p.k
    fr, fe = p.force + p.friction, p.force - p.friction
    tau = ts - th.t_c3
    stuck = ~th.rebounds  # static friction held the sphere at x_cs until the switch
    u0 = -th.x_cs + fr / k
    x = np.where(stuck, -th.x_cs, -fr / k + u0 * np.cos(w * tau))
    v = np.where(stuck, 0.0, -u0 * w * np.sin(w * tau))
    theta0 = np.arctan2(-v / w, x - fe / k)  # in (−π, −π/2): leaving when x = 0
    # exit speed by energy, exit angle −π + atan(k·v_out/(ω(F − f))) (not an arccos)
    v_out = np.sqrt(np.maximum(v * v + (k * x * x - 2.0 * fe * x) / p.mass, 0.0))
    theta_out = -np.pi + np.arctan(k * v_out / (w * fe))
    t_fly, v_imp = _to_plate_from_spring(v_out, p)
    return ts + (theta_out - theta0) / w + t_fly, v_imp


def _case6(ts: Array, th: Thresholds, p: Plant) -> tuple[Array, Array]:
    # eqs. 4.48–4.54: flying out under the posterior force, then pulled to the plate
    a2 = p.a_against
    tau = ts - th.t_c4
    x_s = th.v_exit * tau - 0.5 * a2 * tau * tau
    vs = th.v_exit - a2 * tau
    t_fly, v_imp = _flight(p.length - x_s, vs, p.a_along)
    return ts + t_fly, v_imp


def _subset(th: Thresholds, shape: tuple[int, ...], mask: npt.NDArray[np.bool_]) -> Thresholds:
    picked: dict[str, Any] = {
        f.name: np.broadcast_to(getattr(th, f.name), shape)[mask] for f in fields(th)
    }
    return Thresholds(**picked)


def delta_t(t_s: npt.ArrayLike, v0: npt.ArrayLike, p: Plant) -> Cycle:
    """Δt(t_s, v0+) of eq. 4.9, the impact speed at its end, and the case; broadcasts.

    Thresholds depend on v0 only, so on a grid pass t_s as a column and v0 as a row.
    """
    ts_in = np.asarray(t_s, dtype=np.float64)
    v0_in = np.asarray(v0, dtype=np.float64)
    if np.any(ts_in < 0) or np.any(v0_in < 0):
        raise ValueError("t_s and v0 must be >= 0")
    th_small = thresholds(v0_in, p)
    shape = np.broadcast_shapes(ts_in.shape, v0_in.shape)
    ts = np.broadcast_to(ts_in, shape)

    def full(a: Array) -> Array:
        return np.broadcast_to(a, shape)

    t_c1, t_c2, t_c3 = full(th_small.t_c1), full(th_small.t_c2), full(th_small.t_c3)
    t_c4, t_c5, t_end = full(th_small.t_c4), full(th_small.t_c5), full(th_small.t_end)
    case = np.zeros(shape, dtype=np.int64)
    with np.errstate(invalid="ignore"):
        case[ts < t_end] = 6  # refined below; beyond t_end: 7 if the plate is reached, else 0
        case[ts >= t_end] = np.where(np.isnan(t_c5[ts >= t_end]), 0, 7)
        case[(ts < t_c4) | (np.isnan(t_c4) & (ts < t_end))] = 5
        case[ts == t_c3] = 4
        case[ts < t_c3] = 3
        case[ts <= t_c2] = 2
        case[ts < t_c1] = 1  # NaN compares false: no case 1 when v0² ≥ 2·a2·L
    dt = np.full(shape, np.nan)
    v_imp = np.full(shape, np.nan)
    v0b = full(v0_in)

    def sub(th_field: Array, mask: npt.NDArray[np.bool_]) -> Array:
        return full(th_field)[mask]

    for n in range(1, 8):
        mask = case == n
        if not mask.any():
            continue
        tsm = ts[mask]
        if n in (3, 4, 5, 6):
            th = _subset(th_small, shape, mask)
        if n == 1:
            d, v = _case1(tsm, v0b[mask], p)
        elif n == 2:
            d, v = _case2(tsm, v0b[mask], p)
        elif n == 3:
            d, v = _case3(tsm, th, p)
        elif n == 4:
            d, v = _case4(tsm, th, p)
        elif n == 5:
            d, v = _case5(tsm, th, p)
        elif n == 6:
            d, v = _case6(tsm, th, p)
        else:
            d, v = sub(th_small.t_c5, mask), sub(th_small.v_return, mask)  # case vii
        dt[mask] = d
        v_imp[mask] = v
    return Cycle(dt, v_imp, case)
