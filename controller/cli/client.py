"""`hammer status` and `hammer cmd`: a running daemon asked over Zenoh."""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from typing import Any

from controller.cli import NORMAL_PRIORITY_FLAG
from controller.cli.common import (
    EXIT_OK,
    POSITIVE,
    add_credential_flags,
    fail,
    session_settings,
)
from controller.commands import COMMANDS
from controller.network import USER_ENV

EXIT_REFUSED, EXIT_NO_DAEMON = 1, 3


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("status", help="a running daemon's status, over Zenoh")
    _add_client_flags(p)
    p.add_argument("--json", action="store_true", help="the JSON reply on stdout")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("cmd", help="send one command to a running daemon, over Zenoh")
    p.add_argument("name", choices=COMMANDS, help="the command")
    p.add_argument("value", nargs="?", help="its value (JSON: a number, a string, …)")
    _add_client_flags(p)
    p.set_defaults(func=cmd_cmd)


def _add_client_flags(p: argparse.ArgumentParser) -> None:
    from controller.network import DEFAULT_LISTEN

    p.add_argument(
        "--connect",
        metavar="EP",
        default=DEFAULT_LISTEN,
        help="the daemon's (or a router's) endpoint",
    )
    p.add_argument("--bench-id", default="bench0", metavar="ID", help="the daemon's bench id")
    p.add_argument(
        "--timeout", type=POSITIVE, default=3.0, metavar="S", help="how long to wait for a reply"
    )
    p.add_argument(
        NORMAL_PRIORITY_FLAG,
        action="store_true",
        help="run at normal CPU priority (status and cmd status|config otherwise run "
        "SCHED_IDLE, so that polling never takes a core from a daemon's loop)",
    )
    add_credential_flags(p)


def _ask(
    args: argparse.Namespace, name: str, value: object, last_impact: bool = False
) -> dict[str, Any] | None:
    """The daemon's reply (None: none came); with last_impact, its newest impact record from
    the daemon's history as reply["last_impact"]."""
    from controller.network import BENCH_ID_PATTERN, ENDPOINT_PATTERN

    if not re.match(ENDPOINT_PATTERN, args.connect):
        fail(args, f"--connect {args.connect!r}: not an endpoint (e.g. tcp/127.0.0.1:7448)")
    if not re.match(BENCH_ID_PATTERN, args.bench_id):
        fail(args, f"--bench-id {args.bench_id!r}: 1 to 64 of A-Z, a-z, 0-9, _ and -")
    from controller import telemetry

    session = telemetry.open_client(args.connect, session_settings(args))
    try:
        reply = telemetry.query(session, args.bench_id, name, value, timeout_s=args.timeout)
        if reply is not None and last_impact:
            recent = telemetry.recent_records(session, args.bench_id, "impact", 1)
            reply["last_impact"] = recent[-1] if recent else None
        return reply
    finally:
        session.close()  # type: ignore[no-untyped-call]


def _no_reply(args: argparse.Namespace) -> str:
    """Why a query may go unanswered: no daemon, or (auth on) one that let this one not in."""
    text = f"no daemon answered on {args.connect} (bench {args.bench_id})"
    if args.user or args.ca or os.environ.get(USER_ENV):
        text += (
            ": or its access control dropped the query (a wrong user or password, a "
            "certificate of another CA; a viewer may only ask status and config)"
        )
    return text


def _fixed(value: Any, scale: float, digits: int) -> str:
    """A number scaled and shown with a fixed number of decimals; '-' for none."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return "-"
    return f"{value * scale:.{digits}f}"


def _sig(value: Any, digits: int) -> str:
    """A number to `digits` significant digits; '-' for none."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return "-"
    return f"{value:#.{digits}g}".rstrip(".")


def _table(doc: dict[str, Any], key: str) -> dict[str, Any]:
    value = doc.get(key)
    return value if isinstance(value, dict) else {}


def status_rows(reply: dict[str, Any], bench_id: str) -> list[tuple[str, str]]:
    """The status reply as a table: t_s in ms with 3 decimals, speeds to 4 digits."""
    loop = _table(reply, "loop")
    lat = _table(loop, "lateness_us")
    device = _table(reply, "device")
    protocol = device.get("protocol_version")
    p50, p99 = _fixed(lat.get("p50"), 1.0, 0), _fixed(lat.get("p99"), 1.0, 0)
    last = _table(reply, "last_impact")
    last_text = "-" if not last else f"#{last.get('seq')}, {_sig(last.get('v_pre'), 4)} m/s"
    return [
        ("bench", bench_id),
        ("mode", f"{reply.get('mode')}"),
        ("driving", f"{reply.get('driving')}"),
        ("stopped", f"{reply.get('stopped_reason') or '-'}"),
        ("impacts", f"{reply.get('impacts')}"),
        ("t_s [ms]", _fixed(reply.get("t_s"), 1e3, 3)),
        ("v_last [m/s]", _sig(reply.get("v_last"), 4)),
        ("last impact record", last_text),
        ("coils off", f"{reply.get('coils_off')}"),
        ("uptime [s]", _fixed(reply.get("uptime_s"), 1.0, 1)),
        ("lateness p50/p99 [us]", f"{p50} / {p99}"),
        ("overruns", f"{loop.get('overruns', '-')}"),
        ("device", f"{device.get('name', '-')}"),
        ("protocol version", "-" if protocol is None else f"{protocol}"),
        ("power stage", f"{reply.get('power_stage', '-')} (confirmed: {reply.get('confirmed')})"),
    ]


def cmd_status(args: argparse.Namespace) -> int:
    from controller.cli.common import print_rows

    reply = _ask(args, "status", None, last_impact=True)
    if reply is None:
        print(f"hammer status: {_no_reply(args)}", file=sys.stderr)
        return EXIT_NO_DAEMON
    if args.json:
        print(json.dumps(reply))
        return EXIT_OK if reply.get("ok") else EXIT_REFUSED
    if not reply.get("ok"):
        print(f"hammer status: error: {reply.get('error')}", file=sys.stderr)
        return EXIT_REFUSED
    print_rows(status_rows(reply, args.bench_id))
    return EXIT_OK


def cmd_cmd(args: argparse.Namespace) -> int:
    value: object = None
    if args.value is not None:
        try:
            value = json.loads(args.value)
        except json.JSONDecodeError:
            value = args.value  # a bare word: a mode name
    reply = _ask(args, args.name, value)
    if reply is None:
        print(f"hammer cmd: {_no_reply(args)}", file=sys.stderr)
        return EXIT_NO_DAEMON
    print(json.dumps(reply))
    return EXIT_OK if reply.get("ok") else EXIT_REFUSED
