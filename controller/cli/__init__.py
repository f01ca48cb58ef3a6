"""`hammer` and `hammerd`, the console scripts. This module imports nothing but the
standard library, so that a Ctrl-C while the rest loads is an exit code, not a traceback;
the command line itself is `controller/cli/app.py`."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import argparse
    from collections.abc import Sequence

EXIT_INTERRUPTED = 130


def main(argv: Sequence[str] | None = None) -> int:
    try:
        from controller.cli.app import dispatch

        return dispatch(argv)
    except KeyboardInterrupt:
        print("hammer: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def daemon_main() -> int:
    """`hammerd …` is `hammer run …`."""
    try:
        from controller.cli.app import dispatch, run_daemon_parser

        return dispatch(sys.argv[1:], run_daemon_parser())
    except KeyboardInterrupt:
        print("hammerd: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def build_parser() -> argparse.ArgumentParser:
    """The `hammer` parser (for tools and tests that inspect it)."""
    from controller.cli.app import build_parser as build

    return build()


def daemon_parser() -> argparse.ArgumentParser:
    """The `hammerd` parser."""
    from controller.cli.app import run_daemon_parser

    return run_daemon_parser()
