"""Compiled core of the exact event-driven plant (see firmware_sim.plant for the API).

Within a segment the sphere obeys a linear ODE  x'' = -w2·x + p0 + pA·sin(Ω·τ + φ)
(τ: time since the segment start), so x(τ), v(τ), the net force and the spin are
quasi-polynomials on the basis [1, τ, τ², cos wτ, sin wτ, cos Ωτ, sin Ωτ]. Every event is a
zero of such a function: found by sampling at ≤ 1/8 of the shortest period, checking the
extrema in between, and bracketing with Brent's method to ~1e-15 s.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import types
from numba.extending import overload

from estimator._jit import njit, njit_generic, njit_inline
from firmware_sim.policy import SwitchingPolicy

# Sensor/plant event codes written to the event log.
EV_IMPACT = 0
EV_SPRING_CONTACT = 1
EV_SPRING_RELEASE = 2
EV_REVERSAL = 3
EV_BEAM_BLOCK = 4
EV_BEAM_CLEAR = 5
EV_REST_ON_PLATE = 6
EV_STICK = 7
EV_UNSTICK = 8
EV_ROLL = 9

# Why the run ended.
STATUS_IMPACTS = 0
STATUS_TIME = 1
STATUS_STALLED = 2
STATUS_SEGMENTS = 3
STATUS_RESONANT_DRIVE = 4
STATUS_ZENO = 5  # events without progress in time: a numerical dead end, reported

# Kinds of segment dynamics in the rolling model.
_SLIDE = 0
_ROLL = 1  # thesis §5.5.1 rolling: no drag, spin follows the speed
_GRIP = 2  # rolling without slip held by friction (the Filippov limit of sliding at v_rel = 0)

_NB = 7
_HORIZON_S = 1.0
_COINCIDE_S = 1e-12  # events closer than this to a segment start are taken at its start
_TIE_S = 1e-13  # a mode change this close to another event yields: the policy must see that one
_INF = math.inf


@njit
def _qeval(c: np.ndarray, tau: float, w: float, om: float) -> float:
    r: float = c[0] + tau * (c[1] + tau * c[2])
    if c[3] != 0.0 or c[4] != 0.0:
        r += c[3] * math.cos(w * tau) + c[4] * math.sin(w * tau)
    if c[5] != 0.0 or c[6] != 0.0:
        r += c[5] * math.cos(om * tau) + c[6] * math.sin(om * tau)
    return r


@njit
def _qderiv(c: np.ndarray, w: float, om: float, out: np.ndarray) -> None:
    out[0] = c[1]
    out[1] = 2.0 * c[2]
    out[2] = 0.0
    out[3] = w * c[4]
    out[4] = -w * c[3]
    out[5] = om * c[6]
    out[6] = -om * c[5]


@njit
def _brent(c: np.ndarray, w: float, om: float, a: float, b: float, fa: float, fb: float) -> float:
    """Root of the quasi-polynomial c in [a, b], fa·fb ≤ 0 (Brent 1973, inverse quadratic).
    Not shared with the estimator's Brent: numba (0.68) caches no function that takes
    another compiled function as an argument, so every process would compile both anew."""
    if fa == 0.0:
        return a
    if fb == 0.0:
        return b
    cc, fc = a, fa
    d = e = b - a
    for _ in range(200):
        if (fb > 0.0) == (fc > 0.0):
            cc, fc = a, fa
            d = e = b - a
        if abs(fc) < abs(fb):
            a, b, cc = b, cc, b
            fa, fb, fc = fb, fc, fb
        tol = 2.0 * 2.220446049250313e-16 * abs(b) + 5e-16
        m = 0.5 * (cc - b)
        if abs(m) <= tol or fb == 0.0:
            return b
        if abs(e) >= tol and abs(fa) > abs(fb):
            s = fb / fa
            if a == cc:
                p = 2.0 * m * s
                q = 1.0 - s
            else:
                q = fa / fc
                r = fb / fc
                p = s * (2.0 * m * q * (q - r) - (b - a) * (r - 1.0))
                q = (q - 1.0) * (r - 1.0) * (s - 1.0)
            if p > 0.0:
                q = -q
            else:
                p = -p
            if 2.0 * p < min(3.0 * m * q - abs(tol * q), abs(e * q)):
                e = d
                d = p / q
            else:
                d = m
                e = m
        else:
            d = m
            e = m
        a, fa = b, fb
        if abs(d) > tol:
            b += d
        else:
            b += tol if m > 0.0 else -tol
        fb = _qeval(c, b, w, om)
    return b


@njit
def _mag(c: np.ndarray) -> float:
    r = 0.0
    for i in range(_NB):
        r += abs(c[i])
    return r


@njit
def _side(
    c: np.ndarray, dc: np.ndarray, ddc: np.ndarray, w: float, om: float, atol: float
) -> float:
    """Which side of zero g is on, or about to be on when g(0) ≈ 0 (0: g ≡ 0 to 2nd order).

    A derivative counts only above rounding of its own terms: a touch like v ∝ −τ² must
    not be read from the noise in v'(0).
    """
    g0 = _qeval(c, 0.0, w, om)
    if abs(g0) > atol:
        return 1.0 if g0 > 0.0 else -1.0
    d1 = _qeval(dc, 0.0, w, om)
    if abs(d1) > 1e-12 * _mag(dc):
        return 1.0 if d1 > 0.0 else -1.0
    d2 = _qeval(ddc, 0.0, w, om)
    if abs(d2) > 1e-12 * _mag(ddc):
        return 1.0 if d2 > 0.0 else -1.0
    return 0.0


@njit
def _first_crossing(
    c: np.ndarray,
    dc: np.ndarray,
    w: float,
    om: float,
    tau_max: float,
    side: float,
    atol: float,
) -> float:
    """First τ in (0, tau_max] where g leaves `side` (reaches zero), or inf.

    g(0) ≈ 0 means g has just left zero toward `side`: a return to zero must then pass an
    extremum of g first, so the bracket starts there.
    """
    if side == 0.0 or tau_max <= 0.0:
        return _INF
    fmax = 0.0
    if c[3] != 0.0 or c[4] != 0.0:
        fmax = w
    if (c[5] != 0.0 or c[6] != 0.0) and om > fmax:
        fmax = om
    h = tau_max if fmax == 0.0 else min(tau_max, 2.0 * math.pi / fmax / 8.0)
    a = 0.0
    fa = _qeval(c, 0.0, w, om)
    da = _qeval(dc, 0.0, w, om)
    zero_start = abs(fa) <= atol
    while a < tau_max:
        b = min(a + h, tau_max)
        fb = _qeval(c, b, w, om)
        db = _qeval(dc, b, w, om)
        if zero_start:
            if side * db < 0.0:
                lo, flo = a, da
                if side * da <= 0.0:
                    lo = a + 1e-7 * (b - a)
                    flo = _qeval(dc, lo, w, om)
                if side * flo > 0.0:
                    te = _brent(dc, w, om, lo, b, flo, db)
                    fe = _qeval(c, te, w, om)
                    if side * fe <= 0.0:
                        return te
                    if side * fb <= 0.0:
                        return _brent(c, w, om, te, b, fe, fb)
        else:
            if side * fb <= 0.0:
                return _brent(c, w, om, a, b, fa, fb)
            if side * da < 0.0 and side * db > 0.0:
                # a local minimum of side·g inside (a, b): does it reach zero?
                te = _brent(dc, w, om, a, b, da, db)
                fe = _qeval(c, te, w, om)
                if side * fe <= 0.0:
                    return _brent(c, w, om, a, te, fa, fe)
        a, fa, da = b, fb, db
        zero_start = False
    return _INF


@njit
def _solve_segment(
    x0: float, v0: float, w2: float, p0: float, pa: float, om: float, phi: float, out: np.ndarray
) -> float:
    """Coefficients of x(τ) for x'' = -w2·x + p0 + pa·sin(Ωτ+φ); returns w."""
    for i in range(_NB):
        out[i] = 0.0
    if w2 > 0.0:
        w = math.sqrt(w2)
        dd = 0.0
        if pa != 0.0:
            dd = pa / (w2 - om * om)
        out[0] = p0 / w2
        out[5] = dd * math.sin(phi)
        out[6] = dd * math.cos(phi)
        out[3] = x0 - out[0] - out[5]
        out[4] = (v0 - om * out[6]) / w
        return w
    out[0] = x0
    out[1] = v0
    out[2] = 0.5 * p0
    if pa != 0.0:
        out[0] += pa * math.sin(phi) / (om * om)
        out[1] += pa * math.cos(phi) / om
        out[5] = -pa * math.sin(phi) / (om * om)
        out[6] = -pa * math.cos(phi) / (om * om)
    return 0.0


@njit_inline
def _log(
    log_t: np.ndarray,
    log_kind: np.ndarray,
    log_x: np.ndarray,
    log_v: np.ndarray,
    n: int,
    t: float,
    kind: int,
    x: float,
    v: float,
) -> int:
    if n < log_t.shape[0]:
        log_t[n] = t
        log_kind[n] = kind
        log_x[n] = x
        log_v[n] = v
    return n + 1


# The reflexes (firmware_sim/policies.py: the ideal and the partially closed loop, a constant
# level) as one float64 array, [mode, level, t_s, t_switch], and the functions on it. The
# plant takes that array straight (`run_exact_reflex`, cached on disk: numba caches no kernel
# that takes a jitclass, and compiling the plant for one costs seconds at every daemon's and
# board's start). They live here because numba checks only a kernel's own file for changes.
POSTERIOR = -1.0
ANTERIOR = 1.0
_CONSTANT, _PARTIAL, _IDEAL = 0, 1, 2
_MODE, _LEVEL, _T_S, _T_SWITCH = 0, 1, 2, 3


@njit
def reflex_drive(state: np.ndarray, t: float) -> tuple[float, float, float, float]:
    return state[_LEVEL], 0.0, 0.0, 0.0


@njit
def reflex_next_scheduled(state: np.ndarray) -> float:
    return float(state[_T_SWITCH])


@njit
def reflex_on_impact(state: np.ndarray, t: float, speed_before: float, speed_after: float) -> None:
    if state[_MODE] != _CONSTANT:
        state[_LEVEL] = POSTERIOR
    if state[_MODE] == _PARTIAL:
        state[_T_SWITCH] = t + state[_T_S]


@njit
def reflex_on_reversal(state: np.ndarray, t: float, x: float) -> None:
    if state[_MODE] == _IDEAL:  # the sphere was moving along the force; now the other way
        state[_LEVEL] = -state[_LEVEL]


@njit
def reflex_on_scheduled(state: np.ndarray, t: float) -> None:
    if state[_MODE] == _PARTIAL:
        state[_LEVEL] = ANTERIOR
        state[_T_SWITCH] = math.inf


# The policy's five calls, on a jitclass (its methods) or a reflex's state array (the
# functions above). In Python they dispatch by type; in compiled code the overloads below do.
def _drive(policy: Any, t: float) -> tuple[float, float, float, float]:
    return reflex_drive(policy, t) if isinstance(policy, np.ndarray) else policy.drive(t)


def _next_scheduled(policy: Any) -> float:
    return (
        reflex_next_scheduled(policy) if isinstance(policy, np.ndarray) else policy.next_scheduled()
    )


def _on_impact(policy: Any, t: float, speed_before: float, speed_after: float) -> None:
    if isinstance(policy, np.ndarray):
        reflex_on_impact(policy, t, speed_before, speed_after)
    else:
        policy.on_impact(t, speed_before, speed_after)


def _on_reversal(policy: Any, t: float, x: float) -> None:
    if isinstance(policy, np.ndarray):
        reflex_on_reversal(policy, t, x)
    else:
        policy.on_reversal(t, x)


def _on_scheduled(policy: Any, t: float) -> None:
    if isinstance(policy, np.ndarray):
        reflex_on_scheduled(policy, t)
    else:
        policy.on_scheduled(t)


# The plant calls its policy through these: a jitclass's methods, or a reflex's state array
# (firmware_sim/policies.py) through plain functions, so that one source compiles to both
# kernels below.
@overload(_drive)
def _drive_of(policy: Any, t: Any) -> Any:
    def of_array(policy: Any, t: Any) -> Any:
        return reflex_drive(policy, t)

    def of_class(policy: Any, t: Any) -> Any:
        return policy.drive(t)

    return of_array if isinstance(policy, types.Array) else of_class


@overload(_next_scheduled)
def _next_scheduled_of(policy: Any) -> Any:
    def of_array(policy: Any) -> Any:
        return reflex_next_scheduled(policy)

    def of_class(policy: Any) -> Any:
        return policy.next_scheduled()

    return of_array if isinstance(policy, types.Array) else of_class


@overload(_on_impact)
def _on_impact_of(policy: Any, t: Any, speed_before: Any, speed_after: Any) -> Any:
    def of_array(policy: Any, t: Any, speed_before: Any, speed_after: Any) -> Any:
        reflex_on_impact(policy, t, speed_before, speed_after)

    def of_class(policy: Any, t: Any, speed_before: Any, speed_after: Any) -> Any:
        policy.on_impact(t, speed_before, speed_after)

    return of_array if isinstance(policy, types.Array) else of_class


@overload(_on_reversal)
def _on_reversal_of(policy: Any, t: Any, x: Any) -> Any:
    def of_array(policy: Any, t: Any, x: Any) -> Any:
        reflex_on_reversal(policy, t, x)

    def of_class(policy: Any, t: Any, x: Any) -> Any:
        policy.on_reversal(t, x)

    return of_array if isinstance(policy, types.Array) else of_class


@overload(_on_scheduled)
def _on_scheduled_of(policy: Any, t: Any) -> Any:
    def of_array(policy: Any, t: Any) -> Any:
        reflex_on_scheduled(policy, t)

    def of_class(policy: Any, t: Any) -> Any:
        policy.on_scheduled(t)

    return of_array if isinstance(policy, types.Array) else of_class


def _run_exact(
    policy: SwitchingPolicy | np.ndarray,
    prm: np.ndarray,
    beams: np.ndarray,
    x0: float,
    v0: float,
    resting0: bool,
    slip0: float,
    t0: float,
    n_impacts: int,
    t_max: float,
    max_segments: int,
    imp_t: np.ndarray,
    imp_v: np.ndarray,
    log_t: np.ndarray,
    log_kind: np.ndarray,
    log_x: np.ndarray,
    log_v: np.ndarray,
    final: np.ndarray,
    sample_t: np.ndarray,
    sample_x: np.ndarray,
) -> tuple[int, int, int, int]:
    """Advance the plant from (x0, v0) at t0, slip v0 − r·ω0 = slip0 (the rolling model's);
    returns (status, impacts, events, segments). sample_t: ascending times at which the
    position is written to sample_x (those beyond the run's end are left as they were).

    prm = [m, k, F, L, e, coulomb_friction, rolling(0/1), mu_k·m·g, r_s, band, rest_speed].
    """
    m = prm[0]
    k = prm[1]
    fmag = prm[2]
    length = prm[3]
    e = prm[4]
    fc = prm[5]
    rolling = prm[6] != 0.0
    fmu = prm[7]
    rs = prm[8]
    band = prm[9]
    rest_speed = prm[10]
    nbeam = beams.shape[0]

    X = np.zeros(_NB)
    V = np.zeros(_NB)
    A = np.zeros(_NB)
    G = np.zeros(_NB)
    DG = np.zeros(_NB)
    DDG = np.zeros(_NB)
    FN = np.zeros(_NB)

    t_hi = t0
    t_lo = 0.0
    x = x0
    v = v0
    spin = (v0 - slip0) / rs if rolling else 0.0
    in_spring = x0 < 0.0
    stuck = resting0
    at_plate = resting0
    n_imp = 0
    n_ev = 0
    status = STATUS_SEGMENTS
    seg = 0
    idle = 0
    # zero tests on g(0): wider than the rounding left by a bracketed event
    xatol = 1e-13
    vatol = 1e-13
    fatol = 1e-10 * fmag
    n_samples = sample_t.shape[0]
    j_sample = 0
    while j_sample < n_samples and sample_t[j_sample] < t0:
        j_sample += 1
    while seg < max_segments:
        seg += 1
        if n_imp >= n_impacts:
            status = STATUS_IMPACTS
            break
        t = t_hi + t_lo
        if t >= t_max:
            status = STATUS_TIME
            break
        lvl_c, lvl_a, om, phi = _drive(policy, t)
        t_sched = _next_scheduled(policy)
        tau_s = _INF
        if t_sched < _INF:
            tau_s = max((t_sched - t_hi) - t_lo, 0.0)
        tau_max = min(tau_s, _HORIZON_S, (t_max - t_hi) - t_lo)
        has_sine = lvl_a != 0.0
        if has_sine and om <= 0.0:
            has_sine = False
        spring_f = -k * x if in_spring else 0.0
        # net applied force F_app(τ) + spring on the basis, N (x frozen)
        for i in range(_NB):
            FN[i] = 0.0
        FN[0] = fmag * lvl_c + spring_f
        if has_sine:
            FN[5] = fmag * lvl_a * math.sin(phi)
            FN[6] = fmag * lvl_a * math.cos(phi)
        tau_evt = _INF
        kind = -1
        edge_x = 0.0
        if stuck:
            f_hold = 0.0 if rolling else fc
            if at_plate or rolling:
                f_hold_fwd = _INF
            else:
                f_hold_fwd = f_hold
            _qderiv(FN, 0.0, om, DG)
            _qderiv(DG, 0.0, om, DDG)
            # leave backward when F_net < -f_hold
            for i in range(_NB):
                G[i] = FN[i]
            G[0] += f_hold
            sb = _side(G, DG, DDG, 0.0, om, fatol)
            tb = 0.0 if sb < 0.0 else _first_crossing(G, DG, 0.0, om, tau_max, sb, fatol)
            tf = _INF
            if f_hold_fwd < _INF:
                G[0] -= 2.0 * f_hold
                sf = _side(G, DG, DDG, 0.0, om, fatol)
                tf = 0.0 if sf > 0.0 else _first_crossing(G, DG, 0.0, om, tau_max, sf, fatol)
            tau_evt = min(tb, tf)
            if tau_evt <= tau_max and tau_evt < _INF:
                kind = EV_UNSTICK
            else:
                peak = abs(FN[0]) + (abs(fmag * lvl_a) if has_sine else 0.0)
                if tau_s == _INF and (not has_sine or peak <= f_hold):
                    # nothing can ever change the force again: the sphere stays put
                    status = STATUS_STALLED
                    break
                tau_evt = tau_max
            while j_sample < n_samples and sample_t[j_sample] <= t + tau_evt:
                sample_x[j_sample] = x
                j_sample += 1
        else:
            # --- moving: pick the dynamics of this segment ---
            w2 = k / m if in_spring else 0.0
            fnet0 = FN[0] + FN[5]
            f_slow = fnet0 if rolling or v == 0.0 else fnet0 - (fc if v > 0.0 else -fc)
            if v != 0.0 and v * f_slow < 0.0 and abs(v) * m <= _COINCIDE_S * abs(f_slow):
                # the velocity zero falls within rounding of this segment's start (an event
                # just before it, e.g. t_s = t_c3): it is a reversal now, not a motion
                kind = EV_REVERSAL
                tau_evt = 0.0
            roll_kind = _SLIDE
            sgn = 0.0
            if rolling:
                v_rel = v - rs * spin
                f_dec = fnet0
                if min(abs(abs(fnet0) - fmu), abs(abs(fnet0) - 3.5 * fmu)) <= fatol:
                    # on a threshold (a transition just taken) rounding would pick the side:
                    # where the force is heading does (dF_net/dt the same in every mode)
                    dfn = -k * v if in_spring else 0.0
                    if has_sine:
                        dfn += fmag * lvl_a * om * math.cos(phi)
                    if dfn != 0.0:
                        f_dec = fnet0 + (2.0 * fatol if dfn > 0.0 else -2.0 * fatol)
                if abs(v_rel) <= band * (1.0 + 1e-9) and abs(f_dec) < fmu:
                    roll_kind = _ROLL
                elif abs(v_rel) <= 1e-14 and abs(f_dec) < 3.5 * fmu:
                    roll_kind = _GRIP
                else:
                    roll_kind = _SLIDE
                    if abs(v_rel) > 1e-14:
                        sgn = 1.0 if v_rel > 0.0 else -1.0
                    else:
                        sgn = 1.0 if f_dec > 0.0 else -1.0
                fric = -fmu * sgn if roll_kind == _SLIDE else 0.0
            else:
                if v != 0.0:
                    sgn = 1.0 if v > 0.0 else -1.0
                else:
                    sgn = 1.0 if fnet0 > 0.0 else -1.0
                fric = -fc * sgn
            scale = 5.0 / 7.0 if roll_kind == _GRIP else 1.0
            w2 *= scale
            p0 = scale * (fmag * lvl_c + fric) / m
            pa = scale * fmag * lvl_a / m if has_sine else 0.0
            if pa != 0.0 and w2 > 0.0 and abs(w2 - om * om) <= 1e-9 * w2:
                status = STATUS_RESONANT_DRIVE
                break
            w = _solve_segment(x, v, w2, p0, pa, om, phi, X)
            _qderiv(X, w, om, V)
            _qderiv(V, w, om, A)
            # -- boundaries --
            # _side reads v, then the acceleration, when x sits on a boundary: heading out
            # of the region there (even from v = 0) means the boundary event is now
            _qderiv(A, w, om, DDG)
            if not in_spring:
                for i in range(_NB):
                    G[i] = X[i]
                G[0] -= length
                s = _side(G, V, A, w, om, xatol)
                if s > 0.0:
                    tt = 0.0
                else:
                    tt = _first_crossing(G, V, w, om, tau_max, s, xatol)
                if tt < tau_evt:
                    tau_evt, kind = tt, EV_IMPACT
                s = _side(X, V, A, w, om, xatol)
                if s < 0.0:
                    tt = 0.0
                else:
                    tt = _first_crossing(X, V, w, om, tau_max, s, xatol)
                if tt < tau_evt:
                    tau_evt, kind = tt, EV_SPRING_CONTACT
                for b in range(nbeam):
                    for edge in range(2):
                        for i in range(_NB):
                            G[i] = X[i]
                        G[0] -= beams[b] + (rs if edge == 1 else -rs)
                        s = _side(G, V, A, w, om, xatol)
                        tt = _first_crossing(G, V, w, om, tau_max, s, xatol)
                        if tt < tau_evt:
                            tau_evt = tt
                            edge_x = beams[b] + (rs if edge == 1 else -rs)
                            # inside the beam is between the edges: moving in blocks it
                            kind = EV_BEAM_BLOCK if (s < 0.0) == (edge == 0) else EV_BEAM_CLEAR
            else:
                s = _side(X, V, A, w, om, xatol)
                if s > 0.0:
                    tt = 0.0
                else:
                    tt = _first_crossing(X, V, w, om, tau_max, s, xatol)
                if tt < tau_evt:
                    tau_evt, kind = tt, EV_SPRING_RELEASE
            # -- velocity zero --
            s = _side(V, A, DDG, w, om, vatol)
            tt = _first_crossing(V, A, w, om, tau_max, s, vatol)
            if tt < tau_evt:
                tau_evt, kind = tt, EV_REVERSAL
            # -- rolling-model transitions --
            if rolling:
                # F_net(τ) = F_app(τ) - k·x(τ) on the spring
                for i in range(_NB):
                    FN[i] = -k * X[i] if in_spring else 0.0
                FN[0] += fmag * lvl_c
                if has_sine:
                    FN[5] += fmag * lvl_a * math.sin(phi)
                    FN[6] += fmag * lvl_a * math.cos(phi)
                _qderiv(FN, w, om, DG)
                _qderiv(DG, w, om, DDG)
                if roll_kind == _GRIP:
                    thresholds = (fmu, 3.5 * fmu)
                else:
                    thresholds = (fmu, fmu)
                for j in range(2):
                    for sg in (-1.0, 1.0):
                        for i in range(_NB):
                            G[i] = FN[i]
                        G[0] -= sg * thresholds[j]
                        s = _side(G, DG, DDG, w, om, fatol)
                        tt = _first_crossing(G, DG, w, om, tau_max, s, fatol)
                        if tt < tau_evt - _TIE_S:
                            tau_evt, kind = tt, EV_ROLL
                if roll_kind == _SLIDE:
                    alpha = 2.5 * fmu * sgn / (m * rs)
                    for i in range(_NB):
                        G[i] = V[i]
                    G[0] -= rs * spin
                    G[1] -= rs * alpha
                    _qderiv(G, w, om, DG)
                    _qderiv(DG, w, om, DDG)
                    for j in range(2):
                        off = 0.0 if j == 0 else sgn * band
                        G[0] -= off
                        s = _side(G, DG, DDG, w, om, vatol)
                        tt = _first_crossing(G, DG, w, om, tau_max, s, vatol)
                        G[0] += off
                        if tt < tau_evt - _TIE_S:
                            tau_evt, kind = tt, EV_ROLL
            if tau_evt > tau_max:
                tau_evt = tau_max
                kind = -1
            while j_sample < n_samples and sample_t[j_sample] <= t + tau_evt:
                sample_x[j_sample] = _qeval(X, (sample_t[j_sample] - t_hi) - t_lo, w, om)
                j_sample += 1
            # -- advance the state to the end of the segment --
            xn = _qeval(X, tau_evt, w, om)
            vn = _qeval(V, tau_evt, w, om)
            if rolling:
                if roll_kind == _SLIDE:
                    spin += 2.5 * fmu * sgn / (m * rs) * tau_evt
                elif roll_kind == _ROLL:
                    spin += (vn - v) / rs
                else:
                    spin = vn / rs
            x = xn
            v = vn
        # -- advance time (compensated sum keeps 1e-15 s over long runs) --
        if kind == -1 and tau_evt == tau_s:
            t_hi = t_sched
            t_lo = 0.0
        else:
            y = tau_evt - t_lo
            tn = t_hi + y
            t_lo = (tn - t_hi) - y
            t_hi = tn
        t = t_hi + t_lo
        idle = idle + 1 if tau_evt <= 1e-13 and kind != -1 else 0
        if idle > 64:
            status = STATUS_ZENO
            break
        # -- handle the event --
        if kind == -1:
            if tau_evt == tau_s:
                _on_scheduled(policy, t)
        elif kind == EV_UNSTICK:
            stuck = False
            at_plate = False
            n_ev = _log(log_t, log_kind, log_x, log_v, n_ev, t, EV_UNSTICK, x, 0.0)
        elif kind == EV_IMPACT:
            x = length
            if v <= rest_speed:
                v = 0.0
                spin = 0.0
                stuck = True
                at_plate = True
                n_ev = _log(log_t, log_kind, log_x, log_v, n_ev, t, EV_REST_ON_PLATE, x, 0.0)
            else:
                v_pre = v
                v = -e * v_pre
                imp_t[n_imp] = t
                imp_v[n_imp] = v_pre
                n_imp += 1
                n_ev = _log(log_t, log_kind, log_x, log_v, n_ev, t, EV_IMPACT, x, v_pre)
                _on_impact(policy, t, v_pre, e * v_pre)
        elif kind == EV_SPRING_CONTACT:
            x = 0.0
            in_spring = True
            n_ev = _log(log_t, log_kind, log_x, log_v, n_ev, t, EV_SPRING_CONTACT, x, v)
        elif kind == EV_SPRING_RELEASE:
            x = 0.0
            in_spring = False
            n_ev = _log(log_t, log_kind, log_x, log_v, n_ev, t, EV_SPRING_RELEASE, x, v)
        elif kind == EV_REVERSAL:
            v = 0.0
            n_ev = _log(log_t, log_kind, log_x, log_v, n_ev, t, EV_REVERSAL, x, 0.0)
            _on_reversal(policy, t, x)
            if not rolling:
                c2, a2, _om2, phi2 = _drive(policy, t)
                fnet = fmag * (c2 + a2 * math.sin(phi2)) - (k * x if in_spring else 0.0)
                if abs(fnet) <= fc:
                    stuck = True
                    n_ev = _log(log_t, log_kind, log_x, log_v, n_ev, t, EV_STICK, x, 0.0)
        elif kind == EV_BEAM_BLOCK or kind == EV_BEAM_CLEAR:  # noqa: SIM109 (numba: no tuple `in`)
            x = edge_x
            n_ev = _log(log_t, log_kind, log_x, log_v, n_ev, t, kind, x, v)
        elif kind == EV_ROLL:
            v_rel = v - rs * spin
            if abs(v_rel) <= 1e-12:
                spin = v / rs
            elif abs(abs(v_rel) - band) <= 1e-12:
                spin = (v - (band if v_rel > 0.0 else -band)) / rs
    final[0] = t_hi + t_lo
    final[1] = x
    final[2] = v
    final[3] = spin
    final[4] = 1.0 if stuck else 0.0
    final[5] = 1.0 if in_spring else 0.0
    return status, n_imp, n_ev, seg


# one source, two kernels: any policy class (compiled per class in each process), and a
# reflex's state array (cached on disk: the device's and the board's plant)
run_exact = njit_generic(_run_exact)
run_exact_reflex = njit(_run_exact)
