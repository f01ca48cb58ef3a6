"""Markers the test modules share."""

from __future__ import annotations

import os

import pytest

ROOT = os.geteuid() == 0

# locally a user without the privilege skips these; under CI=true (root) they must run
needs_root = pytest.mark.skipif(
    not ROOT and os.environ.get("CI") != "true",
    reason="SCHED_FIFO and memory locking need CAP_SYS_NICE and CAP_IPC_LOCK: run the suite "
    "as root to include these (CI does, and there they must run); the scheduler's refusal is "
    "reached only with memory locked",
)
