"""The real-time mode (`hammer run --realtime`, `python -m firmware_sim --realtime`): the loop's
thread under SCHED_FIFO with the memory locked while the other threads stay normal, and
without the privilege one clear error naming what is missing, exit 2. The privileges are
taken away from a child here (capabilities dropped, limits lowered); what needs them granted
needs root."""

from __future__ import annotations

import contextlib
import ctypes
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from marks import ROOT, needs_root

from controller.hil import Process, free_port, loopback

CAP_IPC_LOCK, CAP_SYS_NICE = 14, 23
PR_CAPBSET_DROP = 24

# CI runs as root: there these run, and fail if they cannot


def _without(*caps: int, rtprio: int = 0, memlock: int | None = 65536) -> Any:
    """A preexec_fn: the child loses `caps` for good (from the bounding set, so that root's
    exec cannot take them back), and its limits drop."""

    def drop() -> None:
        resource.setrlimit(resource.RLIMIT_RTPRIO, (rtprio, rtprio))
        if memlock is not None:
            resource.setrlimit(resource.RLIMIT_MEMLOCK, (memlock, memlock))
        libc = ctypes.CDLL(None, use_errno=True)
        for cap in caps if ROOT else ():  # (a user has none of them to lose)
            if libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
                raise OSError(ctypes.get_errno(), f"prctl(PR_CAPBSET_DROP, {cap})")

    return drop


HAMMER = [sys.executable, "-m", "controller.cli"]
BOARD = [sys.executable, "-m", "firmware_sim", "--serial-pty", "--realtime"]


@pytest.mark.parametrize(
    ("caps", "memlock", "missing"),
    [
        ((CAP_IPC_LOCK, CAP_SYS_NICE), 65536, "CAP_IPC_LOCK or a larger RLIMIT_MEMLOCK (now 65536"),
        # memory may be locked (CAP_IPC_LOCK kept): the scheduler is next
        pytest.param(
            (CAP_SYS_NICE,), None, "CAP_SYS_NICE or RLIMIT_RTPRIO >= 50 (now 0", marks=needs_root
        ),
    ],
)
@pytest.mark.parametrize("who", ["daemon", "board"])
def test_without_the_privilege_one_line_names_what_is_missing(
    who: str, caps: tuple[int, ...], memlock: int | None, missing: str
) -> None:
    argv = BOARD if who == "board" else [*HAMMER, "run", "--realtime", "--clock", "virtual"]
    argv = argv + ([] if who == "board" else ["--impacts", "5", "--no-telemetry"])
    proc = subprocess.run(
        argv,
        preexec_fn=_without(*caps, memlock=memlock),
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 2, proc.stderr
    assert missing in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def _threads(pid: int) -> dict[int, tuple[str, int, int]]:
    """{tid: (name, policy, rt_priority)} from /proc (policy 1: SCHED_FIFO)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        stat = (task / "stat").read_text()
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2 :].split()
        out[int(task.name)] = (name, int(fields[38]), int(fields[37]))  # policy, rt_priority
    return out


@needs_root
def test_the_loop_thread_runs_fifo_with_locked_memory_and_the_rest_stays_normal() -> None:
    argv = [*HAMMER, "run", "--realtime", "--hal", "sim", "--clock", "real", "--duration", "8"]
    argv += ["--zenoh-listen", loopback(free_port()), "--bench-id", "rt", "--summary-json", "-"]
    daemon = Process("daemon rt", argv, json_from="stderr")
    try:
        daemon.wait_for(lambda d: d.get("event") == "ready", 120.0, "the 'ready' record")
        time.sleep(0.5)
        threads = _threads(daemon.proc.pid)
        status = Path(f"/proc/{daemon.proc.pid}/status").read_text()
        locked_kB = int(next(x for x in status.splitlines() if x.startswith("VmLck")).split()[1])
        daemon.signal(signal.SIGTERM)
        # its shutdown (Zenoh, the interpreter's exit: 100 ms and more) leaves SCHED_FIFO, or
        # it would starve the real-time processes beside it on its CPU meanwhile
        policies = []
        deadline = time.monotonic() + 30.0
        while daemon.proc.poll() is None and time.monotonic() < deadline:
            with contextlib.suppress(OSError, KeyError, ValueError):
                policies.append(_threads(daemon.proc.pid)[daemon.proc.pid][1])
            time.sleep(0.002)
        rc = daemon.wait(30.0)
    finally:
        daemon.stop()
    main = threads[daemon.proc.pid]
    assert main[1:] == (1, 50), threads  # the loop: SCHED_FIFO at 50, up to the signal
    # normal before it exits (the first look may already find it so: the FIFO daemon ends its
    # loop within a tick of the signal, and this niced process may look later than that)
    assert policies and policies[-1] == 0, policies
    others = [t for tid, t in threads.items() if tid != daemon.proc.pid]
    assert others and all(policy == 0 for _, policy, _ in others), threads  # zenoh, writer
    assert locked_kB > 50_000, status  # the resident pages (numba, numpy, zenoh) are locked
    assert rc == 0
