"""What a long-running service (the daemon, the router) shares: its log lines (structlog JSON
on stderr, readable console lines on a terminal), the live status line they share a stream
with, and the signals that stop it cleanly. Kept apart from the daemon so that the router
starts without the physics."""

from __future__ import annotations

import signal
from typing import Any, TextIO

import structlog

# a clean stop (coils off, summary) on each: SIGHUP too, since the terminal or the ssh session
# that started a daemon going away must not kill it without a word (the default action)
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


class StatusLine:
    """The live status line (`--status`) and the log lines on one stream: a log line first
    wipes the status line, then the status line is drawn again under it, so neither
    overwrites the other on a terminal."""

    WIPE = "\r\x1b[K"  # to the start of the line, and clear it

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.text = ""

    def show(self, text: str) -> None:
        self.text = text
        self.stream.write(self.WIPE + text)
        self.stream.flush()

    def log(self, line: str) -> None:
        self.stream.write((self.WIPE if self.text else "") + line + "\n" + self.text)
        self.stream.flush()

    def end(self) -> None:
        """The status line stays as it was last drawn; what follows goes below it."""
        if self.text:
            self.stream.write("\n")
            self.stream.flush()
        self.text = ""


class _LineLogger:
    """structlog's logger for one rendered line per event, written through the status line."""

    def __init__(self, status: StatusLine) -> None:
        self._status = status

    def msg(self, message: str) -> None:
        self._status.log(message)

    debug = info = warning = warn = error = critical = exception = fatal = failure = msg


def configure_logging(status: StatusLine) -> structlog.stdlib.BoundLogger:
    renderer: Any = (
        structlog.dev.ConsoleRenderer(colors=False)
        if status.stream.isatty()
        else structlog.processors.JSONRenderer()
    )
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso"),
            renderer,
        ],
        logger_factory=lambda *_args: _LineLogger(status),
        cache_logger_on_first_use=False,
    )
    log: structlog.stdlib.BoundLogger = structlog.get_logger("hammerd")
    return log
