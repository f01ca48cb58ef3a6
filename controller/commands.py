"""The commands a daemon takes over Zenoh, checked before they reach its loop: a payload of
at most 4 KiB (a larger one is refused unread), JSON of the form `{"value": …}` or empty,
and a value of the command's kind. Nothing here costs more than the 4 KiB it reads, every
failure is a `CommandError` whose message never repeats the value it refused (a reply or a
log line must not echo what a sender chose to put there), and the loop then judges what
remains (ranges, strategy names, the supervisor).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

MAX_PAYLOAD_BYTES = 4096
MAX_NAME_CHARS = 32  # a strategy name; a command name
# each command's value: none, a number (in its unit), or a short name
VALUE_KINDS: dict[str, str | None] = {
    "start": None,
    "stop": None,
    "estop": None,
    "rearm": None,
    "status": None,
    "config": None,
    "mode": "name",
    "t_s": "number",
    "current": "number",
    "freq": "number",
}
UNITS = {"t_s": "s", "current": "A", "freq": "Hz"}  # of the numbers
COMMANDS = tuple(VALUE_KINDS)


class CommandError(ValueError):
    """A command refused before the loop saw it; the message is safe to reply and log."""


@dataclass(frozen=True)
class Command:
    name: str
    value: float | str | None


def preview(value: Any, limit: int = 40) -> str:
    """What a log line may show of a value: its repr, cut to `limit` characters."""
    try:
        text = repr(value)
    except Exception:  # a repr can fail (an int too long to print)
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _kind(value: Any) -> str:
    if isinstance(value, list | dict):
        return f"a {type(value).__name__} of {len(value)}"
    if isinstance(value, str):
        return f"a string of {len(value)} characters"
    return f"a {type(value).__name__}"


def _known(name: str) -> None:
    if name not in VALUE_KINDS:
        shown = name if len(name) <= MAX_NAME_CHARS else name[:MAX_NAME_CHARS] + "..."
        raise CommandError(f"unknown command {shown!r}: choose one of {', '.join(COMMANDS)}")


def oversize(name: str, size: int) -> CommandError:
    """The error for a payload of `size` bytes over the limit (which is not read)."""
    try:
        _known(name)
    except CommandError as err:
        return err
    return CommandError(
        f"{name}: payload of {size:,} bytes refused unread "
        f"(a command carries at most {MAX_PAYLOAD_BYTES:,} bytes)"
    )


def parse(name: str, raw: bytes) -> Command:
    """The command `name` with payload `raw`, or a CommandError saying what is wrong."""
    _known(name)
    if len(raw) > MAX_PAYLOAD_BYTES:
        raise oversize(name, len(raw))
    value: Any = None
    if raw.strip():
        try:
            doc = json.loads(raw)
        except RecursionError:
            raise CommandError(f"{name}: payload nested too deep to be a command") from None
        except ValueError as exc:  # not UTF-8, not JSON, an integer too long to read
            reason = exc.msg if isinstance(exc, json.JSONDecodeError) else type(exc).__name__
            raise CommandError(f"{name}: payload is not JSON ({reason})") from None
        if not isinstance(doc, dict) or set(doc) - {"value"}:
            raise CommandError(f'{name}: payload must be {{"value": …}} or empty')
        value = doc.get("value")
    kind = VALUE_KINDS[name]
    if kind is None:
        if value is not None:
            raise CommandError(f"{name}: takes no value (got {_kind(value)})")
        return Command(name, None)
    if value is None:
        raise CommandError(f"{name}: needs a value ({kind})")
    if kind == "number":
        unit = UNITS[name]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise CommandError(f"{name}: value must be a number of {unit}, not {_kind(value)}")
        try:
            number = float(value)
        except OverflowError:  # a JSON integer of some hundreds of digits
            raise CommandError(f"{name}: value must be a finite number of {unit}") from None
        if not math.isfinite(number):
            raise CommandError(f"{name}: value must be a finite number of {unit}")
        return Command(name, number)
    if not isinstance(value, str) or not 0 < len(value) <= MAX_NAME_CHARS:
        raise CommandError(f"{name}: value must be a name of 1 to {MAX_NAME_CHARS} characters")
    return Command(name, value)
