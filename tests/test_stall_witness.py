"""The host-stall witness (controller/stall_witness.py) and the rerun rule built on it
(tests/conftest.py): a stall the witness was given is written down with its length and time; a
real-time test that fails beside a stall runs again, one that fails with none beside it fails at
once, and one that fails every time fails in the end."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

from marks import needs_root

from controller.stall_witness import StallWitness

REPO = Path(__file__).resolve().parents[1]


def _stop_for(proc: subprocess.Popen[bytes], seconds: float) -> tuple[int, int]:
    """SIGSTOP the process for `seconds`, as a host that gives it no CPU; (stop, cont) ns, each
    read inside the stop (after the SIGSTOP is sent, before the SIGCONT), so that the span they
    give is never longer than the stop itself: a test process preempted between reading the
    clock and sending the signal (nice 10 beside a busy worker) had made it 2.6 ms longer."""
    proc.send_signal(signal.SIGSTOP)
    stop_ns = time.monotonic_ns()
    time.sleep(seconds)
    cont_ns = time.monotonic_ns()
    proc.send_signal(signal.SIGCONT)
    return stop_ns, cont_ns


def test_a_stall_the_witness_was_given_is_written_down(tmp_path: Path) -> None:
    witness = StallWitness(tmp_path / "stalls.log").start()
    try:
        time.sleep(0.3)
        assert witness.proc is not None
        stop_ns, cont_ns = _stop_for(witness.proc, 0.08)
        time.sleep(0.3)
        stalls = witness.stalls(stop_ns, cont_ns + 200_000_000)
    finally:
        witness.stop()
    # woken at most a period (1 ms) after its stop, late by the whole stop after it
    given = (cont_ns - stop_ns) / 1e6
    longest = max((s.late_ns / 1e6 for s in stalls), default=0.0)
    assert given - 2.0 <= longest <= given + 150.0, (given, stalls)
    assert all(s.t_ns >= cont_ns for s in stalls if s.late_ns / 1e6 >= given - 2.0)


@needs_root  # the witness under SCHED_FIFO
def test_the_witness_runs_under_fifo_above_the_boards(tmp_path: Path) -> None:
    witness = StallWitness(tmp_path / "stalls.log").start()
    try:
        assert witness.proc is not None and witness.realtime
        policy = os.sched_getscheduler(witness.proc.pid)
        priority = os.sched_getparam(witness.proc.pid).sched_priority
    finally:
        witness.stop()
    assert policy == os.SCHED_FIFO and priority == 60


def test_a_bad_witness_period_is_refused_naming_it(tmp_path: Path) -> None:
    argv = [sys.executable, "-m", "controller.stall_witness", str(tmp_path / "x.log")]
    proc = subprocess.run([*argv, "--period-ms", "9"], capture_output=True, text=True, check=False)
    assert proc.returncode == 2 and "--period-ms 9.0" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


RULE = """
import os, signal, time
from pathlib import Path
import pytest

from controller.stall_witness import StallWitness

COUNT = Path(os.environ["ATTEMPTS_DIR"])


def _attempt(name):
    path = COUNT / name
    n = int(path.read_text()) + 1 if path.exists() else 1
    path.write_text(str(n))
    return n


@pytest.mark.realtime
def test_fails_once_beside_a_stall():
    if _attempt("beside") == 1:
        _stall_the_witness()
        time.sleep(0.05)  # the witness writes its late wake-up down
        assert False, "a timing budget the host's stall broke"


@pytest.mark.realtime
def test_fails_once_with_no_stall():
    if _attempt("alone") == 1:
        assert False, "a failure of the code"


@pytest.mark.realtime
def test_fails_every_time_beside_a_stall():
    _attempt("always")
    _stall_the_witness()
    time.sleep(0.05)
    assert False, "broken whatever the host does"


@pytest.mark.xdist_group("realtime")  # on the real-time tests' worker: its stall is not theirs
def test_not_real_time_fails_once_beside_a_stall():
    if _attempt("plain") == 1:
        _stall_the_witness()
        time.sleep(0.05)
        assert False, "not a real-time test: never rerun"


def _stall_the_witness():  # as a host that takes the CPU for 30 ms
    pid = StallWitness(Path(os.environ["HAMMER_STALL_LOG"])).pid
    os.kill(pid, signal.SIGSTOP)
    time.sleep(0.03)
    os.kill(pid, signal.SIGCONT)
"""


@needs_root  # the witness under SCHED_FIFO
def test_only_a_real_time_failure_beside_a_host_stall_runs_again(tmp_path: Path) -> None:
    """The project's conftest in an inner session of its own (its own witness)."""
    work = tmp_path / "inner"
    work.mkdir()
    (work / "conftest.py").write_text((REPO / "tests" / "conftest.py").read_text())
    (work / "test_rule.py").write_text(RULE)
    attempts = tmp_path / "attempts"
    attempts.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST_", "HAMMER_"))}
    env |= {"ATTEMPTS_DIR": str(attempts), "PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1"}
    junit = work / "report.xml"
    argv = [sys.executable, "-m", "pytest", "-p", "rerunfailures", "-p", "no:cacheprovider"]
    argv += ["-p", "xdist", "-n", "2", "--dist", "loadgroup", "-q", f"--junitxml={junit}"]
    argv.append(str(work))  # as make test: the real-time group one after the other
    proc = subprocess.run(argv, cwd=work, env=env, capture_output=True, text=True, timeout=120)
    output = proc.stdout + proc.stderr
    ran = {p.name: int(p.read_text()) for p in attempts.iterdir()}
    summary = output.split("real-time tests run again after a host stall")[1]
    # the host itself may stall beside the failure with no stall of ours: then, and only with
    # the witness's evidence in the summary, it ran again
    alone = [line for line in summary.splitlines() if "test_fails_once_with_no_stall: " in line]
    host_stalled = bool(alone) and "saw 0 stalls" not in alone[0]
    assert ran == {"beside": 2, "alone": 2 if host_stalled else 1, "always": 3, "plain": 1}, output
    outcomes = {}
    for case in ET.parse(junit).getroot().iter("testcase"):
        failed = case.find("failure") is not None or case.find("error") is not None
        outcomes[case.get("name", "")] = "failed" if failed else "passed"
    assert outcomes == {
        "test_fails_once_beside_a_stall": "passed",
        "test_fails_once_with_no_stall": "failed",
        "test_fails_every_time_beside_a_stall": "failed",
        "test_not_real_time_fails_once_beside_a_stall": "failed",
    }, output
    line = r"test_rule.py::(\w+): the witness \(SCHED_FIFO\) saw \d+ stalls .*?longest ([\d.]+) ms"
    reruns = re.findall(line, summary)
    assert sorted(name for name, _ in reruns if name != "test_fails_once_with_no_stall") == [
        "test_fails_every_time_beside_a_stall",
        "test_fails_every_time_beside_a_stall",
        "test_fails_once_beside_a_stall",
    ], summary
    assert all(float(ms) >= 29.0 for _, ms in reruns), summary
