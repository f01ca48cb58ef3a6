"""One cycle of the partially closed loop in closed form (thesis §4.2.1, eqs. 4.9–4.54).

The cycle starts just after an impact: x = L, moving posterior at v0 = v0+ ≥ 0, force
posterior; at t_s the force turns anterior and stays so until the next impact. Δt is the
time to that impact. Derived phase by phase from first principles (the printed forms are
cross-checks; docs/closed_form.md lists where they are garbled), with Coulomb friction f <
F built in: the acceleration is a1 = (F − f)/m when the force is along the motion and a2 =
(F + f)/m against it; on the spring each phase is a harmonic arc about its own
equilibrium. With f = 0 both are a = F/m and the seven cases of eq. 4.9 come out.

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

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from estimator._jit import as_plane, njit
from estimator.params import HammerParams

Array = npt.NDArray[np.float64]
FRICTION_CAP = 0.9  # Plant.from_params(capped=True): friction at most this share of F
PlantConstants = tuple[float, float, float, float, float]  # k, F, f, L, m
ThresholdTuple = tuple[float, float, float, float, float, float, float, float, float, float, float]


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

    @classmethod
    def from_params(cls, params: HammerParams, *, capped: bool = False) -> Plant:
        """The closed forms' plant of the hammer (its Coulomb friction). capped: friction at
        most 0.9·F, so that an identified or configured friction near F (a sphere that barely
        moves) still gives a plant the kernels can evaluate."""
        p = params
        friction = min(p.friction, FRICTION_CAP * p.force) if capped else p.friction
        return cls(p.k, p.force, p.length, p.mass, friction)

    @property
    def omega(self) -> float:
        return float(np.sqrt(self.k / self.mass))  # eq. 4.15

    @property
    def constants(self) -> PlantConstants:
        """(k, F, f, L, m): the arguments of the compiled kernels."""
        return (
            float(self.k),
            float(self.force),
            float(self.friction),
            float(self.length),
            float(self.mass),
        )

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


@njit
def _flight(d: float, v: float, acc: float) -> tuple[float, float]:
    """Time and final speed over distance d, starting at speed v, speeding up at acc."""
    v_end = math.sqrt(v * v + 2.0 * acc * d)
    return 2.0 * d / (v + v_end), v_end


@njit
def _stage_spring(v0: float, a1: float, a2: float, L: float) -> tuple[float, float, float]:
    """t_c1 (NaN: absent), t_c2 and the speed v1 on reaching the spring."""
    # t_c1: the turning point after the switch lies exactly on the spring's free end;
    # a1(a1+a2)t² + 2v0(a1+a2)t + v0² − 2a2L = 0, written without cancellation
    # (eq. 4.10 as corrected, docs/closed_form.md errata, when f = 0; exists only if v0² < 2·a2·L)
    s = a1 + a2
    t_c1 = math.nan
    if v0 * v0 < 2.0 * a2 * L:
        disc = v0 * v0 * s * s - a1 * s * (v0 * v0 - 2.0 * a2 * L)
        t_c1 = (2.0 * a2 * L - v0 * v0) / (v0 * s + math.sqrt(disc))
    t_c2, v1 = _flight(L, v0, a1)  # eq. 4.11
    return t_c1, t_c2, v1


@njit
def _stage_compression(
    t_c2: float, v1: float, k: float, F: float, f: float, m: float
) -> tuple[float, float]:
    """t_c3 and the maximum compression x_cs under the posterior force."""
    w = math.sqrt(k / m)
    fe = F - f  # compression under the posterior force: equilibrium at −(F − f)/k
    t_c3 = t_c2 + (math.pi - math.atan(k * v1 / (w * fe))) / w  # eq. 4.12
    x_cs = (math.sqrt(fe * fe + k * m * v1 * v1) + fe) / k  # eq. 4.7 with v = v0
    return t_c3, x_cs


@njit
def _stage_return(
    v0: float,
    v1: float,
    t_c3: float,
    x_cs: float,
    k: float,
    F: float,
    f: float,
    L: float,
    m: float,
) -> tuple[float, float, float, float, float, float]:
    """rebounds (1.0/0.0), v_exit, t_c4, v_ret, t_c5 (NaN: absent) and t_end."""
    w = math.sqrt(k / m)
    a2 = (F + f) / m
    fr = F + f  # rebound under the posterior force: equilibrium at −(F + f)/k
    rebounds = 1.0 if k * x_cs - F > f else 0.0  # a flag, as a float: one tuple type
    # energy: F's work cancels over in-and-out, friction takes f per metre each way, so
    # the exit and return speeds carry no cancellation (exactly v1 and v0 when f = 0)
    v_exit_sq = v1 * v1 - 4.0 * f * x_cs / m
    v_ret_sq = v0 * v0 - 4.0 * f * (L + x_cs) / m
    v_exit = t_c4 = t_c5 = math.nan
    v_ret = math.sqrt(v_ret_sq) if v_ret_sq >= 0.0 else math.nan
    if v_exit_sq >= 0.0:
        v_exit = math.sqrt(v_exit_sq)
        # rebound arc about −(F + f)/k: ωτ = π − atan(k·v_exit/(ω(F + f))); arctan, not
        # arccos, keeps a nearly tangent exit accurate
        t_c4 = t_c3 + (math.pi - math.atan(k * v_exit / (w * fr))) / w  # eq. 4.13 when f = 0
        if v_ret_sq >= 0.0:
            # under the posterior force after leaving the spring: back to the plate, or turn
            t_c5 = t_c4 + 2.0 * L / (v_exit + v_ret)  # eq. 4.14 when f = 0
        t_turn = t_c4 + v_exit / a2
    elif rebounds != 0.0:
        t_turn = t_c3 + math.pi / w
    else:
        t_turn = math.inf
    t_end = t_turn if math.isnan(t_c5) else t_c5
    return rebounds, v_exit, t_c4, v_ret, t_c5, t_end


@njit
def thresholds_scalar(
    v0: float, k: float, F: float, f: float, L: float, m: float
) -> ThresholdTuple:
    """The fields of `Thresholds`, in order, for one v0 (the compiled core)."""
    a1, a2 = (F - f) / m, (F + f) / m
    t_c1, t_c2, v1 = _stage_spring(v0, a1, a2, L)
    t_c3, x_cs = _stage_compression(t_c2, v1, k, F, f, m)
    rebounds, v_exit, t_c4, v_ret, t_c5, t_end = _stage_return(v0, v1, t_c3, x_cs, k, F, f, L, m)
    return t_c1, t_c2, t_c3, t_c4, t_c5, v1, x_cs, rebounds, v_exit, v_ret, t_end


@njit
def _rebound_from_rest(y: float, k: float, fe: float, m: float) -> tuple[float, float]:
    """From rest at compression y, force anterior: time to leave the spring, exit speed."""
    w = math.sqrt(k / m)
    v = math.sqrt((k * y * y + 2.0 * fe * y) / m)  # eq. 4.39
    # eq. 4.35 / 4.5 is acos(F/(k·y + F))/ω; the same angle as atan(k·v/(ωF)) keeps its
    # accuracy for small y, where acos near 1 loses half the digits
    return math.atan(k * v / (w * fe)) / w, v


@njit
def _case1(ts: float, v0: float, a1: float, a2: float) -> tuple[float, float]:
    # eq. 4.17: stop at x_min > 0 under the anterior force, then fly from rest to the plate
    vs = v0 + a1 * ts
    drop = v0 * ts + 0.5 * a1 * ts * ts + vs * vs / (2.0 * a2)  # L − x_min
    return ts + vs / a2 + math.sqrt(2.0 * drop / a1), math.sqrt(2.0 * a1 * drop)


@njit
def _case2(
    ts: float, v0: float, k: float, F: float, f: float, L: float, m: float
) -> tuple[float, float]:
    # eqs. 4.18–4.22 (4.19–4.21 as corrected: docs/closed_form.md errata)
    w = math.sqrt(k / m)
    a1, a2, fe, fr = (F - f) / m, (F + f) / m, F - f, F + f
    x_s = L - v0 * ts - 0.5 * a1 * ts * ts
    vs = v0 + a1 * ts
    vc = math.sqrt(max(vs * vs - 2.0 * a2 * x_s, 0.0))  # v_2,1a: speed at the spring
    t_in = 2.0 * x_s / (vs + vc)  # t_2,1a
    # compressing against the anterior force
    y = m * vc * vc / (math.sqrt(fr * fr + k * m * vc * vc) + fr)
    t_comp = math.atan(k * vc / (w * fr)) / w  # half of eq. 4.19's when f = 0
    t_reb, v_out = _rebound_from_rest(y, k, fe, m)
    t_fly, v_imp = _flight(L, v_out, a1)  # eqs. 4.20, 4.26, 4.36, 4.42
    return ts + t_in + t_comp + t_reb + t_fly, v_imp


@njit
def _case3(
    ts: float, t_c2: float, v1: float, k: float, F: float, f: float, L: float, m: float
) -> tuple[float, float]:
    # switch while compressing: go on compressing against F + f, then rebound with F − f
    # (eq. 4.25 is wrong in print, docs/closed_form.md errata; the energy form below
    # replaces 4.25–4.32)
    w = math.sqrt(k / m)
    a1, fe, fr = (F - f) / m, F - f, F + f
    tau = ts - t_c2
    u0 = fe / k
    c, sn = math.cos(w * tau), math.sin(w * tau)
    x = -u0 + u0 * c - (v1 / w) * sn  # eqs. 4.28–4.29 in x, v
    v = -u0 * w * sn - v1 * c
    theta0 = math.atan2(-v / w, x - fr / k)  # in (π/2, π]: the turn is at θ = π
    # compression y by energy about the new equilibrium (no difference of near-equals):
    # k·y² + 2·fc·y = m·v² + k·x² − 2·fc·x
    rhs = m * v * v + k * x * x - 2.0 * fr * x
    y = rhs / (math.sqrt(fr * fr + k * rhs) + fr)
    t_reb, v_out = _rebound_from_rest(y, k, fe, m)
    t_fly, v_imp = _flight(L, v_out, a1)
    return ts + (math.pi - theta0) / w + t_reb + t_fly, v_imp


@njit
def _case4(
    ts: float, x_cs: float, k: float, F: float, f: float, L: float, m: float
) -> tuple[float, float]:
    t_reb, v_out = _rebound_from_rest(x_cs, k, F - f, m)  # eqs. 4.34–4.39
    t_fly, v_imp = _flight(L, v_out, (F - f) / m)
    return ts + t_reb + t_fly, v_imp


@njit
def _case5(
    ts: float,
    t_c3: float,
    x_cs: float,
    rebounds: float,
    k: float,
    F: float,
    f: float,
    L: float,
    m: float,
) -> tuple[float, float]:
    # switch during the rebound: from the state under the posterior force, leave the
    # spring with F − f (replaces eqs. 4.40–4.47: the same arc, by angle)
    w = math.sqrt(k / m)
    fe, fr = F - f, F + f
    tau = ts - t_c3
    if rebounds != 0.0:
        u0 = -x_cs + fr / k
        x = -fr / k + u0 * math.cos(w * tau)
        v = -u0 * w * math.sin(w * tau)
    else:  # static friction held the sphere at x_cs until the switch
        x, v = -x_cs, 0.0
    theta0 = math.atan2(-v / w, x - fe / k)  # in (−π, −π/2): leaving when x = 0
    # exit speed by energy, exit angle −π + atan(k·v_out/(ω(F − f))) (not an arccos)
    v_out = math.sqrt(max(v * v + (k * x * x - 2.0 * fe * x) / m, 0.0))
    theta_out = -math.pi + math.atan(k * v_out / (w * fe))
    t_fly, v_imp = _flight(L, v_out, fe / m)
    return ts + (theta_out - theta0) / w + t_fly, v_imp


@njit
def _case6(
    ts: float, t_c4: float, v_exit: float, F: float, f: float, L: float, m: float
) -> tuple[float, float]:
    # eqs. 4.48–4.54: flying out under the posterior force, then pulled to the plate
    a2 = (F + f) / m
    tau = ts - t_c4
    x_s = v_exit * tau - 0.5 * a2 * tau * tau
    vs = v_exit - a2 * tau
    t_fly, v_imp = _flight(L - x_s, vs, (F - f) / m)
    return ts + t_fly, v_imp


@njit
def _late_cases(
    ts: float,
    t_c3: float,
    x_cs: float,
    rebounds: float,
    t_c4: float,
    t_c5: float,
    v_exit: float,
    v_ret: float,
    t_end: float,
    k: float,
    F: float,
    f: float,
    L: float,
    m: float,
) -> tuple[float, float, int]:
    """Cases 5–7 and 0, once t_s is past t_c3."""
    if ts < t_c4 or (math.isnan(t_c4) and ts < t_end):
        d, v = _case5(ts, t_c3, x_cs, rebounds, k, F, f, L, m)
        return d, v, 5
    if ts < t_end:
        d, v = _case6(ts, t_c4, v_exit, F, f, L, m)
        return d, v, 6
    if math.isnan(t_c5):
        return math.nan, math.nan, 0
    return t_c5, v_ret, 7  # case vii: no switch before the impact


@njit
def cycle_scalar(
    ts: float, v0: float, k: float, F: float, f: float, L: float, m: float
) -> tuple[float, float, int]:
    """(Δt s, impact speed m/s, case) for one (t_s, v0+), computing only the thresholds
    the case needs (the estimator's inner loop)."""
    a1, a2 = (F - f) / m, (F + f) / m
    t_c1, t_c2, v1 = _stage_spring(v0, a1, a2, L)
    if ts < t_c1:  # NaN compares false: no case 1 when v0² ≥ 2·a2·L
        d, v = _case1(ts, v0, a1, a2)
        return d, v, 1
    if ts <= t_c2:
        d, v = _case2(ts, v0, k, F, f, L, m)
        return d, v, 2
    t_c3, x_cs = _stage_compression(t_c2, v1, k, F, f, m)
    if ts < t_c3:
        d, v = _case3(ts, t_c2, v1, k, F, f, L, m)
        return d, v, 3
    if ts == t_c3:
        d, v = _case4(ts, x_cs, k, F, f, L, m)
        return d, v, 4
    rebounds, v_exit, t_c4, v_ret, t_c5, t_end = _stage_return(v0, v1, t_c3, x_cs, k, F, f, L, m)
    return _late_cases(ts, t_c3, x_cs, rebounds, t_c4, t_c5, v_exit, v_ret, t_end, k, F, f, L, m)


@njit
def _cycle_given(
    ts: float, v0: float, th: ThresholdTuple, k: float, F: float, f: float, L: float, m: float
) -> tuple[float, float, int]:
    """`cycle_scalar` with the thresholds of v0 already known (grids over t_s)."""
    t_c1, t_c2, t_c3, t_c4, t_c5, v1, x_cs, rebounds, v_exit, v_ret, t_end = th
    if ts < t_c1:
        d, v = _case1(ts, v0, (F - f) / m, (F + f) / m)
        return d, v, 1
    if ts <= t_c2:
        d, v = _case2(ts, v0, k, F, f, L, m)
        return d, v, 2
    if ts < t_c3:
        d, v = _case3(ts, t_c2, v1, k, F, f, L, m)
        return d, v, 3
    if ts == t_c3:
        d, v = _case4(ts, x_cs, k, F, f, L, m)
        return d, v, 4
    return _late_cases(ts, t_c3, x_cs, rebounds, t_c4, t_c5, v_exit, v_ret, t_end, k, F, f, L, m)


@njit
def _thresholds_kernel(
    v0: Array, k: float, F: float, f: float, L: float, m: float, out: Array
) -> None:
    for i in range(v0.size):
        th = thresholds_scalar(v0[i], k, F, f, L, m)
        for j in range(11):
            out[j, i] = th[j]


@njit
def _delta_t_kernel(
    ts: Array,
    v0: Array,
    by_column: bool,
    k: float,
    F: float,
    f: float,
    L: float,
    m: float,
    dt: Array,
    v_imp: Array,
    case: npt.NDArray[np.int64],
) -> None:
    """ts, v0: 2-D broadcast views. Thresholds depend on v0 only: computed once per column
    when v0 is constant down each column (by_column), else whenever v0 changes."""
    n0, n1 = ts.shape
    if by_column:
        row = np.empty((n1, 11))  # small: stays in cache while the rows go by in order
        for j in range(n1):
            row[j, :] = thresholds_scalar(v0[0, j], k, F, f, L, m)
        for i in range(n0):
            for j in range(n1):
                th = (
                    row[j, 0],
                    row[j, 1],
                    row[j, 2],
                    row[j, 3],
                    row[j, 4],
                    row[j, 5],
                    row[j, 6],
                    row[j, 7],
                    row[j, 8],
                    row[j, 9],
                    row[j, 10],
                )
                dt[i, j], v_imp[i, j], case[i, j] = _cycle_given(
                    ts[i, j], v0[0, j], th, k, F, f, L, m
                )
        return
    last = math.nan
    th = thresholds_scalar(0.0, k, F, f, L, m)
    for i in range(n0):
        for j in range(n1):
            if v0[i, j] != last:
                last = v0[i, j]
                th = thresholds_scalar(last, k, F, f, L, m)
            dt[i, j], v_imp[i, j], case[i, j] = _cycle_given(ts[i, j], last, th, k, F, f, L, m)


def thresholds(v0: npt.ArrayLike, p: Plant) -> Thresholds:
    """Switching-time thresholds for post-impact speeds v0 (m/s)."""
    v0 = np.asarray(v0, dtype=np.float64)
    out = np.empty((11, v0.size))
    _thresholds_kernel(np.ascontiguousarray(v0).ravel(), *p.constants, out)
    cols = [out[j].reshape(v0.shape) for j in range(11)]
    cols[7] = cols[7] != 0.0
    return Thresholds(*cols)


def delta_t(t_s: npt.ArrayLike, v0: npt.ArrayLike, p: Plant) -> Cycle:
    """Δt(t_s, v0+) of eq. 4.9, the impact speed at its end, and the case; broadcasts.

    Thresholds depend on v0 only, so on a grid pass t_s as a column and v0 as a row.
    """
    ts_in = np.asarray(t_s, dtype=np.float64)
    v0_in = np.asarray(v0, dtype=np.float64)
    if np.any(ts_in < 0) or np.any(v0_in < 0):
        raise ValueError("t_s and v0 must be >= 0")
    shape = np.broadcast_shapes(ts_in.shape, v0_in.shape)
    ts2, v02 = as_plane(ts_in, shape), as_plane(v0_in, shape)
    dt = np.empty(ts2.shape)
    v_imp = np.empty(ts2.shape)
    case = np.empty(ts2.shape, dtype=np.int64)
    by_column = v02.strides[0] == 0
    _delta_t_kernel(ts2, v02, by_column, *p.constants, dt, v_imp, case)
    return Cycle(dt.reshape(shape), v_imp.reshape(shape), case.reshape(shape))
