"""Hypothesis profiles: CI replays a fixed set of examples (derandomized) so that main
stays green for a reason; `HYPOTHESIS_PROFILE=explore` hunts with many fresh ones. And the
session's priority: its workers (numba runs, in-process plans, Chromium) run 10 nicer than
the real-time boards and daemons the HIL kit starts for them (controller/hil.py)."""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci",
    max_examples=40,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile(
    "explore", max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_configure(config: object) -> None:
    # once, in the first process (xdist's workers inherit both): two cores shared by a
    # worker at 100 % and a 1 kHz board starved its 50 ms watchdog (CI, issue 24's kit)
    if "HAMMER_HIL_NICE" not in os.environ:
        os.environ["HAMMER_HIL_NICE"] = str(os.getpriority(os.PRIO_PROCESS, 0))
        os.nice(10)
