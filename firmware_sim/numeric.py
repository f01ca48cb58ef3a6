"""Numeric mode of the plant: a force that depends on t, x, v and extra ODE states.

Adaptive integration (scipy `solve_ivp`, DOP853) between events, with terminal event
location for the plate, the spring boundary, velocity zero and (when stuck) break-away.
The state is [x, v, z…]; the force law supplies the force and dz/dt (later: coil currents).
Same policy interface, start conditions and outputs as the exact mode; Coulomb friction.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from estimator.params import HammerParams
from firmware_sim.plant import (
    REST_SPEED_M_PER_S,
    EndReason,
    EventKind,
    FloatArray,
    Start,
    Trajectory,
)
from firmware_sim.policy import SwitchingPolicy

_HORIZON_S = 1.0
_COINCIDE_S = 1e-12  # a velocity zero this close to a segment start is taken at the start


class ForceLaw(Protocol):
    """Force on the sphere along the tube, given the policy's drive level (in units of F_mag)."""

    @property
    def n_states(self) -> int: ...

    def initial_states(self) -> FloatArray: ...

    def evaluate(
        self, t: float, x: float, v: float, z: FloatArray, level: float
    ) -> tuple[float, FloatArray]:
        """(force N, dz/dt) at time t (s), position x (m), velocity v (m/s), states z."""
        ...


@dataclass(frozen=True)
class ConstantForceLaw:
    """F = F_mag · level: the thesis' constant gradient force, as a numeric-mode force law."""

    force: float

    @property
    def n_states(self) -> int:
        return 0

    def initial_states(self) -> FloatArray:
        return np.zeros(0)

    def evaluate(
        self, t: float, x: float, v: float, z: FloatArray, level: float
    ) -> tuple[float, FloatArray]:
        return self.force * level, np.zeros(0)


@dataclass(frozen=True)
class _Drive:
    """The policy's drive from time t0: level c + a·sin(Ω·(t − t0) + φ)."""

    c: float
    a: float
    om: float
    phi: float
    t0: float

    def level(self, t: float) -> float:
        return self.c + self.a * math.sin(self.om * (t - self.t0) + self.phi) if self.a else self.c


def _event(func: Callable[[float, FloatArray], float], direction: float) -> Callable[..., float]:
    ev: Callable[..., float] = func
    ev.terminal = True  # type: ignore[attr-defined]
    ev.direction = direction  # type: ignore[attr-defined]
    return ev


def _missed_crossing(
    sol: object, t_rev: float, in_spring: bool, length: float
) -> tuple[float, EventKind] | None:
    """A boundary crossed and re-crossed inside one step shows no sign change at the step
    ends; only a reversal turns x back, so a reversal beyond a boundary betrays it."""
    dense = sol.sol  # type: ignore[attr-defined]
    x_rev = float(dense(t_rev)[0])
    if in_spring:
        if x_rev <= 0.0:
            return None
        bound, kind = 0.0, EventKind.SPRING_RELEASE
    elif x_rev < 0.0:
        bound, kind = 0.0, EventKind.SPRING_CONTACT
    elif x_rev > length:
        bound, kind = length, EventKind.IMPACT
    else:
        return None
    sign = 1.0 if x_rev > bound else -1.0
    steps = [float(tt) for tt in sol.t if tt < t_rev]  # type: ignore[attr-defined]
    t_ok = next(tt for tt in reversed(steps) if sign * (float(dense(tt)[0]) - bound) < 0.0)
    root = brentq(lambda tt: float(dense(tt)[0]) - bound, t_ok, t_rev, xtol=1e-15, rtol=1e-15)
    return float(root), kind


def simulate_numeric(
    params: HammerParams,
    policy: SwitchingPolicy,
    n_impacts: int,
    *,
    force_law: ForceLaw | None = None,
    start: Start | None = None,
    t_max: float = math.inf,
    rtol: float = 1e-12,
    atol: float = 1e-15,
    max_segments: int | None = None,
) -> Trajectory:
    """Integrate the plant numerically until n_impacts impacts, t_max, or a stall."""
    if params.friction_model != "coulomb":
        raise ValueError(
            f"friction_model = {params.friction_model!r}: the numeric plant has Coulomb "
            "friction only (the exact plant has the rolling model)"
        )
    law: ForceLaw = force_law or ConstantForceLaw(params.force)
    start = start or Start.rest_on_plate(params)
    m, k, length, fc = params.mass, params.k, params.length, params.friction
    t = 0.0
    x, v = float(start.x), float(start.v)
    z = np.asarray(law.initial_states(), dtype=np.float64)
    nz = z.shape[0]
    in_spring = x < 0.0
    stuck = start.resting_on_plate
    at_plate = start.resting_on_plate
    impacts: list[tuple[float, float]] = []
    log: list[tuple[float, int, float, float]] = []
    reason = EndReason.SEGMENTS
    segments = 0
    budget = max_segments if max_segments is not None else 10_000 + 400 * n_impacts

    while segments < budget:
        if len(impacts) >= n_impacts:
            reason = EndReason.IMPACTS
            break
        if t >= t_max:
            reason = EndReason.TIME
            break
        segments += 1
        if not stuck:
            # a crossing that fell on the end of the last span is not reported by solve_ivp
            if not in_spring and x <= 0.0 and v < 0.0:
                x, in_spring = 0.0, True
                log.append((t, int(EventKind.SPRING_CONTACT), x, v))
            elif in_spring and x >= 0.0 and v > 0.0:
                x, in_spring = 0.0, False
                log.append((t, int(EventKind.SPRING_RELEASE), x, v))
        drive = _Drive(*policy.drive(t), t0=t)
        k_now = k if in_spring else 0.0

        t_sched = policy.next_scheduled()
        t_end = min(t_sched, t + _HORIZON_S, t_max)
        if t_end <= t:
            if t_sched <= t:
                policy.on_scheduled(t_sched)
            continue
        if stuck:
            hold_fwd = not at_plate

            def f_net(
                tt: float, zz: FloatArray, x: float = x, d: _Drive = drive, ks: float = k_now
            ) -> float:
                return law.evaluate(tt, x, 0.0, zz, d.level(tt))[0] - ks * x

            f0 = f_net(t, z)
            if f0 < -fc or (hold_fwd and f0 > fc):
                stuck = at_plate = False
                log.append((t, int(EventKind.UNSTICK), x, 0.0))
                continue
            if nz == 0 and drive.a == 0.0 and t_sched == math.inf:
                reason = EndReason.STALLED
                break

            def rhs_stuck(tt: float, y: FloatArray, x: float = x, d: _Drive = drive) -> FloatArray:
                return law.evaluate(tt, x, 0.0, y, d.level(tt))[1]

            events = [_event(lambda tt, y: f_net(tt, y) + fc, -1.0)]
            if hold_fwd:
                events.append(_event(lambda tt, y: f_net(tt, y) - fc, 1.0))
            sol = solve_ivp(
                rhs_stuck, (t, t_end), z, method="DOP853", rtol=rtol, atol=atol, events=events
            )
            hit = [(float(te[0]), i) for i, te in enumerate(sol.t_events) if len(te)]
            if hit:
                t_hit, i_ev = min(hit)
                t, z = t_hit, np.asarray(sol.y_events[i_ev][0], dtype=np.float64)
                stuck = at_plate = False
                log.append((t, int(EventKind.UNSTICK), x, 0.0))
            else:
                t, z = t_end, np.asarray(sol.y[:, -1], dtype=np.float64)
                if t_end == t_sched:
                    policy.on_scheduled(t)
            continue
        # moving: the friction direction is fixed for the segment
        f0 = law.evaluate(t, x, v, z, drive.level(t))[0] - k_now * x
        f_slow = f0 if v == 0.0 else f0 - (fc if v > 0.0 else -fc)
        if v != 0.0 and v * f_slow < 0.0 and abs(v) * m <= _COINCIDE_S * abs(f_slow):
            # a velocity zero within rounding of this start (an event just before it)
            v = 0.0
            log.append((t, int(EventKind.REVERSAL), x, 0.0))
            policy.on_reversal(t, x)
            drive = _Drive(*policy.drive(t), t0=t)
            if abs(law.evaluate(t, x, 0.0, z, drive.level(t))[0] - k_now * x) <= fc:
                stuck = True
                log.append((t, int(EventKind.STICK), x, 0.0))
                continue
        if v != 0.0:
            sgn = 1.0 if v > 0.0 else -1.0
        else:
            sgn = 1.0 if law.evaluate(t, x, 0.0, z, drive.level(t))[0] - k_now * x > 0.0 else -1.0

        def rhs(
            tt: float, y: FloatArray, sgn: float = sgn, d: _Drive = drive, ks: float = k_now
        ) -> FloatArray:
            force, dz = law.evaluate(tt, y[0], y[1], y[2:], d.level(tt))
            out = np.empty(2 + nz)
            out[0] = y[1]
            out[1] = (force - ks * y[0] - fc * sgn) / m
            out[2:] = dz
            return out

        kinds: list[EventKind] = []
        events = []
        if in_spring:
            events.append(_event(lambda tt, y: y[0], 1.0))
            kinds.append(EventKind.SPRING_RELEASE)
        else:
            if not (x >= length and v <= 0.0 and sgn < 0.0):
                # leaving the plate, the sphere cannot return before a reversal ends the span;
                # a force that ramps up from zero would let x − L stay 0 to rounding and
                # solve_ivp report that as a root at the start
                events.append(_event(lambda tt, y: y[0] - length, 1.0))
                kinds.append(EventKind.IMPACT)
            events.append(_event(lambda tt, y: y[0], -1.0))
            kinds.append(EventKind.SPRING_CONTACT)
        events.append(_event(lambda tt, y: y[1], -sgn))
        kinds.append(EventKind.REVERSAL)
        y0 = np.concatenate(([x, v], z))
        sol = solve_ivp(
            rhs,
            (t, t_end),
            y0,
            method="DOP853",
            rtol=rtol,
            atol=atol,
            events=events,
            dense_output=True,
        )
        hit = [(float(te[0]), i) for i, te in enumerate(sol.t_events) if len(te)]
        if not hit:
            t = t_end
            y = sol.y[:, -1]
            x, v, z = float(y[0]), float(y[1]), np.asarray(y[2:], dtype=np.float64)
            if t_end == t_sched:
                policy.on_scheduled(t)
            continue
        t_hit, i_ev = min(hit)
        kind = kinds[i_ev]
        if kind is EventKind.REVERSAL:
            missed = _missed_crossing(sol, t_hit, in_spring, length)
            if missed is not None:
                t_hit, kind = missed
        y = sol.sol(t_hit) if kind is not kinds[i_ev] else sol.y_events[i_ev][0]
        t = t_hit
        x, v, z = float(y[0]), float(y[1]), np.asarray(y[2:], dtype=np.float64)
        if kind is EventKind.IMPACT:
            x = length
            if v <= REST_SPEED_M_PER_S:
                v = 0.0
                stuck = at_plate = True
                log.append((t, int(EventKind.REST_ON_PLATE), x, 0.0))
            else:
                impacts.append((t, v))
                log.append((t, int(kind), x, v))
                policy.on_impact(t, v, params.e * v)
                v = -params.e * v
        elif kind is EventKind.SPRING_CONTACT or kind is EventKind.SPRING_RELEASE:
            x = 0.0
            in_spring = kind is EventKind.SPRING_CONTACT
            log.append((t, int(kind), x, v))
        else:
            v = 0.0
            log.append((t, int(kind), x, 0.0))
            policy.on_reversal(t, x)
            c2, a2, _om2, phi2 = policy.drive(t)
            lvl = c2 + a2 * math.sin(phi2)
            if abs(law.evaluate(t, x, 0.0, z, lvl)[0] - (k * x if in_spring else 0.0)) <= fc:
                stuck = True
                log.append((t, int(EventKind.STICK), x, 0.0))
    times = np.array([i[0] for i in impacts])
    speeds = np.array([i[1] for i in impacts])
    return Trajectory(
        impact_times=times,
        impact_speeds=speeds,
        impact_speeds_after=params.e * speeds,
        event_times=np.array([r[0] for r in log]),
        event_kinds=np.array([r[1] for r in log], dtype=np.int64),
        event_x=np.array([r[2] for r in log]),
        event_v=np.array([r[3] for r in log]),
        end_reason=reason,
        final_time=t,
        final_x=x,
        final_v=v,
        segments=segments,
    )
