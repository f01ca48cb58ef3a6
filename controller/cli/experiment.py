"""`hammer experiment`: the thesis' experiments as plans a daemon runs (controller/experiments/),
against a daemon over Zenoh or, with `--sim`, an in-process daemon on the sim backend in
virtual time; and `fit-friction`, friction identified from a current sweep.

Exit codes: 0 done (a step that never settled is reported, not an error), 1 the daemon
refused a step, stopped the drive or went away mid-plan (what was measured is written),
2 bad input (before anything is commanded), 3 no daemon answers, 130/143 SIGINT/SIGTERM
(the drive stopped, what was measured written).
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import math
import signal
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from controller.cli.common import (
    COUNT,
    EXIT_OK,
    POSITIVE,
    SEED,
    add_credential_flags,
    add_json_flag,
    emit_json,
    fail,
    output_dir,
    session_settings,
    warn,
)

if TYPE_CHECKING:
    from controller.config import DaemonConfig
    from controller.experiments.api import Run
    from controller.experiments.bench import Bench

EXIT_FAILED, EXIT_NO_DAEMON = 1, 3
EXIT_SIGNAL = {"SIGINT": 130, "SIGTERM": 143}
DEFAULT_OUT = Path("experiments")


def add_parsers(sub: Any) -> None:
    top = sub.add_parser(
        "experiment", help="run a plan (current sweep, frequency sweep, t_s scan) on a daemon"
    )
    plans = top.add_subparsers(dest="plan", required=True, parser_class=type(top))

    p = plans.add_parser("current-sweep", help="Fig. 5.15: the optimum frequency against I_max")
    p.add_argument(
        "--currents",
        default="5:15:11",
        metavar="A:B:N|I,I,…",
        help="the coil currents, A: N from A to B, or a list; ascending",
    )
    p.add_argument(
        "--manual-ts",
        type=int,
        default=0,
        metavar="N",
        help="also tune by hand (§5.5): N t_s values across the tuner's ± --manual-span "
        "at each current, the t_s of the highest frequency (default: 0, off)",
    )
    p.add_argument(
        "--manual-span", type=POSITIVE, default=0.3, metavar="R", help="the manual scan's ± share"
    )
    p.add_argument(
        "--coulomb-friction",
        type=POSITIVE,
        metavar="N",
        help="the Coulomb model curve's friction (default: [robot] friction, else 10 %% of "
        "F_mag at the lowest current)",
    )
    p.add_argument(
        "--mu-k", type=POSITIVE, default=0.2, metavar="MU", help="the rolling model curve's μ_k"
    )
    _add_plan_flags(p)
    p.set_defaults(func=cmd_plan)

    p = plans.add_parser("freq-sweep", help="Fig. 4.3 on the bench: speed against the drive")
    p.add_argument("--strategy", choices=("open-square", "open-sine", "partial"), required=True)
    p.add_argument("--freq-min", type=POSITIVE, required=True, metavar="HZ")
    p.add_argument("--freq-max", type=POSITIVE, required=True, metavar="HZ")
    _add_points_and_current(p)
    _add_plan_flags(p)
    p.set_defaults(func=cmd_plan)

    p = plans.add_parser("ts-scan", help="the manual tuning curve: frequency and speed against t_s")
    p.add_argument("--ts-min", type=POSITIVE, required=True, metavar="S")
    p.add_argument("--ts-max", type=POSITIVE, required=True, metavar="S")
    _add_points_and_current(p)
    _add_plan_flags(p)
    p.set_defaults(func=cmd_plan)

    p = plans.add_parser(
        "fit-friction", help="μ_k (rolling model) and a Coulomb friction from a current sweep"
    )
    p.add_argument("sweep", type=Path, metavar="CURRENT_SWEEP_JSON", help="a current-sweep.json")
    p.add_argument(
        "--out",
        type=Path,
        metavar="DIR",
        help="where fit-friction.json and .png go (default: beside the sweep)",
    )
    add_json_flag(p)
    p.set_defaults(func=cmd_fit)


def _add_points_and_current(p: argparse.ArgumentParser) -> None:
    """A sweep's number of points, and the drive current it runs at."""
    p.add_argument("--points", type=COUNT, required=True, metavar="N")
    p.add_argument(
        "--current", type=POSITIVE, metavar="A", help="the drive current (default: the daemon's)"
    )


def _add_plan_flags(p: argparse.ArgumentParser) -> None:
    from controller.network import DEFAULT_LISTEN

    g = p.add_argument_group("the step (impacts; bench time)")
    g.add_argument(
        "--settle-impacts",
        type=COUNT,
        default=20,
        metavar="N",
        help="steady when the last N frequencies vary by < 0.5 %%",
    )
    g.add_argument(
        "--measure-impacts", type=COUNT, default=30, metavar="N", help="impacts measured per step"
    )
    g.add_argument(
        "--settle-timeout",
        type=POSITIVE,
        default=60.0,
        metavar="S",
        help="a step not steady by then is reported unsettled",
    )
    g = p.add_argument_group("the daemon")
    g.add_argument(
        "--connect",
        action="append",
        metavar="EP",
        help=f"its endpoint, repeatable; default {DEFAULT_LISTEN}",
    )
    add_credential_flags(p)
    g.add_argument("--bench-id", default="bench0", metavar="ID", help="its bench id")
    g.add_argument(
        "--timeout", type=POSITIVE, default=3.0, metavar="S", help="how long a reply may take"
    )
    g.add_argument(
        "--sim", action="store_true", help="an in-process daemon on the sim backend, virtual time"
    )
    g.add_argument(
        "--config", type=Path, metavar="FILE", help="--sim: its config (as hammer run --config)"
    )
    g.add_argument("--seed", type=SEED, metavar="N", help="--sim: the device's seed")
    p.add_argument(
        "--out",
        type=Path,
        default=DEFAULT_OUT,
        metavar="DIR",
        help="where <plan>.json, .png and .mcap go",
    )
    p.add_argument(
        "--no-model", action="store_true", help="no model curves (they take seconds per point)"
    )
    add_json_flag(p)


# --- input, checked before anything is commanded ---------------------------------------------


def parse_currents(args: argparse.Namespace, text: str) -> list[float]:
    """`A:B:N` (N evenly spaced from A to B) or `I,I,…`; finite, > 0, strictly ascending."""
    try:
        if ":" in text:
            lo_s, hi_s, n_s = text.split(":")
            lo, hi, n = float(lo_s), float(hi_s), int(n_s)
            if n < 1:
                fail(args, f"--currents {text!r}: N = {n}, need >= 1")
            values = [lo] if n == 1 else [lo + (hi - lo) * i / (n - 1) for i in range(n)]
        else:
            values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        fail(args, f"--currents {text!r}: not A:B:N or a comma-separated list of currents")
    if not values:
        fail(args, f"--currents {text!r}: no currents")
    for v in values:
        if not math.isfinite(v) or v <= 0:
            fail(args, f"--currents {text!r}: {v:g} A, every current must be > 0")
    for a, b in itertools.pairwise(values):
        if b <= a:
            fail(args, f"--currents {text!r}: {b:g} A after {a:g} A, they must ascend")
    return values


def _check_drive(args: argparse.Namespace, cfg: DaemonConfig) -> None:
    """The plan's setpoints against the daemon's limits, before the first command."""
    i_max = cfg.safety.i_max_A
    currents = getattr(args, "currents_A", None) or []
    if getattr(args, "current", None) is not None:
        currents = [args.current]
    for current in currents:
        if current > i_max:
            fail(args, f"current {current:g} A: above the daemon's [safety] i_max_A = {i_max:g} A")
    if args.plan == "freq-sweep":
        for flag in ("freq_min", "freq_max"):
            f = getattr(args, flag)
            if f > 100:
                fail(args, f"--{flag.replace('_', '-')} {f:g}: must be in (0, 100] Hz")
        if args.freq_max < args.freq_min:
            fail(args, f"--freq-max {args.freq_max:g} Hz below --freq-min {args.freq_min:g} Hz")
    if args.plan == "ts-scan":
        if args.ts_max > 10:
            fail(args, f"--ts-max {args.ts_max:g}: must be in (0, 10] s")
        if args.ts_max < args.ts_min:
            fail(args, f"--ts-max {args.ts_max:g} s below --ts-min {args.ts_min:g} s")


def _setpoints(lo: float, hi: float, n: int) -> list[float]:
    return [lo] if n == 1 else [lo + (hi - lo) * i / (n - 1) for i in range(n)]


def _sim_config(args: argparse.Namespace) -> DaemonConfig:
    from controller.config import load_config

    cfg = load_config(args.config, {})
    if cfg.hal.backend != "sim":
        warn(
            args,
            f"--sim: {args.config}'s hal.backend = {cfg.hal.backend!r} is run on the sim backend",
        )
        cfg = cfg.model_copy(update={"hal": cfg.hal.model_copy(update={"backend": "sim"})})
    if args.seed is not None:
        cfg = cfg.model_copy(update={"loop": cfg.loop.model_copy(update={"seed": args.seed})})
    if cfg.coils.force_law == "bench":
        fail(
            args,
            f"--sim: {args.config}: [coils] force_law = 'bench' is not simulated by the sim "
            "device (use 'constant')",
        )
    return cfg


# --- the run --------------------------------------------------------------------------------


@contextmanager
def _signals() -> Iterator[list[str]]:
    """SIGINT and SIGTERM set a flag the plan checks between impacts (the drive is then
    stopped and the result written); the old handlers come back after."""
    caught: list[str] = []
    old = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in old:
        signal.signal(sig, lambda s, _f: caught.append(signal.Signals(s).name))
    try:
        yield caught
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _open_bench(args: argparse.Namespace, out: Path) -> tuple[Bench, Any, DaemonConfig]:
    """The bench, its recording (both closed by the caller) and the daemon's config."""
    from controller import package_version
    from controller.experiments.bench import SimBench, ZenohBench
    from controller.recording import Recorder

    mcap = out / f"{args.plan}.mcap"
    if args.sim:
        cfg = _sim_config(args)
        _check_drive(args, cfg)
        recorder = Recorder(
            mcap,
            cfg.telemetry.bench_id,
            config=cfg.model_dump(mode="json"),
            version=package_version(),
        )
        try:
            return SimBench(cfg, recorder), recorder, cfg
        except BaseException:
            recorder.close("start failed")
            raise
    from controller.cli.watch import _bench_id, _endpoints
    from controller.watch.record import RemoteRecorder

    connect = _endpoints(args)
    bench_id = _bench_id(args, args.bench_id)
    settings = session_settings(args)
    bench = ZenohBench(connect, bench_id, timeout_s=args.timeout, settings=settings)
    try:
        cfg = bench.config()
        _check_drive(args, cfg)
        return bench, RemoteRecorder(mcap, bench_id, connect, settings), cfg
    except BaseException:
        bench.close()
        raise


def _plan(args: argparse.Namespace, run: Run, cfg: DaemonConfig) -> Callable[[], None]:
    from controller.experiments import plans

    settings = plans.StepSettings(
        settle_impacts=args.settle_impacts,
        measure_impacts=args.measure_impacts,
        settle_timeout_s=args.settle_timeout,
        measure_timeout_s=max(args.settle_timeout, 10.0),
    )
    if args.plan == "current-sweep":
        return lambda: plans.current_sweep(
            run,
            args.currents_A,
            settings,
            manual_points=args.manual_ts,
            manual_span=args.manual_span,
        )
    if args.plan == "freq-sweep":
        freqs = _setpoints(args.freq_min, args.freq_max, args.points)
        if args.current is not None:
            run.set(current_A=args.current)
        return lambda: plans.freq_sweep(run, args.strategy, freqs, settings)
    t_s = _setpoints(args.ts_min, args.ts_max, args.points)
    return lambda: plans.ts_scan(run, t_s, settings, args.current)


def _steps_total(args: argparse.Namespace) -> int:
    if args.plan == "current-sweep":
        return len(args.currents_A)
    return int(args.points)


def cmd_plan(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from controller.experiments.api import Interrupted, PlanError, Run
    from controller.experiments.bench import BenchGone

    args.command = f"experiment {args.plan}"
    if args.plan == "current-sweep":
        args.currents_A = parse_currents(args, args.currents)
        if args.manual_ts < 0:
            fail(args, f"--manual-ts {args.manual_ts}: must be >= 0")
    if (args.config is not None or args.seed is not None) and not args.sim:
        fail(args, "--config and --seed are for --sim (a remote daemon has its own)")
    out = output_dir(args, "--out", args.out)
    with _signals() as caught:
        try:
            bench, recording, cfg = _open_bench(args, out)
        except BenchGone as err:
            print(f"hammer {args.command}: {err}", file=sys.stderr)
            return EXIT_NO_DAEMON
        bar = tqdm(
            total=_steps_total(args), unit="step", file=sys.stderr, disable=None, desc=args.plan
        )
        run = Run(
            bench,
            args.plan,
            out,
            stop_requested=lambda: caught[0] if caught else None,
            progress=lambda text: bar.set_postfix_str(text, refresh=False),
            on_step=lambda _step: _advance(bar),
            keep_impacts=False,
        )
        run.extra["config"] = {
            "robot": cfg.model_dump(mode="json")["robot"],
            "coils": cfg.coils.model_dump(mode="json"),
            "i_max_A": cfg.safety.i_max_A,
        }
        code = EXIT_OK
        try:
            _plan(args, run, cfg)()
        except Interrupted as why:
            run.aborted = str(why)
            code = EXIT_SIGNAL.get(str(why), 130)
            _stop_quietly(run)
        except (BenchGone, PlanError) as err:
            run.aborted = str(err)
            code = EXIT_FAILED
            if isinstance(err, PlanError):
                _stop_quietly(run)
        finally:
            bar.close()
            run.close()
            bench.close()
            _close_recording(bench, recording, run.aborted or "plan done")
        run.write()
        _figure(run)  # what was measured, before the models (seconds: a Ctrl-C ends them)
    if not args.no_model and run.steps and code == EXIT_OK:
        if sys.stderr.isatty():
            print(f"hammer {args.command}: the model curves …", file=sys.stderr)
        if args.plan == "current-sweep":
            _current_models(args, run, cfg)
        else:
            _exact_models(args, run, cfg)
        run.write()
        _figure(run)
    if run.aborted:
        print(
            f"hammer {args.command}: stopped: {run.aborted}; "
            f"{len(run.steps)} step(s) in {run.json_path}",
            file=sys.stderr,
        )
    if args.json:
        emit_json(run.result())
    else:
        _print_steps(run)
    return code


def _stop_quietly(run: Run) -> None:
    """The drive off on the way out; a daemon that is gone has its coils off already."""
    from controller.experiments.api import PlanError
    from controller.experiments.bench import BenchGone

    with contextlib.suppress(BenchGone, PlanError):  # the plan's own error is the one to report
        run.stop()


def _close_recording(bench: Bench, recording: Any, why: str) -> None:
    """The MCAP file closed; the in-process daemon's summary goes in first (a remote one
    publishes its own, which the recorder took)."""
    from controller.experiments.bench import SimBench

    if isinstance(bench, SimBench) and bench.summary is not None:
        recording.record_doc("summary", bench.summary)
    recording.close(why)


def _current_models(args: argparse.Namespace, run: Run, cfg: DaemonConfig) -> None:
    from controller.experiments.models import CurrentModels

    models = CurrentModels(cfg)
    currents = [s["current_A"] for s in run.steps]
    friction = args.coulomb_friction or models.default_coulomb_N(currents)
    run.model = models.curves(currents, friction, args.mu_k)
    run.extra["model_parameters"] = {"coulomb_friction_N": friction, "mu_k": args.mu_k}


def _exact_models(args: argparse.Namespace, run: Run, cfg: DaemonConfig) -> None:
    from controller.experiments.models import exact_drive_points

    run.model = {
        "exact": exact_drive_points(
            cfg, args.plan, run.steps, getattr(args, "strategy", "partial"), args.current
        )
    }


def _figure(run: Run) -> None:
    from controller.experiments.report import plot

    plot(run.result(), run.out / f"{run.plan}.png")


def _num(v: Any, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def _print_steps(run: Run) -> None:
    key = {"current-sweep": "current_A", "freq-sweep": "freq_hz_set", "ts-scan": "t_s_set"}[
        run.plan
    ]
    print(f"{key:>12}  settled  impacts  freq [Hz]  sd [Hz]  v [m/s]  t_s [ms]")
    for s in run.steps:
        t_s_ms = None if s["t_s"] is None else s["t_s"] * 1e3
        print(
            f"{s[key]:>12.5g}  {s['settled']!s:>7}  {s['impacts']:>7}  "
            f"{_num(s['freq_hz'], '9.4f')}  {_num(s['freq_sd_hz'], '7.4f')}  "
            f"{_num(s['v_mean'], '7.4f')}  {_num(t_s_ms, '8.3f')}"
        )
    print(f"{run.json_path}, {run.out / (run.plan + '.png')}")


# --- fit-friction ---------------------------------------------------------------------------


def cmd_fit(args: argparse.Namespace) -> int:
    from controller.experiments.fit import FitError, fit_sweep

    args.command = "experiment fit-friction"
    out = output_dir(args, "--out", args.out or args.sweep.parent)
    from tqdm import tqdm

    bar = tqdm(unit=" model curves", file=sys.stderr, disable=None, desc="fit-friction")
    try:
        result = fit_sweep(args.sweep, out, progress=lambda n: _advance(bar, n - bar.n))
    except FitError as err:
        fail(args, str(err))
    finally:
        bar.close()
    if args.json:
        emit_json(result)
    else:
        for name in ("rolling", "coulomb"):
            fit = result[name]
            lo, hi = fit["ci95"]
            print(
                f"{name:>8}: {fit['parameter']} = {fit['value']:.4g} "
                f"(95 % CI {lo:.4g} … {hi:.4g}), rms {fit['rms_hz']:.3g} Hz"
            )
        print(f"{out / 'fit-friction.json'}, {out / 'fit-friction.png'}")
    return EXIT_OK


def _advance(bar: Any, n: float = 1) -> None:
    bar.update(n)
