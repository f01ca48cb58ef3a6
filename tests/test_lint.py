"""The house rules: ruff and mypy --strict clean (CI runs only `make test`)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent


def _run(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600, check=False)


def test_ruff_clean() -> None:
    proc = _run(
        str(BIN / "ruff"),
        "check",
        "estimator",
        "firmware_sim",
        "hal",
        "controller",
        "bench",
        "tests",
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_mypy_strict_clean() -> None:
    proc = _run(str(BIN / "mypy"), "estimator", "firmware_sim", "hal", "controller")
    assert proc.returncode == 0, proc.stdout + proc.stderr
