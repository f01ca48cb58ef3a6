"""`hammer hall mc` and `hammer hall objective`: locating the sphere from a Hall-probe row
(thesis §5.4), its Monte Carlo and its objective function, with the Cramér–Rao bound."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from controller.cli.common import (
    EXIT_OK,
    POSITIVE,
    add_json_flag,
    emit_json,
    fail,
    interruptible,
    number,
    output_dir,
    print_rows,
)


def _probe_counts(text: str) -> list[int]:
    try:
        counts = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: probe counts like 5,10,20") from None
    if not counts or any(not 2 <= c <= 200 for c in counts):
        raise argparse.ArgumentTypeError(f"{text!r}: each probe count in [2, 200]")
    return counts


def add_parsers(sub: Any) -> None:
    hall = sub.add_parser("hall", help="the Hall-probe array of §5.4: Monte Carlo, objective")
    cmds = hall.add_subparsers(dest="hall_command", required=True)

    def common(p: argparse.ArgumentParser, noise_flag: str, noise_default: float) -> None:
        p.add_argument(
            "--probes",
            type=_probe_counts,
            default=[5, 10, 20],
            metavar="N,N,…",
            help="probe counts (between −15 and +15 mm)",
        )
        p.add_argument(
            noise_flag,
            type=number(float, lambda x: math.isfinite(x) and 0 < x <= 0.1, "in (0, 0.1]"),
            default=noise_default,
            metavar="T",
            help="noise level (T)",
        )
        p.add_argument("--rp", type=POSITIVE, default=0.005, metavar="M", help="probe radius R_p")
        p.add_argument(
            "--config",
            choices=("section-5.4.4", "section-5.4.4-uniform", "bench"),
            default="section-5.4.4",
            help="the §5.4.4 coils (opposite 15 A; -uniform: the same direction) or the "
            "Table 5.1 bench (posterior 15 A)",
        )
        p.add_argument(
            "--seed", type=number(int, lambda x: x >= 0, ">= 0"), default=0, help="the seed"
        )
        p.add_argument("--out", type=Path, metavar="DIR", help="write the PNGs and their JSON")
        add_json_flag(p)

    p = cmds.add_parser("mc", help="error against noise level, each solver, with the CRLB")
    common(p, "--noise-max", 1e-3)
    p.add_argument(
        "--trials",
        type=number(int, lambda x: 10 <= x <= 1_000_000, "in [10, 1000000]"),
        default=1000,
        metavar="N",
        help="trials per probe count",
    )
    p.add_argument("--solver", choices=("thesis", "robust", "both"), default="both")
    p.set_defaults(func=cmd_mc)

    p = cmds.add_parser("objective", help="eq. 5.6 against Z_m, without noise and with it")
    common(p, "--noise", 1e-3)
    p.add_argument(
        "--z",
        type=number(float, lambda x: abs(x) <= 0.01, "in [-0.01, 0.01]"),
        default=0.003,
        metavar="M",
        help="where the sphere is",
    )
    p.set_defaults(func=cmd_objective)


def cmd_mc(args: argparse.Namespace) -> int:
    from controller import hall_study

    solvers = hall_study.SOLVERS if args.solver == "both" else (args.solver,)
    if args.out is not None:
        output_dir(args, "--out", args.out)
    doc = interruptible(
        args,
        lambda: hall_study.monte_carlo(
            args.config, args.probes, args.trials, args.noise_max, args.seed, solvers, args.rp
        ),
    )
    if args.out is not None:
        paths = hall_study.write_mc_figures(doc, args.out)
        if not args.json:
            for path in paths:
                print(path)
    public = {k: v for k, v in doc.items() if k != "points"}
    if args.json:
        emit_json(public)
        return EXIT_OK
    print_rows(
        [
            (key, f"95 % within 1 mm up to NL = {value * 1e3:.1f} mT")
            for key, value in doc["nl_95_within_1mm_T"].items()
        ]
    )
    return EXIT_OK


def cmd_objective(args: argparse.Namespace) -> int:
    from controller import hall_study

    if args.out is None and not args.json:
        fail(args, "say where the figure goes (--out DIR) or ask for --json")
    doc = hall_study.objective_curves(
        args.config, args.probes, [0.0, args.noise], args.seed, args.z, args.rp
    )
    if args.out is not None:
        output_dir(args, "--out", args.out)
        path = hall_study.write_objective_figure(doc, args.out)
        if not args.json:
            print(path)
    if args.json:
        emit_json(doc)
    return EXIT_OK
