"""`python -m firmware_sim --serial-pty [--symlink PATH]`: the simulated board as a device.

The first stdout line is `{"port": "/dev/pts/N"}`; then JSON log lines (host_hello, mode,
watchdog_trip, inject, disconnect, port, exit). Stdin takes JSON lines
`{"inject": NAME, "value": X}` (NAME one of firmware_sim.protocol.INJECTIONS).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from typing import Any

from firmware_sim import protocol as p


def _rate(text: str) -> float:
    value = float(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"{text}: a rate in [0, 1)")
    return value


def _nonneg(text: str) -> float:
    value = float(text)
    if not value >= 0.0:
        raise argparse.ArgumentTypeError(f"{text}: must be >= 0")
    return value


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m firmware_sim", description=__doc__)
    ap.add_argument("--serial-pty", action="store_true", required=True,
                    help="be the board on the far end of a new pty")  # fmt: skip
    ap.add_argument(
        "--symlink", type=Path, help="a stable name for the pty (kept across reconnects)"
    )
    ap.add_argument("--params", type=Path, metavar="FILE", help="TOML file with a [robot] section")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timing-noise-s", type=_nonneg, default=0.0)
    ap.add_argument("--lost-rate", type=_rate, default=0.0)
    ap.add_argument("--watchdog-ms", type=_nonneg, default=50.0)
    g = ap.add_argument_group("fault injection (also over the link, or on stdin)")
    g.add_argument("--corrupt-rate", type=_rate, default=0.0, help="per byte, both directions")
    g.add_argument("--drop-rate", type=_rate, default=0.0, help="per byte, both directions")
    g.add_argument("--delay-ms", type=_nonneg, default=0.0, help="hold every frame to the host")
    g.add_argument("--miss-rate", type=_rate, default=0.0, help="impacts not detected")
    g.add_argument("--stuck-laser", action="store_true", help="the beam reads blocked")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    from controller.config import ConfigError, robot_config
    from firmware_sim.board import Board, Injection
    from firmware_sim.device import DeviceSettings
    from firmware_sim.serial_board import PtyLink, SerialBoard

    try:
        params = robot_config(args.params, {}).params()
    except ConfigError as err:
        print(f"firmware_sim: {err}", file=sys.stderr)
        return 2

    def emit(doc: dict[str, Any]) -> None:
        sys.stdout.write(json.dumps(doc) + "\n")
        sys.stdout.flush()

    settings = DeviceSettings(
        timing_noise_s=args.timing_noise_s, lost_rate=args.lost_rate, miss_rate=args.miss_rate,
        watchdog_ns=round(args.watchdog_ms * 1e6), seed=args.seed,
    )  # fmt: skip
    injection = Injection(
        corrupt_rate=args.corrupt_rate, drop_rate=args.drop_rate, delay_ms=args.delay_ms,
        stuck_laser=args.stuck_laser, miss_rate=args.miss_rate,
    )  # fmt: skip
    board = Board(params, settings, injection, emit)
    board.device.warm_up()  # before the port exists: a host that finds it finds it ready
    link = PtyLink(args.symlink)
    try:
        port = link.open()
    except OSError as err:
        print(f"firmware_sim: cannot create the pty or --symlink {args.symlink}: {err}",
              file=sys.stderr)  # fmt: skip
        return 2
    shell = SerialBoard(board, link, args.seed, emit)
    emit({"port": str(args.symlink) if args.symlink else port, "pty": port,
          "protocol_version": p.PROTOCOL_VERSION, "t0_monotonic_ns": shell.t0})  # fmt: skip
    stopping: list[str] = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda s, _f: stopping.append(signal.Signals(s).name))
    try:
        control = None if sys.stdin.isatty() else sys.stdin.fileno()
        shell.run(lambda: bool(stopping), stdin_fd=control)
    finally:
        link.remove()
    emit({"event": "exit", "reason": stopping[0] if stopping else "done",
          "coils_off": board.device.mode == "off", "tx_dropped_bytes": shell.tx_dropped,
          "rx_errors": shell.decoder.errors})  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
