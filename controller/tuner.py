"""Automatic t_s tuning toward resonance (thesis §4.2.3, made to work online).

Pure: an impact record in, the next t_s out; no clock, no I/O. The device runs the partial
reflex (posterior at the impact edge, anterior t_s later); after each impact record the tuner
answers with the t_s for the cycle already under way, which the host must deliver before t_s
has elapsed (tens of ms).

Per record:
1. the outbound speed v0+ of the previous impact: the laser's, carried to the plate, or the
   estimator's from (Δt, t_s), its region-A branch picked by the spring-contact flag or by
   the tuner's own prediction;
2. identification over a window of records: e from laser speed pairs, F and the Coulomb
   friction from the cycles the lasers bracket;
3. the outbound speed of this impact, v0+ = ê·v_impact (measured, or predicted by the model),
   and the model-based step t_s = t_c3(v0+): the switch at maximum compression (case iv);
4. extremum seeking on the measured impact speed (a square dither on t_s, demodulated), which
   corrects what the model gets wrong once the build-up has settled;
5. t_s is kept inside [t_c2 + ½(t_c3 − t_c2), t_c4] of the predicted v0+: never in the short-t_s
   region where friction collapses the velocity (Fig. 4.6), and back as soon as it is there.

Missed impacts (no record and no reflex): `deadline_s` says when the next impact is overdue
(the predicted Δt · 1.5 + 20 ms);
the host then restarts the cycle from wherever the sphere is with `on_missed()`'s t_s.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimator.identification import fit_force_friction, fit_restitution, speed_at_plate
from estimator.params import HammerParams
from estimator.partial_loop import Plant, cycle_scalar, thresholds_scalar
from estimator.velocity import estimate_v0

_LASER_MAX_SPAN_S = 0.02
_MIN_FIT_RECORDS = 4


@dataclass(frozen=True)
class ImpactRecord:
    """One detected impact as the device reports it (speeds m/s, times s)."""

    seq: int  # the device's impact counter: a gap means lost records
    dt: float | None  # since the previous detected impact (None: the first after a start)
    t_s: float  # the switching time the device used in the cycle that ended here
    v_pre: float | None = None  # laser speed at the beam just before this impact
    v_post_prev: float | None = None  # laser speed at the beam just after the previous one
    spring_contact: bool | None = None


@dataclass(frozen=True)
class TunerSettings:
    laser_x: float | None = None  # beam position (m); None: Δt and t_s only
    window: int = 10  # records in the identification window
    identify_force: bool = True
    identify_friction: bool = True
    es_amplitude: float = 0.004  # extremum-seeking dither, share of t_s (0: off)
    es_gain: float = 2.0  # offset change per unit of demodulated relative speed change
    es_settle: float = 0.003  # the build-up has settled below this relative change per impact
    deadline_margin: float = 0.5  # share of the predicted Δt (plus 20 ms)

    def __post_init__(self) -> None:
        if self.window < 3:
            raise ValueError(f"window = {self.window}: need at least 3 records")
        for name in ("es_amplitude", "es_gain", "es_settle", "deadline_margin"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} = {value!r}: must be a finite number >= 0")


class Tuner:
    """The t_s tuner; `params` holds the identified model, `plant` its plant."""

    def __init__(self, nominal: HammerParams, t_s0: float, settings: TunerSettings) -> None:
        if not (math.isfinite(t_s0) and t_s0 > 0):
            raise ValueError(f"t_s0 = {t_s0!r}: must be > 0 s")
        self._use(nominal)
        self.settings = settings
        self.t_s = t_s0
        self._v0_now = 0.0  # the predicted outbound speed of the cycle under way
        self._last: ImpactRecord | None = None
        self._last_v_impact: float | None = None  # the previous impact's laser speed
        self._cycles: deque[tuple[float, float, float, float]] = deque(maxlen=settings.window)
        self._e_pairs: deque[tuple[float, float]] = deque(maxlen=settings.window)
        self._speeds: deque[float] = deque(maxlen=8)
        self._fits = 0
        self._predicted = True  # from the start (at rest, v0+ = 0) the model predicts
        self._deadline: float | None = None
        self._es_offset = 0.0  # share of t_c3
        self._es_sign = 1.0
        self._es_trace: deque[tuple[float, float]] = deque(maxlen=8)

    # --- the model --------------------------------------------------------------------------

    def _use(self, params: HammerParams) -> None:
        """The model from now on, and its plant (the kernels' arguments)."""
        p = self.params = params
        self.plant = Plant.from_params(p, capped=True)

    def _carry(self, v_beam: float | None, inbound: bool, anterior: bool) -> float | None:
        """A laser speed (2·r_s/t_i) carried to the plate along the model's force: the exact
        constant-acceleration kinematics over the blocked span, then to the plate. Slow
        passes (t_i > 20 ms) are dropped: the force changes the speed too much within one."""
        x_b = self.settings.laser_x
        if v_beam is None or x_b is None or not v_beam > 0:
            return None
        p, r = self.plant, self.params.sphere_radius
        t_i = 2.0 * r / v_beam
        if t_i > _LASER_MAX_SPAN_S:
            return None
        along = (p.force - p.friction) / p.mass
        against = -(p.force + p.friction) / p.mass
        near = p.length - x_b - r  # from the plate to the beam span's plate side
        if inbound:
            acc = along if anterior else against  # toward the plate
            v_exit = (2.0 * r + 0.5 * acc * t_i * t_i) / t_i  # speed leaving the span
            return speed_at_plate(v_exit, near, acc)
        v_entry = (2.0 * r - 0.5 * along * t_i * t_i) / t_i  # outbound: the force speeds it up
        return speed_at_plate(v_entry, near, -along)

    def _window_limits(self, v0: float) -> tuple[float, float, float]:
        _, t_c2, t_c3, t_c4, *_ = thresholds_scalar(v0, *self.plant.constants)
        hi = t_c4 if math.isfinite(t_c4) else t_c3 + 0.5 * math.pi / self.plant.omega
        return t_c2 + 0.5 * (t_c3 - t_c2), t_c3, hi

    # --- records in, t_s out ----------------------------------------------------------------

    def on_impact(self, rec: ImpactRecord) -> float:
        """The t_s for the cycle that this impact started."""
        if not (math.isfinite(rec.t_s) and rec.t_s >= 0):
            raise ValueError(f"record {rec.seq}: t_s = {rec.t_s!r} must be a finite number >= 0")
        consecutive = self._last is not None and rec.seq == self._last.seq + 1
        no_switch = rec.dt is not None and rec.t_s >= rec.dt
        v_imp_meas = self._carry(rec.v_pre, inbound=True, anterior=not no_switch)
        v0_prev_meas = self._carry(rec.v_post_prev, inbound=False, anterior=False)
        if consecutive and v0_prev_meas is not None and self._last_v_impact is not None:
            self._e_pairs.append((self._last_v_impact, v0_prev_meas))
        if rec.dt is not None and v0_prev_meas is not None and v_imp_meas is not None:
            self._cycles.append((rec.t_s, v0_prev_meas, rec.dt, v_imp_meas))
        self._identify()

        v_impact = v_imp_meas
        if v_impact is None and rec.dt is not None:
            # Δt and t_s only: the estimator gives the previous outbound speed, the model
            # the impact speed at the end of that cycle
            est = estimate_v0(
                rec.dt,
                rec.t_s,
                self.plant,
                spring_contact=rec.spring_contact,
                prior=self._v0_now if consecutive else None,
            )
            _, v_model, _ = cycle_scalar(rec.t_s, est.v0, *self.plant.constants)
            v_impact = v_model if math.isfinite(v_model) else None
        self._last = rec
        self._last_v_impact = v_imp_meas
        if v_impact is None:
            self._predicted = False
            return self.t_s  # nothing to go on: keep the last command
        self._extremum_seeking(v_impact, consecutive)
        self._v0_now = self.params.e * v_impact
        self._predicted = True
        self.t_s = self._step(self._v0_now)
        self._deadline = None
        return self.t_s

    def _step(self, v0: float) -> float:
        lo, t_c3, hi = self._window_limits(v0)
        wanted = t_c3 * (1.0 + self._es_offset + self._es_sign * self.settings.es_amplitude)
        return min(max(wanted, lo), hi)

    def _identify(self) -> None:
        p = self.params
        found: dict[str, Any] = {}
        if len(self._e_pairs) >= _MIN_FIT_RECORDS:
            e = fit_restitution(*zip(*self._e_pairs, strict=True))
            if e is not None:
                found["e"] = e
        if self.settings.identify_force and len(self._cycles) >= _MIN_FIT_RECORDS:
            ts, v0, dt, vi = (np.array(c) for c in zip(*self._cycles, strict=True))
            # a full fit with restarts once per window, a short polish from the last one between
            self._fits += 1
            full = self._fits % self.settings.window == 1
            fit = fit_force_friction(
                ts,
                v0,
                dt,
                vi,
                k=p.k,
                length=p.length,
                mass=p.mass,
                guess=(p.force, p.friction),
                fit_friction=self.settings.identify_friction,
                restarts=full,
                max_nfev=100 if full else 20,
            )
            if fit is not None and fit.friction < 0.9 * fit.force:
                found.update(force=fit.force, friction=fit.friction)
        if found:
            self._use(dataclasses.replace(p, **found))

    def _extremum_seeking(self, v_impact: float, consecutive: bool) -> None:
        """Square dither of ±amplitude on t_s; the impact speed it produced, high-passed
        by the mean of the recent ones, demodulated and integrated into the offset."""
        s = self.settings
        if not v_impact > 0.0:  # a sphere that came back at rest: no speed to seek on
            return
        self._speeds.append(v_impact)
        if s.es_amplitude == 0.0 or not consecutive:
            return
        self._es_trace.append((self._es_sign, v_impact))
        recent = list(self._speeds)
        settled = len(recent) >= 6 and all(
            abs(b / a - 1.0) < s.es_settle for a, b in zip(recent[-6:-1], recent[-5:], strict=True)
        )
        if settled and len(self._es_trace) >= 4:  # eight numbers: plain floats, not numpy
            trace = self._es_trace
            mean = sum(v for _, v in trace) / len(trace)
            gradient = sum(sign * (v / mean - 1.0) for sign, v in trace) / len(trace)
            self._es_offset = min(max(self._es_offset + s.es_gain * gradient, -0.2), 0.2)
        self._es_sign = -self._es_sign

    def warm_up(self) -> None:
        """Compile every kernel the tuner calls (seconds of numba, once per process) on a
        scratch copy fed with model cycles, so that no loop tick pays for it."""
        scratch = copy.deepcopy(self)
        t_s, v0 = self.t_s, 0.0
        for seq in range(1, 2 * _MIN_FIT_RECORDS + 2):
            dt, v_imp, _ = cycle_scalar(t_s, v0, *self.plant.constants)
            laser = seq <= _MIN_FIT_RECORDS + 1  # then Δt and t_s only: the estimator's path
            rec = ImpactRecord(
                seq,
                dt if seq > 1 else None,
                t_s,
                v_imp if laser else None,
                v0 if laser and seq > 1 else None,
            )
            t_s, v0 = scratch.on_impact(rec), self.params.e * v_imp
        scratch.expected_dt()
        scratch.on_missed()
        # the force fit needs four cycles the lasers bracket, and from rest the first passes
        # are too slow to count: fit model cycles at speed here
        v0s = np.linspace(0.8, 1.2, _MIN_FIT_RECORDS)
        cycles = [cycle_scalar(self.t_s, v, *self.plant.constants) for v in v0s]
        p = self.params
        fit_force_friction(
            np.full(v0s.size, self.t_s),
            v0s,
            [c[0] for c in cycles],
            [c[1] for c in cycles],
            k=p.k,
            length=p.length,
            mass=p.mass,
            guess=(p.force, p.friction),
        )

    # --- missed impacts ---------------------------------------------------------------------

    def expected_dt(self) -> float:
        """Predicted Δt of the cycle under way, s."""
        d, _, _ = cycle_scalar(self.t_s, self._v0_now, *self.plant.constants)
        return d if math.isfinite(d) else 0.5

    def deadline_s(self) -> float:
        """Time after the last impact by which the next one is overdue, s."""
        if not self._predicted:
            return 1.0  # nothing predicted yet (no usable record since the start)
        if self._deadline is None:  # once per command, not per tick
            d = self.expected_dt()
            self._deadline = d * (1.0 + self.settings.deadline_margin) + 20e-3
        return self._deadline

    def on_missed(self) -> float:
        """No impact by the deadline: the sphere sits (or bounces) at the plate under the
        anterior force. The t_s for a restart from rest there, as at t = 0."""
        self._last = None
        self._last_v_impact = None
        self._v0_now = 0.0
        self.t_s = self._step(0.0)
        self._deadline = None
        return self.t_s
