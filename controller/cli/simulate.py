"""`hammer sim` (one strategy on the plant) and `hammer sweep` (mean impact speed against the
driving frequency, thesis §4.3)."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from controller.cli.common import (
    COUNT,
    EXIT_OK,
    FINITE,
    NONNEG,
    OPEN_LOOP_HZ,
    POSITIVE,
    add_json_flag,
    add_robot_flags,
    emit_json,
    fail,
    interruptible,
    print_rows,
    progress_bar,
    robot,
    warn,
)
from controller.cli.magnets import add_magnet_flags
from estimator.params import OPEN_LOOP_FREQ_HZ, HammerParams

STRATEGIES = ("ideal", "partial", "open-square", "open-sine")


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("sim", help="simulate one strategy on the exact plant")
    p.add_argument("--strategy", choices=STRATEGIES, default="ideal", help="the control strategy")
    p.add_argument(
        "--t-s",
        "--ts",
        dest="t_s",
        type=POSITIVE,
        metavar="S",
        help="partial: the switching time t_s; default the ideal loop's at resonance",
    )
    p.add_argument(
        "--freq",
        type=OPEN_LOOP_HZ,
        metavar="HZ",
        help=f"open loop: drive frequency, (0, 100] Hz; default {OPEN_LOOP_FREQ_HZ:g}",
    )
    p.add_argument("--impacts", type=COUNT, default=1000, metavar="N", help="impacts to run")
    p.add_argument(
        "--beam",
        type=NONNEG,
        action="append",
        default=[],
        metavar="M",
        help="a laser beam at x = M (repeatable): JSON gains beam_block_times, "
        "beam_clear_times, one list per beam",
    )
    p.add_argument("--events", action="store_true", help="JSON gains the full event log")
    add_json_flag(p)
    g = p.add_argument_group("force law")
    g.add_argument(
        "--force-law",
        choices=("constant", "bench"),
        default="constant",
        help="constant F_mag (exact plant), or the Table 5.1 coils with their transients "
        "(numeric plant)",
    )
    g.add_argument(
        "--current",
        type=POSITIVE,
        metavar="A",
        help="coil current: the bench setpoint, or constant F_mag scaled from 15 A; default 15",
    )
    g.add_argument(
        "--force-scaling",
        choices=("induced", "saturated"),
        default="induced",
        help="constant F_mag against --current: (I/15 A)² induced (bench), linear saturated (MRI)",
    )
    g.add_argument(
        "--position",
        type=FINITE,
        metavar="M",
        help="bench: z of the middle of the free region from the system centre; default 0",
    )
    g.add_argument("--gap", type=POSITIVE, default=0.05, metavar="M", help="bench coil gap")
    add_robot_flags(p)
    add_magnet_flags(p)
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("sweep", help="average impact speed against driving frequency")
    p.add_argument(
        "--strategy",
        choices=("partial", "open-square", "open-sine"),
        required=True,
        help="the strategy to sweep (partial: t_s = 1/(2f))",
    )
    p.add_argument("--freq-min", type=OPEN_LOOP_HZ, required=True, metavar="HZ", help="lowest f")
    p.add_argument("--freq-max", type=OPEN_LOOP_HZ, required=True, metavar="HZ", help="highest f")
    p.add_argument("--points", type=COUNT, required=True, metavar="N", help="frequencies")
    p.add_argument(
        "--avg-from", type=COUNT, required=True, metavar="A", help="first impact (1-based)"
    )
    p.add_argument(
        "--avg-to", type=COUNT, required=True, metavar="B", help="last impact (included)"
    )
    add_json_flag(p)
    add_robot_flags(p)
    p.set_defaults(func=cmd_sweep)


# --- hammer sim ---------------------------------------------------------------------------


def cmd_sim(args: argparse.Namespace) -> int:
    from controller.simulation import default_t_s, run_strategy
    from estimator.bench_coils import I_MAX_A
    from estimator.force_law import scaled_constant_force

    if args.t_s is not None and args.strategy != "partial":
        fail(args, f"--t-s: only the partial strategy takes a t_s (--strategy {args.strategy})")
    if args.freq is not None and not args.strategy.startswith("open"):
        fail(args, f"--freq: only the open-loop strategies take one (--strategy {args.strategy})")
    args.freq = OPEN_LOOP_FREQ_HZ if args.freq is None else args.freq
    params = robot(args)
    if args.force_law == "bench":
        traj, t_s = _sim_bench(args, params)
    else:
        if args.position is not None:
            fail(args, "--position needs --force-law bench")
        if args.current is not None:
            force = scaled_constant_force(params.force, args.current, I_MAX_A, args.force_scaling)
            params = dataclasses.replace(params, force=force)
        t_s = args.t_s if args.t_s is not None else default_t_s(params)
        for xb in args.beam:
            if not 0.0 <= xb <= params.length:
                fail(args, f"--beam {xb}: must lie in the free region [0, L = {params.length}]")
        traj = interruptible(
            args,
            lambda: run_strategy(
                params,
                args.strategy,
                args.impacts,
                t_s=t_s,
                freq=args.freq,
                beams=tuple(args.beam),
                log_events=args.events or bool(args.beam),
            ),
        )
    n = traj.impact_speeds.size
    if n < args.impacts:
        end = traj.end_reason.name.lower()
        warn(args, f"only {n} of {args.impacts} impacts: the run ended ({end})")
    if args.json:
        emit_json(
            {
                "impact_times": traj.impact_times.tolist(),
                "impact_velocities": traj.impact_speeds.tolist(),
                "strategy": args.strategy,
                "t_s": t_s if args.strategy == "partial" else None,
                "freq": args.freq if args.strategy.startswith("open") else None,
                "end_reason": traj.end_reason.name.lower(),
                "force_law": args.force_law,
                "current_A": args.current,
                **_event_log(traj, args, params.sphere_radius),
            }
        )
        return EXIT_OK
    speeds = traj.impact_speeds
    rows = [
        ("strategy", args.strategy),
        ("impacts", f"{n}"),
        ("simulated time", f"{traj.final_time:.6g} s"),
    ]
    if args.strategy == "partial":
        rows.append(("t_s", f"{t_s:.6g} s"))
    if args.strategy.startswith("open"):
        rows.append(("frequency", f"{args.freq:.6g} Hz"))
    if n:
        rows += [
            ("first impact speed", f"{speeds[0]:.6f} m/s"),
            ("last impact speed", f"{speeds[-1]:.6f} m/s"),
            ("mean impact speed", f"{float(speeds.mean()):.6f} m/s"),
            ("max impact speed", f"{float(speeds.max()):.6f} m/s"),
        ]
    rows.append(("ended by", traj.end_reason.name.lower()))
    print_rows(rows)
    return EXIT_OK


def _sim_bench(args: argparse.Namespace, params: HammerParams) -> tuple[Any, float]:
    """`hammer sim --force-law bench`: numeric mode, coil transients, the bench force law."""
    from controller.simulation import BenchDrive, default_t_s, run_bench_strategy
    from estimator.bench_coils import I_MAX_A

    if args.beam:
        fail(args, "--beam: not available with --force-law bench")
    if args.current is not None and not 0.0 < args.current <= I_MAX_A:
        fail(args, f"--current {args.current}: must be in (0, {I_MAX_A:g}] A")
    drive = BenchDrive(
        current_A=I_MAX_A if args.current is None else args.current,
        gap_m=args.gap,
        position_m=0.0 if args.position is None else args.position,
        mu_r=args.mu_r,
        ms_A_per_m=args.ms,
    )
    t_s = args.t_s if args.t_s is not None else default_t_s(drive.equivalent_params(params))
    if args.impacts > 200:
        warn(args, f"the numeric bench plant takes about 0.2 s per impact: {args.impacts} impacts")
    traj = interruptible(
        args,
        lambda: run_bench_strategy(
            params, args.strategy, args.impacts, drive, t_s=t_s, freq=args.freq
        ),
    )
    return traj, t_s


def _event_log(traj: Any, args: argparse.Namespace, radius: float) -> dict[str, Any]:
    """The beams' edges, one list per beam in --beam order, and the whole event log."""
    import numpy as np

    from firmware_sim.plant import EventKind

    out: dict[str, Any] = {}
    if args.beam:
        beams = np.asarray(args.beam)
        edges = (traj.event_kinds == EventKind.BEAM_BLOCK) | (
            traj.event_kinds == EventKind.BEAM_CLEAR
        )
        x, kinds, times = traj.event_x[edges], traj.event_kinds[edges], traj.event_times[edges]
        # an edge lies r_s from its beam's centre line: the nearest beam is its own
        miss = np.abs(np.abs(x[:, None] - beams[None, :]) - radius)
        owner = np.argmin(miss, axis=1)
        out["beam_block_times"] = [
            times[(owner == b) & (kinds == EventKind.BEAM_BLOCK)].tolist()
            for b in range(beams.size)
        ]
        out["beam_clear_times"] = [
            times[(owner == b) & (kinds == EventKind.BEAM_CLEAR)].tolist()
            for b in range(beams.size)
        ]
    if args.events:
        out["events"] = [
            {"t": float(t), "kind": EventKind(k).name.lower(), "x": float(x), "v": float(v)}
            for t, k, x, v in zip(
                traj.event_times, traj.event_kinds, traj.event_x, traj.event_v, strict=True
            )
        ]
    return out


# --- hammer sweep -------------------------------------------------------------------------


def cmd_sweep(args: argparse.Namespace) -> int:
    from controller.simulation import linspace, sweep

    params = robot(args)
    if args.freq_max < args.freq_min:
        fail(args, f"--freq-max {args.freq_max} must be >= --freq-min {args.freq_min}")
    if args.avg_to < args.avg_from:
        fail(args, f"--avg-to {args.avg_to} must be >= --avg-from {args.avg_from}")
    freqs = linspace(args.freq_min, args.freq_max, args.points)
    result = interruptible(
        args,
        lambda: sweep(
            params,
            args.strategy,
            freqs,
            args.avg_from,
            args.avg_to,
            progress=progress_bar(f"sweep {args.strategy}"),
        ),
    )
    short = [f for f, ok in zip(result.freq, result.complete, strict=True) if not ok]
    if short:
        warn(args, f"{len(short)} frequencies ended before impact {args.avg_to}: {short}")
    if args.json:
        emit_json(
            {
                "freq": result.freq,
                "v_avg": result.v_avg,
                "v_avg_ideal": result.v_avg_ideal,
                "complete": result.complete,
                "strategy": args.strategy,
                "avg_from": args.avg_from,
                "avg_to": args.avg_to,
            }
        )
        return EXIT_OK
    print(f"{'freq (Hz)':>10}  {'v_avg (m/s)':>12}")
    for f, v in zip(result.freq, result.v_avg, strict=True):
        print(f"{f:>10.4g}  {'-' if v is None else f'{v:.6f}':>12}")
    ideal = result.v_avg_ideal
    print(
        f"ideal closed loop over the same impacts: {'-' if ideal is None else f'{ideal:.6f}'} m/s"
    )
    return EXIT_OK
