"""Run the benchmarks; one JSON line each: {"name", "value", "unit", "baseline", "ratio", …}.

Quote medians and ratios measured in one run: the machines are shared and noisy.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from bench import armed, gil, link, power, realtime_refused, sensing, soak, start, watch
from bench.thesis_method import ideal_impact_speeds
from controller.config import LoopConfig
from controller.simulation import linspace, run_strategy, sweep
from controller.strategies import PartiallyClosedLoop
from estimator.params import HammerParams
from estimator.partial_loop import Plant, delta_t, thresholds
from firmware_sim.plant import Start, simulate_exact


def _median_time(fn: Callable[[], Any], repeats: int) -> float:
    fn()  # warm-up: compile or load the kernels
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _emit(**row: Any) -> None:
    print(json.dumps(row), flush=True)


def sim_ideal_1000() -> None:
    p = HammerParams()
    exact_s = _median_time(lambda: run_strategy(p, "ideal", 1000), repeats=7)
    t0 = time.perf_counter()
    ref = ideal_impact_speeds(p, 1000)
    ref_s = time.perf_counter() - t0
    ours = run_strategy(p, "ideal", 1000).impact_speeds
    _emit(
        name="sim_ideal_1000",
        value=exact_s,
        unit="s",
        baseline=ref_s,
        ratio=ref_s / exact_s,
        max_rel_diff_impact_speed=float(np.max(np.abs(ours / ref - 1.0))),
        goal="ratio >= 1000",
    )


def sweep_fig43() -> None:
    """The three Fig. 4.3 sweeps on the pool (both cores), beside the same sweeps in one
    thread (`kernel_s`: the bare kernel's time for the same impacts); the results must be
    bit-identical."""
    p = HammerParams()
    freqs = linspace(1.0, 20.0, 40)
    results: dict[int, list[Any]] = {}

    def run(workers: int) -> None:
        results[workers] = [
            sweep(p, strategy, freqs, 100, 1100, workers=workers)
            for strategy in ("partial", "open-square", "open-sine")
        ]

    wall = _median_time(lambda: run(2), repeats=3)
    kernel_s = _median_time(lambda: run(1), repeats=3)
    _emit(
        name="sweep_fig43",
        value=wall,
        unit="s",
        baseline=kernel_s,
        ratio=wall / kernel_s,
        kernel_s=kernel_s,
        identical=results[1] == results[2],
        detail="40 frequencies x 3 strategies x 1100 impacts (+ the ideal reference per sweep); "
        "baseline: the same in one thread",
        goal="value <= 2 s and ratio <= 0.6 (2 cores), identical",
    )


def model_dt_per_s() -> None:
    p = HammerParams()
    plant = Plant.from_params(p)
    ts = np.linspace(1e-4, 0.3, 2000)[:, None]
    v0 = np.linspace(0.0, 1.5, 1000)[None, :]
    wall = _median_time(lambda: delta_t(ts, v0, plant), repeats=5)
    n = ts.size * v0.size
    _emit(
        name="model_dt_per_s",
        value=n / wall,
        unit="evaluations/s",
        baseline=1e7,
        ratio=n / wall / 1e7,
        detail="Δt(t_s, v0+) on a 2000 x 1000 grid, all seven cases, one thread",
        goal="value >= 1e7",
    )


def model_accuracy() -> None:
    """Largest relative error of the closed forms against the exact simulator, per case,
    over seeded random plants (k 0.5–2e4 N/m, friction 0/10/45 % of F)."""
    rng = np.random.default_rng(20261213)
    worst: dict[str, float] = {}
    for _ in range(3000):
        force = rng.uniform(1e-4, 2e-2)
        hp = HammerParams(
            k=float(np.exp(rng.uniform(np.log(0.5), np.log(2e4)))),
            force=force,
            length=rng.uniform(0.003, 0.1),
            mass=float(np.exp(rng.uniform(np.log(5e-5), np.log(1e-2)))),
            friction=float(rng.choice([0.0, 0.1, 0.45])) * force,
        )
        plant = Plant.from_params(hp)
        v0 = rng.uniform(0.02, 4.0) * np.sqrt(2 * plant.a_along * plant.length)
        th = thresholds(np.array(v0), plant)
        t_s = rng.uniform(0.0, 1.2) * float(th.t_end if np.isfinite(th.t_end) else th.t_c3)
        cyc = delta_t(t_s, v0, plant)
        if int(cyc.case) == 0 or t_s <= 0:
            continue
        traj = simulate_exact(hp, PartiallyClosedLoop(t_s), 1, start=Start.after_impact(hp, v0))
        key = f"case_{int(cyc.case)}"
        err = max(
            abs(float(cyc.dt) / traj.impact_times[0] - 1),
            abs(float(cyc.v_impact) / traj.impact_speeds[0] - 1),
        )
        worst[key] = max(worst.get(key, 0.0), err)
    _emit(
        name="model_accuracy",
        value=max(worst.values()),
        unit="max relative error (Δt and impact speed)",
        baseline=1e-9,
        ratio=max(worst.values()) / 1e-9,
        per_case=dict(sorted(worst.items())),
        goal="<= 1e-9",
    )


def field_points_per_s() -> None:
    """Loop-field evaluations per second (one loop at one point), ours against magpylib's
    Circle on the same 2 × 400 Gauss–Legendre loops of the bench coils and the same points
    (they agree to ~1e-14, tests/test_magnetics.py)."""
    import magpylib as magpy

    from estimator.bench_coils import Bench
    from estimator.magnetics import loop_field

    bench = Bench()
    loops = [c.nodes(20, 20) for c in (bench.posterior, bench.anterior)]
    radii = np.concatenate([n[0] for n in loops])
    zs = np.concatenate([n[1] for n in loops])
    currents = 15.0 * np.concatenate([n[2] for n in loops])
    rng = np.random.default_rng(1)
    n_pts = 2000
    rho = rng.uniform(0.0, 0.012, n_pts)  # the bore, where the robot is
    z = rng.uniform(-0.05, 0.05, n_pts)

    def ours() -> None:
        loop_field(radii[:, None], currents[:, None], rho[None, :], z[None, :] - zs[:, None])

    collection = magpy.Collection(
        *[
            magpy.current.Circle(current=float(i), diameter=2 * float(a), position=(0, 0, float(c)))
            for a, c, i in zip(radii, zs, currents, strict=True)
        ]
    )
    obs = np.column_stack([rho, np.zeros(n_pts), z])

    def theirs() -> None:
        magpy.getB(collection, obs)

    n = radii.size * n_pts
    t_ours = _median_time(ours, repeats=5)
    t_theirs = _median_time(theirs, repeats=5)
    _emit(
        name="field_points_per_s",
        value=n / t_ours,
        unit="loop-point field evaluations/s",
        baseline=n / t_theirs,
        ratio=t_theirs / t_ours,
        detail=f"{radii.size} loops x {n_pts} points in the bore, magpylib {magpy.__version__}",
        goal="ratio >= 2",
    )


def force_law_evals_per_s() -> None:
    """The bench force law as the numeric plant calls it: the Python scalar path, and the
    compiled force + coil-state rates (BenchCoilForceLaw.evaluate) of the inner loop."""
    from controller.simulation import BenchDrive

    p = HammerParams()
    law = BenchDrive().force_law(p)
    states = np.array([3.0, 0.1, 0.0, 0.0, 3.0, 0.1])
    xs = np.linspace(-0.005, 0.03, 1000).tolist()

    def scalar() -> None:
        for x in xs:
            law.law.force_scalar(x, 15.0, 0.2)

    def evaluate() -> None:
        for x in xs:
            law.evaluate(0.0, x, 0.0, states, 1.0)

    t_scalar = _median_time(scalar, repeats=7) / len(xs)
    t_eval = _median_time(evaluate, repeats=7) / len(xs)
    _emit(
        name="force_law_evals_per_s",
        value=1.0 / t_eval,
        unit="evaluations/s (force and dz/dt, compiled)",
        baseline=1.0 / t_scalar,
        ratio=t_scalar / t_eval,
        detail="baseline: BenchForceLaw.force_scalar in pure Python (force only)",
        goal="report",
    )


def _estimator_inputs(n: int) -> tuple[Any, Any, Any, Plant]:
    from estimator.partial_loop import delta_t as dt_of

    p = Plant(50.0, 1.5e-3, 0.03, 5.58e-4)
    rng = np.random.default_rng(3)
    ts = rng.uniform(1e-3, 0.1, n)
    v0 = rng.uniform(0.0, 2.0, n)
    cyc = dt_of(ts, v0, p)
    return cyc.dt, ts, np.where(cyc.case == 1, 0, 1), p


def estimate_scalar_us() -> None:
    """One `estimate_v0` call from Python (Δt, t_s, contact flag), thesis plant."""
    from estimator.velocity import estimate_v0

    dt, ts, contact, p = _estimator_inputs(2000)
    pairs = [(float(a), float(b), bool(c)) for a, b, c in zip(dt, ts, contact, strict=True)]

    def run() -> None:
        for a, b, c in pairs:
            estimate_v0(a, b, p, spring_contact=c)

    per_call = _median_time(run, repeats=7) / len(pairs) * 1e6
    _emit(
        name="estimate_scalar_us",
        value=per_call,
        unit="µs per call (median of 7 runs of 2,000 calls)",
        baseline=20.0,
        ratio=per_call / 20.0,
        goal="value <= 20 µs",
    )


def estimate_vector_per_s() -> None:
    from estimator.velocity import estimate_v0_many

    dt, ts, contact, p = _estimator_inputs(1_000_000)
    wall = _median_time(lambda: estimate_v0_many(dt, ts, p, contact), repeats=5)
    _emit(
        name="estimate_vector_per_s",
        value=dt.size / wall,
        unit="estimates/s",
        baseline=1e6,
        ratio=dt.size / wall / 1e6,
        detail="1e6 random (t_s, v0+) on the thesis plant, all cases, both cores (prange)",
        goal="value >= 1e6",
    )


def estimate_noise_table() -> None:
    """Bias and spread of v0+ estimates when Δt carries Gaussian timing noise σ."""
    from estimator import closed_form as cf
    from estimator.partial_loop import delta_t as dt_of
    from estimator.partial_loop import thresholds as th_of
    from estimator.velocity import estimate_v0_many

    hp = HammerParams()
    p = Plant.from_params(hp)
    v_res = cf.v_res(hp.k, hp.e, hp.force, hp.length, hp.mass, 0.0)
    rng = np.random.default_rng(4)
    rows = []
    for label, v0 in (("resonance", hp.e * v_res), ("build-up", 0.5 * hp.e * v_res)):
        ts = float(th_of(np.array(v0), p).t_c3)  # the tuner's operating point
        dt = float(dt_of(ts, v0, p).dt)
        for sigma in (10e-6, 50e-6, 100e-6):
            noisy = dt + rng.normal(0.0, sigma, 100_000)
            est = estimate_v0_many(noisy, ts, p, 1)
            rel = est.v0 / v0 - 1.0
            rows.append(
                {
                    "point": label,
                    "v0": v0,
                    "t_s": ts,
                    "sigma_us": sigma * 1e6,
                    "bias_rel": float(np.mean(rel)),
                    "spread_rel": float(np.std(rel)),
                    "infeasible_share": float(np.mean(~est.feasible)),
                }
            )
    worst = max(r["spread_rel"] for r in rows)
    _emit(
        name="estimate_noise_table",
        value=worst,
        unit="largest relative spread of v0+ (σ = 100 µs)",
        baseline=None,
        ratio=None,
        rows=rows,
        goal="report",
    )


def virtual_1000_impacts_s() -> None:
    """The daemon's loop in virtual time: auto tuner, sim backend, until 1,000 impacts."""
    import asyncio

    from controller.loop import BenchLoop
    from controller.simulation import default_t_s
    from controller.strategies.online import AutoStrategy
    from controller.supervisor import SafetyLimits, Supervisor
    from controller.tuner import Tuner, TunerSettings
    from firmware_sim.device import DeviceSettings
    from firmware_sim.plant import laser_beam_x
    from hal.clock import VirtualClock
    from hal.sim import SimHal

    p = HammerParams()

    def run() -> None:
        clock = VirtualClock()
        hal = SimHal(p, clock, DeviceSettings())
        beam = laser_beam_x(p)
        strategy = AutoStrategy(Tuner(p, default_t_s(p), TunerSettings(laser_x=beam)))
        loop = BenchLoop(clock, hal, strategy, Supervisor(SafetyLimits()))
        asyncio.run(loop.run(impacts=1000))

    wall = _median_time(run, repeats=3)
    _emit(
        name="virtual_1000_impacts_s",
        value=wall,
        unit="s",
        baseline=2.0,
        ratio=wall / 2.0,
        detail="1 kHz loop, ~57 s of device time",
        goal="value <= 2 s",
    )


def loop_1khz() -> None:
    """A 20 s real-time run of the daemon with the auto tuner, telemetry on (its own summary:
    lateness and whole-process CPU), beside a plain C clock_nanosleep loop and the daemon's
    bare Python wake-up, each measured right after it under the same scheduling; one line
    per mode (normal, then SCHED_FIFO)."""
    import subprocess

    from bench.wakeup import RT_WAKE, floor, run_in_own_process
    from controller.stall_witness import steal_ms

    seconds, rate_hz, rt_priority = 20.0, 1000.0, LoopConfig().rt_priority
    for realtime in (False, True):
        refused = realtime_refused("loop_1khz") if realtime else None
        if refused is not None:
            _emit(**refused)
            continue
        argv = [sys.executable, "-m", "controller.cli", "run", "--clock", "real"]
        argv += ["--strategy", "auto", "--duration", str(seconds), "--summary-json", "-"]
        argv += ["--zenoh-listen", f"tcp/127.0.0.1:{_free_port()}", "--bench-id", "bench1k"]
        stolen0 = steal_ms()
        out = subprocess.run(
            argv + (["--realtime"] if realtime else []),
            check=True,
            capture_output=True,
            text=True,
        )
        loop = json.loads(out.stdout)["loop"]
        c = floor(seconds, rt_priority=rt_priority if realtime else 0)
        # the daemon's own wake-up with nothing in the tick: RealClock's two event-loop
        # passes, then clock_nanosleep (in real-time mode, to rt_spin_us before the deadline)
        if realtime:
            py = run_in_own_process(RT_WAKE, seconds, rt_priority)
        else:
            py = run_in_own_process("clock_nanosleep_slack1us", seconds)
        stolen = steal_ms() - stolen0
        lat = loop["lateness_us"]
        c_cpu = c.get("cpu_percent")
        goal = (
            "p99 <= max(25, c_floor p99 + 10) us, max <= 1000 us, 0 overruns; cpu_ratio <= 5"
            if realtime
            else "cpu_ratio <= 5 (lateness no worse than before)"
        )
        _emit(
            name="loop_1khz",
            realtime=realtime,
            value=lat["p99"],
            unit="us",
            baseline=c.get("p99"),
            ratio=lat["p99"] / c["p99"] if c.get("p99") else None,
            lateness_us=lat,
            overruns=loop["overruns"],
            cpu_percent=loop["cpu_percent"],
            cpu_us_per_tick=loop["cpu_percent"] / 100.0 * 1e6 / rate_hz,
            cpu_ratio=loop["cpu_percent"] / c_cpu if c_cpu else None,
            c_floor_us={k: c.get(k) for k in ("p50", "p99", "p999", "max")},
            c_floor_cpu_percent=c_cpu,
            c_floor_error=c.get("error"),
            py_floor_us={k: py[k] for k in ("p50", "p99", "p999", "max")},
            py_floor_cpu_percent=py["cpu_percent"],
            spin_us=LoopConfig(realtime=realtime).tick_spin_us,
            cpu_ratio_to_py_floor=loop["cpu_percent"] / py["cpu_percent"],
            steal_ms=stolen,  # the hypervisor's share over both runs (both CPUs)
            goal=goal,
        )


def _free_port() -> int:
    from controller.hil import free_port

    return free_port()


def wakeup_study() -> None:
    """Each way of waking the loop (bench/wakeup.py), 5 s each, and the C floor."""
    from bench.wakeup import study

    for row in study(5.0):
        _emit(name="wakeup_study", **row)


def telemetry_records_per_s() -> None:
    """Impact records through Telemetry (queue, writer thread, Zenoh) to a subscriber session
    over loopback: records/s received, and enqueue → receipt latency."""
    import socket
    import threading

    from controller.telemetry import Telemetry, open_session

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    sub_session = open_session([ep], [])
    pub_session = open_session([], [ep])
    n = 20_000
    got: list[int] = []
    done = threading.Event()

    def on_sample(sample: Any) -> None:
        got.append(time.monotonic_ns() - json.loads(sample.payload.to_bytes())["sent_ns"])
        if len(got) >= n:
            done.set()

    sub = sub_session.declare_subscriber("hammer/bench/impact", on_sample)
    tel = Telemetry(pub_session, "bench")
    time.sleep(1.0)  # the sessions find each other
    t0 = time.perf_counter()
    for k in range(n):
        tel.impact({"seq": k, "sent_ns": time.monotonic_ns(), "t": k * 0.057, "v_pre": 1.39})
        if k % 100 == 99:
            time.sleep(0.001)  # bursts of 100, as a loop would not send faster
    done.wait(60)
    wall = time.perf_counter() - t0
    received = len(got)
    tel.close()
    # latency of an isolated record (not queued behind a burst)
    got.clear()
    tel = Telemetry(pub_session, "bench")
    for k in range(300):
        before = len(got)
        tel.impact({"seq": k, "sent_ns": time.monotonic_ns()})
        deadline = time.monotonic() + 1.0
        while len(got) == before and time.monotonic() < deadline:
            time.sleep(0.0002)
    single = list(got)
    tel.close()
    sub.undeclare()
    pub_session.close()
    sub_session.close()
    lat = np.array(single, dtype=np.float64) / 1e3
    _emit(
        name="telemetry_records_per_s",
        value=n / wall,
        unit="records/s",
        baseline=None,
        ratio=None,
        sent=n,
        received=received,
        isolated_latency_us={
            "p50": float(np.percentile(lat, 50)),
            "p99": float(np.percentile(lat, 99)),
        }
        if lat.size
        else None,
        goal="report",
    )


BENCHMARKS = {
    "sim_ideal_1000": sim_ideal_1000,
    "sweep_fig43": sweep_fig43,
    "model_dt_per_s": model_dt_per_s,
    "model_accuracy": model_accuracy,
    "field_points_per_s": field_points_per_s,
    "force_law_evals_per_s": force_law_evals_per_s,
    "estimate_scalar_us": estimate_scalar_us,
    "estimate_vector_per_s": estimate_vector_per_s,
    "estimate_noise_table": estimate_noise_table,
    "virtual_1000_impacts_s": virtual_1000_impacts_s,
    "loop_1khz": loop_1khz,
    "wakeup_study": wakeup_study,
    "telemetry_records_per_s": telemetry_records_per_s,
    "fuzz_frames": lambda: _emit(**link.fuzz_frames()),
    "serial_latency": lambda: _emit(**link.serial_latency()),
    "can_link": lambda: _emit(**link.can_link()),
    "telemetry_to_page_ms": lambda: _emit(**watch.telemetry_to_page_ms()),
    "record_records_per_s": lambda: _emit(**watch.record_records_per_s()),
    "loop_1khz_record": lambda: _emit(**watch.loop_1khz_record()),
    "soak_faults": lambda: _emit(**soak.soak_faults()),
    "client_start_s": lambda: _emit(**start.client_start_s()),
    "daemon_start_s": lambda: _emit(**start.daemon_start_s()),
    "cli_virtual_1000_s": lambda: _emit(**start.cli_virtual_1000_s()),
    "cmd_calls_overruns": lambda: [_emit(**row) for row in start.cmd_calls_overruns()],
    "loop_gil_wait": lambda: _emit(**gil.loop_gil_wait()),
    "impact_to_armed": lambda: [_emit(**row) for row in armed.impact_to_armed()],
    "detector_table": lambda: [_emit(**row) for row in sensing.detector_table()],
    "direct_share": lambda: [_emit(**row) for row in power.direct_share()],
}
LONG = {"soak_faults"}  # 10 minutes: `make soak` (or `python -m bench soak_faults`)


def main(argv: list[str]) -> int:
    names = argv or [name for name in BENCHMARKS if name not in LONG]
    for name in names:
        if name not in BENCHMARKS:
            print(
                f"bench: unknown benchmark {name!r} (known: {', '.join(BENCHMARKS)})",
                file=sys.stderr,
            )
            return 2
        BENCHMARKS[name]()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
