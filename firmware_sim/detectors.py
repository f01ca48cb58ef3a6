"""The board's impact detectors, as its firmware would run them on the sensor streams.

`OnsetDetector` (the microphone, thesis §5.5: "the impact noise creates a larger pulsed
signal"): a Butterworth band-pass (`butter_bandpass_sos`, the bilinear design scipy.signal's
`butter` makes — tests hold the two to 1e-12 — written here because importing scipy.signal
costs the board 1.7 s at start), run sample by sample with its state carried, the rectified
signal smoothed to an envelope, a noise floor that follows the envelope only while it is
below the threshold (so the rings themselves do not raise it), an onset where the envelope
crosses ratio × floor upward, re-armed once it falls below half the threshold (the ring's
modes beat), and a refractory period after each onset. Streaming: chunks of any length give
the onsets one long call would.

`BeamImpactDetector` (the anterior laser, §5.3.1): the sphere releases the beam before the
impact and blocks it again after it; a block that comes within gap_ratio × the interruption
just released is an impact, reported at that block edge (the gap across the plate is
(1 + 1/e)·(L_s − 2 r_s)/(2 r_s) ≈ 0.2 of the interruption for the default beam; the gap
across the spring is many interruptions long).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from estimator._jit import njit

Floats = npt.NDArray[np.float64]
Ints = npt.NDArray[np.int64]


def butter_bandpass_sos(order: int, band_hz: tuple[float, float], rate_hz: float) -> Floats:
    """Second-order sections (b0, b1, b2, 1, a1, a2) of the digital Butterworth band-pass of
    `order` between band_hz at rate_hz: the analog prototype's poles moved to the band,
    through the bilinear transform with prewarped edges."""
    lo, hi = band_hz
    if not (order >= 1 and 0 < lo < hi < rate_hz / 2):
        raise ValueError(
            f"band_hz = {band_hz!r}: must lie within (0, {rate_hz / 2:g}) Hz, low < high"
        )
    fs2 = 2.0 * rate_hz
    w_lo, w_hi = fs2 * math.tan(math.pi * lo / rate_hz), fs2 * math.tan(math.pi * hi / rate_hz)
    w0, bw = math.sqrt(w_lo * w_hi), w_hi - w_lo
    proto = np.exp(1j * math.pi * (2 * np.arange(order) + order + 1) / (2 * order))
    half = proto * bw / 2.0
    root = np.sqrt(half * half - w0 * w0)
    poles = np.concatenate((half + root, half - root))  # 2·order analog poles
    z = (fs2 + poles) / (fs2 - poles)
    gain = float(np.real(bw**order * fs2**order / np.prod(fs2 - poles)))
    upper = z[z.imag > 1e-12]
    real = np.sort(z[np.abs(z.imag) <= 1e-12].real)
    sections = [[1.0, -2.0 * p.real, abs(p) ** 2] for p in upper]
    sections += [[1.0, -(a + b), a * b] for a, b in zip(real[::2], real[1::2], strict=True)]
    sos = np.array([[1.0, 0.0, -1.0, *a] for a in sections])
    sos[0, :3] *= gain
    return sos


@njit
def _onsets(
    x: Floats,
    sos: Floats,
    zi: Floats,
    n0: int,
    state: Floats,
    a_env: float,
    a_floor: float,
    ratio: float,
    min_threshold: float,
    refractory_n: int,
    arm_n: int,
    first_only: bool = False,
) -> Ints:
    """Onset sample numbers in the chunk x (its first sample is n0), band-passed by the
    sections sos (their state zi, transposed direct form II). state: [envelope, floor, last
    onset's sample number, 1.0 while above the threshold]. first_only: stop just after the
    first onset's sample (the state is then the one the sample after it starts from)."""
    env, floor, last, above = state[0], state[1], state[2], state[3]
    out = np.empty(x.size, np.int64)
    k = 0
    for i in range(x.size):
        y = x[i]
        for j in range(sos.shape[0]):
            v = sos[j, 0] * y + zi[j, 0]
            zi[j, 0] = sos[j, 1] * y - sos[j, 4] * v + zi[j, 1]
            zi[j, 1] = sos[j, 2] * y - sos[j, 5] * v
            y = v
        env += a_env * (abs(y) - env)
        if floor < 0.0:  # the first sample: the floor starts where the envelope is
            floor = env
        threshold = max(ratio * floor, min_threshold)
        if env > threshold:
            if above == 0.0 and n0 + i - last >= refractory_n:
                out[k] = n0 + i
                k += 1
                last = n0 + i
            above = 1.0
        elif env < 0.5 * threshold:  # re-armed well below: the ring's beats do not fire again
            above = 0.0
        if n0 + i < arm_n:  # before the detector arms, the floor settles ten times faster
            floor += min(1.0, 10.0 * a_floor) * (env - floor)
        elif above == 1.0:
            floor += 0.02 * a_floor * (env - floor)  # a louder room, followed slowly
        else:
            floor += a_floor * (env - floor)
        if first_only and k:
            break
    state[0], state[1], state[2], state[3] = env, floor, last, above
    return out[:k]


class OnsetDetector:
    """Impact onsets in a microphone stream at rate_hz, fed in chunks by `feed`."""

    def __init__(
        self,
        rate_hz: float,
        *,
        band_hz: tuple[float, float] = (2_000.0, 14_000.0),
        order: int = 2,
        envelope_s: float = 1e-4,
        floor_s: float = 0.05,
        ratio: float = 8.0,
        min_threshold: float = 2e-3,
        refractory_s: float = 0.015,
    ) -> None:
        """Onsets only after floor_s of listening (the floor settles first)."""
        self.rate = rate_hz
        self._sos = butter_bandpass_sos(order, band_hz, rate_hz)
        self._zi = np.zeros((self._sos.shape[0], 2))
        self._a_env = 1.0 - math.exp(-1.0 / (envelope_s * rate_hz))
        self._a_floor = 1.0 - math.exp(-1.0 / (floor_s * rate_hz))
        self._ratio, self._min = ratio, min_threshold
        self._refractory = max(1, round(refractory_s * rate_hz))
        self._arm_n = round(floor_s * rate_hz)
        self._state = np.array([0.0, -1.0, float(self._arm_n - self._refractory), 0.0])
        self.next_n = 0  # the sample number the next chunk starts at

    def feed(self, x: Floats) -> Ints:
        """Onsets (sample numbers) in the next len(x) samples of the stream."""
        if x.size == 0:
            return np.zeros(0, np.int64)
        onsets = self._run(x, False)
        self.next_n += x.size
        return onsets

    def feed_to_first(self, x: Floats) -> int | None:
        """The first onset (its sample number) in the next len(x) samples, the detector left
        just after it, as if fed only up to it; without one, as `feed`."""
        if x.size == 0:
            return None
        onsets = self._run(x, True)
        if onsets.size:
            self.next_n = int(onsets[0]) + 1
            return int(onsets[0])
        self.next_n += x.size
        return None

    def _run(self, x: Floats, first_only: bool) -> Ints:
        return _onsets(
            np.ascontiguousarray(x, np.float64),
            self._sos,
            self._zi,
            self.next_n,
            self._state,
            self._a_env,
            self._a_floor,
            self._ratio,
            self._min,
            self._refractory,
            self._arm_n,
            first_only,
        )


class BeamImpactDetector:
    """Impacts from the anterior beam's edges, fed in time order (`edge`)."""

    def __init__(self, gap_ratio: float = 1.0) -> None:
        self.gap_ratio = gap_ratio
        self._blocked_at: float | None = None
        self._released: tuple[float, float] | None = None  # (time, the interruption's length)

    def edge(self, t_s: float, blocked: bool) -> bool:
        """True when this edge is an impact's: a block soon after a release."""
        if not blocked:
            if self._blocked_at is not None:
                self._released = (t_s, t_s - self._blocked_at)
            return False
        self._blocked_at = t_s
        released, self._released = self._released, None
        return released is not None and t_s - released[0] <= self.gap_ratio * released[1]


def match_detections(
    true_s: Floats, detected_s: Floats, window_s: float
) -> tuple[Floats, int, int]:
    """Each true impact's first detection within [t, t + window_s): (latencies s of the
    matched ones, misses, false positives: detections that matched no impact)."""
    order = np.searchsorted(detected_s, true_s, side="left")
    latencies = []
    used = np.zeros(detected_s.size, bool)
    misses = 0
    for t, k in zip(true_s.tolist(), order.tolist(), strict=True):
        if k < detected_s.size and detected_s[k] - t < window_s and not used[k]:
            latencies.append(detected_s[k] - t)
            used[k] = True
        else:
            misses += 1
    return np.asarray(latencies), misses, int((~used).sum())
