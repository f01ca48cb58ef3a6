"""Numeric mode of the plant: a force that depends on t, x, v and extra ODE states.

Adaptive integration (scipy `solve_ivp`, DOP853) between events, with terminal event
location for the plate, the spring boundary, velocity zero and (when stuck) break-away.
The state is [x, v, z…] (and the slip v − r·ω in the rolling model); the force law supplies
the force and dz/dt (the coil currents).
Same policy interface, start conditions and outputs as the exact mode; Coulomb friction, or
the rolling/sliding model of thesis §5.5.1 with the exact mode's rules (docs/plant.md: roll
while |v − r·ω| < 0.005 m/s and |F_net| < μ_k·m·g, grip while v_rel = 0 and |F_net| <
3.5·μ_k·m·g, slide otherwise), each a segment whose ends are located as events.
"""

from __future__ import annotations

import functools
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
    ROLLING_BAND_M_PER_S,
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


_COULOMB, _ROLL, _GRIP, _SLIDE = 0, 1, 2, 3
Root = Callable[[float, FloatArray], float]


def _force_at(net_force: Root, level: float) -> Root:
    """An event function: the net force crosses `level`."""
    return lambda tt, y: net_force(tt, y) - level


def _toward_zero(
    root: Root,
    rhs: Callable[[float, FloatArray], FloatArray],
    t: float,
    y: FloatArray,
    tol: float,
) -> float | None:
    """The direction in which `root` can next cross zero from the segment's start: toward
    zero from its side, or, at zero now (a transition just taken), opposite to where it is
    heading (a short step tells); None when it stays at zero (nothing to locate)."""
    g0 = root(t, y)
    if abs(g0) > tol:
        return -1.0 if g0 > 0.0 else 1.0
    # a Heun step of 0.1 µs: second order, for a root whose rate is itself zero at the start
    # (the slip at F_net = 3.5·μ_k·m·g); an Euler step would see only the rounding
    h = 1e-7
    k1 = rhs(t, y)
    k2 = rhs(t + h, y + h * k1)
    step = root(t + h, y + 0.5 * h * (k1 + k2)) - g0
    if abs(step) <= 1e-6 * tol:
        return None
    return -1.0 if step > 0.0 else 1.0


def _slip_at(slip_index: int, offset: float) -> Root:
    """An event function: the slip v − r·ω crosses `offset`."""
    return lambda tt, y: float(y[slip_index] - offset)


def _rolling_mode(v_rel: float, f_net: float, fmu: float, band: float) -> tuple[int, float]:
    """The rolling model's dynamics from a state (docs/plant.md), and the sliding friction's
    sign (the sign of v_rel, or of the force that sets it sliding)."""
    if abs(v_rel) <= band * (1.0 + 1e-9) and abs(f_net) < fmu:
        return _ROLL, 0.0
    if abs(v_rel) <= 1e-14 and abs(f_net) < 3.5 * fmu:
        return _GRIP, 0.0
    if abs(v_rel) > 1e-14:
        return _SLIDE, 1.0 if v_rel > 0.0 else -1.0
    return _SLIDE, 1.0 if f_net > 0.0 else -1.0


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
    law: ForceLaw = force_law or ConstantForceLaw(params.force)
    start = start or Start.rest_on_plate(params)
    m, k, length = params.mass, params.k, params.length
    rolling = params.friction_model == "rolling"
    # the rolling model replaces the Coulomb friction (and holds nothing at rest: it rolls)
    fc = 0.0 if rolling else params.friction
    fmu, band = params.rolling_friction, ROLLING_BAND_M_PER_S
    # the slip v − r·ω, m/s, integrated itself (as a difference of two speeds it would carry
    # their rounding, far above the zero the transitions are located at); the start's (0 from
    # rest, where ω = v/r: docs/plant.md, assumption 3)
    slip = float(start.slip) if rolling else 0.0
    n_slip = 1 if rolling else 0  # the slip is a state of the rolling model only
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
            if not rolling and abs(law.evaluate(t, x, 0.0, z, drive.level(t))[0] - k_now * x) <= fc:
                stuck = True
                log.append((t, int(EventKind.STICK), x, 0.0))
                continue
        if v != 0.0:
            sgn = 1.0 if v > 0.0 else -1.0
        else:
            sgn = 1.0 if law.evaluate(t, x, 0.0, z, drive.level(t))[0] - k_now * x > 0.0 else -1.0

        def rhs(
            tt: float,
            y: FloatArray,
            sgn: float = sgn,
            d: _Drive = drive,
            ks: float = k_now,
            mode: int = _COULOMB,
            slide: float = 0.0,
        ) -> FloatArray:
            force, dz = law.evaluate(tt, y[0], y[1], y[2 : 2 + nz], d.level(tt))
            net = force - ks * y[0]
            out = np.empty(2 + nz + n_slip)
            out[0] = y[1]
            if mode == _COULOMB:
                out[1] = (net - fc * sgn) / m
            elif mode == _SLIDE:
                out[1] = (net - fmu * slide) / m
            else:  # rolling: no drag; gripping: (2/7)·F_net holds it, x'' = (5/7)·F_net/m
                out[1] = (net if mode == _ROLL else net * 5.0 / 7.0) / m
            out[2 : 2 + nz] = dz
            if n_slip:
                # v' − r·ω': sliding, the friction's torque spins the sphere (I = 2/5·m·r²);
                # rolling and gripping, ω follows v and the slip stays as it is
                out[2 + nz] = out[1] - 2.5 * fmu * slide / m if mode == _SLIDE else 0.0
            return out

        def net_force(tt: float, y: FloatArray, d: _Drive = drive, ks: float = k_now) -> float:
            return float(law.evaluate(tt, y[0], y[1], y[2 : 2 + nz], d.level(tt))[0] - ks * y[0])

        mode, slide = _COULOMB, 0.0  # the rolling model's dynamics for this segment
        y0 = np.concatenate(([x, v], z, [slip] if rolling else []))
        if rolling:
            f_now = f0
            if min(abs(abs(f0) - fmu), abs(abs(f0) - 3.5 * fmu)) <= 1e-9 * fmu:
                # on a threshold (a transition just taken): where the force is heading decides
                # (to first order the same whatever the dynamics: x' = v, z' the law's)
                h = 1e-9
                f_now = net_force(t + h, y0 + h * rhs(t, y0, mode=_ROLL))
            mode, slide = _rolling_mode(slip, f_now, fmu, band)
        seg_rhs = functools.partial(rhs, mode=mode, slide=slide)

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
        if rolling:  # the ends of this rolling-model segment: re-decide the dynamics there
            limits = (fmu, 3.5 * fmu) if mode == _GRIP else (fmu, fmu)
            # (root, what counts as zero: a transition just taken leaves it within rounding)
            roots = [
                (_force_at(net_force, side * lim), 1e-9 * fmu)
                for lim in limits
                for side in (-1.0, 1.0)
            ]
            if mode == _SLIDE:
                roots += [(_slip_at(2 + nz, off), 1e-9 * band) for off in (0.0, slide * band)]
            for root, tol in roots:
                direction = _toward_zero(root, seg_rhs, t, y0, tol)
                if direction is not None:
                    events.append(_event(root, direction))
                    kinds.append(EventKind.ROLL_MODE)
        sol = solve_ivp(
            seg_rhs,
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
            x, v, z = float(y[0]), float(y[1]), np.asarray(y[2 : 2 + nz], dtype=np.float64)
            slip = float(y[2 + nz]) if rolling else 0.0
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
        x, v, z = float(y[0]), float(y[1]), np.asarray(y[2 : 2 + nz], dtype=np.float64)
        slip = float(y[2 + nz]) if rolling else 0.0
        if kind is EventKind.ROLL_MODE:  # rolling ↔ gripping ↔ sliding: a new segment decides
            if abs(slip) <= 1e-9 * band:  # the slip ended: exactly, not to rounding
                slip = 0.0
            elif abs(abs(slip) - band) <= 1e-9 * band:  # at the band's edge, exactly
                slip = band if slip > 0.0 else -band
            continue
        if kind is EventKind.IMPACT:
            x = length
            if v <= REST_SPEED_M_PER_S:
                v = slip = 0.0  # at rest: ω = 0 (assumption 3)
                stuck = at_plate = True
                log.append((t, int(EventKind.REST_ON_PLATE), x, 0.0))
            else:
                impacts.append((t, v))
                log.append((t, int(kind), x, v))
                policy.on_impact(t, v, params.e * v)
                slip -= (1.0 + params.e) * v  # v reverses, ω does not (assumption 2)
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
            f_rev = law.evaluate(t, x, 0.0, z, lvl)[0] - (k * x if in_spring else 0.0)
            if not rolling and abs(f_rev) <= fc:  # rolling, nothing holds it (docs/plant.md)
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
        final_slip=slip,
    )
