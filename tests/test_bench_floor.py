"""The benchmarks' C floor (bench/floor.c, run through bench.wakeup.Floor): a loop given no CPU
for 30 ms, as a machine that stalls it, counts the stall once as an overrun the way the daemon's
loop does, skips the ticks it missed instead of bunching them, and reports how late it was."""

from __future__ import annotations

import os
import signal
import time

from marks import needs_cc

from bench.wakeup import Floor


@needs_cc
def test_a_stalled_floor_counts_one_overrun_and_skips_the_missed_ticks() -> None:
    with Floor() as floor:
        pid = floor.start(1.0).pid  # 1,000 ticks at 1 kHz
        assert pid is not None
        time.sleep(0.4)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(0.03)
        os.kill(pid, signal.SIGCONT)
        row = floor.result()
    assert row["max"] >= 29_000  # µs: the whole stop, at least
    assert row["late_by_a_period"] >= 1
    assert 1 <= row["overruns"] <= row["late_by_a_period"]
    # about 29 ticks fell in the stop: skipped, so not 1,000 samples of lateness
    assert row["ticks"] <= 1000 - 25
    assert row["p50"] < 1000  # the ticks after the stop were not run late to catch up
