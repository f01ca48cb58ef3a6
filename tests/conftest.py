"""Hypothesis profiles: CI replays a fixed set of examples (derandomized) so that main
stays green for a reason; `HYPOTHESIS_PROFILE=explore` hunts with many fresh ones. And the
session's priority: its workers (numba runs, in-process plans, Chromium) run 10 nicer than
the real-time boards and daemons the HIL kit starts for them (controller/hil.py), and the tests
with a board one at a time, on one worker (`make test` runs `--dist loadgroup`)."""

from __future__ import annotations

import os

import pytest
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


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "realtime: a real-time board runs in the test (one such test at a time)"
    )
    # once, in the first process (xdist's workers inherit both): two cores shared by a
    # worker at 100 % and a 1 kHz board starved its 50 ms watchdog (CI, issue 24's kit)
    if "HAMMER_HIL_NICE" not in os.environ:
        os.environ["HAMMER_HIL_NICE"] = str(os.getpriority(os.PRIO_PROCESS, 0))
        os.nice(10)
    # and where the session may, the kit's boards and real-time daemons run as a bench runs
    # them (--realtime: SCHED_FIFO, memory locked): the test machines' proactive reclaim paged
    # a board's code out and stalled it for 100 ms, whatever its niceness
    if os.geteuid() == 0:
        os.environ.setdefault("HAMMER_HIL_REALTIME", "1")


# a fixture that starts a firmware_sim board: 1 kHz host and board, a 50 ms watchdog
BOARD_FIXTURES = frozenset({"hammer_board", "board"})


@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    # two boards with their daemons on two shared cores starved each other's watchdogs
    for item in items:
        uses_board = BOARD_FIXTURES & set(getattr(item, "fixturenames", ()))
        if uses_board or item.get_closest_marker("realtime"):
            item.add_marker(pytest.mark.xdist_group("realtime"))
