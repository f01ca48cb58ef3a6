"""Markers the test modules share."""

from __future__ import annotations

import os

import pytest

from bench.wakeup import c_compiler

ROOT = os.geteuid() == 0

# locally a user without the privilege skips these; under CI=true (root) they must run
needs_root = pytest.mark.skipif(
    not ROOT and os.environ.get("CI") != "true",
    reason="SCHED_FIFO and memory locking need CAP_SYS_NICE and CAP_IPC_LOCK: run the suite "
    "as root to include these (CI does, and there they must run); the scheduler's refusal is "
    "reached only with memory locked",
)

# the benchmarks' C floor is built on the spot; CI installs a compiler (.ci/run) and runs these
needs_cc = pytest.mark.skipif(
    c_compiler() is None and os.environ.get("CI") != "true",
    reason="the benchmarks' C floor loop (bench/floor.c) is compiled by the test: install cc "
    "or gcc to include it (CI does, and there it must run)",
)
