"""The bench's sensors as the board sees them (thesis §5.3.1, §5.5): the `[sensors]`
settings, the two laser beams' geometry and their receivers' edges. The microphone's stream
is firmware_sim.microphone's; the detectors are firmware_sim.detectors'.

Lasers: a beam is blocked while the sphere's centre is within r_s of it (the plant's
beam events); the receiver reports an edge late by its rise time (a first-order receiver
with the given 10–90 % rise time crosses its 50 % comparator τ·ln 2 after the edge) plus a
jitter uniform in ±laser_jitter_s, so |measured − true| t_i is bounded by 2·laser_jitter_s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import numpy.typing as npt

from estimator.closed_form import v_res, x_cs
from estimator.params import HammerParams

Floats = npt.NDArray[np.float64]
ImpactDetector = Literal["exact", "microphone", "laser", "both"]
IMPACT_DETECTORS: tuple[str, ...] = ("exact", "microphone", "laser", "both")


@dataclass(frozen=True)
class SensorSettings:
    """The `[sensors]` section as the board uses it (units in the names; amplitudes in the
    microphone's full scale, 1.0).

    impact_detector: what reports an impact — the microphone's onset, the anterior beam's
    double interruption, both (the first that fires; disagreements reported), or `exact`
    (the plant's own impact time, for physics tests). l_s_m: anterior beam to the impact
    plate (thesis L_s); l_b_m: posterior beam to the free spring (L_b).
    """

    impact_detector: ImpactDetector = "microphone"
    mic_rate_hz: float = 48_000.0
    ring_per_m_s: float = 0.3  # ring amplitude per m/s of impact speed
    click_per_m_s: float = 0.008  # spring-contact click per m/s
    switch_noise: float = 0.01  # a coil switch's burst
    noise_rms: float = 0.004
    hum: float = 0.02  # mains hum amplitude (filtered out by the detector's band)
    hum_hz: float = 50.0
    l_s_m: float = 5.5e-3
    l_b_m: float = 5.5e-3
    laser_jitter_s: float = 2e-6
    laser_rise_s: float = 1e-6
    agree_window_s: float = 0.01  # both: the other detector must fire within this
    seed: int = 0

    def __post_init__(self) -> None:
        if self.impact_detector not in IMPACT_DETECTORS:
            raise ValueError(
                f"impact_detector = {self.impact_detector!r}: choose one of "
                f"{', '.join(IMPACT_DETECTORS)}"
            )
        for name in ("mic_rate_hz", "l_s_m", "l_b_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} = {value!r}: must be > 0")
        for name in ("ring_per_m_s", "click_per_m_s", "switch_noise", "noise_rms", "hum"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} = {value!r}: must be >= 0")
        if not 8_000 <= self.mic_rate_hz <= 384_000:
            raise ValueError(f"mic_rate_hz = {self.mic_rate_hz!r}: must be in [8000, 384000]")

    def scaled_noise(self, factor: float) -> SensorSettings:
        """The same bench with its noise (background, hum, switching, the lasers' jitter)
        times `factor`."""
        return replace(
            self,
            noise_rms=self.noise_rms * factor,
            hum=self.hum * factor,
            switch_noise=self.switch_noise * factor,
            laser_jitter_s=self.laser_jitter_s * factor,
        )


def max_spring_compression(params: HammerParams) -> float:
    """S_c: the spring's maximum compression at resonance (ideal loop), m."""
    friction = params.friction if params.friction < params.force else 0.0
    v = v_res(params.k, params.e, params.force, params.length, params.mass, friction)
    return float(x_cs(params.e * v, params.k, params.force, params.length, params.mass, friction))


def beam_positions(params: HammerParams, sensors: SensorSettings) -> tuple[float, float]:
    """(anterior, posterior) beam positions in the plant's coordinate (x = 0 the free spring,
    x = L the plate, x the sphere's centre less r_s from the plate side): the sphere's centre
    is within r_s of a beam while it blocks it. Raises ValueError naming the §5.3.1 rule a
    geometry breaks."""
    r = params.sphere_radius
    if not sensors.l_s_m > 2.0 * r:
        raise ValueError(
            f"l_s_m = {sensors.l_s_m!r}: the anterior beam must leave the sphere room to clear "
            f"it before the plate, L_s > 2·r_s = {2.0 * r!r} m (thesis §5.3.1)"
        )
    s_c = max_spring_compression(params)
    if not sensors.l_b_m > 2.0 * r - s_c:
        raise ValueError(
            f"l_b_m = {sensors.l_b_m!r}: the posterior beam must leave the sphere room to clear "
            f"it at the spring's maximum compression, L_b > 2·r_s − S_c = {2.0 * r - s_c:.6g} m "
            f"(S_c = {s_c:.6g} m at resonance; thesis §5.3.1)"
        )
    x_ant = params.length + r - sensors.l_s_m
    x_post = sensors.l_b_m - r
    if not 0.0 <= x_post < x_ant <= params.length:
        raise ValueError(
            f"l_s_m = {sensors.l_s_m!r}, l_b_m = {sensors.l_b_m!r}: the beams must lie inside "
            f"the tube's free length, posterior before anterior (L = {params.length!r} m)"
        )
    return x_ant, x_post


def blocked_intervals(edges: list[tuple[float, bool]]) -> list[tuple[float, float]]:
    """(block, clear) times of a beam's complete interruptions, from its (time, blocked)
    edges in order."""
    out = []
    block: float | None = None
    for t, is_block in edges:
        if is_block:
            block = t
        elif block is not None:
            out.append((block, t))
            block = None
    return out


def first_and_last_t_i(edges: list[tuple[float, bool]]) -> tuple[float | None, float | None]:
    """(the first, the last) interruption's t_i, s: outbound after the previous impact and
    inbound before this one (None without two)."""
    spans = blocked_intervals(edges)
    if len(spans) < 2:
        return None, None
    return spans[0][1] - spans[0][0], spans[-1][1] - spans[-1][0]


def receiver_delay_s(sensors: SensorSettings) -> float:
    """How late a laser receiver's comparator reports an edge, s."""
    tau = sensors.laser_rise_s / math.log(9.0)
    return tau * math.log(2.0)


class Receivers:
    """The beams' receivers: the time each reports for a beam edge. The jitter's uniforms
    come from `rng` a batch at a time, the same numbers `rng.uniform(-j, j)` would give one
    by one (low + (high − low)·u, u the generator's next double), at a tenth of the cost."""

    _BATCH = 256

    def __init__(self, sensors: SensorSettings, rng: np.random.Generator) -> None:
        self.delay_s = receiver_delay_s(sensors)
        self.jitter_s = jitter = sensors.laser_jitter_s
        self._low, self._range = -jitter, jitter - -jitter  # as numpy's uniform has them
        self._rng = rng
        self._unit: list[float] = []  # the next uniforms in [0, 1), last first

    def measured(self, true_s: float) -> float:
        """The receiver's time for a beam edge at true_s."""
        if not self.jitter_s:
            return true_s + self.delay_s
        if not self._unit:
            self._unit = self._rng.random(self._BATCH).tolist()[::-1]
        return true_s + self.delay_s + (self._low + self._range * self._unit.pop())
