"""The two coil power stages of the bench: coupled RL circuits, a ±25 V driver and a current
loop (PID on a Hall current-sensor reading, with anti-windup).

Electrical model: [L M; M L]·di/dt = V − R·i (the mutual inductance M couples the coils).
Two forms of the same regulator:

- `CoilDriver`: the board as it runs, a discrete PID at `pid_rate_Hz` on a noisy Hall reading,
  its voltage held between ticks (zero-order hold) and the RL circuit propagated exactly over
  each hold (the common and differential modes decouple, with inductances L ± M);
- `coil_derivatives`: the same PID in continuous time and without sensor noise, so that the
  coil currents can be ODE states of the plant's numeric mode (`BenchCoilForceLaw`).

Default gains (docs/magnetics.md): the feedforward R·i_set supplies the steady voltage, so the
proportional loop alone is first order with its pole at (R + Kp)/L; Kp = L·ω_c with
ω_c = 2π·1 kHz. The integrator only trims the error of R (the coil warms up): Ki = R·ω_c/10,
whose slow mode overshoots by Ki/(L·ω_c²) ≈ 0.15 % of a step. Kd = 0 because a derivative of
the Hall reading only amplifies its noise (the D path is there, filtered).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import numpy.typing as npt
from numba.extending import register_jitable

from estimator._jit import njit
from estimator.bench_coils import DRIVER_V, I_MAX_A, Bench, coil_pair_step
from estimator.force_law import BenchForceLaw, CoilConstants, axial_force_point
from firmware_sim.plant import FloatArray

DEFAULT_BANDWIDTH_HZ = 1000.0
HALL_NOISE_A = 0.03  # rms noise of a ±20 A Hall current sensor at full bandwidth (assumed)


@dataclass(frozen=True)
class CoilParams:
    """One coil pair's electrical constants and its current loop; SI units."""

    resistance_ohm: float
    inductance_H: float
    mutual_H: float
    v_max_V: float = DRIVER_V
    i_max_A: float = I_MAX_A
    kp_V_per_A: float = 0.0  # 0: L·ω_c
    ki_V_per_A_s: float = 0.0  # 0: R·ω_c/10
    kd_V_s_per_A: float = 0.0
    d_filter_s: float = 1e-4  # time constant of the derivative's low-pass filter
    bandwidth_Hz: float = DEFAULT_BANDWIDTH_HZ
    noise_A: float = HALL_NOISE_A
    pid_rate_Hz: float = 20_000.0

    def __post_init__(self) -> None:
        for name in ("resistance_ohm", "inductance_H", "v_max_V", "i_max_A", "d_filter_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} = {value!r}: must be a finite number > 0")
        if not (math.isfinite(self.mutual_H) and abs(self.mutual_H) < self.inductance_H):
            raise ValueError(f"mutual_H = {self.mutual_H!r}: need |M| < L")
        for name in ("kp_V_per_A", "ki_V_per_A_s", "kd_V_s_per_A", "noise_A"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} = {value!r}: must be a finite number >= 0")
        if not (self.pid_rate_Hz > 0 and self.bandwidth_Hz > 0):
            raise ValueError("pid_rate_Hz and bandwidth_Hz must be > 0")

    @classmethod
    def from_bench(cls, bench: Bench, **overrides: float) -> CoilParams:
        c = bench.circuit()
        return cls(c.resistance_ohm, c.self_inductance_H, c.mutual_H, **overrides)

    def packed(self) -> FloatArray:
        """The constants `_coil_rates` reads, in its order."""
        return np.array(
            [
                self.resistance_ohm,
                self.inductance_H,
                self.mutual_H,
                self.v_max_V,
                self.kp,
                self.ki,
                self.kd_V_s_per_A,
                self.d_filter_s,
            ]
        )

    @property
    def kp(self) -> float:
        return self.kp_V_per_A or self.inductance_H * 2.0 * math.pi * self.bandwidth_Hz

    @property
    def ki(self) -> float:
        return self.ki_V_per_A_s or self.resistance_ohm * 2.0 * math.pi * self.bandwidth_Hz / 10


@register_jitable
def _pid_voltage(
    r: float,
    kp: float,
    ki: float,
    kd: float,
    v_max: float,
    setpoint: float,
    measured: float,
    integral: float,
    derivative: float,
) -> tuple[float, bool]:
    """Driver voltage (clamped to ±v_max) and whether the integrator may run (anti-windup by
    conditional integration: it stops while the output is clamped and the error would push it
    further into the clamp)."""
    error = setpoint - measured
    u = r * setpoint + kp * error + ki * integral - kd * derivative
    if u > v_max:
        return v_max, error < 0.0
    if u < -v_max:
        return -v_max, error > 0.0
    return u, True


@register_jitable
def _coil_rates(
    c: FloatArray, state: FloatArray, sp_ant: float, sp_post: float, out: FloatArray
) -> None:
    """d/dt of the 6 coil states into out[0:6]; c = CoilParams.packed()."""
    r, la, lm, v_max, kp, ki, kd, tau = c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]
    volts = np.empty(2)
    for k in range(2):
        sp = sp_ant if k == 0 else sp_post
        i = state[k]
        derivative = (i - state[4 + k]) / tau
        volts[k], integrate = _pid_voltage(r, kp, ki, kd, v_max, sp, i, state[2 + k], derivative)
        out[2 + k] = sp - i if integrate else 0.0
        out[4 + k] = derivative
    det = la * la - lm * lm
    ea = volts[0] - r * state[0]
    ep = volts[1] - r * state[1]
    out[0] = (la * ea - lm * ep) / det
    out[1] = (la * ep - lm * ea) / det


@njit
def _coil_rates_kernel(
    c: FloatArray, state: FloatArray, sp_ant: float, sp_post: float
) -> FloatArray:
    out = np.empty(6)
    _coil_rates(c, state, sp_ant, sp_post, out)
    return out


@njit
def _bench_kernel(
    ant: CoilConstants,
    post: CoilConstants,
    moment_per_tesla: float,
    moment_sat: float,
    z_bench: float,
    c: FloatArray,
    state: FloatArray,
    sp_ant: float,
    sp_post: float,
) -> tuple[float, FloatArray]:
    force = axial_force_point(ant, post, moment_per_tesla, moment_sat, z_bench, state[0], state[1])
    out = np.empty(6)
    _coil_rates(c, state, sp_ant, sp_post, out)
    return force, out


def coil_derivatives(
    p: CoilParams, state: FloatArray, setpoints: tuple[float, float]
) -> FloatArray:
    """d/dt of [i_ant, i_post, ∫e_ant, ∫e_post, f_ant, f_post] (A, A·s, A; f: the filtered
    current the derivative term acts on), noise-free continuous PID."""
    return _coil_rates_kernel(p.packed(), np.asarray(state, dtype=np.float64), *setpoints)


@njit
def saturated_response(
    i0: float, before: float, after: float, split: int, n: int, decay: float, i_drive: float
) -> FloatArray:
    """n samples (one every Δt, decay = e^(−Δt·R/L)) of a coil whose loop slews at the
    full driver voltage (i_drive = V/R) toward its setpoint and holds it once there: the
    closed-form response of a saturated current loop. The setpoint is `before` for the
    first `split` samples, `after` from then on."""
    out = np.empty(n)
    i = i0
    for k in range(n):
        sp = before if k < split else after
        if sp > i:
            i = min(i_drive + (i - i_drive) * decay, sp)
        else:
            i = max(-i_drive + (i + i_drive) * decay, sp)
        out[k] = i
    return out


@njit
def saturated_samples(
    first_ns: int,
    n: int,
    step_ns: int,
    cycle_start_ns: int,
    switch_s: float,
    i0_ant: float,
    i0_post: float,
    before_ant: float,
    before_post: float,
    after_ant: float,
    after_post: float,
    decay: float,
    i_drive: float,
) -> tuple[npt.NDArray[np.int64], FloatArray, FloatArray]:
    """`saturated_response` of both coils at the n sample times first_ns + k·step_ns, the
    setpoints switching from `before` to `after` at the first sample switch_s or more into
    the cycle (may be inf): (times_ns, i_ant_A, i_post_A) in one compiled call."""
    times = first_ns + step_ns * np.arange(n)
    split = 0
    while split < n and (times[split] - cycle_start_ns) / 1e9 < switch_s:
        split += 1
    ant = saturated_response(i0_ant, before_ant, after_ant, split, n, decay, i_drive)
    post = saturated_response(i0_post, before_post, after_post, split, n, decay, i_drive)
    return times, ant, post


def rl_step(
    params: CoilParams, currents_A: FloatArray, volts_V: FloatArray, dt: float
) -> FloatArray:
    """The coil pair's currents after dt s at constant volts, exactly (its constants')."""
    p = params
    return coil_pair_step(p.resistance_ohm, p.inductance_H, p.mutual_H, currents_A, volts_V, dt)


@dataclass
class CoilDriver:
    """The board's two current loops in discrete time, with Hall-sensor noise.

    `step(dt)` advances by dt seconds in PID ticks; currents are exact between ticks.
    """

    params: CoilParams
    rng: np.random.Generator
    currents_A: FloatArray = field(default_factory=lambda: np.zeros(2))
    setpoints_A: tuple[float, float] = (0.0, 0.0)
    volts_V: FloatArray = field(default_factory=lambda: np.zeros(2))
    _integral: FloatArray = field(default_factory=lambda: np.zeros(2))
    _filtered: FloatArray = field(default_factory=lambda: np.zeros(2))
    _phase_s: float = 0.0  # time since the last PID tick

    def command(self, i_ant: float, i_post: float) -> None:
        """New setpoints, A, clamped to the coil limit."""
        lim = self.params.i_max_A
        self.setpoints_A = (max(-lim, min(lim, i_ant)), max(-lim, min(lim, i_post)))

    def off(self) -> None:
        self.command(0.0, 0.0)

    def measure(self) -> FloatArray:
        """One Hall-sensor reading of both currents, A."""
        noise = self.rng.normal(0.0, self.params.noise_A, 2) if self.params.noise_A else 0.0
        return self.currents_A + noise

    def _tick(self) -> None:
        p, h = self.params, 1.0 / self.params.pid_rate_Hz
        measured = self.measure()
        alpha = h / (p.d_filter_s + h)
        for c in (0, 1):
            derivative = (measured[c] - self._filtered[c]) / p.d_filter_s
            self._filtered[c] += alpha * (measured[c] - self._filtered[c])
            volts, integrate = _pid_voltage(
                p.resistance_ohm,
                p.kp,
                p.ki,
                p.kd_V_s_per_A,
                p.v_max_V,
                self.setpoints_A[c],
                measured[c],
                self._integral[c],
                derivative,
            )
            if integrate:
                self._integral[c] += (self.setpoints_A[c] - measured[c]) * h
            self.volts_V[c] = volts

    def _propagate(self, dt: float) -> None:
        self.currents_A = rl_step(self.params, self.currents_A, self.volts_V, dt)

    def step(self, dt: float) -> None:
        h = 1.0 / self.params.pid_rate_Hz
        left = dt
        while left > 0.0:
            if self._phase_s <= 0.0:
                self._tick()
                self._phase_s = h
            span = min(left, self._phase_s)
            self._propagate(span)
            self._phase_s -= span
            left -= span


@njit
def pid_pair_advance(
    c: FloatArray,
    rate_Hz: float,
    currents_A: FloatArray,
    integral: FloatArray,
    volts_V: FloatArray,
    setpoints_A: FloatArray,
    phase_s: float,
    dt: float,
) -> float:
    """`CoilDriver.step` without the Hall noise and the derivative path (Kd = 0), in one
    compiled call: the two PI loops at rate_Hz, their volts held between ticks and the coupled
    pair propagated exactly over each hold. currents_A, integral and volts_V are updated in
    place; returns the time left to the next tick (pass it back). c = CoilParams.packed()."""
    r, la, lm, v_max, kp, ki = c[0], c[1], c[2], c[3], c[4], c[5]
    h = 1.0 / rate_Hz
    left = dt
    while left > 0.0:
        if phase_s <= 0.0:
            for k in range(2):
                sp, i = setpoints_A[k], currents_A[k]
                volts_V[k], integrate = _pid_voltage(r, kp, ki, 0.0, v_max, sp, i, integral[k], 0.0)
                if integrate:
                    integral[k] += (sp - i) * h
            phase_s = h
        span = min(left, phase_s)
        # the common and differential modes decay with L + M and L − M (coil_pair_step)
        s0, s1 = volts_V[0] / r, volts_V[1] / r
        common = 0.5 * (currents_A[0] - s0 + currents_A[1] - s1) * math.exp(-r * span / (la + lm))
        diff = 0.5 * (currents_A[0] - s0 - currents_A[1] + s1) * math.exp(-r * span / (la - lm))
        currents_A[0], currents_A[1] = s0 + common + diff, s1 + common - diff
        phase_s -= span
        left -= span
    return phase_s


def regulated_rise_time(
    params: CoilParams, target_A: float = I_MAX_A, *, seed: int = 0, t_max: float = 0.05
) -> float:
    """Time from 0 A until the posterior current stays within 1 % of target, s (discrete
    loop with noise; the anterior coil is held at 0 A against the mutual coupling)."""
    driver = CoilDriver(params, np.random.default_rng(seed))
    driver.command(0.0, target_A)
    h = 1.0 / params.pid_rate_Hz
    last_outside = 0.0
    n_steps = round(t_max / h)
    for n in range(1, n_steps + 1):
        driver.step(h)
        if abs(driver.currents_A[1] - target_A) > 0.01 * abs(target_A):
            last_outside = n * h
    return math.inf if last_outside >= t_max - h else last_outside


@dataclass(frozen=True)
class BenchCoilForceLaw:
    """Numeric-mode force law: the policy's level sets the coil currents (level > 0: the
    anterior coil at level·I, level < 0: the posterior one at |level|·I), the coil states
    follow through the continuous current loop, and the force is the bench law of the
    actual currents."""

    law: BenchForceLaw
    coils: CoilParams
    current_A: float = I_MAX_A

    @cached_property
    def _packed(self) -> FloatArray:
        return self.coils.packed()

    @property
    def n_states(self) -> int:
        return 6

    def initial_states(self) -> FloatArray:
        return np.zeros(6)

    def setpoints(self, level: float) -> tuple[float, float]:
        if level >= 0.0:
            return self.current_A * level, 0.0
        return 0.0, -self.current_A * level

    def evaluate(
        self, t: float, x: float, v: float, z: FloatArray, level: float
    ) -> tuple[float, FloatArray]:
        sp_ant, sp_post = self.setpoints(level)
        z_bench = self.law.position + x - 0.5 * self.law.length
        force, rates = _bench_kernel(
            *self.law.point_constants, z_bench, self._packed, z, sp_ant, sp_post
        )
        return force, rates
