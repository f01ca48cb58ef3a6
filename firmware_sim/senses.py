"""What the simulated board hears and sees between its sensors and its detectors: the
microphone stream and the beams' measured edges, fed to the detectors up to a device time.

The device tells it what the sphere did (`impact`, and the sounds and beam edges of the
plan in force, `log_plan`) up to a time, then asks `listen(t)` for the first detection up to
then. A detection changes the drive, so what was logged after it from the old plan is taken
back (`forget_after`) before the device logs the new plan. Time in s of device time.
"""

from __future__ import annotations

import bisect
import copy
import math
from dataclasses import dataclass

import numpy as np

from firmware_sim.detectors import BeamImpactDetector, OnsetDetector
from firmware_sim.microphone import SWITCH, Microphone
from firmware_sim.sensors import (
    Receivers,
    SensorSettings,
    blocked_intervals,
    first_and_last_t_i,
)

_RING_SPAN_S = 0.07  # how long a sound is kept after its time (the ring's decay)


@dataclass(frozen=True)
class Detection:
    t_s: float
    detector: str  # "microphone" or "laser"


class Senses:
    def __init__(self, sensors: SensorSettings, seed: int) -> None:
        self.sensors = sensors
        kind = sensors.impact_detector
        self.hears = kind in ("microphone", "both")
        self.sees = kind in ("laser", "both")
        self.mic = Microphone(sensors) if self.hears else None
        self.onset = OnsetDetector(sensors.mic_rate_hz) if self.hears else None
        self.beam = BeamImpactDetector()
        self.receivers = Receivers(sensors, np.random.default_rng((seed, 0x5E)))
        # measured edges not yet processed: (measured t, true t, blocked, posterior beam)
        self._edges: list[tuple[float, float, bool, bool]] = []
        self.beam_log: list[tuple[float, bool]] = []  # anterior edges since the last impact
        self.post_log: list[tuple[float, bool]] = []  # posterior edges since the last impact
        self._last: Detection | None = None  # both: waiting for the other to confirm it
        self.disagreements: list[Detection] = []
        self._knocks: list[tuple[float, float]] = []  # (time, amplitude) of knocks to come

    def warm_up(self) -> None:
        """Compile the onset kernel before the loop runs."""
        if self.hears:  # (a first call inside a running board would stall it for seconds)
            OnsetDetector(self.sensors.mic_rate_hz).feed(np.zeros(64))
            Microphone(self.sensors).samples(0, 64)

    @property
    def waiting_ns(self) -> int | None:
        """Both detectors: since when one waits for the other to confirm it (device ns)."""
        return None if self._last is None else round(self._last.t_s * 1e9)

    def impact(self, t_s: float, speed: float) -> None:
        if self.mic is not None:
            self.mic.impact(t_s, speed)

    def spring_contact(self, t_s: float, speed: float) -> None:
        if self.mic is not None:
            self.mic.spring_contact(t_s, speed)

    def coil_switch(self, t_s: float) -> None:
        if self.mic is not None:
            self.mic.coil_switch(t_s)

    def knock(self, t_s: float, amplitude: float, n: int = 5, span_s: float = 0.1) -> None:
        """A knock on the table: n loud broadband bursts over span_s from t_s."""
        if self.mic is not None:
            for k in range(n):
                self.mic.add(t_s + k * span_s / n, amplitude, SWITCH)
                self._knocks.append((t_s + k * span_s / n, amplitude))

    def edge(self, true_t_s: float, blocked: bool, posterior: bool = False) -> None:
        """An edge of a beam (true time): its receiver reports it late."""
        measured = self.receivers.measured(true_t_s)
        bisect.insort(self._edges, (measured, true_t_s, blocked, posterior))

    def forget_after(self, t_s: float) -> None:
        """What was logged after t_s from a plan that no longer holds."""
        if self.mic is not None:
            self.mic.forget_after(t_s)
            self._knocks = [k for k in self._knocks if k[0] > t_s]
            for t, amplitude in self._knocks:  # not the plan's: they still come
                self.mic.add(t, amplitude, SWITCH)
        self._edges = [e for e in self._edges if e[1] <= t_s]

    def listen(self, t_s: float) -> Detection | None:
        """The first detection up to device time t_s that is not the other detector
        confirming the last one; the detectors are left just after it (or at t_s). With both
        detectors, one that fires alone goes to `disagreements` (its time, its name) once
        the window has passed."""
        window = self.sensors.agree_window_s
        while True:
            found = self._first(t_s)
            last = self._last
            if last is not None:
                other = found is not None and found.detector != last.detector
                if other and found is not None and found.t_s - last.t_s <= window:
                    self._last = None  # the other detector confirms it
                    continue
                if found is not None or t_s - last.t_s > window:
                    self.disagreements.append(last)
                    self._last = None
            if found is None:
                return None
            if self.hears and self.sees:
                self._last = found
            return found

    def _first(self, t_s: float) -> Detection | None:
        seen_t = self._first_seen(t_s) if self.sees else None
        heard: Detection | None = None
        if self.onset is not None and self.mic is not None:
            # the drive changes at the first detection: hear only up to the beam's, if first
            n0 = self.onset.next_n
            n1 = math.floor((t_s if seen_t is None else seen_t) * self.onset.rate) + 1
            if n1 > n0:
                onset = self.onset.feed_to_first(self.mic.samples(n0, n1))
                if onset is not None:
                    heard = Detection(onset / self.onset.rate, "microphone")
                self.mic.forget_before(t_s - _RING_SPAN_S)
        seen: Detection | None = None
        upto = t_s if heard is None else heard.t_s
        while self._edges and self._edges[0][0] <= upto:
            measured, _, blocked, posterior = self._edges.pop(0)
            if posterior:
                self.post_log.append((measured, blocked))
                continue
            self.beam_log.append((measured, blocked))
            if self.beam.edge(measured, blocked) and self.sees:
                seen = Detection(measured, "laser")
                break
        if seen is not None and (heard is None or seen.t_s < heard.t_s):
            return seen
        return heard

    def _first_seen(self, t_s: float) -> float | None:
        """When the anterior beam's detector fires next, up to t_s (its edges left as
        they are)."""
        beam = copy.copy(self.beam)
        for measured, _, blocked, posterior in self._edges:
            if measured > t_s:
                break
            if not posterior and beam.edge(measured, blocked):
                return measured
        return None

    def spring_contact_time(self, radius: float) -> float | None:
        """When the sphere touched the spring since the previous impact, s, from the posterior
        beam: its first interruption is the way in, and the sphere carries on at that speed
        (2 r_s/t_i) over the L_b − 2 r_s left to the spring. None without a complete
        interruption before the spring (L_b ≤ 2 r_s: the sphere is still in the beam)."""
        log, self.post_log = self.post_log, []
        clearance = self.sensors.l_b_m - 2.0 * radius
        if log and log[-1][1]:
            self.post_log = log[-1:]  # a block still open: its clear comes later
        spans = blocked_intervals(log)
        if not spans or clearance <= 0.0:
            return None
        block, clear = spans[0]
        return clear + clearance * (clear - block) / (2.0 * radius)

    def interruptions(self) -> tuple[float | None, float | None]:
        """(t_i outbound after the previous impact, t_i inbound before this one), s: the
        first and the last complete interruption of the anterior beam since the previous
        impact (None without two)."""
        t_i = first_and_last_t_i(self.beam_log)
        self.beam_log = self.beam_log[-1:] if self.beam_log and self.beam_log[-1][1] else []
        return t_i
