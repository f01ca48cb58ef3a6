"""`hammer` and `hammerd`, the console scripts. This module imports nothing but the
standard library, so that a Ctrl-C while the rest loads is an exit code, not a traceback;
the command line itself is `controller/cli/app.py`."""

from __future__ import annotations

import signal
import sys
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import argparse
    from collections.abc import Callable, Sequence

EXIT_INTERRUPTED = 130


class _Interrupts:
    """Ctrl-C while the program loads: a C extension's import can swallow the
    KeyboardInterrupt and fail with an ImportError of its own instead (numpy's datetime
    capsule); with the SIGINT written down, that failure is the interrupt it was."""

    def __init__(self) -> None:
        self.seen = False

    def __call__(self, signum: int, frame: Any) -> None:
        self.seen = True
        raise KeyboardInterrupt


def _guarded(name: str, run: Callable[[], int]) -> int:
    interrupts = _Interrupts()
    signal.signal(signal.SIGINT, interrupts)
    try:
        return run()
    except (KeyboardInterrupt, ImportError) as exc:
        if isinstance(exc, ImportError) and not interrupts.seen:
            raise
        print(f"{name}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def main(argv: Sequence[str] | None = None) -> int:
    def run() -> int:
        from controller.cli.app import dispatch

        return dispatch(argv)

    return _guarded("hammer", run)


def daemon_main() -> int:
    """`hammerd …` is `hammer run …`."""

    def run() -> int:
        from controller.cli.app import dispatch, run_daemon_parser

        return dispatch(sys.argv[1:], run_daemon_parser())

    return _guarded("hammerd", run)


def build_parser() -> argparse.ArgumentParser:
    """The `hammer` parser (for tools and tests that inspect it)."""
    from controller.cli.app import build_parser as build

    return build()


def daemon_parser() -> argparse.ArgumentParser:
    """The `hammerd` parser."""
    from controller.cli.app import run_daemon_parser

    return run_daemon_parser()
