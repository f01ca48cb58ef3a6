"""The microphone's audio stream, synthesised from what the sphere did (thesis §5.5): each
impact rings the rod (three decaying modes, amplitude proportional to the impact speed),
spring contact clicks (weaker, shorter), every coil switch gives a burst of broadband noise,
under a background of white noise and mains hum. Sample n is at device time n / rate; the
background noise of each block of samples is drawn from its own seeded generator, so any
span of the stream can be generated again and comes out the same."""

from __future__ import annotations

import bisect
import math

import numpy as np
import numpy.typing as npt

from estimator._jit import njit
from firmware_sim.sensors import SensorSettings

Floats = npt.NDArray[np.float64]
RING = 0  # an impact on the rod
CLICK = 1  # spring contact
SWITCH = 2  # a coil switching
_BLOCK = 4096  # samples per seeded noise block
# the rod's modes: (frequency Hz, relative amplitude, decay time s)
_RING_MODES = ((4200.0, 1.0, 8e-3), (7300.0, 0.6, 5e-3), (11800.0, 0.35, 3e-3))
_CLICK_MODE = (2500.0, 1e-3)
_SWITCH_DECAY_S = 3e-4
_SOURCE_SPAN = 6  # a source is heard for this many of its longest decay times


class Microphone:
    """The audio stream: `sources` are heard from their time on; `samples(n0, n1)` is the
    stream from sample n0 up to n1 (device time n / rate)."""

    def __init__(self, sensors: SensorSettings) -> None:
        self.sensors = sensors
        self.rate = sensors.mic_rate_hz
        self._times: list[float] = []  # sources, in time order
        self._amps: list[float] = []
        self._kinds: list[int] = []
        self._sources: tuple[Floats, Floats, npt.NDArray[np.int64]] | None = None  # as arrays
        self._blocks: dict[int, Floats] = {}

    def add(self, t_s: float, amplitude: float, kind: int) -> None:
        """A sound at device time t_s (impacts: ring_per_m_s × speed, and so on)."""
        k = bisect.bisect_right(self._times, t_s)  # after any at the same time
        self._times.insert(k, t_s)
        self._amps.insert(k, amplitude)
        self._kinds.insert(k, kind)
        self._sources = None

    def impact(self, t_s: float, speed_m_s: float) -> None:
        self.add(t_s, self.sensors.ring_per_m_s * speed_m_s, RING)

    def spring_contact(self, t_s: float, speed_m_s: float) -> None:
        self.add(t_s, self.sensors.click_per_m_s * speed_m_s, CLICK)

    def coil_switch(self, t_s: float) -> None:
        self.add(t_s, self.sensors.switch_noise, SWITCH)

    def forget_after(self, t_s: float) -> None:
        """Drop the sources after t_s (a plan that no longer holds made them)."""
        k = bisect.bisect_right(self._times, t_s)
        if k < len(self._times):
            del self._times[k:], self._amps[k:], self._kinds[k:]
            self._sources = None

    def forget_before(self, t_s: float) -> None:
        """Drop the sources no longer heard at t_s and the noise blocks before it."""
        k = bisect.bisect_left(self._times, t_s - _SOURCE_SPAN * _RING_MODES[0][2])
        if k:
            del self._times[:k], self._amps[:k], self._kinds[:k]
            self._sources = None
        first = int(t_s * self.rate) // _BLOCK
        for b in [b for b in self._blocks if b < first - 1]:
            del self._blocks[b]

    def _noise(self, n0: int, n1: int) -> tuple[Floats, Floats]:
        """Two independent unit white-noise streams over [n0, n1): background, bursts (views
        of a block when the span lies in one: most of the board's chunks)."""
        b0, b1 = n0 // _BLOCK, (n1 - 1) // _BLOCK
        if b0 == b1:
            block = self._block(b0)
            return block[0, n0 - b0 * _BLOCK : n1 - b0 * _BLOCK], block[
                1, n0 - b0 * _BLOCK : n1 - b0 * _BLOCK
            ]
        out = np.empty((2, n1 - n0))
        for b in range(b0, b1 + 1):
            block = self._block(b)
            lo, hi = max(n0, b * _BLOCK), min(n1, (b + 1) * _BLOCK)
            out[:, lo - n0 : hi - n0] = block[:, lo - b * _BLOCK : hi - b * _BLOCK]
        return out[0], out[1]

    def _block(self, b: int) -> Floats:
        block = self._blocks.get(b)
        if block is None:
            block = np.random.default_rng((self.sensors.seed, b)).standard_normal((2, _BLOCK))
            self._blocks[b] = block
        return block

    def samples(self, n0: int, n1: int) -> Floats:
        if n1 <= n0:
            return np.zeros(0)
        s = self.sensors
        background, bursts = self._noise(n0, n1)
        if self._sources is None:
            self._sources = (
                np.array(self._times),
                np.array(self._amps),
                np.array(self._kinds, np.int64),
            )
        return _synthesise(
            n0,
            self.rate,
            *self._sources,
            background,
            bursts,
            s.noise_rms,
            s.hum,
            2.0 * math.pi * s.hum_hz,
        )


_MODES = np.array(_RING_MODES)


@njit
def _decaying_sine(
    x: Floats, k0: int, n: int, t_first: float, rate: float, amp: float, f: float, d: float
) -> None:
    """x[k0:k0+n] += amp·e^(−τ/d)·sin(2πfτ), τ = t_first + k/rate: the first sample in closed
    form, the rest by rotating and shrinking the phasor one sample at a time."""
    a = amp * math.exp(-t_first / d)
    re, im = a * math.cos(2.0 * math.pi * f * t_first), a * math.sin(2.0 * math.pi * f * t_first)
    shrink = math.exp(-1.0 / (d * rate))
    c, s = shrink * math.cos(2.0 * math.pi * f / rate), shrink * math.sin(2.0 * math.pi * f / rate)
    for k in range(k0, k0 + n):
        x[k] += im
        re, im = re * c - im * s, re * s + im * c


@njit
def _synthesise(
    n0: int,
    rate: float,
    times: Floats,
    amps: Floats,
    kinds: npt.NDArray[np.int64],
    background: Floats,
    bursts: Floats,
    noise_rms: float,
    hum: float,
    hum_w: float,
) -> Floats:
    """The stream's samples n0… (len(background) of them) from its sources."""
    n = background.size
    x = noise_rms * background
    if hum != 0.0:
        t0 = n0 / rate
        f = hum_w / (2.0 * math.pi)
        _decaying_sine(x, 0, n, t0, rate, hum, f, math.inf)
        _decaying_sine(x, 0, n, t0 + 0.7 / (3.0 * hum_w), rate, 0.3 * hum, 3.0 * f, math.inf)
    t_hi = (n0 + n - 1) / rate
    span = _SOURCE_SPAN * _MODES[0, 2]
    for j in range(times.size):
        t0, amp, kind = times[j], amps[j], kinds[j]
        if t0 > t_hi:
            break
        if amp == 0.0:
            continue
        k0 = max(0, math.ceil(t0 * rate) - n0)
        # cut per sample at the span: any chunking gives the same stream
        k1 = min(n, math.floor((t0 + span) * rate) - n0 + 1)
        if k1 <= k0:
            continue
        tau0 = (n0 + k0) / rate - t0
        if kind == RING:
            for m in range(_MODES.shape[0]):
                _decaying_sine(
                    x, k0, k1 - k0, tau0, rate, amp * _MODES[m, 1], _MODES[m, 0], _MODES[m, 2]
                )
        elif kind == CLICK:
            _decaying_sine(x, k0, k1 - k0, tau0, rate, amp, _CLICK_MODE[0], _CLICK_MODE[1])
        else:
            for k in range(k0, k1):
                tau = (n0 + k) / rate - t0
                x[k] += amp * math.exp(-tau / _SWITCH_DECAY_S) * bursts[k]
    return x


def drop_bounce_times(
    e: float, height_m: float, n_bounces: int, g: float, t_first_s: float = 0.0
) -> Floats:
    """The impact times of a sphere dropped from height_m onto a rigid rod with restitution e
    (thesis §5.2): the first at t_first_s, then flights of 2·e^n·v0/g (v0 = √(2 g H))."""
    v0 = math.sqrt(2.0 * g * height_m)
    flights = 2.0 * v0 / g * e ** np.arange(1, n_bounces)
    return np.concatenate(([t_first_s], t_first_s + np.cumsum(flights)))


def drop_recording(
    e: float,
    height_m: float,
    sensors: SensorSettings,
    *,
    g: float,
    echo_delay_s: float = 4e-3,
    echo_gain: float = 0.3,
    lead_s: float = 0.1,
    min_speed_m_s: float = 0.02,
) -> tuple[Floats, Floats, Floats]:
    """A synthetic drop test: (audio, bounce times s, bounce speeds m/s). The bounces whose
    speed is at least min_speed_m_s ring the rod (speed ∝ amplitude), a room echo repeats the
    sound echo_delay_s later at echo_gain, under the bench's background noise."""
    v0 = math.sqrt(2.0 * g * height_m)
    n = max(2, int(math.log(min_speed_m_s / v0) / math.log(e)) + 1) if e < 1 else 50
    times = drop_bounce_times(e, height_m, n, g, lead_s)
    speeds: Floats = v0 * e ** np.arange(n, dtype=np.float64)
    mic = Microphone(sensors)
    for t, v in zip(times.tolist(), speeds.tolist(), strict=True):
        mic.impact(t, v)
        mic.add(t + echo_delay_s, echo_gain * sensors.ring_per_m_s * v, RING)
    total = int((times[-1] + 0.2) * sensors.mic_rate_hz)
    return mic.samples(0, total), times, speeds
