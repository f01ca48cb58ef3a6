"""`hammer model` (the closed forms of thesis ch. 4) and `hammer estimate` (v0+ from a measured
Δt and t_s)."""

from __future__ import annotations

import argparse
import math
from typing import Any

from controller.cli.common import (
    EXIT_OK,
    NONNEG,
    POSITIVE,
    add_json_flag,
    add_robot_flags,
    emit_json,
    fail,
    print_rows,
    robot,
)
from estimator.params import HammerParams


def _t_s_list(text: str) -> list[float]:
    values = []
    for part in text.split(","):
        try:
            value = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{part!r} is not a number") from None
        if not (math.isfinite(value) and value >= 0):
            raise argparse.ArgumentTypeError(f"{part!r}: each t_s must be >= 0 s")
        values.append(value)
    return values


def add_parsers(sub: Any) -> None:
    p = sub.add_parser(
        "model", help="closed forms: ideal resonance, partial-loop thresholds and Δt"
    )
    p.add_argument("--v0", type=NONNEG, metavar="V", help="post-impact speed v0+, m/s")
    p.add_argument(
        "--t-s",
        "--ts",
        dest="t_s",
        type=_t_s_list,
        metavar="T1,T2,…",
        help="switching times t_s, s (with --v0)",
    )
    add_json_flag(p)
    add_robot_flags(p)
    p.set_defaults(func=cmd_model)

    p = sub.add_parser("estimate", help="post-impact speed v0+ from a measured Δt and t_s")
    p.add_argument("--dt", type=POSITIVE, required=True, metavar="S", help="time between impacts")
    p.add_argument(
        "--t-s",
        "--ts",
        dest="t_s",
        type=NONNEG,
        required=True,
        metavar="S",
        help="posterior switching time",
    )
    contact = p.add_mutually_exclusive_group()
    contact.add_argument(
        "--spring-contact",
        dest="spring_contact",
        action="store_true",
        default=None,
        help="the sphere touched the spring (region A: the high solution)",
    )
    contact.add_argument(
        "--no-spring-contact",
        dest="spring_contact",
        action="store_false",
        help="it turned back before the spring (region A: the low solution)",
    )
    add_json_flag(p)
    add_robot_flags(p)
    p.set_defaults(func=cmd_estimate)


def closed_form_plant(args: argparse.Namespace, p: HammerParams) -> Any:
    """The closed forms' Plant of the robot, or a UsageError saying why there is none."""
    from estimator.partial_loop import Plant

    if p.friction_model != "coulomb":
        fail(args, "--friction-model rolling: the closed forms cover Coulomb friction only")
    if p.friction >= p.force:
        fail(
            args,
            f"--friction {p.friction}: must be below --force {p.force} (the sphere never moves)",
        )
    return Plant.from_params(p)


def _null(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def cmd_model(args: argparse.Namespace) -> int:
    import numpy as np

    from controller.simulation import ideal_loop_summary
    from estimator.partial_loop import delta_t, thresholds

    if args.t_s is not None and args.v0 is None:
        fail(args, "--t-s needs --v0 (the post-impact speed)")
    params = robot(args)
    plant = closed_form_plant(args, params)
    doc: dict[str, Any] = ideal_loop_summary(params)
    if args.v0 is not None:
        th = thresholds(np.array(args.v0), plant)
        doc["v0"] = args.v0
        doc["t_c"] = [_null(float(getattr(th, f"t_c{i}"))) for i in range(1, 6)]
        if args.t_s is not None:
            cyc = delta_t(np.array(args.t_s), args.v0, plant)
            doc["t_s"] = args.t_s
            doc["ts"] = args.t_s  # the key's first name, kept for scripts that read it
            doc["dt"] = [_null(x) for x in cyc.dt]
            doc["case"] = [int(c) for c in cyc.case]
            doc["v_impact"] = [_null(x) for x in cyc.v_impact]
    if args.json:
        emit_json(doc)
        return EXIT_OK
    units = {"v_res": "m/s", "x_cs": "m", "omega": "rad/s", "v0": "m/s"}
    print("ideal closed loop at resonance")
    for key in ("v_res", "t_res", "t_pos1", "t_pos2", "t_ant1", "t_ant2", "x_cs", "omega"):
        print(f"  {key:<7} {doc[key]:.9g} {units.get(key, 's')}")
    if "t_c" in doc:
        print(f"partial loop after an impact at v0+ = {args.v0:g} m/s")
        for i, t in enumerate(doc["t_c"], start=1):
            print(f"  t_c{i}    {'absent' if t is None else f'{t:.9g} s'}")
    if "t_s" in doc:
        print(f"  {'t_s (s)':>12} {'case':>4} {'dt (s)':>14} {'v_impact (m/s)':>15}")
        for t, c, d, v in zip(doc["t_s"], doc["case"], doc["dt"], doc["v_impact"], strict=True):
            d_txt = "-" if d is None else f"{d:.9g}"
            v_txt = "-" if v is None else f"{v:.9g}"
            print(f"  {t:>12.6g} {c:>4} {d_txt:>14} {v_txt:>15}")
    return EXIT_OK


def cmd_estimate(args: argparse.Namespace) -> int:
    from estimator.velocity import estimate_v0

    plant = closed_form_plant(args, robot(args))
    est = estimate_v0(args.dt, args.t_s, plant, spring_contact=args.spring_contact)
    doc = {"v0": est.v0, "case": est.case, "branch": est.branch, "feasible": est.feasible}
    if args.json:
        emit_json(doc)
        return EXIT_OK
    feasible = f"{est.feasible}" + ("" if est.feasible else " (nearest feasible estimate)")
    print_rows(
        [
            ("v0+", f"{est.v0:.9g} m/s"),
            ("case", f"{est.case}"),
            ("branch", f"{est.branch}"),
            ("feasible", feasible),
        ]
    )
    return EXIT_OK
