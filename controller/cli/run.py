"""`hammer run` (also installed as `hammerd`): the bench daemon."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from controller.cli.common import (
    COUNT,
    EXIT_OK,
    OPEN_LOOP_HZ,
    POSITIVE,
    SEED,
    fail,
    new_file,
    output_file,
)

EXIT_SAFETY_STOP = 1  # a safety stop or a fault ended the run


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("run", help="the bench daemon (also installed as hammerd)")
    add_run_arguments(p)

    p = sub.add_parser("install-unit", help="install hammerd as a systemd service")
    p.add_argument(
        "--prefix",
        type=Path,
        metavar="DIR",
        help="the environment hammerd is installed in (PREFIX/bin/hammerd; default: this one)",
    )
    p.add_argument(
        "--dest",
        type=Path,
        default=Path("/etc/systemd/system"),
        metavar="DIR",
        help="where the unit goes",
    )
    p.add_argument("--dry-run", action="store_true", help="print the unit instead of writing it")
    p.set_defaults(func=cmd_install_unit)

    p = sub.add_parser(
        "router", help="a Zenoh router for a lab's benches, carrying their access control"
    )
    p.add_argument(
        "--config",
        type=Path,
        required=True,
        metavar="FILE",
        help="the router's TOML: listen, [benches], [auth], [tls] (deploy/lab/router.toml)",
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="EP",
        help="listen endpoint, repeatable (over the file's listen; default tcp/127.0.0.1:7447)",
    )
    p.set_defaults(func=cmd_router)


def cmd_install_unit(args: argparse.Namespace) -> int:
    """The packaged unit with @HAMMERD@ rendered as the installed hammerd."""
    import shutil
    import sys
    from importlib import resources

    if args.prefix is not None:
        hammerd = args.prefix / "bin" / "hammerd"
    else:
        beside = Path(sys.executable).parent / "hammerd"
        found = shutil.which("hammerd")
        hammerd = beside if beside.exists() else Path(found) if found else beside
    if not hammerd.is_file() or not os.access(hammerd, os.X_OK):
        fail(args, f"{hammerd}: no hammerd there (install the package, or give --prefix)")
    template = resources.files("controller").joinpath("hammerd.service").read_text()
    unit = template.replace("@HAMMERD@", str(hammerd.absolute()))
    if args.dry_run:
        sys.stdout.write(unit)
        return EXIT_OK
    target = output_file(args, "--dest", args.dest / "hammerd.service")
    target.write_text(unit)
    print(f"wrote {target} (hammerd: {hammerd})", file=sys.stderr)
    print(
        "next: the config in /etc/hammer/hammerd.toml (deploy/hammerd.toml is the example), "
        "then systemctl daemon-reload && systemctl enable --now hammerd",
        file=sys.stderr,
    )
    return EXIT_OK


def cmd_router(args: argparse.Namespace) -> int:
    from controller.config import load_router_config
    from controller.network import NetworkConfigError
    from controller.router import run_router

    cfg = load_router_config(args.config, args.listen)
    try:
        return run_router(cfg)
    except (OSError, NetworkConfigError) as exc:  # a port taken, an open door, a bad file
        fail(args, str(exc))


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """`hammer run`'s flags, each over a config key ([section] key, its default)."""
    p.add_argument(
        "--config", type=Path, metavar="FILE", help="the daemon's TOML (deploy/hammerd.toml)"
    )
    p.add_argument(
        "--hal",
        choices=("sim", "serial", "can", "direct"),
        help="HAL backend ([hal] backend, default sim; direct: [hal.power] and [hal.sensors])",
    )
    p.add_argument("--port", metavar="PORT", help="serial: the board's port ([hal] port)")
    p.add_argument(
        "--sensors-port",
        metavar="PORT",
        help="direct: the sensor-only board's port ([hal.sensors] port)",
    )
    p.add_argument(
        "--power-kind",
        choices=("syren", "cia402"),
        help="direct: the power stages ([hal.power] kind, default syren)",
    )
    p.add_argument(
        "--power-port",
        metavar="PORT",
        help="direct: the SyRen stages' serial line ([hal.power] port)",
    )
    p.add_argument(
        "--power-interface",
        metavar="NAME",
        help="direct: the CiA 402 drives' python-can interface ([hal.power] interface)",
    )
    p.add_argument(
        "--power-channel",
        metavar="CH",
        help="direct: the CiA 402 drives' CAN channel ([hal.power] channel)",
    )
    p.add_argument(
        "--baud", type=COUNT, metavar="N", help="serial: baud rate ([hal] baud, default 115200)"
    )
    p.add_argument(
        "--can-interface", metavar="NAME", help="can: python-can interface ([hal] can_interface)"
    )
    p.add_argument("--can-channel", metavar="CH", help="can: channel ([hal] can_channel)")
    p.add_argument(
        "--bitrate", type=COUNT, metavar="N", help="can: bit rate ([hal] bitrate, default 500000)"
    )
    p.add_argument(
        "--can-log", metavar="FILE", help="can: capture every frame, .blf, .asc, … ([hal] can_log)"
    )
    p.add_argument("--clock", choices=("real", "virtual"), help="[loop] clock (default real)")
    p.add_argument(
        "--strategy",
        choices=("ideal", "partial", "auto", "open-square", "open-sine"),
        help="[loop] strategy (default auto)",
    )
    p.add_argument(
        "--t-s",
        "--ts",
        dest="t_s",
        type=POSITIVE,
        metavar="S",
        help="partial: t_s; auto: the first t_s ([loop] t_s, default the ideal loop's)",
    )
    p.add_argument(
        "--freq",
        type=OPEN_LOOP_HZ,
        metavar="HZ",
        help="open loop: drive frequency ([loop] freq_hz, default 7.8)",
    )
    p.add_argument(
        "--rate", type=POSITIVE, metavar="HZ", help="loop rate ([loop] rate_hz, default 1000)"
    )
    p.add_argument("--seed", type=SEED, help="the simulated bench's seed ([loop] seed, default 0)")
    p.add_argument(
        "--duration",
        type=POSITIVE,
        metavar="S",
        help="stop after S s of device time (default: run on)",
    )
    p.add_argument(
        "--impacts", type=COUNT, metavar="N", help="stop after N impacts (default: run on)"
    )
    p.add_argument(
        "--summary-json", metavar="PATH|-", help="write the run summary there at exit (-: stdout)"
    )
    p.add_argument("--status", action="store_true", help="one live status line on stderr")
    p.add_argument(
        "--record",
        type=Path,
        metavar="FILE.mcap",
        help="record the whole run as MCAP ([recording] path)",
    )
    p.add_argument(
        "--force",
        action="store_const",
        const=True,
        help="overwrite an existing recording ([recording] force)",
    )
    p.add_argument(
        "--bench-id", metavar="ID", help="keys hammer/ID/… ([telemetry] bench_id, default bench0)"
    )
    p.add_argument(
        "--zenoh-listen",
        action="append",
        metavar="EP",
        help="listen endpoint, repeatable ([telemetry] listen, default tcp/127.0.0.1:7448)",
    )
    p.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="EP",
        help="connect endpoint, e.g. a zenohd router, repeatable ([telemetry] connect)",
    )
    p.add_argument(
        "--no-telemetry",
        dest="telemetry",
        action="store_const",
        const=False,
        help="no Zenoh session: no telemetry, no commands ([telemetry] enabled = false)",
    )
    p.add_argument(
        "--realtime",
        action="store_const",
        const=True,
        help="the loop under SCHED_FIFO, memory locked ([loop] realtime, rt_priority, cpu)",
    )
    p.add_argument(
        "--wait-start",
        dest="autostart",
        action="store_const",
        const=False,
        help="coils off until cmd/start ([loop] autostart = false)",
    )
    p.set_defaults(func=cmd_run, command="run")


def _refuse_contradictions(args: argparse.Namespace) -> None:
    """Flags given together that cannot both be meant."""
    strategy = args.strategy
    if args.t_s is not None and strategy in ("ideal", "open-square", "open-sine"):
        fail(
            args, f"--t-s: only the partial and auto strategies take a t_s (--strategy {strategy})"
        )
    if args.freq is not None and strategy in ("ideal", "partial", "auto"):
        fail(
            args, f"--freq: only the open-loop strategies take a frequency (--strategy {strategy})"
        )
    if args.autostart is False and args.telemetry is False:
        fail(args, "--wait-start with --no-telemetry: nothing could send cmd/start")


def cmd_run(args: argparse.Namespace) -> int:
    import gc

    collecting = gc.isenabled()
    gc.collect()  # the parsers' 1,600 objects of garbage: 4 ms while the heap is small
    # the imports and the checks make only what lives as long as this process (550 objects of
    # garbage among 74,000): the collector's 180 passes over them cost 54-80 ms of a warm start
    gc.disable()
    try:
        import asyncio

        from controller import daemon
        from controller.config import RUN_FLAGS, load_config
        from controller.network import NetworkConfigError

        _refuse_contradictions(args)
        cfg = load_config(args.config, {dest: getattr(args, dest) for dest in RUN_FLAGS})
        if args.summary_json not in (None, "-"):
            output_file(args, "--summary-json", Path(args.summary_json))
        if cfg.hal.can_log is not None:
            output_file(args, "hal.can_log", cfg.hal.can_log)
        if cfg.recording.path is not None:
            new_file(args, "--record", cfg.recording.path, cfg.recording.force)
        latch = cfg.safety.latch_file
        if latch is not None and not latch.exists():  # (one that exists is a stop to honour)
            output_file(args, "safety.latch_file", latch)
        # what start-up made so far, out of the collector's sight: the loop's full collection
        # before it drives walks only what came after; here, past every check, so that a
        # command refused in a caller's process leaves its heap be
        gc.freeze()
    finally:
        if collecting:  # for what comes after: a cold start's compile makes much garbage
            gc.enable()
    try:
        doc = asyncio.run(
            daemon.run_daemon(
                cfg, duration_s=args.duration, impacts=args.impacts, status_line=args.status
            )
        )
    except (OSError, NetworkConfigError) as exc:  # a port taken, an open door, no privilege
        fail(args, str(exc))
    daemon.write_summary(doc, args.summary_json)
    reason = str(doc["exit_reason"])
    if reason.startswith("fault") or reason.startswith("exception"):
        return EXIT_SAFETY_STOP
    return EXIT_OK
