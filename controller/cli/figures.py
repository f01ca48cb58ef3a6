"""`hammer figures` (the thesis' plots, PNG with their data as JSON) and `hammer demo` (the
strategies compared offline)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from controller.cli.common import (
    COUNT,
    EXIT_OK,
    add_robot_flags,
    interruptible,
    output_dir,
    robot,
)


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("figures", help="write PNGs (and their data as JSON) of thesis figures")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="where they go")
    add_robot_flags(p)
    p.set_defaults(func=cmd_figures)

    p = sub.add_parser("demo", help="compare the strategies on the thesis parameters")
    p.add_argument(
        "--out", type=Path, default=Path("demo-out"), metavar="DIR", help="where the PNG goes"
    )
    p.add_argument("--impacts", type=COUNT, default=1000, metavar="N", help="impacts per run")
    add_robot_flags(p)
    p.set_defaults(func=cmd_demo)


def cmd_figures(args: argparse.Namespace) -> int:
    from controller import figures  # matplotlib only when a picture is wanted

    params = robot(args)
    output_dir(args, "--out", args.out)
    paths = interruptible(
        args,
        lambda: figures.write_all(
            params, args.out, progress=lambda msg: print(msg, file=sys.stderr)
        ),
    )
    for path in paths:
        print(path)
    return EXIT_OK


def cmd_demo(args: argparse.Namespace) -> int:
    from controller import figures

    params = robot(args)
    output_dir(args, "--out", args.out)
    table, png = interruptible(args, lambda: figures.demo(params, args.out, args.impacts))
    print(table)
    print(f"picture: {png}")
    return EXIT_OK
