"""What every `hammer` command shares: the one error path (`UsageError`, exit 2), the parser
and its help format (every option says its default), number types that refuse NaN and inf,
the robot flags, JSON on stdout, warnings and progress on stderr."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn, TypeVar

from controller import package_version
from firmware_sim.numba_cache import check_writable_dir

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
T = TypeVar("T")


class UsageError(Exception):
    """Bad flags or values: one line on stderr, exit code 2. The message is what follows the
    command's prefix (`hammer sim: error: …`)."""


class VersionAction(argparse.Action):
    """`--version`: "<prog> <the installed package's version>" on stdout, exit 0. The version
    is looked up only when asked: importlib.metadata costs every command 20-40 ms to import."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: Any) -> None:
        kwargs.setdefault("help", "show the version and exit")
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: object,
        option_string: str | None = None,
    ) -> None:
        sys.stdout.write(f"{parser.prog} {package_version()}\n")
        parser.exit()


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every option's help ends with its default, unless the help already says where the
    default comes from (a config key, or "default")."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        shown = default not in (None, False, argparse.SUPPRESS) and default != []
        if shown and "default" not in text and "%(default)" not in text:
            text += " (default: %(default)s)"
        return text


class Parser(argparse.ArgumentParser):
    """An argparse parser whose errors are UsageErrors (one line, the command named)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: error: {message}")


def fail(args: argparse.Namespace, message: str) -> NoReturn:
    """Stop the command with `hammer <command>: error: message` and exit code 2."""
    raise UsageError(f"{prog(args)}: error: {message}")


def prog(args: argparse.Namespace) -> str:
    return f"hammer {args.command}" if getattr(args, "command", None) else "hammer"


def number(
    kind: Callable[[str], Any], check: Callable[[Any], bool], what: str
) -> Callable[[str], Any]:
    """An argparse type: `kind(text)` that passes `check`, else a message saying `what`."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except (ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"{text!r} is not a valid {kind.__name__}") from None
        if not check(value):
            raise argparse.ArgumentTypeError(f"{text!r}: must be {what}")
        return value

    parse.__name__ = kind.__name__
    return parse


def output_file(args: argparse.Namespace, flag: str, path: Path) -> Path:
    """A file the command will write at the end, checked before the work: its directory
    exists and takes a new file, and it is not a directory itself."""
    if path.is_dir():
        fail(args, f"{flag} {path}: a directory, not a file")
    if not path.parent.is_dir():
        fail(args, f"{flag} {path}: no such directory {path.parent}")
    existed = path.exists()
    try:
        with path.open("a"):
            pass
    except OSError as err:
        fail(args, f"{flag} {path}: cannot write there ({err.strerror})")
    if not existed:
        path.unlink(missing_ok=True)
    return path


def new_file(args: argparse.Namespace, flag: str, path: Path, force: bool) -> Path:
    """A file the command creates (a recording): as output_file, and not there already
    unless `force`."""
    if path.exists() and not path.is_dir() and not force:
        fail(args, f"{flag} {path}: exists (--force to overwrite it)")
    return output_file(args, flag, path)


def output_dir(args: argparse.Namespace, flag: str, path: Path) -> Path:
    """A directory the command will fill, made now if missing, and checked to take files."""
    if path.exists() and not path.is_dir():
        fail(args, f"{flag} {path}: exists and is not a directory")
    try:
        check_writable_dir(path)
    except OSError as err:
        fail(args, f"{flag} {path}: cannot write there ({err.strerror})")
    return path


def finite(x: float) -> bool:
    return math.isfinite(x)


POSITIVE = number(float, lambda x: finite(x) and x > 0, "> 0")
NONNEG = number(float, lambda x: finite(x) and x >= 0, ">= 0")
FINITE = number(float, finite, "a finite number")
COUNT = number(int, lambda n: n >= 1, ">= 1")
SEED = number(int, lambda n: n >= 0, ">= 0")
RATE = number(float, lambda x: finite(x) and 0 <= x < 1, "in [0, 1)")
OPEN_LOOP_HZ = number(float, lambda x: finite(x) and 0 < x <= 100, "in (0, 100] Hz")


def add_robot_flags(p: argparse.ArgumentParser) -> None:
    """The `[robot]` flags (defaults: the thesis values, or the --params file's)."""
    g = p.add_argument_group("physical parameters (defaults: thesis §4.1, or the --params file)")
    g.add_argument(
        "--params",
        type=Path,
        metavar="FILE",
        help="TOML file with a [robot] section (checked like hammer run --config)",
    )
    g.add_argument("--k", type=FINITE, metavar="N_PER_M", help="spring constant; default 50")
    g.add_argument("--e", type=FINITE, metavar="E", help="coefficient of restitution; default 0.9")
    g.add_argument("--force", type=FINITE, metavar="N", help="magnetic force F_mag; default 1.5e-3")
    g.add_argument("--length", type=FINITE, metavar="M", help="free length L; default 0.03")
    g.add_argument("--mass", type=FINITE, metavar="KG", help="sphere mass; default 5.58e-4")
    g.add_argument(
        "--sphere-radius", type=FINITE, metavar="M", help="sphere radius r_s; default 0.0025"
    )
    g.add_argument("--friction", type=FINITE, metavar="N", help="Coulomb friction; default 0")
    g.add_argument("--mu-k", type=FINITE, metavar="MU", help="rolling-model μ_k; default 0.2")
    g.add_argument(
        "--friction-model",
        choices=("coulomb", "rolling"),
        help="Coulomb friction of --friction, or thesis §5.5.1 rolling/sliding; default coulomb",
    )


def robot(args: argparse.Namespace) -> Any:
    """The validated HammerParams of --params and the robot flags."""
    from controller.config import ROBOT_FLAGS, robot_config

    return robot_config(args.params, {key: getattr(args, key) for key in ROBOT_FLAGS})


def add_json_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="JSON on stdout instead of a table")


def emit_json(obj: Any) -> None:
    """One JSON document on stdout, written whole or not at all (NaN and inf are errors)."""
    text = json.dumps(obj, allow_nan=False)
    sys.stdout.write(text + "\n")


def print_rows(rows: list[tuple[str, str]]) -> None:
    width = max(len(key) for key, _ in rows)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")


def warn(args: argparse.Namespace, msg: str) -> None:
    print(f"{prog(args)}: warning: {msg}", file=sys.stderr)


def interruptible(args: argparse.Namespace, work: Callable[[], T]) -> T:
    """work() in a daemon thread while this one waits: the compiled kernels release the GIL
    but return to Python only when done, so a Ctrl-C would wait for a whole run (minutes).
    Interrupted: one line, exit 130 at once (the work, and any pool it started, goes with the
    process)."""
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["result"] = work()
        except BaseException as exc:  # re-raised in the waiting thread
            box["error"] = exc

    thread = threading.Thread(target=run, name="work", daemon=True)
    thread.start()
    try:
        while thread.is_alive():
            thread.join(0.1)
    except KeyboardInterrupt:
        print(f"{prog(args)}: interrupted", file=sys.stderr)
        sys.stderr.flush()
        sys.stdout.flush()
        os._exit(EXIT_INTERRUPTED)
    if "error" in box:
        raise box["error"]
    result: T = box["result"]
    return result


def progress_bar(label: str) -> Callable[[int, int], None] | None:
    """A bar on stderr when it is a terminal (None otherwise)."""
    if not sys.stderr.isatty():
        return None

    def show(done: int, total: int) -> None:
        filled = round(30 * done / total)
        end = "\n" if done == total else ""
        sys.stderr.write(f"\r{label} [{'#' * filled}{'.' * (30 - filled)}] {done}/{total}{end}")
        sys.stderr.flush()

    return show


def add_credential_flags(p: argparse.ArgumentParser) -> None:
    """Who this client is to a daemon with auth and TLS (README, "Who may command")."""
    g = p.add_argument_group("credentials (a daemon with [telemetry.auth] / [telemetry.tls])")
    g.add_argument("--user", metavar="NAME", help="the user name ($HAMMER_ZENOH_USER)")
    g.add_argument(
        "--password-file",
        type=Path,
        metavar="FILE",
        help="its password, the first line of a file only you can read ($HAMMER_ZENOH_PASSWORD)",
    )
    g.add_argument("--ca", type=Path, metavar="CA.pem", help="the CA of the daemon's certificate")
    g.add_argument("--cert", type=Path, metavar="CERT.pem", help="mutual TLS: this client's")
    g.add_argument("--key", type=Path, metavar="KEY.pem", help="mutual TLS: its private key")


def session_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The Zenoh settings of the credential flags (an error naming the flag: exit 2)."""
    from controller.network import NetworkConfigError, client_credentials

    try:
        creds = client_credentials(args.user, args.password_file, args.ca, args.cert, args.key)
    except NetworkConfigError as err:
        fail(args, str(err))
    return creds.settings()
