"""`hammer` and `hammerd`, the console scripts. This module imports nothing but the
standard library, so that a Ctrl-C while the rest loads is an exit code, not a traceback;
the command line itself is `controller/cli/app.py`."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import argparse
    from collections.abc import Callable, Sequence

EXIT_INTERRUPTED = 130
NORMAL_PRIORITY_FLAG = "--normal-priority"
ASKING = (["status"], ["config"])  # the `cmd` names that only ask


def asks_only(argv: Sequence[str]) -> bool:
    """`hammer status` or `hammer cmd status|config` (the name right after `cmd`: where it
    stands elsewhere, the command may act, and is taken to)."""
    words = list(argv)
    if NORMAL_PRIORITY_FLAG in words:
        return False
    return words[:1] == ["status"] or (words[:1] == ["cmd"] and words[1:2] in ASKING)


def yield_to_the_bench(argv: Sequence[str]) -> None:
    """A command that only asks runs under SCHED_IDLE, from before the rest loads, so that a
    shell loop of them never takes a core from a normal-mode daemon's loop (docs/loop.md: a
    daemon's overruns with 60 calls in 12 s); a command that acts (a stop above all) keeps
    normal priority, never behind anything."""
    if asks_only(argv) and hasattr(os, "sched_setscheduler"):
        with contextlib.suppress(OSError):  # (a kernel without it: the call runs as it is)
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


class _Interrupts:
    """Ctrl-C while the program loads: a C extension's import can swallow the
    KeyboardInterrupt and fail with an ImportError of its own instead (numpy's datetime
    capsule); with the SIGINT written down, that failure is the interrupt it was. And one
    raised inside a callback no caller has (an import lock's weakref callback, a __del__) is
    lost to the interpreter's "Exception ignored" print: `unraisable` delivers it again."""

    def __init__(self) -> None:
        self.seen = False

    def __call__(self, signum: int, frame: Any) -> None:
        self.seen = True
        raise KeyboardInterrupt

    def unraisable(self, unraisable: Any) -> None:
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            import _thread

            # from a new thread, which waits for the GIL this one holds until it is out of here
            # (raised from this hook, the interrupt would be lost in it as in the callback)
            _thread.start_new_thread(_thread.interrupt_main, ())
            return
        sys.__unraisablehook__(unraisable)


def _guarded(name: str, run: Callable[[], int]) -> int:
    interrupts = _Interrupts()
    signal.signal(signal.SIGINT, interrupts)
    hook, sys.unraisablehook = sys.unraisablehook, interrupts.unraisable
    try:
        return run()
    except (KeyboardInterrupt, ImportError) as exc:
        if isinstance(exc, ImportError) and not interrupts.seen:
            raise
        print(f"{name}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        sys.unraisablehook = hook


def main(argv: Sequence[str] | None = None) -> int:
    """The `hammer` command line; argv None: this process's own, which may then yield to the
    bench (a caller passing its argv, a test, keeps its scheduling: threads and processes it
    starts later would inherit SCHED_IDLE)."""
    if argv is None:
        yield_to_the_bench(sys.argv[1:])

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
