"""The switching policies of thesis ch. 4 (and the device reflexes) as numba jitclasses.

Shared conventions: at t = 0 the sphere rests on the plate and the force points posterior
(level −1). Each class implements firmware_sim.policy.SwitchingPolicy and is compiled with
numba so that the exact plant can call it from its event loop.
"""

from __future__ import annotations

import math

from estimator._jit import float64, int64, jitclass, njit_generic

POSTERIOR = -1.0
ANTERIOR = 1.0


_CONSTANT, _PARTIAL, _IDEAL = 0, 1, 2


@jitclass([("mode", int64), ("level", float64), ("t_s", float64), ("t_switch", float64)])
class Reflex:
    """The policies that switch at the sphere's own events, as one compiled type: the ideal
    closed loop (§4.1), the partially closed loop (§4.2) and a constant level. One type means
    one compile of the plant per process for all three (numba cannot cache a kernel that takes
    a jitclass, and each compile costs seconds). Made by the three constructors below."""

    def __init__(self, mode: int, level: float, t_s: float) -> None:
        self.mode = mode
        self.level = level
        self.t_s = t_s
        self.t_switch = t_s if mode == _PARTIAL else math.inf

    def drive(self, t: float) -> tuple[float, float, float, float]:
        return self.level, 0.0, 0.0, 0.0

    def next_scheduled(self) -> float:
        return self.t_switch

    def on_impact(self, t: float, speed_before: float, speed_after: float) -> None:
        if self.mode != _CONSTANT:
            self.level = POSTERIOR
        if self.mode == _PARTIAL:
            self.t_switch = t + self.t_s

    def on_reversal(self, t: float, x: float) -> None:
        if self.mode == _IDEAL:  # the sphere was moving along the force; now the other way
            self.level = -self.level

    def on_scheduled(self, t: float) -> None:
        if self.mode == _PARTIAL:
            self.level = ANTERIOR
            self.t_switch = math.inf


@njit_generic
def _reflex(mode: int, level: float, t_s: float) -> Reflex:
    # made in compiled code: the jitclass's Python constructor costs ~40 µs (argument
    # binding), this ~1 µs, and the device makes one per planned cycle
    return Reflex(mode, level, t_s)


def IdealClosedLoop() -> Reflex:
    """Force along the motion (thesis §4.1): posterior at each impact, anterior at reversal."""
    return _reflex(_IDEAL, POSTERIOR, 0.0)


def PartiallyClosedLoop(t_s: float) -> Reflex:
    """Posterior at every impact, anterior t_s after it (thesis §4.2); t = 0 acts as an impact."""
    return _reflex(_PARTIAL, POSTERIOR, float(t_s))


def ConstantLevel(level: float) -> Reflex:
    """A fixed drive level that ignores every event: a device whose reflex did not fire."""
    return _reflex(_CONSTANT, float(level), 0.0)


@jitclass([("freq", float64), ("n_next", int64), ("level", float64)])
class OpenLoopSquare:
    """Square wave of frequency f (thesis §4.3): posterior while frac(f·t) < 1/2."""

    def __init__(self, freq: float) -> None:
        self.freq = freq
        self.n_next = 1
        self.level = POSTERIOR

    def drive(self, t: float) -> tuple[float, float, float, float]:
        return self.level, 0.0, 0.0, 0.0

    def next_scheduled(self) -> float:
        # switch n happens at n/(2f); counting n avoids re-scheduling by rounding
        return self.n_next / (2.0 * self.freq)

    def on_impact(self, t: float, speed_before: float, speed_after: float) -> None:
        pass

    def on_reversal(self, t: float, x: float) -> None:
        pass

    def on_scheduled(self, t: float) -> None:
        self.level = ANTERIOR if self.n_next % 2 == 1 else POSTERIOR
        self.n_next += 1


@jitclass([("freq", float64)])
class OpenLoopSine:
    """Sinusoidal force F(t) = −F_mag·sin(2πft) (thesis §4.3)."""

    def __init__(self, freq: float) -> None:
        self.freq = freq

    def drive(self, t: float) -> tuple[float, float, float, float]:
        cycles = self.freq * t
        return 0.0, -1.0, 2.0 * math.pi * self.freq, 2.0 * math.pi * (cycles - math.floor(cycles))

    def next_scheduled(self) -> float:
        return math.inf

    def on_impact(self, t: float, speed_before: float, speed_after: float) -> None:
        pass

    def on_reversal(self, t: float, x: float) -> None:
        pass

    def on_scheduled(self, t: float) -> None:
        pass
