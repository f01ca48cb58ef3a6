"""The house rules: ruff (lint and format) and mypy --strict clean (CI runs only `make test`)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
PYTHON_ROOMS = ("estimator", "firmware_sim", "hal", "controller", "bench", "tests")


def _run(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600, check=False)


def test_ruff_clean() -> None:
    proc = _run(str(BIN / "ruff"), "check", *PYTHON_ROOMS)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_ruff_formatted_without_exceptions() -> None:
    """One convention: `ruff format`, and no skip or off markers to step around it."""
    proc = _run(str(BIN / "ruff"), "format", "--check", *PYTHON_ROOMS)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    marker = "fmt: " + "skip"  # (split so that this file does not match itself)
    off = "fmt: " + "off"
    hits = [
        f"{path.relative_to(ROOT)}:{n}"
        for room in PYTHON_ROOMS
        for path in sorted((ROOT / room).rglob("*.py"))
        for n, line in enumerate(path.read_text().splitlines(), start=1)
        if marker in line or off in line
    ]
    assert not hits, hits


def test_mypy_strict_clean() -> None:
    proc = _run(str(BIN / "mypy"), "estimator", "firmware_sim", "hal", "controller")
    assert proc.returncode == 0, proc.stdout + proc.stderr
