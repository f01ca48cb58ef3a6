"""Hypothesis profiles: CI replays a fixed set of examples (derandomized) so that main
stays green for a reason; `HYPOTHESIS_PROFILE=explore` hunts with many fresh ones. And the
session's priority: its workers (numba runs, in-process plans, Chromium) run 10 nicer than
the real-time boards and daemons the HIL kit starts for them (controller/hil.py), and the tests
with a board one at a time, on one worker (`make test` runs `--dist loadgroup`).

And those real-time tests are judged against the host: a witness process of the session
(controller/stall_witness.py, SCHED_FIFO above the boards) writes down every millisecond the
machine did not give. A real-time test that fails while the witness saw a stall of
STALL_BUDGET_MS or more runs again, up to RERUNS times (pytest-rerunfailures: an R in the
summary, with the stalls); a failure with no stall beside it is final, as is the last one."""

from __future__ import annotations

import functools
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from controller.stall_witness import Stall, StallWitness, steal_ms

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
    if STALL_LOG_ENV not in os.environ:  # the first process: xdist's workers read its log
        log = Path(tempfile.mkdtemp(prefix="hammer-stalls-")) / "stalls.log"
        os.environ[STALL_LOG_ENV] = str(log)
        config.stash[_WITNESS] = StallWitness(log).start()


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.outcome == "rerun":  # (in the first process too: the summary below is its)
        stalls = [text for name, text in report.sections if name == "host stalls"]
        _RERUNS.append(f"{report.nodeid}: {' '.join(stalls)}")


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if _RERUNS:
        terminalreporter.section("real-time tests run again after a host stall")
        for line in _RERUNS:
            terminalreporter.line(line)


def pytest_unconfigure(config: pytest.Config) -> None:
    witness = config.stash.get(_WITNESS, None)
    if witness is not None:
        witness.stop()


# a fixture that starts a firmware_sim board: 1 kHz host and board, a 50 ms watchdog
BOARD_FIXTURES = frozenset({"hammer_board", "board"})
STALL_LOG_ENV = "HAMMER_STALL_LOG"
# the tightest timing a real-time test asserts is a few ms (a silence measured to ±5 ms, a
# 10 ms heartbeat against a 50 ms watchdog): a host stall of 5 ms can fail one of them
STALL_BUDGET_MS = 5.0
RERUNS = 2
_WITNESS = pytest.StashKey[StallWitness]()
_ATTEMPT_T0 = pytest.StashKey[int]()
_ATTEMPT_STEAL = pytest.StashKey[float]()
_RERUNS: list[str] = []  # this process's reruns, for its summary


def _witness() -> StallWitness:
    """The session's witness (its log, which xdist's workers read too)."""
    return StallWitness(Path(os.environ[STALL_LOG_ENV]))


def _attempt_stalls(item: pytest.Item) -> tuple[StallWitness, list[Stall]]:
    """The session's witness and the stalls it saw in this attempt of `item` so far."""
    witness = _witness()
    return witness, witness.stalls(item.stash.get(_ATTEMPT_T0, 0), time.monotonic_ns())


def _host_stalled(item: pytest.Item) -> bool:
    """Did the witness, under SCHED_FIFO, see a stall of STALL_BUDGET_MS or more in this
    attempt of `item` (setup to teardown)?"""
    witness, stalls = _attempt_stalls(item)
    return witness.realtime and any(s.late_ns >= STALL_BUDGET_MS * 1e6 for s in stalls)


@pytest.fixture
def host_stalls() -> Callable[[int, int], list[Stall]]:
    """The stalls the witness saw between two CLOCK_MONOTONIC ns, where it saw them from
    SCHED_FIFO (a normal witness's lateness is the tests' own load too: none then)."""

    def between(t0_ns: int, t1_ns: int) -> list[Stall]:
        witness = _witness()
        return witness.stalls(t0_ns, t1_ns) if witness.realtime else []

    return between


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    item.stash[_ATTEMPT_T0] = time.monotonic_ns()
    item.stash[_ATTEMPT_STEAL] = steal_ms()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> pytest.TestReport:
    report: pytest.TestReport = yield
    if report.failed and item.get_closest_marker("flaky"):
        witness, stalls = _attempt_stalls(item)
        late_ms = [s.late_ns / 1e6 for s in stalls]
        rank = "SCHED_FIFO" if witness.realtime else "not real-time: no rerun"
        stolen = steal_ms() - item.stash.get(_ATTEMPT_STEAL, 0.0)
        elapsed_s = (time.monotonic_ns() - item.stash.get(_ATTEMPT_T0, 0)) / 1e9
        report.sections.append(
            (
                "host stalls",
                f"the witness ({rank}) saw {len(late_ms)} stalls of 5 ms or more, the longest "
                f"{max(late_ms, default=0.0):.1f} ms ({sum(late_ms):.0f} ms in all); the "
                f"hypervisor took {stolen:.0f} ms of CPU (steal) in {elapsed_s:.1f} s",
            )
        )
    return report


@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    # two boards with their daemons on two shared cores starved each other's watchdogs
    for item in items:
        uses_board = BOARD_FIXTURES & set(getattr(item, "fixturenames", ()))
        if uses_board or item.get_closest_marker("realtime"):
            item.add_marker(pytest.mark.xdist_group("realtime"))
            stalled = functools.partial(_host_stalled, item)
            item.add_marker(pytest.mark.flaky(reruns=RERUNS, condition=stalled))
