"""`hammer`: the command line. JSON on stdout with --json; logs and progress on stderr."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from controller.config import ROBOT_FLAGS, ConfigError, RobotConfig, robot_config
from controller.simulation import (
    BenchDrive,
    default_t_s,
    ideal_loop_summary,
    linspace,
    run_bench_strategy,
    run_strategy,
    sweep,
)
from controller.strategies import STRATEGIES
from estimator.bench_coils import I_MAX_A
from estimator.force_law import scaled_constant_force
from estimator.partial_loop import Plant, delta_t, thresholds
from firmware_sim.plant import EventKind, Trajectory

EXIT_OK = 0
EXIT_USAGE = 2


class UsageError(Exception):
    """Bad flags or values: one line on stderr, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: error: {message}")


def _number(
    kind: Callable[[str], Any], check: Callable[[Any], bool], what: str
) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a valid {kind.__name__}") from None
        if not check(value):
            raise argparse.ArgumentTypeError(f"{text!r}: must be {what}")
        return value

    parse.__name__ = kind.__name__
    return parse


def _finite(x: float) -> bool:
    return math.isfinite(x)


POSITIVE = _number(float, lambda x: _finite(x) and x > 0, "> 0")
NONNEG = _number(float, lambda x: _finite(x) and x >= 0, ">= 0")
FINITE = _number(float, _finite, "a finite number")
COUNT = _number(int, lambda n: n >= 1, ">= 1")


def _add_robot_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("physical parameters (defaults: thesis §4.1)")
    g.add_argument("--params", type=Path, metavar="FILE", help="TOML file with a [robot] section")
    g.add_argument("--k", type=FINITE, metavar="N_PER_M", help="spring constant (50)")
    g.add_argument("--e", type=FINITE, metavar="E", help="coefficient of restitution (0.9)")
    g.add_argument("--force", type=FINITE, metavar="N", help="magnetic force F_mag (1.5e-3)")
    g.add_argument("--length", type=FINITE, metavar="M", help="free length L (0.03)")
    g.add_argument("--mass", type=FINITE, metavar="KG", help="sphere mass (5.58e-4)")
    g.add_argument("--sphere-radius", type=FINITE, metavar="M", help="sphere radius (0.0025)")
    g.add_argument("--friction", type=FINITE, metavar="N", help="Coulomb friction (0)")
    g.add_argument("--mu-k", type=FINITE, metavar="MU", help="rolling-model μ_k (0.2)")
    g.add_argument(
        "--friction-model",
        choices=("coulomb", "rolling"),
        help="Coulomb friction of --friction, or thesis §5.5.1 rolling/sliding (coulomb)",
    )


def _robot(args: argparse.Namespace) -> RobotConfig:
    return robot_config(args.params, {key: getattr(args, key) for key in ROBOT_FLAGS})


def _emit_json(obj: Any) -> None:
    json.dump(obj, sys.stdout, allow_nan=False)
    sys.stdout.write("\n")


def _floats(a: np.ndarray) -> list[float]:
    return [float(x) for x in a]


def _warn(msg: str) -> None:
    print(f"hammer: warning: {msg}", file=sys.stderr)


# --- hammer sim ---------------------------------------------------------------------------


def cmd_sim(args: argparse.Namespace) -> int:
    robot = _robot(args)
    params = robot.params()
    if args.force_law == "bench":
        traj, t_s = _sim_bench(args, robot)
    else:
        if args.position is not None:
            raise UsageError("hammer sim: error: --position needs --force-law bench")
        if args.current is not None:
            params = dataclasses.replace(
                params,
                force=scaled_constant_force(
                    params.force, args.current, I_MAX_A, args.force_scaling
                ),
            )
        t_s = args.ts if args.ts is not None else default_t_s(params)
        for xb in args.beam:
            if not 0.0 <= xb <= params.length:
                raise UsageError(
                    f"hammer sim: error: --beam {xb}: must lie in the free region "
                    f"[0, L = {params.length}]"
                )
        traj = run_strategy(
            params,
            args.strategy,
            args.impacts,
            t_s=t_s,
            freq=args.freq,
            friction_model=robot.friction_model,
            beams=tuple(args.beam),
            log_events=args.events or bool(args.beam),
        )
    n = traj.impact_speeds.size
    if n < args.impacts:
        _warn(f"only {n} of {args.impacts} impacts: the run ended ({traj.end_reason.name.lower()})")
    if args.json:
        _emit_json(
            {
                "impact_times": _floats(traj.impact_times),
                "impact_velocities": _floats(traj.impact_speeds),
                "strategy": args.strategy,
                "t_s": t_s if args.strategy == "partial" else None,
                "freq": args.freq if args.strategy.startswith("open") else None,
                "end_reason": traj.end_reason.name.lower(),
                "force_law": args.force_law,
                "current_A": args.current,
                **_event_log(traj, args),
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
            ("mean impact speed", f"{float(np.mean(speeds)):.6f} m/s"),
            ("max impact speed", f"{float(np.max(speeds)):.6f} m/s"),
        ]
    rows.append(("ended by", traj.end_reason.name.lower()))
    width = max(len(r[0]) for r in rows)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")
    return EXIT_OK


def _sim_bench(args: argparse.Namespace, robot: RobotConfig) -> tuple[Trajectory, float]:
    """`hammer sim --force-law bench`: numeric mode, coil transients, the bench force law."""
    if args.beam:
        raise UsageError("hammer sim: error: --beam: not available with --force-law bench")
    if robot.friction_model != "coulomb":
        raise UsageError(
            "hammer sim: error: --friction-model rolling: --force-law bench runs the numeric "
            "plant, which has Coulomb friction only"
        )
    if args.current is not None and not 0.0 < args.current <= I_MAX_A:
        raise UsageError(
            f"hammer sim: error: --current {args.current}: must be in (0, {I_MAX_A:g}] A"
        )
    drive = BenchDrive(
        current_A=I_MAX_A if args.current is None else args.current,
        gap_m=args.gap,
        position_m=0.0 if args.position is None else args.position,
        mu_r=args.mu_r,
        ms_A_per_m=args.ms,
    )
    params = robot.params()
    t_s = args.ts if args.ts is not None else default_t_s(drive.equivalent_params(params))
    if args.impacts > 200 and sys.stderr.isatty():
        _warn(f"the numeric bench plant takes about 0.2 s per impact: {args.impacts} impacts")
    return run_bench_strategy(
        params, args.strategy, args.impacts, drive, t_s=t_s, freq=args.freq
    ), t_s


def _event_log(traj: Trajectory, args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if args.beam:
        block = traj.event_kinds == EventKind.BEAM_BLOCK
        clear = traj.event_kinds == EventKind.BEAM_CLEAR
        out["beam_block_times"] = _floats(traj.event_times[block])
        out["beam_clear_times"] = _floats(traj.event_times[clear])
    if args.events:
        out["events"] = [
            {"t": float(t), "kind": EventKind(k).name.lower(), "x": float(x), "v": float(v)}
            for t, k, x, v in zip(
                traj.event_times, traj.event_kinds, traj.event_x, traj.event_v, strict=True
            )
        ]
    return out


# --- hammer sweep -------------------------------------------------------------------------


def _progress_bar(label: str) -> Callable[[int, int], None] | None:
    if not sys.stderr.isatty():
        return None

    def show(done: int, total: int) -> None:
        filled = round(30 * done / total)
        end = "\n" if done == total else ""
        sys.stderr.write(f"\r{label} [{'#' * filled}{'.' * (30 - filled)}] {done}/{total}{end}")
        sys.stderr.flush()

    return show


def cmd_sweep(args: argparse.Namespace) -> int:
    robot = _robot(args)
    if args.freq_max < args.freq_min:
        raise UsageError(
            f"hammer sweep: error: --freq-max {args.freq_max} must be >= --freq-min {args.freq_min}"
        )
    if args.avg_to < args.avg_from:
        raise UsageError(
            f"hammer sweep: error: --avg-to {args.avg_to} must be >= --avg-from {args.avg_from}"
        )
    freqs = linspace(args.freq_min, args.freq_max, args.points)
    result = sweep(
        robot.params(),
        args.strategy,
        freqs,
        args.avg_from,
        args.avg_to,
        friction_model=robot.friction_model,
        progress=_progress_bar(f"sweep {args.strategy}"),
    )
    short = [f for f, ok in zip(result.freq, result.complete, strict=True) if not ok]
    if short:
        _warn(f"{len(short)} frequencies ended before impact {args.avg_to}: {short}")
    if args.json:
        _emit_json(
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


# --- hammer model --------------------------------------------------------------------------


def _ts_list(text: str) -> list[float]:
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


def _null(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def cmd_model(args: argparse.Namespace) -> int:
    robot = _robot(args)
    if args.ts is not None and args.v0 is None:
        raise UsageError("hammer model: error: --ts needs --v0 (the post-impact speed)")
    plant = _closed_form_plant(robot, "model")
    p = robot.params()
    doc: dict[str, Any] = ideal_loop_summary(p)
    if args.v0 is not None:
        th = thresholds(np.array(args.v0), plant)
        doc["v0"] = args.v0
        doc["t_c"] = [_null(float(getattr(th, f"t_c{i}"))) for i in range(1, 6)]
        if args.ts is not None:
            cyc = delta_t(np.array(args.ts), args.v0, plant)
            doc["ts"] = args.ts
            doc["dt"] = [_null(x) for x in cyc.dt]
            doc["case"] = [int(c) for c in cyc.case]
            doc["v_impact"] = [_null(x) for x in cyc.v_impact]
    if args.json:
        _emit_json(doc)
        return EXIT_OK
    units = {"v_res": "m/s", "x_cs": "m", "omega": "rad/s", "v0": "m/s"}
    print("ideal closed loop at resonance")
    for key in ("v_res", "t_res", "t_pos1", "t_pos2", "t_ant1", "t_ant2", "x_cs", "omega"):
        print(f"  {key:<7} {doc[key]:.9g} {units.get(key, 's')}")
    if "t_c" in doc:
        print(f"partial loop after an impact at v0+ = {args.v0:g} m/s")
        for i, t in enumerate(doc["t_c"], start=1):
            print(f"  t_c{i}    {'absent' if t is None else f'{t:.9g} s'}")
    if "ts" in doc:
        print(f"  {'t_s (s)':>12} {'case':>4} {'dt (s)':>14} {'v_impact (m/s)':>15}")
        for t, c, d, v in zip(doc["ts"], doc["case"], doc["dt"], doc["v_impact"], strict=True):
            d_txt = "-" if d is None else f"{d:.9g}"
            v_txt = "-" if v is None else f"{v:.9g}"
            print(f"  {t:>12.6g} {c:>4} {d_txt:>14} {v_txt:>15}")
    return EXIT_OK


# --- hammer estimate -----------------------------------------------------------------------


def _closed_form_plant(robot: RobotConfig, command: str) -> Plant:
    if robot.friction_model != "coulomb":
        raise UsageError(
            f"hammer {command}: error: --friction-model rolling: the closed forms cover "
            "Coulomb friction only"
        )
    p = robot.params()
    if p.friction >= p.force:
        raise UsageError(
            f"hammer {command}: error: --friction {p.friction}: must be below --force "
            f"{p.force} (the sphere never moves)"
        )
    return Plant(p.k, p.force, p.length, p.mass, p.friction)


def cmd_estimate(args: argparse.Namespace) -> int:
    from estimator.velocity import estimate_v0

    plant = _closed_form_plant(_robot(args), "estimate")
    est = estimate_v0(args.dt, args.ts, plant, spring_contact=args.spring_contact)
    doc = {"v0": est.v0, "case": est.case, "branch": est.branch, "feasible": est.feasible}
    if args.json:
        _emit_json(doc)
        return EXIT_OK
    print(f"v0+       {est.v0:.9g} m/s\ncase      {est.case}\nbranch    {est.branch}")
    print(f"feasible  {est.feasible}" + ("" if est.feasible else " (nearest feasible estimate)"))
    return EXIT_OK


# --- hammer tune-sim ------------------------------------------------------------------------


def cmd_tune_sim(args: argparse.Namespace) -> int:
    from controller import tune_sim as ts_mod

    robot = _robot(args)
    plant = robot.params()
    _closed_form_plant(robot, "tune-sim")
    if (args.force_step_at is None) != (args.force_step is None):
        raise UsageError("hammer tune-sim: error: --force-step-at and --force-step go together")
    if args.force_step_at is not None and args.force_step_at >= args.impacts:
        raise UsageError(
            f"hammer tune-sim: error: --force-step-at {args.force_step_at}: must be below "
            f"--impacts {args.impacts}"
        )
    nominal = dataclasses.replace(plant, friction=args.nominal_friction)
    t_s0 = args.ts0 if args.ts0 is not None else default_t_s(nominal)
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
    say = print if sys.stderr.isatty() else (lambda *a, **k: None)
    say("v_best: brute force over fixed t_s …", file=sys.stderr)
    v_best, ts_best = ts_mod.best_fixed_t_s(plant)
    result = ts_mod.run_tune_sim(cfg, progress=_progress_bar("tune-sim"))
    speeds = result.impact_velocities
    doc: dict[str, Any] = {
        "t_s": result.t_s,
        "impact_velocities": speeds,
        "v_best": v_best,
        "ts_best": ts_best,
        "impacts_to_99pct": ts_mod.impacts_to_fraction(speeds, v_best),
        "ideal_impacts_to_99pct": ts_mod.ideal_impacts_to_99(plant, v_best),
        "t_s0": t_s0,
        "mean_50_300": float(np.mean(speeds[49:300])) if len(speeds) >= 50 else None,
        "missed": result.missed,
        "lost": result.lost,
        "recovery": result.recovery,
    }
    if args.force_step_at is not None:
        stepped = dataclasses.replace(plant, force=plant.force * args.force_step)
        v_after, ts_after = ts_mod.best_fixed_t_s(stepped)
        back = ts_mod.impacts_to_fraction(speeds, v_after, start=args.force_step_at + 1)
        doc |= {
            "v_best_after_step": v_after,
            "ts_best_after_step": ts_after,
            "impacts_to_99pct_after_step": None if back is None else back - args.force_step_at,
        }
    if args.plot is not None:
        from controller import figures

        doc["plot"] = str(figures.tune_sim_plot(doc, args.plot))
    if args.json:
        _emit_json(doc)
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
    width = max(len(r[0]) for r in rows)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")
    return EXIT_OK


# --- hammer run ------------------------------------------------------------------------------


def cmd_run(args: argparse.Namespace) -> int:
    import asyncio

    from controller import daemon

    overrides = {dest: getattr(args, dest) for dest in daemon.RUN_FLAGS}
    cfg = daemon.load_config(args.config, overrides)
    if args.summary_json not in (None, "-"):
        target = Path(args.summary_json)
        if not target.parent.exists():
            raise UsageError(f"hammer run: error: --summary-json {target}: no such directory")
    try:
        doc = asyncio.run(
            daemon.run_daemon(
                cfg, duration_s=args.duration, impacts=args.impacts, status_line=args.status
            )
        )
    except OSError as exc:  # the Zenoh session could not open (a port taken, …)
        raise UsageError(f"hammer run: error: {exc}") from None
    daemon.write_summary(doc, args.summary_json)
    reason = str(doc["exit_reason"])
    if reason.startswith("fault") or reason.startswith("exception"):
        return 1
    return EXIT_OK


# --- hammer status / cmd ---------------------------------------------------------------------

COMMANDS = ("start", "stop", "estop", "rearm", "mode", "t_s", "status", "config")
EXIT_REFUSED, EXIT_NO_DAEMON = 1, 3


def _add_client_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--connect",
        metavar="EP",
        default="tcp/127.0.0.1:7448",
        help="the daemon's (or a router's) endpoint (tcp/127.0.0.1:7448)",
    )
    p.add_argument("--bench-id", default="bench0", metavar="ID", help="bench id (bench0)")
    p.add_argument("--timeout", type=POSITIVE, default=3.0, metavar="S", help="wait (3 s)")


def _ask(args: argparse.Namespace, name: str, value: object) -> dict[str, object] | None:
    from controller import telemetry

    if not telemetry.ENDPOINT.match(args.connect):
        raise UsageError(
            f"hammer {args.command}: error: --connect {args.connect!r}: not an endpoint"
        )
    session = telemetry.open_client(args.connect)
    try:
        return telemetry.query(session, args.bench_id, name, value, timeout_s=args.timeout)
    finally:
        session.close()  # type: ignore[no-untyped-call]


def cmd_status(args: argparse.Namespace) -> int:
    reply = _ask(args, "status", None)
    if reply is None:
        print(
            f"hammer status: no daemon answered on {args.connect} (bench {args.bench_id})",
            file=sys.stderr,
        )
        return EXIT_NO_DAEMON
    if args.json:
        print(json.dumps(reply))
        return EXIT_OK if reply.get("ok") else EXIT_REFUSED
    if not reply.get("ok"):
        print(f"hammer status: {reply.get('error')}", file=sys.stderr)
        return EXIT_REFUSED
    loop = reply.get("loop") or {}
    lat = loop.get("lateness_us") or {} if isinstance(loop, dict) else {}
    rows = [
        ("bench", args.bench_id),
        ("mode", reply.get("mode")),
        ("driving", reply.get("driving")),
        ("stopped", reply.get("stopped_reason") or "-"),
        ("impacts", reply.get("impacts")),
        ("t_s [s]", reply.get("t_s")),
        ("v_last [m/s]", reply.get("v_last")),
        ("coils off", reply.get("coils_off")),
        ("uptime [s]", reply.get("uptime_s")),
        ("lateness p50/p99 [us]", f"{lat.get('p50', 0):.0f} / {lat.get('p99', 0):.0f}"),
        ("overruns", loop.get("overruns") if isinstance(loop, dict) else None),
    ]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")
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
        print(
            f"hammer cmd: no daemon answered on {args.connect} (bench {args.bench_id})",
            file=sys.stderr,
        )
        return EXIT_NO_DAEMON
    print(json.dumps(reply))
    return EXIT_OK if reply.get("ok") else EXIT_REFUSED


# --- hammer coil / mri / buoyancy ------------------------------------------------------------


def cmd_coil(args: argparse.Namespace) -> int:
    from estimator.bench_coils import DRIVER_V, Bench, rise_time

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
        _emit_json(
            {
                k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in doc.items()
            }
        )
        return EXIT_OK
    for key, value in doc.items():
        print(f"{key:<20} {value:.6g}" if isinstance(value, float) else f"{key:<20} {value}")
    return EXIT_OK


def cmd_mri(args: argparse.Namespace) -> int:
    from estimator.magnetics import mri_force

    force, saturated = mri_force(args.b0, args.gradient, args.sphere_radius, args.mu_r, args.ms)
    doc = {"force_N": force, "saturated": saturated}
    if args.json:
        _emit_json(doc)
    else:
        print(f"force     {force:.6g} N\nsaturated {saturated}")
    return EXIT_OK


def cmd_buoyancy(args: argparse.Namespace) -> int:
    from estimator.magnetics import buoyancy

    doc = buoyancy(args.volume, args.mass, args.fluid_density)
    if args.json:
        _emit_json(doc)
    else:
        for key, value in doc.items():
            print(f"{key:<24} {value}")
    return EXIT_OK


def _add_magnet_flags(p: argparse.ArgumentParser) -> None:
    from estimator.magnetics import MS_STEEL_A_PER_M

    p.add_argument(
        "--mu-r",
        type=_number(float, lambda x: _finite(x) and x >= 1, ">= 1"),
        default=1000.0,
        metavar="X",
        help="relative permeability (1000)",
    )
    p.add_argument(
        "--ms",
        type=POSITIVE,
        default=MS_STEEL_A_PER_M,
        metavar="A_PER_M",
        help=f"saturation magnetisation ({MS_STEEL_A_PER_M:g}, bearing steel)",
    )


def _add_sphere_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sphere-radius", type=POSITIVE, default=0.0025, metavar="M")
    _add_magnet_flags(p)


# --- hammer figures / demo ----------------------------------------------------------------


def cmd_figures(args: argparse.Namespace) -> int:
    from controller import figures  # matplotlib only when a picture is wanted

    robot = _robot(args)
    for path in figures.write_all(
        robot, args.out, progress=lambda msg: print(msg, file=sys.stderr)
    ):
        print(path)
    return EXIT_OK


def cmd_demo(args: argparse.Namespace) -> int:
    from controller import figures

    robot = _robot(args)
    table, png = figures.demo(robot, args.out, args.impacts)
    print(table)
    print(f"picture: {png}")
    return EXIT_OK


# --- entry point --------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="hammer", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("sim", help="simulate one strategy on the exact plant")
    p.add_argument("--strategy", choices=STRATEGIES, default="ideal")
    p.add_argument(
        "--ts", type=POSITIVE, metavar="S", help="partial: t_s (default: ideal at resonance)"
    )
    p.add_argument("--freq", type=POSITIVE, default=7.5, metavar="HZ", help="open loop: f (7.5)")
    p.add_argument("--impacts", type=COUNT, default=1000, metavar="N")
    p.add_argument(
        "--beam",
        type=NONNEG,
        action="append",
        default=[],
        metavar="M",
        help="a laser beam at x = M (repeatable): JSON gains beam_block_times, beam_clear_times",
    )
    p.add_argument("--events", action="store_true", help="JSON gains the full event log")
    p.add_argument("--json", action="store_true", help="JSON on stdout")
    g = p.add_argument_group("force law")
    g.add_argument(
        "--force-law",
        choices=("constant", "bench"),
        default="constant",
        help="constant F_mag (exact plant), or the Table 5.1 coils with their transients "
        "(numeric plant) (constant)",
    )
    g.add_argument(
        "--current",
        type=NONNEG,
        metavar="A",
        help="coil current: bench setpoint (15), or constant F_mag scaled from 15 A",
    )
    g.add_argument(
        "--force-scaling",
        choices=("induced", "saturated"),
        default="induced",
        help="constant F_mag against --current: (I/15 A)² induced (bench), linear saturated "
        "(MRI) (induced)",
    )
    g.add_argument(
        "--position",
        type=FINITE,
        metavar="M",
        help="bench: z of the middle of the free region from the system centre (0)",
    )
    g.add_argument("--gap", type=POSITIVE, default=0.05, metavar="M", help="bench coil gap")
    _add_robot_flags(p)
    _add_magnet_flags(p)
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("sweep", help="average impact speed against driving frequency")
    p.add_argument("--strategy", choices=("partial", "open-square", "open-sine"), required=True)
    p.add_argument("--freq-min", type=POSITIVE, required=True, metavar="HZ")
    p.add_argument("--freq-max", type=POSITIVE, required=True, metavar="HZ")
    p.add_argument("--points", type=COUNT, required=True, metavar="N")
    p.add_argument(
        "--avg-from", type=COUNT, required=True, metavar="A", help="first impact (1-based)"
    )
    p.add_argument(
        "--avg-to", type=COUNT, required=True, metavar="B", help="last impact (included)"
    )
    p.add_argument("--json", action="store_true", help="JSON on stdout")
    _add_robot_flags(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser(
        "model", help="closed forms: ideal resonance, partial-loop thresholds and Δt"
    )
    p.add_argument("--v0", type=NONNEG, metavar="V", help="post-impact speed v0+, m/s")
    p.add_argument("--ts", type=_ts_list, metavar="T1,T2,…", help="switching times t_s, s")
    p.add_argument("--json", action="store_true", help="JSON on stdout")
    _add_robot_flags(p)
    p.set_defaults(func=cmd_model)

    p = sub.add_parser("estimate", help="post-impact speed v0+ from a measured Δt and t_s")
    p.add_argument("--dt", type=POSITIVE, required=True, metavar="S", help="time between impacts")
    p.add_argument("--ts", type=NONNEG, required=True, metavar="S", help="posterior switching time")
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
    p.add_argument("--json", action="store_true", help="JSON on stdout")
    _add_robot_flags(p)
    p.set_defaults(func=cmd_estimate)

    rate = _number(float, lambda x: _finite(x) and 0 <= x < 1, "in [0, 1)")
    p = sub.add_parser("tune-sim", help="the t_s tuner against the simulated plant")
    p.add_argument("--ts0", type=POSITIVE, metavar="S", help="first t_s (ideal at resonance)")
    p.add_argument("--impacts", type=COUNT, default=300, metavar="N")
    p.add_argument(
        "--timing-noise", type=NONNEG, default=0.0, metavar="S", help="σ on impact times"
    )
    p.add_argument("--lost-rate", type=rate, default=0.0, metavar="P", help="records lost")
    p.add_argument("--miss-rate", type=rate, default=0.0, metavar="P", help="impacts missed")
    p.add_argument("--force-step-at", type=COUNT, metavar="N", help="impact after which F steps")
    p.add_argument("--force-step", type=POSITIVE, metavar="RATIO", help="F changes by this ratio")
    p.add_argument("--no-laser", action="store_true", help="Δt and t_s only")
    p.add_argument(
        "--nominal-friction",
        type=NONNEG,
        default=0.0,
        metavar="N",
        help="the friction the controller is told (0: it must find it)",
    )
    p.add_argument("--seed", type=_number(int, lambda n: n >= 0, ">= 0"), default=0)
    p.add_argument("--plot", type=Path, metavar="FILE.png", help="t_s and speed per impact")
    p.add_argument("--json", action="store_true", help="JSON on stdout")
    _add_robot_flags(p)
    p.set_defaults(func=cmd_tune_sim)

    p = sub.add_parser("coil", help="the Table 5.1 bench coils: field, R, L, force at the centre")
    p.add_argument("--current", type=FINITE, default=15.0, metavar="A")
    p.add_argument(
        "--gap", type=POSITIVE, default=0.05, metavar="M", help="face-to-face gap (0.05)"
    )
    p.add_argument(
        "--energised",
        choices=("anterior", "posterior", "both-same", "both-opposite"),
        default="posterior",
    )
    p.add_argument(
        "--axis-plot", type=Path, metavar="FILE.png", help="B, dB/dz and force along the axis"
    )
    p.add_argument("--json", action="store_true", help="JSON on stdout")
    _add_sphere_flags(p)
    p.set_defaults(func=cmd_coil)

    p = sub.add_parser("mri", help="force on the saturated sphere in an MRI gradient")
    p.add_argument("--b0", type=POSITIVE, required=True, metavar="T")
    p.add_argument(
        "--gradient", type=FINITE, required=True, metavar="T_PER_M", help="40 mT/m is 0.04"
    )
    p.add_argument("--json", action="store_true", help="JSON on stdout")
    _add_sphere_flags(p)
    p.set_defaults(func=cmd_mri)

    p = sub.add_parser("buoyancy", help="density of a robot design against blood (eq. 3.13)")
    p.add_argument("--volume", type=POSITIVE, required=True, metavar="M3")
    p.add_argument("--mass", type=POSITIVE, required=True, metavar="KG")
    p.add_argument("--fluid-density", type=POSITIVE, default=1060.0, metavar="KG_PER_M3")
    p.add_argument("--json", action="store_true", help="JSON on stdout")
    p.set_defaults(func=cmd_buoyancy)

    p = sub.add_parser("run", help="the bench daemon (also installed as hammerd)")
    p.add_argument("--config", type=Path, metavar="FILE", help="daemon TOML (deploy/hammerd.toml)")
    p.add_argument("--hal", choices=("sim", "serial", "can"), help="HAL backend ([hal] backend)")
    p.add_argument("--port", metavar="PORT", help="serial: the board's port ([hal] port)")
    p.add_argument("--baud", type=COUNT, metavar="N", help="serial: baud rate ([hal] baud, 115200)")
    p.add_argument("--can-interface", metavar="NAME", help="can: python-can interface")
    p.add_argument("--can-channel", metavar="CH", help="can: channel ([hal] can_channel)")
    p.add_argument("--bitrate", type=COUNT, metavar="N", help="can: bit rate ([hal] bitrate)")
    p.add_argument("--can-log", metavar="FILE", help="can: capture every frame (.blf, .asc)")
    p.add_argument("--clock", choices=("real", "virtual"), help="[loop] clock (real)")
    p.add_argument(
        "--strategy",
        choices=("ideal", "partial", "auto", "open-square", "open-sine"),
        help="[loop] strategy",
    )
    p.add_argument("--ts", type=POSITIVE, metavar="S", help="partial: t_s; auto: the first t_s")
    p.add_argument("--freq", type=POSITIVE, metavar="HZ", help="open loop: f ([loop] freq_hz, 7.8)")
    p.add_argument("--rate", type=POSITIVE, metavar="HZ", help="loop rate ([loop] rate_hz, 1000)")
    p.add_argument("--seed", type=_number(int, lambda n: n >= 0, ">= 0"), help="[loop] seed")
    p.add_argument("--duration", type=POSITIVE, metavar="S", help="stop after S s device time")
    p.add_argument("--impacts", type=COUNT, metavar="N", help="stop after N impacts")
    p.add_argument("--summary-json", metavar="PATH|-", help="write the run summary there at exit")
    p.add_argument("--status", action="store_true", help="one live status line on stderr")
    p.add_argument("--bench-id", metavar="ID", help="[telemetry] bench_id: keys hammer/ID/…")
    p.add_argument(
        "--zenoh-listen",
        action="append",
        metavar="EP",
        help="[telemetry] listen endpoint (repeat; default tcp/127.0.0.1:7448)",
    )
    p.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="EP",
        help="[telemetry] connect endpoint, e.g. a zenohd router (repeat)",
    )
    p.add_argument(
        "--no-telemetry",
        dest="telemetry",
        action="store_const",
        const=False,
        help="no Zenoh session: no telemetry, no commands",
    )
    p.add_argument(
        "--wait-start",
        dest="autostart",
        action="store_const",
        const=False,
        help="coils off until cmd/start ([loop] autostart = false)",
    )
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("status", help="a running daemon's status, over Zenoh")
    _add_client_flags(p)
    p.add_argument("--json", action="store_true", help="the JSON reply on stdout")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("cmd", help="send one command to a running daemon, over Zenoh")
    p.add_argument("name", choices=COMMANDS, help="the command")
    p.add_argument("value", nargs="?", help="its value (JSON: a number, a string, …)")
    _add_client_flags(p)
    p.set_defaults(func=cmd_cmd)

    p = sub.add_parser("figures", help="write PNGs (and their data as JSON) of thesis figures")
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    _add_robot_flags(p)
    p.set_defaults(func=cmd_figures)

    p = sub.add_parser("demo", help="compare the strategies on the thesis parameters")
    p.add_argument("--out", type=Path, default=Path("demo-out"), metavar="DIR")
    p.add_argument("--impacts", type=COUNT, default=1000, metavar="N")
    _add_robot_flags(p)
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        code: int = args.func(args)
        return code
    except UsageError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_USAGE
    except (ConfigError, ValueError) as exc:
        print(f"hammer: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("hammer: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return EXIT_OK


def daemon_main() -> int:
    """`hammerd …` is `hammer run …`."""
    return main(["run", *sys.argv[1:]])


if __name__ == "__main__":
    sys.exit(main())
