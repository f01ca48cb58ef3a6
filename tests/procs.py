"""Subprocesses the tests start (daemons, boards): their JSON lines collected as they come."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


class Process:
    """A subprocess whose JSON lines (stdout or stderr) are collected as they come."""

    def __init__(
        self,
        argv: list[str],
        lines_from: str,
        stdin: bool = False,
        env: dict[str, str] | None = None,
    ) -> None:
        self.proc = subprocess.Popen(
            argv,
            cwd=REPO,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            env={**os.environ, **(env or {})},
        )
        self.lines: list[dict[str, Any]] = []
        self.raw: list[str] = []
        stream = self.proc.stdout if lines_from == "stdout" else self.proc.stderr
        self._reader = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._reader.start()

    def _read(self, stream: Any) -> None:
        for line in stream:
            self.raw.append(line)
            try:
                doc = json.loads(line)
            except ValueError:
                continue
            if isinstance(doc, dict):
                doc["_host_ns"] = time.monotonic_ns()
                self.lines.append(doc)

    def wait_for(
        self, pred: Callable[[dict[str, Any]], bool], timeout: float, after: int = 0
    ) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for doc in self.lines[after:]:
                if pred(doc):
                    return doc
            if self.proc.poll() is not None and self._reader.is_alive() is False:
                break
            time.sleep(0.01)
        raise AssertionError(f"not seen in {timeout} s; last lines: {''.join(self.raw[-15:])}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


class DaemonProcess(Process):
    """`hammer run … --summary-json -`: logs on stderr (the reader thread's), the summary on
    stdout."""

    def __init__(self, args: list[str], env: dict[str, str] | None = None) -> None:
        argv = [sys.executable, "-m", "controller.cli", "run", "--summary-json", "-", *args]
        super().__init__(argv, "stderr", env=env)

    def finish(self, timeout: float = 60.0) -> tuple[int, dict[str, Any]]:
        """Wait for the exit; (exit code, summary). Not communicate(): it would read stderr
        too, racing the reader thread and closing the pipe under it (the summary is far
        below a pipe's buffer)."""
        self.proc.wait(timeout=timeout)
        self._reader.join(5)
        assert self.proc.stdout is not None
        return self.proc.returncode, json.loads(self.proc.stdout.read())
