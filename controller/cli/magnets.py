"""`hammer coil` (the Table 5.1 bench coils), `hammer mri` (the force in an MRI gradient) and
`hammer buoyancy` (a design's density against blood)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from controller.cli.common import (
    EXIT_OK,
    FINITE,
    POSITIVE,
    add_json_flag,
    emit_json,
    fail,
    number,
    output_file,
    print_rows,
)
from estimator.params import MS_STEEL_A_PER_M


def add_magnet_flags(p: argparse.ArgumentParser) -> None:
    """The sphere's magnetic material."""
    p.add_argument(
        "--mu-r",
        type=number(float, lambda x: math.isfinite(x) and x >= 1, ">= 1"),
        default=1000.0,
        metavar="X",
        help="relative permeability of the sphere",
    )
    p.add_argument(
        "--ms",
        type=POSITIVE,
        default=MS_STEEL_A_PER_M,
        metavar="A_PER_M",
        help="saturation magnetisation of the sphere (bearing steel)",
    )


def _add_sphere_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--sphere-radius", type=POSITIVE, default=0.0025, metavar="M", help="sphere radius"
    )
    add_magnet_flags(p)


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("coil", help="the Table 5.1 bench coils: field, R, L, force at the centre")
    p.add_argument("--current", type=FINITE, default=15.0, metavar="A", help="coil current")
    p.add_argument("--gap", type=POSITIVE, default=0.05, metavar="M", help="face-to-face gap")
    p.add_argument(
        "--energised",
        choices=("anterior", "posterior", "both-same", "both-opposite"),
        default="posterior",
        help="which coils carry the current (both-opposite: opposite directions)",
    )
    p.add_argument(
        "--axis-plot",
        type=Path,
        metavar="FILE.png",
        help="B, dB/dz and force along the axis (and FILE.json with the data)",
    )
    add_json_flag(p)
    _add_sphere_flags(p)
    p.set_defaults(func=cmd_coil)

    p = sub.add_parser("mri", help="force on the saturated sphere in an MRI gradient")
    p.add_argument("--b0", type=POSITIVE, required=True, metavar="T", help="the main field B0")
    p.add_argument(
        "--gradient", type=FINITE, required=True, metavar="T_PER_M", help="40 mT/m is 0.04"
    )
    add_json_flag(p)
    _add_sphere_flags(p)
    p.set_defaults(func=cmd_mri)

    p = sub.add_parser("buoyancy", help="density of a robot design against blood (eq. 3.13)")
    p.add_argument("--volume", type=POSITIVE, required=True, metavar="M3", help="its volume")
    p.add_argument("--mass", type=POSITIVE, required=True, metavar="KG", help="its mass")
    p.add_argument(
        "--fluid-density", type=POSITIVE, default=1060.0, metavar="KG_PER_M3", help="blood"
    )
    add_json_flag(p)
    p.set_defaults(func=cmd_buoyancy)


def cmd_coil(args: argparse.Namespace) -> int:
    from estimator.bench_coils import DRIVER_V, Bench, rise_time

    if args.axis_plot is not None:
        output_file(args, "--axis-plot", args.axis_plot)
        output_file(args, "--axis-plot (its data)", args.axis_plot.with_suffix(".json"))
    bench = Bench(gap=args.gap)
    i_ant, i_post = bench.currents(args.energised, args.current)
    b, g = bench.axis_field(i_ant, i_post, 0.0)
    force, saturated = bench.force(0.0, i_ant, i_post, args.sphere_radius, args.mu_r, args.ms)
    r = bench.resistance
    ind = bench.self_inductance()
    doc = {
        "B_center_T": float(b),
        "dBdz_center_T_per_m": float(g),
        "R_ohm": r,
        "L_H": ind,
        "M_mutual_H": bench.mutual_inductance(),
        "didt_max_A_per_s": DRIVER_V / ind,
        "force_center_N": float(force),
        "rise_time_s": rise_time(r, ind, target=abs(args.current)),
        "saturated": bool(saturated),
        "turns": bench.turns,
        "energised": args.energised,
        "current_A": args.current,
        "gap_m": args.gap,
    }
    if args.axis_plot is not None:
        from controller import figures

        doc["axis_plot"] = str(figures.coil_axis_plot(bench, args, args.axis_plot))
    if args.json:
        emit_json(
            {
                k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in doc.items()
            }
        )
        return EXIT_OK
    print_rows([(k, f"{v:.6g}" if isinstance(v, float) else f"{v}") for k, v in doc.items()])
    return EXIT_OK


def cmd_mri(args: argparse.Namespace) -> int:
    from estimator.magnetics import mri_force

    force, saturated = mri_force(args.b0, args.gradient, args.sphere_radius, args.mu_r, args.ms)
    doc = {"force_N": force, "saturated": saturated}
    if args.json:
        emit_json(doc)
    else:
        print_rows([("force", f"{force:.6g} N"), ("saturated", f"{saturated}")])
    return EXIT_OK


def cmd_buoyancy(args: argparse.Namespace) -> int:
    from estimator.magnetics import buoyancy

    doc = buoyancy(args.volume, args.mass, args.fluid_density)
    if not all(math.isfinite(v) for v in doc.values() if isinstance(v, float)):
        fail(args, f"--mass {args.mass} / --volume {args.volume}: the density overflows a float")
    if args.json:
        emit_json(doc)
    else:
        print_rows([(k, f"{v}") for k, v in doc.items()])
    return EXIT_OK
