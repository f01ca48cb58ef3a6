"""The plan's side of a run: `set` the drive, `wait_steady`, `measure`, `record` a step.

A plan is a function of a `Run`; the run talks to a `Bench` (controller/experiments/
bench.py), the same for the bench over Zenoh and the simulated one in this process. Every
recorded step is written to `DIR/<plan>.json` at once (an interrupted plan leaves what it
measured), and every impact the plan saw goes to `DIR/<plan>.impacts.jsonl` unless the run
is recorded as MCAP.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from controller.experiments.bench import Bench

STEADY_TOLERANCE = 0.005  # the trailing frequencies vary by less than 0.5 %
# a setpoint's command, in the order they are sent: the mode first (it makes the strategy
# the others adjust)
SETPOINTS = {"mode": "mode", "current_A": "current", "freq_hz": "freq", "t_s": "t_s"}


class PlanError(RuntimeError):
    """The daemon refused a step of the plan (its error says why)."""


class Interrupted(RuntimeError):
    """A signal asked the plan to stop; the name of the signal."""


@dataclass(frozen=True)
class Measurement:
    """One step's impacts: the oscillation frequency (mean of 1/Δt, Hz), the impact speed
    (the laser's, m/s) and the switching time in force (s), means and spreads."""

    impacts: int
    freq_hz: float | None
    freq_sd_hz: float | None
    v_mean: float | None
    v_sd: float | None
    t_s: float | None

    def as_json(self) -> dict[str, Any]:
        return asdict(self)


def summarize(records: list[dict[str, Any]]) -> Measurement:
    """The statistics of a step's impact records."""

    def stats(values: list[float]) -> tuple[float | None, float | None]:
        if not values:
            return None, None
        a = np.asarray(values, dtype=np.float64)
        return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0

    freqs = [1.0 / r["dt"] for r in records if isinstance(r.get("dt"), float) and r["dt"] > 0]
    speeds = [r["v_pre"] for r in records if isinstance(r.get("v_pre"), float)]
    f, f_sd = stats(freqs)
    v, v_sd = stats(speeds)
    # the device reports t_s = 0 outside the partial reflex: no switching time then
    t_s = [r["t_s"] for r in records if isinstance(r.get("t_s"), float) and r["t_s"] > 0]
    return Measurement(len(records), f, f_sd, v, v_sd, float(np.mean(t_s)) if t_s else None)


def steady(freqs: list[float], tolerance: float = STEADY_TOLERANCE) -> bool:
    """The trailing frequencies vary by less than `tolerance` of their mean."""
    a = np.asarray(freqs, dtype=np.float64)
    return bool(a.size > 1 and (a.max() - a.min()) < tolerance * a.mean())


Progress = Callable[[str], None]


class Run:
    """One plan's run against a bench."""

    def __init__(
        self,
        bench: Bench,
        plan: str,
        out: Path,
        *,
        stop_requested: Callable[[], str | None] = lambda: None,
        progress: Progress | None = None,
        on_step: Callable[[dict[str, Any]], None] | None = None,
        keep_impacts: bool = True,
    ) -> None:
        self.bench, self.plan, self.out = bench, plan, out
        self.stop_requested = stop_requested
        self.progress = progress
        self.on_step = on_step
        self.steps: list[dict[str, Any]] = []
        self.model: dict[str, list[dict[str, Any]]] = {}
        self.extra: dict[str, Any] = {}  # what a plan adds to its JSON
        self.aborted: str | None = None
        out.mkdir(parents=True, exist_ok=True)
        self.json_path = out / f"{plan}.json"
        self._impacts: TextIO | None = (
            (out / f"{plan}.impacts.jsonl").open("w") if keep_impacts else None
        )
        self.impacts_seen = 0
        self._since_t = -math.inf  # device time (s) of the last `set`
        self.faults: list[dict[str, Any]] = []  # the daemon's fault records during the run
        # faults since the last `set` (a watchdog trip, a lost link: the drive was disturbed)
        self.disturbances = 0

    # --- the drive ------------------------------------------------------------------------

    def command(self, name: str, value: Any = None) -> dict[str, Any]:
        """One command; PlanError when the daemon refuses it."""
        reply = self.bench.command(name, value)
        if not reply.get("ok"):
            raise PlanError(str(reply.get("error", f"{name}: refused")))
        return reply

    def set(self, **setpoints: Any) -> dict[str, Any]:
        """Set `mode`, `current_A`, `freq_hz`, `t_s` (any of them), in that order; the impacts
        from before are dropped, so what follows is the new drive's."""
        unknown = set(setpoints) - set(SETPOINTS)
        if unknown:
            raise ValueError(f"set: unknown setpoint {sorted(unknown)} (known: {list(SETPOINTS)})")
        reply: dict[str, Any] = {}
        for key, name in SETPOINTS.items():
            if key in setpoints:
                reply = self.command(name, setpoints[key])
        # records of impacts before now may still come (in flight, or a new subscriber's
        # recovery of the daemon's history): the device's time now is where this drive begins
        t_now = self.command("status").get("t")
        if isinstance(t_now, int | float):
            self._since_t = float(t_now)
        self._drop_queued()
        return reply

    def start(self) -> None:
        self.command("start")

    def stop(self) -> None:
        """The drive off (the daemon runs on with its coils off)."""
        self.command("stop")

    def check_driving(self) -> None:
        """PlanError if the daemon has stopped the drive itself (a safety stop, an e-stop):
        clearing it is the operator's call (`cmd/rearm`), not a plan's."""
        reason = self.command("status").get("stopped_reason")
        if reason:
            raise PlanError(f"the daemon stopped the drive ({reason}); rearm it to go on")

    def _drop_queued(self) -> None:
        while (doc := self.bench.next_impact(0.0)) is not None:
            self._keep(doc)

    # --- impacts --------------------------------------------------------------------------

    def _keep(self, doc: dict[str, Any]) -> None:
        self.impacts_seen += 1
        if self._impacts is not None:
            self._impacts.write(json.dumps(doc) + "\n")

    def next_impact(self, deadline_s: float) -> dict[str, Any] | None:
        """The next impact record before the bench's time `deadline_s` (None: none came);
        Interrupted as soon as a signal asks."""
        while True:
            why = self.stop_requested()
            if why is not None:
                raise Interrupted(why)
            left = deadline_s - self.bench.now_s()
            if left <= 0:
                return None
            doc = self.bench.next_impact(min(left, 0.25))
            self.poll_faults()
            if doc is not None:
                self._keep(doc)
                t = doc.get("t")
                if isinstance(t, int | float) and t < self._since_t:
                    continue  # an impact of the drive before the last `set`
                return doc

    def poll_faults(self) -> None:
        """Take the fault records that came; those since the last `set` count as disturbances."""
        for fault in self.bench.faults():
            self.faults.append(fault)
            t = fault.get("t")
            if not isinstance(t, int | float) or t >= self._since_t:
                self.disturbances += 1

    def wait_steady(
        self,
        impacts: int = 20,
        *,
        tolerance: float = STEADY_TOLERANCE,
        timeout_s: float = 60.0,
        label: str = "",
    ) -> bool:
        """Until the trailing `impacts` oscillation frequencies vary by < `tolerance`; False
        when `timeout_s` of the bench's time passes first."""
        deadline = self.bench.now_s() + timeout_s
        freqs: list[float] = []
        disturbances = self.disturbances
        while True:
            doc = self.next_impact(deadline)
            if doc is None:
                return False
            if self.disturbances != disturbances:  # a fault broke the build-up: again
                freqs, disturbances = [], self.disturbances
            dt = doc.get("dt")
            if isinstance(dt, float) and dt > 0:
                freqs = [*freqs[-(impacts - 1) :], 1.0 / dt] if impacts > 1 else [1.0 / dt]
            if self.progress is not None:
                self.progress(f"{label} settling: {len(freqs)} impacts")
            if len(freqs) >= impacts and steady(freqs, tolerance):
                return True

    def measure(
        self, impacts: int = 30, *, timeout_s: float = 60.0, label: str = ""
    ) -> Measurement:
        """The statistics of the next `impacts` impacts (fewer if `timeout_s` passes)."""
        deadline = self.bench.now_s() + timeout_s
        got: list[dict[str, Any]] = []
        while len(got) < impacts:
            doc = self.next_impact(deadline)
            if doc is None:
                break
            got.append(doc)
            if self.progress is not None:
                self.progress(f"{label} measuring: {len(got)}/{impacts}")
        return summarize(got)

    # --- the result -----------------------------------------------------------------------

    def record(self, step: dict[str, Any]) -> None:
        """A step of the result, written to DIR/<plan>.json at once."""
        self.steps.append(_finite(step))
        self.write()
        if self.on_step is not None:
            self.on_step(self.steps[-1])

    def result(self) -> dict[str, Any]:
        return {
            "plan": self.plan,
            "steps": self.steps,
            "model": self.model,
            "aborted": self.aborted,
            "out": str(self.out),
            **self.extra,
        }

    def write(self) -> None:
        """DIR/<plan>.json, replaced atomically."""
        partial = self.json_path.with_name(self.json_path.name + ".new")
        partial.write_text(json.dumps(self.result(), indent=2, allow_nan=False) + "\n")
        partial.replace(self.json_path)

    def close(self) -> None:
        if self._impacts is not None:
            self._impacts.close()
            self._impacts = None


def _finite(doc: dict[str, Any]) -> dict[str, Any]:
    """NaN and infinities as null (JSON has neither)."""
    return {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in doc.items()
    }
