"""`hammer`: the command line, one module per family of commands, each holding its parsers
next to its handlers (as python-can's `can/cli.py` plus one module per tool):

- `simulate`: sim, sweep (the plant offline) · `model`: model, estimate (closed forms)
- `tune`: tune-sim · `magnets`: coil, mri, buoyancy · `figures`: figures, demo
- `run`: run (the daemon, also `hammerd`), install-unit · `client`: status, cmd (a daemon
  over Zenoh) · `watch`: dash, record, replay, report, foxglove (watching and keeping a run)
- `experiment`: current-sweep, freq-sweep, ts-scan, fit-friction (plans a daemon runs)
- `cor`: cor (the coefficient of restitution from a drop recording) · `hall`: hall mc,
  hall objective (the Hall-probe array of §5.4)
- `common`: the shared number types, robot flags, JSON output and the one error path.

JSON on stdout with --json; logs, warnings and progress on stderr. Bad input: one line
`hammer <command>: error: …` and exit code 2.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from controller.cli import (
    client,
    cor,
    experiment,
    figures,
    hall,
    magnets,
    model,
    run,
    simulate,
    tune,
    watch,
)
from controller.cli.common import EXIT_OK, EXIT_USAGE, Parser, UsageError, VersionAction
from firmware_sim.numba_cache import ensure_writable_cache

FAMILIES = (simulate, model, tune, magnets, figures, run, client, watch, experiment, cor, hall)


def build_parser() -> Parser:
    parser = Parser(prog="hammer", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action=VersionAction)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for family in FAMILIES:
        family.add_parsers(sub)
    return parser


def run_daemon_parser() -> Parser:
    """`hammerd`: `hammer run` under its own name."""
    parser = Parser(prog="hammerd", description="The bench daemon (the same as `hammer run`).")
    parser.add_argument("--version", action=VersionAction)
    run.add_run_arguments(parser)
    return parser


def dispatch(argv: Sequence[str] | None = None, parser: Parser | None = None) -> int:
    """Parse, run the command, map its errors to one line and an exit code."""
    prog = "hammer"
    ensure_writable_cache()  # before any command loads numba
    try:
        args = (parser or build_parser()).parse_args(argv)
        prog = f"hammer {args.command}"
        code: int = args.func(args)
        return code
    except UsageError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_USAGE
    except ValueError as exc:  # ConfigError among them: the message names the field
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return EXIT_OK
