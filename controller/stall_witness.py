"""A witness of the host's stalls, for real-time tests on shared machines: a small process that
wakes every millisecond under SCHED_FIFO above the boards and daemons (priority 60), its memory
locked, and writes down every wake-up it got late by more than a few milliseconds.

Nothing of the project runs in it (no plant, no link, no Zenoh), and at that priority no process
of a test can hold it off: a late wake-up is time the machine itself did not give (the VM's
host running another guest, a kernel section that does not preempt). So a real-time test that
failed while the witness saw a stall longer than the test's timing budget failed for the host,
and one that failed without one failed for the code (tests/conftest.py reruns only the first).

    python -m controller.stall_witness LOG [--priority 60] [--period-ms 1] [--min-ms 5]

LOG gets one line per stall, `<CLOCK_MONOTONIC ns at the wake-up> <lateness ns>`, after a first
line `# <pid> fifo <priority>` or `# <pid> normal <why>` (without the privilege it still runs, as
a normal process: what it sees is then the test's own load too, and `StallWitness.realtime` is
False).
The process ends when its parent does.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from firmware_sim.realtime import RealtimeError, enter_realtime

WITNESS_PRIORITY = 60  # above the kit's boards and daemons (50): their load cannot hold it off


@dataclass(frozen=True)
class Stall:
    """One late wake-up of the witness: when (CLOCK_MONOTONIC ns) and how late (ns)."""

    t_ns: int
    late_ns: int


def _watch(log: Path, period_ns: int, min_ns: int) -> None:
    parent = os.getppid()
    with log.open("a", buffering=1) as out:
        deadline = time.monotonic_ns()
        wakes = 0
        while True:
            deadline += period_ns
            now = time.monotonic_ns()
            if deadline > now:
                time.sleep((deadline - now) / 1e9)
                now = time.monotonic_ns()
            late = now - deadline
            if late >= min_ns:
                out.write(f"{now} {late}\n")
                deadline = now  # one stall is one line, not one per missed period
            wakes += 1
            if wakes % 1000 == 0 and os.getppid() != parent:
                return  # the session that started it is gone


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m controller.stall_witness", description=__doc__)
    ap.add_argument("log", type=Path)
    ap.add_argument("--priority", type=int, default=WITNESS_PRIORITY)
    ap.add_argument("--period-ms", type=float, default=1.0)
    ap.add_argument("--min-ms", type=float, default=5.0)
    args = ap.parse_args(argv)
    if not (0 < args.period_ms < args.min_ms):
        ap.error(f"--period-ms {args.period_ms}: must be > 0 and below --min-ms {args.min_ms}")
    try:
        enter_realtime(args.priority)
        rank = f"fifo {args.priority}"
    except RealtimeError as err:
        rank = f"normal {err.strerror}"
    args.log.write_text(f"# {os.getpid()} {rank}\n")
    with contextlib.suppress(KeyboardInterrupt):
        _watch(args.log, int(args.period_ms * 1e6), int(args.min_ms * 1e6))
    return 0


def steal_ms() -> float:
    """The CPU time the hypervisor gave other guests while this one's vCPUs were ready to
    run, since boot, all CPUs together (/proc/stat's steal; 0 where there is none)."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return 0.0
    if fields[:1] != ["cpu"] or len(fields) < 9:
        return 0.0
    return int(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")


class StallWitness:
    """The witness process and its log: started once per session, read per test."""

    def __init__(self, log: Path) -> None:
        self.log = log
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, timeout_s: float = 10.0) -> StallWitness:
        self.log.unlink(missing_ok=True)
        argv = [sys.executable, "-m", "controller.stall_witness", str(self.log)]
        self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL)
        until = time.monotonic() + timeout_s
        while not self._rank():
            if self.proc.poll() is not None or time.monotonic() > until:
                raise RuntimeError(f"the stall witness did not start (exit {self.proc.poll()})")
            time.sleep(0.02)
        return self

    def _rank(self) -> str:
        """The log's first line after its '#': '<pid> fifo 60' ('' before it is written)."""
        try:
            with self.log.open() as f:
                first = f.readline()
        except FileNotFoundError:
            return ""
        return first[2:].strip() if first.startswith("# ") and first.endswith("\n") else ""

    @property
    def pid(self) -> int:
        """The witness process's id, as its log says (for a reader in another process)."""
        return int(self._rank().split()[0])

    @property
    def realtime(self) -> bool:
        """True when the witness runs under SCHED_FIFO (only then is a stall the host's)."""
        return self._rank().split()[1:2] == ["fifo"]

    def stalls(self, t0_ns: int, t1_ns: int) -> list[Stall]:
        """The stalls whose wake-up fell in [t0_ns, t1_ns] (CLOCK_MONOTONIC)."""
        found = []
        with self.log.open() as f:
            for line in f:
                if line.startswith("#") or not line.endswith("\n"):
                    continue
                t_ns, late_ns = (int(v) for v in line.split())
                if t0_ns <= t_ns <= t1_ns:
                    found.append(Stall(t_ns, late_ns))
        return found

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)


if __name__ == "__main__":
    raise SystemExit(main())
