"""`hammer dash`, `hammer record`, `hammer replay`, `hammer report`, `hammer foxglove`:
watching and keeping a run (controller/watch/)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from typing import Any

from controller.cli.common import (
    EXIT_OK,
    NONNEG,
    POSITIVE,
    add_credential_flags,
    add_json_flag,
    emit_json,
    fail,
    new_file,
    output_dir,
    output_file,
    session_settings,
)

BENCH_DEFAULT = "bench0"


def _add_network_flags(p: argparse.ArgumentParser) -> None:
    from controller.network import DEFAULT_LISTEN

    p.add_argument(
        "--connect",
        action="append",
        metavar="EP",
        help=f"a daemon's (or a router's) endpoint, repeatable; default {DEFAULT_LISTEN}",
    )
    add_credential_flags(p)


def _endpoints(args: argparse.Namespace, flag: str = "connect") -> list[str]:
    import re

    from controller.network import DEFAULT_LISTEN, ENDPOINT_PATTERN

    given = getattr(args, flag) or ([DEFAULT_LISTEN] if flag == "connect" else [])
    for ep in given:
        if not re.match(ENDPOINT_PATTERN, ep):
            fail(args, f"--{flag} {ep!r}: not an endpoint (e.g. tcp/127.0.0.1:7448)")
    return list(given)


def _loopback_host(args: argparse.Namespace, what: str) -> None:
    """The Foxglove bridge serves this machine only: foxglove-sdk's server has no hook to
    check a token (its commands go out with this client's credentials)."""
    from controller.network import is_loopback_host

    if not is_loopback_host(args.host):
        fail(
            args,
            f"--host {args.host}: {what} serves this machine only (it cannot check a token): "
            f"reach it from elsewhere through ssh -L {args.port}:127.0.0.1:{args.port} <bench PC>",
        )


def _dash_access(args: argparse.Namespace) -> tuple[Any, str | None]:
    """The dashboard's TLS context and token from its flags: both needed off this machine
    (a page that sends commands with this client's credentials); errors name the flag."""
    import ssl

    from controller.network import (
        NetworkConfigError,
        is_loopback_host,
        private_file,
        read_password,
    )

    if (args.tls_cert is None) != (args.tls_key is None):
        fail(args, "--tls-cert and --tls-key: both or neither")
    if not is_loopback_host(args.host):
        lacks = [] if args.tls_cert is not None else ["TLS (--tls-cert FILE --tls-key FILE)"]
        if args.token_file is None:
            lacks.append("a token (--token-file FILE)")
        if lacks:
            fail(
                args,
                f"--host {args.host}: the dashboard off this machine needs {' and '.join(lacks)}"
                f"; or reach it through ssh -L {args.port}:127.0.0.1:{args.port} <bench PC>",
            )
    token = None
    try:
        if args.token_file is not None:
            token = read_password("--token-file", args.token_file)
            if len(token) < 16:
                fail(args, f"--token-file {args.token_file}: a token of 16 characters or more")
        context = None
        if args.tls_cert is not None:
            private_file("--tls-key", args.tls_key)
            context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
            context.load_cert_chain(args.tls_cert, args.tls_key)
    except NetworkConfigError as exc:
        fail(args, str(exc))
    except (OSError, ssl.SSLError) as exc:
        fail(args, f"--tls-cert {args.tls_cert}, --tls-key {args.tls_key}: {exc}")
    return context, token


def _bench_id(args: argparse.Namespace, value: str) -> str:
    import re

    from controller.network import BENCH_ID_PATTERN

    if not re.match(BENCH_ID_PATTERN, value):
        fail(args, f"--bench-id {value!r}: 1 to 64 of A-Z, a-z, 0-9, _ and -")
    return value


def _stop_flag() -> list[str]:
    """Set by SIGINT or SIGTERM: the caller ends its work cleanly (files closed)."""
    stopped: list[str] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda s, _f: stopped.append(signal.Signals(s).name))
    return stopped


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("dash", help="the live dashboard in a browser")
    _add_network_flags(p)
    p.add_argument(
        "--bench-id", metavar="ID", help="the bench shown first (default: the first seen)"
    )
    p.add_argument("--host", default="127.0.0.1", metavar="HOST", help="where the page is served")
    p.add_argument(
        "--port", type=_port, default=8050, metavar="PORT", help="its port (0: a free one)"
    )
    p.add_argument(
        "--allow-commands",
        action="store_true",
        help="show start, stop, rearm, mode and t_s (the E-STOP is always there)",
    )
    p.add_argument(
        "--tls-cert", type=Path, metavar="FILE", help="serve HTTPS with this certificate (PEM)"
    )
    p.add_argument("--tls-key", type=Path, metavar="FILE", help="… and its key (mode 600)")
    p.add_argument(
        "--token-file",
        type=Path,
        metavar="FILE",
        help="every request shows this token (its first line; mode 600): ?token= once, a cookie",
    )
    p.add_argument("--open", action="store_true", help="open the page in the default browser")
    p.add_argument(
        "--screenshot",
        type=Path,
        metavar="FILE.png",
        help="take a picture of the page after --duration (default 5 s) and exit (Chromium)",
    )
    p.add_argument(
        "--duration", type=POSITIVE, metavar="S", help="serve this long, then exit (default: on)"
    )
    p.set_defaults(func=cmd_dash)

    p = sub.add_parser("foxglove", help="bridge a bench's telemetry to Foxglove (WebSocket)")
    _add_network_flags(p)
    p.add_argument("--bench-id", default=BENCH_DEFAULT, metavar="ID", help="the daemon's bench id")
    p.add_argument("--host", default="127.0.0.1", metavar="HOST", help="where Foxglove connects")
    p.add_argument("--port", type=_port, default=8765, metavar="PORT", help="its port (0: free)")
    p.add_argument(
        "--allow-commands", action="store_true", help="offer the commands as Foxglove services"
    )
    p.add_argument(
        "--duration", type=POSITIVE, metavar="S", help="bridge this long, then exit (default: on)"
    )
    p.set_defaults(func=cmd_foxglove)

    p = sub.add_parser("record", help="record a running daemon's telemetry as MCAP")
    p.add_argument("--out", type=Path, required=True, metavar="FILE.mcap", help="the recording")
    _add_network_flags(p)
    p.add_argument("--bench-id", default=BENCH_DEFAULT, metavar="ID", help="the daemon's bench id")
    p.add_argument(
        "--duration", type=POSITIVE, metavar="S", help="stop after S s (default: the run's end)"
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing file")
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("replay", help="publish a recording on Zenoh with its timing")
    p.add_argument("recording", type=Path, metavar="FILE.mcap", help="the recording")
    p.add_argument(
        "--speed", type=NONNEG, default=1.0, metavar="X", help="× real time (0: as fast as it goes)"
    )
    p.add_argument(
        "--bench-id", metavar="ID", help="publish as this bench (default: the recording's)"
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="EP",
        help="where subscribers connect, repeatable; default tcp/127.0.0.1:7448",
    )
    p.add_argument(
        "--connect", action="append", metavar="EP", help="join a router or a peer, repeatable"
    )
    p.add_argument(
        "--insecure-network",
        action="store_true",
        help="let --listen/--connect be off this machine (a replay has no auth: anyone there "
        "sees the recording)",
    )
    p.add_argument(
        "--linger",
        type=NONNEG,
        default=2.0,
        metavar="S",
        help="keep the history this long after the last message, for late joiners",
    )
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("report", help="PNGs and the run's summary from a recording")
    p.add_argument("recording", type=Path, metavar="FILE.mcap", help="the recording")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="where the PNGs go")
    p.add_argument(
        "--window",
        metavar="T0:T1",
        help="coil currents between device times T0 and T1 s (default: the last 2 s)",
    )
    add_json_flag(p)
    p.set_defaults(func=cmd_report)


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: a port is 0 to 65535")
    return value


def cmd_dash(args: argparse.Namespace) -> int:
    import asyncio
    from urllib.parse import quote

    from controller.watch.dashboard import serve

    tls, token = _dash_access(args)
    connect, settings = _endpoints(args), session_settings(args)
    preselect = None if args.bench_id is None else _bench_id(args, args.bench_id)
    if args.screenshot is not None:
        output_file(args, "--screenshot", args.screenshot)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        urls: list[str] = []

        def ready(addresses: list[Any]) -> None:
            host, port = addresses[0][:2]
            url = f"{'https' if tls is not None else 'http'}://{host}:{port}/"
            urls.append(url if token is None else f"{url}?token={quote(token)}")
            shown = "" if token is None else " (once with ?token=<the token file's line>)"
            print(f"hammer dash: {url}{shown}", file=sys.stderr)
            if args.open:
                import webbrowser

                webbrowser.open(urls[0])

        server = asyncio.ensure_future(
            serve(
                connect,
                args.host,
                args.port,
                preselect=preselect,
                allow_commands=args.allow_commands,
                ready=ready,
                stop=stop,
                settings=settings,
                tls=tls,
                token=token,
            )
        )
        if args.screenshot is not None or args.duration is not None:
            while not urls and not server.done():
                await asyncio.sleep(0.05)
            if args.screenshot is not None and urls:
                from controller.watch.browser import screenshot

                await asyncio.to_thread(
                    screenshot,
                    urls[0],
                    args.screenshot,
                    args.duration or 5.0,
                    own_certificate=tls is not None,
                )
            elif args.duration is not None:
                await asyncio.sleep(args.duration)
            stop.set()
        await server

    try:
        asyncio.run(main())
    except OSError as err:  # the port is taken
        fail(args, f"--host {args.host} --port {args.port}: {err.strerror or err}")
    return EXIT_OK


def cmd_foxglove(args: argparse.Namespace) -> int:
    import time

    from controller.watch.foxglove import Bridge

    _loopback_host(args, "the Foxglove bridge")
    bench = _bench_id(args, args.bench_id)
    connect = _endpoints(args)
    stopped = _stop_flag()
    try:
        bridge = Bridge(
            connect, bench, args.host, args.port, args.allow_commands, session_settings(args)
        )
    except RuntimeError as err:  # the port is taken
        fail(args, f"--host {args.host} --port {args.port}: {err}")
    print(f"hammer foxglove: ws://{args.host}:{bridge.port} (bench {bench})", file=sys.stderr)
    t_end = None if args.duration is None else time.monotonic() + args.duration
    try:
        while not stopped and (t_end is None or time.monotonic() < t_end):
            time.sleep(0.1)
    finally:
        bridge.close()
    print(
        f"hammer foxglove: {bridge.forwarded} forwarded, {bridge.malformed} malformed",
        file=sys.stderr,
    )
    return EXIT_OK


def _recording(args: argparse.Namespace, path: Path) -> Any:
    from controller.recording import NotMcap, read

    try:
        recording = read(path)
    except NotMcap as err:
        fail(args, str(err))
    if not recording.complete:
        print(
            f"{path}: truncated ({recording.unreadable}); recovered {recording.recovered} messages",
            file=sys.stderr,
        )
    return recording


def cmd_record(args: argparse.Namespace) -> int:
    from controller.watch.record import record

    bench = _bench_id(args, args.bench_id)
    connect = _endpoints(args)
    new_file(args, "--out", args.out, args.force)
    stopped = _stop_flag()
    tty = sys.stderr.isatty()

    def progress(written: dict[str, int]) -> None:
        if tty:
            sys.stderr.write(f"\r{args.out}: {written.get('impact', 0)} impacts ")
            sys.stderr.flush()

    settings = session_settings(args)
    result = record(
        args.out, bench, connect, args.duration, lambda: bool(stopped), progress, settings
    )
    written = result["written"]
    if tty:
        sys.stderr.write("\n")
    print(
        f"{args.out}: {written.get('impact', 0)} impacts, {written.get('fault', 0)} faults, "
        f"{sum(written.values())} messages ({result['ended_by']})",
        file=sys.stderr,
    )
    if result["impacts_missing"]:
        print(
            f"hammer record: warning: {result['impacts_missing']} impact(s) missing from "
            f"{args.out} (it starts at impact {result['first_impact_seq']}): the daemon's "
            "history did not reach this recorder, or had dropped them",
            file=sys.stderr,
        )
    return EXIT_OK


def cmd_replay(args: argparse.Namespace) -> int:
    from controller.network import is_loopback
    from controller.watch.replay import replay

    listen = _endpoints(args, "listen") or ["tcp/127.0.0.1:7448"]
    connect = _endpoints(args, "connect") if args.connect else []
    doors = [ep for ep in listen + connect if not is_loopback(ep)]
    if doors and not args.insecure_network:
        fail(
            args,
            f"{', '.join(doors)}: off this machine, and a replay has no auth (anyone there "
            "would see the recording): --insecure-network if that is meant",
        )
    recording = _recording(args, args.recording)
    bench = _bench_id(args, args.bench_id or recording.bench_id or BENCH_DEFAULT)
    stopped = _stop_flag()
    try:
        sent = replay(
            recording,
            bench_id=bench,
            listen=listen,
            connect=connect,
            speed=args.speed,
            stop=lambda: bool(stopped),
            linger_s=args.linger,
        )
    except OSError as err:
        fail(args, str(err))
    print(f"replayed {sum(sent.values())} messages as bench {bench}: {sent}", file=sys.stderr)
    return EXIT_OK


def _window(args: argparse.Namespace) -> tuple[float, float] | None:
    if args.window is None:
        return None
    try:
        lo, hi = (float(x) for x in args.window.split(":"))
    except ValueError:
        fail(args, f"--window {args.window!r}: T0:T1 in device seconds, e.g. 10:12")
    if not lo < hi:
        fail(args, f"--window {args.window!r}: T0 must be below T1")
    return lo, hi


def cmd_report(args: argparse.Namespace) -> int:
    from controller.watch import report

    window = _window(args)
    recording = _recording(args, args.recording)
    output_dir(args, "--out", args.out)
    doc = report.summary(recording)
    paths = report.write(recording, args.out, window)
    lost = report.losses(recording)
    doc_out = {
        **doc,
        **lost,
        "recovered": recording.recovered,
        "complete": recording.complete,
        "bench_id": recording.bench_id,
        "pictures": [str(p) for p in paths],
    }
    (args.out / "summary.json").write_text(json.dumps(doc_out, indent=2) + "\n")
    if args.json:
        emit_json(doc_out)
        return EXIT_OK
    print(f"{args.recording}: {recording.recovered} messages, bench {recording.bench_id}")
    for key in ("impacts", "v_avg_last100", "t_s_final", "exit_reason"):
        print(f"  {key:<14} {doc[key]}")
    print(f"  {'faults':<14} {len(doc['faults'])}")
    dropped = [f"{kind} {n}" for kind, n in lost["dropped"].items() if n]
    if dropped:  # (what gave way under overload: the streams only, never a record)
        print(f"  {'dropped':<14} {', '.join(dropped)}")
    if lost["refused_records"]:
        print(f"  {'refused':<14} {lost['refused_records']} (not JSON: NaN, ±inf)")
    for path in paths:
        print(path)
    return EXIT_OK
