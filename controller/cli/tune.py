"""`hammer tune-sim`: the t_s tuner against the exact plant, with faults, and its plot."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from controller.cli.common import (
    COUNT,
    EXIT_OK,
    NONNEG,
    POSITIVE,
    RATE,
    SEED,
    add_json_flag,
    add_robot_flags,
    emit_json,
    fail,
    interruptible,
    output_file,
    print_rows,
    progress_bar,
    robot,
)
from controller.cli.model import closed_form_plant


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("tune-sim", help="the t_s tuner against the simulated plant")
    p.add_argument(
        "--t-s0",
        "--ts0",
        dest="t_s0",
        type=POSITIVE,
        metavar="S",
        help="first t_s; default the ideal loop's at resonance",
    )
    p.add_argument("--impacts", type=COUNT, default=300, metavar="N", help="impacts to run")
    p.add_argument(
        "--timing-noise", type=NONNEG, default=0.0, metavar="S", help="σ on impact times"
    )
    p.add_argument("--lost-rate", type=RATE, default=0.0, metavar="P", help="records lost")
    p.add_argument("--miss-rate", type=RATE, default=0.0, metavar="P", help="impacts missed")
    p.add_argument("--force-step-at", type=COUNT, metavar="N", help="impact after which F steps")
    p.add_argument("--force-step", type=POSITIVE, metavar="RATIO", help="F changes by this ratio")
    p.add_argument("--no-laser", action="store_true", help="Δt and t_s only, no laser speeds")
    p.add_argument(
        "--nominal-friction",
        type=NONNEG,
        default=0.0,
        metavar="N",
        help="the friction the controller is told (0: it must find it)",
    )
    p.add_argument("--seed", type=SEED, default=0, help="the faults' random seed")
    p.add_argument("--plot", type=Path, metavar="FILE.png", help="t_s and speed per impact")
    add_json_flag(p)
    add_robot_flags(p)
    p.set_defaults(func=cmd_tune_sim)


def cmd_tune_sim(args: argparse.Namespace) -> int:
    import numpy as np

    from controller import tune_sim as ts_mod
    from controller.simulation import default_t_s

    plant = robot(args)
    closed_form_plant(args, plant)
    if args.plot is not None:
        output_file(args, "--plot", args.plot)
    if (args.force_step_at is None) != (args.force_step is None):
        fail(args, "--force-step-at and --force-step go together")
    if args.force_step_at is not None and args.force_step_at >= args.impacts:
        fail(args, f"--force-step-at {args.force_step_at}: must be below --impacts {args.impacts}")
    nominal = dataclasses.replace(plant, friction=args.nominal_friction)
    t_s0 = args.t_s0 if args.t_s0 is not None else default_t_s(nominal)
    cfg = ts_mod.TuneSimConfig(
        plant=plant,
        nominal=nominal,
        t_s0=t_s0,
        impacts=args.impacts,
        timing_noise_s=args.timing_noise,
        lost_rate=args.lost_rate,
        miss_rate=args.miss_rate,
        force_step_at=args.force_step_at,
        force_step=1.0 if args.force_step is None else args.force_step,
        laser=not args.no_laser,
        seed=args.seed,
    )
    if sys.stderr.isatty():
        print("v_best: brute force over fixed t_s …", file=sys.stderr)
    v_best, ts_best = interruptible(args, lambda: ts_mod.best_fixed_t_s(plant))
    result = interruptible(
        args, lambda: ts_mod.run_tune_sim(cfg, progress=progress_bar("tune-sim"))
    )
    speeds = result.impact_velocities
    doc: dict[str, Any] = {
        "t_s": result.t_s,
        "impact_velocities": speeds,
        "v_best": v_best,
        "ts_best": ts_best,
        "t_s_best": ts_best,
        "impacts_to_99pct": ts_mod.impacts_to_fraction(speeds, v_best),
        "ideal_impacts_to_99pct": interruptible(
            args, lambda: ts_mod.ideal_impacts_to_99(plant, v_best)
        ),
        "t_s0": t_s0,
        "mean_50_300": float(np.mean(speeds[49:300])) if len(speeds) >= 50 else None,
        "missed": result.missed,
        "lost": result.lost,
        "recovery": result.recovery,
    }
    if args.force_step_at is not None:
        stepped = dataclasses.replace(plant, force=plant.force * args.force_step)
        v_after, ts_after = interruptible(args, lambda: ts_mod.best_fixed_t_s(stepped))
        back = ts_mod.impacts_to_fraction(speeds, v_after, start=args.force_step_at + 1)
        doc |= {
            "v_best_after_step": v_after,
            "ts_best_after_step": ts_after,
            "t_s_best_after_step": ts_after,
            "impacts_to_99pct_after_step": None if back is None else back - args.force_step_at,
        }
    if args.plot is not None:
        doc["plot"] = str(tune_sim_plot(doc, args.plot))
    if args.json:
        emit_json(doc)
        return EXIT_OK
    n99, ni = doc["impacts_to_99pct"], doc["ideal_impacts_to_99pct"]
    rows = [
        ("impacts", f"{len(speeds)}"),
        ("v_best (fixed t_s)", f"{v_best:.6f} m/s at t_s = {ts_best * 1e3:.4f} ms"),
        ("last impact speed", f"{speeds[-1]:.6f} m/s ({speeds[-1] / v_best:.2%} of v_best)"),
        ("last t_s", f"{result.t_s[-1] * 1e3:.4f} ms"),
        ("at 99 % from impact", f"{n99} (ideal closed loop: {ni})"),
    ]
    if doc["mean_50_300"] is not None:
        rows.append(("mean impacts 50-300", f"{doc['mean_50_300'] / v_best:.2%} of v_best"))
    if result.missed:
        rows.append(("missed impacts", f"{result.missed}, recovered in {result.recovery}"))
    if "plot" in doc:
        rows.append(("plot", doc["plot"]))
    print_rows(rows)
    return EXIT_OK


def tune_sim_plot(doc: dict[str, Any], path: Path) -> Path:
    """t_s and the impact speed per impact against v_best."""
    import numpy as np

    from controller.figures import save_png, subplots

    speeds = np.asarray(doc["impact_velocities"])
    n = np.arange(1, speeds.size + 1)
    fig, (ax_t, ax_v) = subplots(2, 1, figsize=(9, 6.5), sharex=True)
    ax_t.plot(n, np.asarray(doc["t_s"]) * 1e3, lw=0.9, label="t_s used")
    ax_t.axhline(doc["ts_best"] * 1e3, color="k", ls=":", lw=0.8, label="ts_best (fixed)")
    ax_t.set_ylabel("t_s (ms)")
    ax_t.set_ylim(0, min(4 * doc["ts_best"], float(np.max(doc["t_s"]))) * 1.1e3)
    ax_t.legend(fontsize=8)
    ax_t.grid(alpha=0.3)
    ax_v.plot(n, speeds, lw=0.9, label="impact speed")
    ax_v.axhline(doc["v_best"], color="k", ls=":", lw=0.8, label="v_best")
    ax_v.axhspan(0.99 * doc["v_best"], doc["v_best"], color="green", alpha=0.15, label="99 %")
    for m in doc.get("missed", []):
        ax_v.axvline(m, color="red", lw=0.6, alpha=0.6)
    if doc.get("impacts_to_99pct"):
        ax_v.axvline(doc["impacts_to_99pct"], color="green", ls="--", lw=0.8)
    ax_v.set_xlabel("impact number (red: missed impacts; dashed: at 99 % from here on)")
    ax_v.set_ylabel("impact velocity (m/s)")
    ax_v.legend(fontsize=8, loc="lower right")
    ax_v.grid(alpha=0.3)
    ax_t.set_title(
        f"t_s tuner: at 99 % of v_best from impact {doc['impacts_to_99pct']} "
        f"(ideal closed loop {doc['ideal_impacts_to_99pct']})"
    )
    return save_png(fig, path)
