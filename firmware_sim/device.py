"""The bench board, simulated: the exact plant, the reflex at its sensor edges, the laser
beam, the coil current loops and the heartbeat watchdog, on device time in integer ns.

The host advances it (`advance_to`) and reads what happened. The plant runs cycle by cycle
on the exact simulator: a cycle starts at a detected impact (or a restart) with the reflex
in force then; a new t_s that arrives before the cycle's switch re-plans the cycle (the
trajectory up to the arrival is the same either way: posterior until the switch). The force
follows the reflex level at once (the exact plant); the coil currents reported in the
samples come from the discrete current loop (firmware_sim.coils), driven by the same levels.
Watchdog: 50 ms of device time without a heartbeat zeroes the coil commands.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from estimator.bench_coils import DRIVER_V, I_MAX_A, Bench
from estimator.params import HammerParams
from firmware_sim.plant import (
    EndReason,
    EventKind,
    Start,
    Trajectory,
    beam_speeds,
    laser_beam_x,
    simulate_exact,
)
from firmware_sim.policies import ConstantLevel, IdealClosedLoop, PartiallyClosedLoop

NS = 1_000_000_000
WATCHDOG_NS = 50_000_000
_PLAN_HORIZON_S = 2.0
_SAMPLE_NS = 1_000_000  # one current sample per ms


@dataclass(frozen=True)
class DeviceImpact:
    t_ns: int
    seq: int
    dt_ns: int | None
    t_s: float
    v_pre: float | None
    v_post_prev: float | None
    true_speed: float  # what the plant did (for tests and the simulation's own records)


@dataclass(frozen=True)
class DeviceFault:
    t_ns: int
    code: str
    detail: str


@dataclass(frozen=True)
class DeviceSettings:
    timing_noise_s: float = 0.0
    lost_rate: float = 0.0
    miss_rate: float = 0.0
    watchdog_ns: int = WATCHDOG_NS
    seed: int = 0


class SimDevice:
    def __init__(self, params: HammerParams, settings: DeviceSettings) -> None:
        self.params = params
        self.settings = settings
        self.rng = np.random.default_rng(settings.seed)
        self.beam_x = laser_beam_x(params)
        self.now_ns = 0
        self.mode = "off"
        self.t_s = 0.0
        self.current_A = 15.0
        self.last_heartbeat_ns = 0
        self.tripped = False
        self.seq = 0
        self._last_detected_ns: int | None = None
        self._cycle_start_ns = 0
        self._cycle_state = Start.rest_on_plate(params)
        self._plan: Trajectory | None = None
        self._plan_level = 0.0
        self._impacts: list[DeviceImpact] = []
        self._faults: list[DeviceFault] = []
        self._samples: list[tuple[int, float, float]] = []
        bench = Bench()
        self._rl = (bench.resistance, bench.self_inductance(16), DRIVER_V)
        self._i = [0.0, 0.0]
        self._next_sample_ns = 0
        self._hold = False  # an undetected impact: the force stays anterior, no reflex
        self.true_speeds: list[float] = []

    # --- host commands ----------------------------------------------------------------------

    def warm_up(self) -> None:
        """Compile the plant for each reflex before the loop runs (seconds of numba, once per
        process): a first plan compiled inside a 1 ms tick would stall the loop."""
        start = Start.rest_on_plate(self.params)
        for policy in (PartiallyClosedLoop(0.03), IdealClosedLoop(), ConstantLevel(0.0)):
            simulate_exact(self.params, policy, 1, start=start, beams=(self.beam_x,), t_max=0.2)

    def power_on(self, t_ns: int) -> None:
        """The board comes up at device time t_ns: at rest, coils off, watchdog fed."""
        self.now_ns = self.last_heartbeat_ns = self._cycle_start_ns = self._next_sample_ns = t_ns

    def heartbeat(self) -> None:
        self.last_heartbeat_ns = self.now_ns
        self.tripped = False

    def set_reflex(self, mode: str, t_s: float, current_A: float) -> None:
        """A new reflex from now on; a new t_s re-plans the cycle if its switch is ahead."""
        if self.tripped:
            return
        elapsed = (self.now_ns - self._cycle_start_ns) / NS
        replan = mode != self.mode or (
            mode == "partial" and t_s != self.t_s and elapsed < min(t_s, self.t_s)
        )
        restart = self.mode == "off" and mode != "off"
        self.mode, self.t_s, self.current_A = mode, t_s, current_A
        if restart:  # armed: the cycle starts now, as after an impact, and Δt counts from here
            self._start_cycle(self.now_ns, self._state_now())
            self._last_detected_ns = self.now_ns
        elif replan:
            self._plan = None

    def coils_off(self) -> None:
        self._set_off()

    def restart(self, since_seq: int) -> bool:
        """Start a cycle now (posterior first, as after an impact) if no impact was detected
        since `since_seq`: the host's answer to an overdue impact. A record lost on the way
        leaves seq ahead, and the reflex is then left alone."""
        if self.seq != since_seq or self.mode == "off":
            return False
        state = self._state_now()
        self._hold = False
        self._start_cycle(self.now_ns, state)
        self._last_detected_ns = self.now_ns
        return True

    # --- device time ------------------------------------------------------------------------

    def advance_to(self, t_ns: int) -> None:
        while True:
            if not self.tripped and t_ns - self.last_heartbeat_ns > self.settings.watchdog_ns:
                trip_ns = self.last_heartbeat_ns + self.settings.watchdog_ns
                self._run_plant_to(trip_ns)
                self._faults.append(
                    DeviceFault(
                        trip_ns,
                        "watchdog_trip",
                        f"{self.settings.watchdog_ns / 1e6:g} ms without a heartbeat",
                    )
                )
                self._set_off(at_ns=trip_ns)
                self.tripped = True
                continue
            self._run_plant_to(t_ns)
            return

    def drain(self) -> tuple[list[DeviceImpact], list[DeviceFault], list[tuple[int, float, float]]]:
        out = self._impacts, self._faults, self._samples
        self._impacts, self._faults, self._samples = [], [], []
        return out

    # --- the plant ------------------------------------------------------------------------

    def _policy(self) -> object:
        if self._hold:
            return ConstantLevel(1.0)
        if self.mode == "partial":
            return PartiallyClosedLoop(self.t_s)
        if self.mode == "ideal":
            return IdealClosedLoop()
        return ConstantLevel(0.0)

    def _params(self) -> HammerParams:
        """F_mag at the reflex current: (I/I_max)² for the induced moment (the off policy
        drives level 0, so the force then does not matter)."""
        scale = max((self.current_A / I_MAX_A) ** 2, 1e-12)
        return dataclasses.replace(self.params, force=self.params.force * scale)

    def _planned(self) -> Trajectory:
        if self._plan is None:
            plan = simulate_exact(
                self._params(), self._policy(), 10_000 if self._hold else 1,  # type: ignore[arg-type]
                start=self._cycle_state, beams=(self.beam_x,), t_max=_PLAN_HORIZON_S,
                log_events=True,
            )  # fmt: skip
            if self._hold:  # bounces at the plate under the held force: no hammer impacts
                plan = dataclasses.replace(
                    plan, impact_times=np.zeros(0), impact_speeds=np.zeros(0)
                )
            self._plan = plan
        return self._plan

    def _state_now(self) -> Start:
        """Where the sphere is now, within the current plan (re-run to now)."""
        elapsed = (self.now_ns - self._cycle_start_ns) / NS
        if elapsed <= 0:
            return self._cycle_state
        traj = simulate_exact(
            self._params(), self._policy(), 10_000 if self._hold else 1,  # type: ignore[arg-type]
            start=self._cycle_state, t_max=elapsed, log_events=False,
        )  # fmt: skip
        if traj.impact_times.size and not self._hold:  # an impact inside: the cycle logic's
            return self._cycle_state
        return Start.where_ended(traj, self.params)

    def _start_cycle(self, t_ns: int, state: Start) -> None:
        self._cycle_start_ns = t_ns
        self._cycle_state = state
        self._plan = None

    def _set_off(self, at_ns: int | None = None) -> None:
        if at_ns is not None and at_ns > self.now_ns:
            self._run_plant_to(at_ns)
        state = self._state_now()
        self.mode = "off"
        self._start_cycle(self.now_ns, state)

    def _run_plant_to(self, t_ns: int) -> None:
        while True:
            plan = self._planned()
            if plan.impact_times.size == 0:
                end_ns = self._cycle_start_ns + round(plan.final_time * NS)
                # stalled, or no progress at all: nothing moves until a new drive
                stuck = plan.end_reason is EndReason.STALLED or end_ns <= self._cycle_start_ns
                if end_ns > t_ns or self.mode == "off" or stuck:
                    self._coils_to(t_ns)
                    self.now_ns = max(self.now_ns, t_ns)
                    return
                # nothing happened for the whole horizon: continue from where it ended
                self._coils_to(end_ns)
                self.now_ns = end_ns
                self._start_cycle(end_ns, Start.where_ended(plan, self.params))
                continue
            t_imp_ns = self._cycle_start_ns + round(float(plan.impact_times[0]) * NS)
            if t_imp_ns > t_ns:
                self._coils_to(t_ns)
                self.now_ns = max(self.now_ns, t_ns)
                return
            self._coils_to(t_imp_ns)
            self.now_ns = t_imp_ns
            self._impact(plan, t_imp_ns)

    def _impact(self, plan: Trajectory, t_imp_ns: int) -> None:
        v = float(plan.impact_speeds[0])
        self.true_speeds.append(v)
        after = Start.after_impact(self.params, self.params.e * v)
        if self.rng.random() < self.settings.miss_rate:
            # undetected: no reflex, the force stays anterior until the host restarts
            self._hold = True
            self._start_cycle(t_imp_ns, after)
            return
        v_out, v_in = beam_speeds(plan, self.params.sphere_radius)
        noise = self.settings.timing_noise_s
        t_rep = t_imp_ns + (round(self.rng.normal(0.0, noise) * NS) if noise else 0)
        dt = None if self._last_detected_ns is None else t_rep - self._last_detected_ns
        self.seq += 1
        if self.rng.random() >= self.settings.lost_rate:
            self._impacts.append(
                DeviceImpact(
                    t_rep, self.seq, dt, self.t_s if self.mode == "partial" else 0.0, v_in, v_out, v
                )
            )
        self._last_detected_ns = t_rep
        self._start_cycle(t_imp_ns, after)

    def _coils_to(self, t_ns: int) -> None:
        """Current samples once per ms: each coil slews at the full ±25 V along its RL curve
        until it reaches the setpoint, then holds it (the regulated loop's closed-form,
        saturated response; the mutual coupling and the PID's 0.2 ms tail are left out:
        firmware_sim.coils has them)."""
        r, ind, v = self._rl
        decay = math.exp(-r * (_SAMPLE_NS / NS) / ind)
        while self._next_sample_ns <= t_ns:
            level = self._level_at(self._next_sample_ns)
            i_set = self.current_A if level else 0.0  # the level is −1, 0 or +1
            setpoints = (i_set if level > 0 else 0.0, i_set if level < 0 else 0.0)
            for c in (0, 1):
                i, sp = self._i[c], setpoints[c]
                drive = v / r if sp > i else -v / r
                nxt = drive + (i - drive) * decay
                self._i[c] = min(nxt, sp) if sp > i else max(nxt, sp)
            self._samples.append((self._next_sample_ns, self._i[0], self._i[1]))
            self._next_sample_ns += _SAMPLE_NS

    def _level_at(self, t_ns: int) -> float:
        if self.mode == "off":
            return 0.0
        if self._hold:
            return 1.0
        elapsed = (t_ns - self._cycle_start_ns) / NS
        if self.mode == "partial":
            return -1.0 if elapsed < self.t_s else 1.0
        return -1.0 if elapsed < self._ideal_reversal_s() else 1.0

    def _ideal_reversal_s(self) -> float:
        plan = self._plan
        if plan is None:
            return math.inf
        rev = plan.event_times[plan.event_kinds == EventKind.REVERSAL]
        return float(rev[0]) if rev.size else math.inf
