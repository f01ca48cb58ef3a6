"""The thesis' experiments as plans (controller/experiments/): against the in-process
simulated bench in virtual time, a sim daemon over Zenoh in real time, and the serial HIL
board; checked against the closed form and the exact simulator."""

from __future__ import annotations

import itertools
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.cli import main
from controller.config import DaemonConfig
from controller.experiments import plans
from controller.experiments.api import Run
from controller.experiments.bench import SimBench
from controller.experiments.models import (
    CurrentModels,
    closed_form_point,
    frictionless,
    simulated_point,
)
from controller.recording import read
from estimator import closed_form as cf
from estimator.params import HammerParams

HAMMER = [sys.executable, "-m", "controller.cli"]


def _closed_form_hz(current_A: float) -> float:
    """The ideal loop's frequency without friction at a current, force (I/15 A)² of 1.5 mN."""
    p = HammerParams()
    force = p.force * (current_A / 15.0) ** 2
    return 1.0 / cf.t_res(p.k, p.e, force, p.length, p.mass, 0.0)


def _experiment(*argv: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*HAMMER, "experiment", *argv], capture_output=True, text=True, timeout=timeout
    )


# --- the models ---------------------------------------------------------------------------


def test_the_closed_form_model_is_the_exact_plants_ideal_loop() -> None:
    """The no-friction curve (eqs. 4.1–4.8) against the exact plant run to steady state."""
    for current in (5.0, 15.0):
        params = CurrentModels(DaemonConfig()).params(current)
        closed = closed_form_point(frictionless(params), current)
        simulated = simulated_point(frictionless(params), current)
        assert closed.freq_hz == pytest.approx(_closed_form_hz(current), rel=1e-12)
        assert simulated.freq_hz == pytest.approx(closed.freq_hz, rel=1e-6)
        assert simulated.v == pytest.approx(closed.v, rel=1e-6)


# --- in process, virtual time -------------------------------------------------------------


def test_the_default_current_sweep_finds_the_closed_form_without_friction(tmp_path: Path) -> None:
    """Fig. 5.15 on the simulated bench, no friction: the auto tuner's optimum frequencies at
    the 11 default currents rise with I_max and are the closed form's within 1 %."""
    code = main(["experiment", "current-sweep", "--sim", "--out", str(tmp_path), "--json"])
    assert code == 0
    result = json.loads((tmp_path / "current-sweep.json").read_text())
    steps = result["steps"]
    assert [s["current_A"] for s in steps] == pytest.approx(np.linspace(5, 15, 11))
    assert all(s["settled"] and s["impacts"] == 30 for s in steps)
    freqs = [s["freq_hz"] for s in steps]
    assert all(b > a for a, b in itertools.pairwise(freqs))
    for s in steps:
        assert abs(s["freq_hz"] / _closed_form_hz(s["current_A"]) - 1) < 0.01
    # the three model curves at the same currents, friction below the closed form
    model = result["model"]
    for name in ("no_friction", "coulomb", "rolling"):
        assert [p["current_A"] for p in model[name]] == [s["current_A"] for s in steps]
    for closed, coulomb, rolling in zip(
        model["no_friction"], model["coulomb"], model["rolling"], strict=True
    ):
        assert closed["freq_hz"] == pytest.approx(_closed_form_hz(closed["current_A"]), 1e-12)
        assert coulomb["freq_hz"] < closed["freq_hz"] and rolling["freq_hz"] < closed["freq_hz"]
    assert result["model_parameters"]["mu_k"] == 0.2
    assert (tmp_path / "current-sweep.png").stat().st_size > 10_000
    assert (tmp_path / "current-sweep.mcap").stat().st_size > 10_000


def test_with_rolling_friction_the_sweep_falls_below_and_the_fit_recovers_mu_k(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "rolling.toml"
    config.write_text('[robot]\nfriction_model = "rolling"\nmu_k = 0.02\n')
    out = tmp_path / "sweep"
    argv = ["--sim", "--config", str(config), "--currents", "8:15:8", "--out", str(out)]
    assert main(["experiment", "current-sweep", *argv, "--no-model"]) == 0
    result = json.loads((out / "current-sweep.json").read_text())
    assert result["model"] == {}
    for s in result["steps"]:
        assert s["settled"]
        assert s["freq_hz"] < 0.985 * _closed_form_hz(s["current_A"])  # friction's gap
    capsys.readouterr()
    assert main(["experiment", "fit-friction", str(out / "current-sweep.json"), "--json"]) == 0
    fit = json.loads(capsys.readouterr().out)
    rolling = fit["rolling"]
    assert rolling["parameter"] == "mu_k"
    assert abs(rolling["value"] / 0.02 - 1) < 0.10
    lo, hi = rolling["ci95"]
    assert lo <= rolling["value"] <= hi and hi - lo < 0.01
    # sliding the whole way at this μ_k: a Coulomb friction of μ_k·m·g explains it as well
    mu_mg = 0.02 * HammerParams().mass * 9.80665
    assert abs(fit["coulomb"]["value"] / mu_mg - 1) < 0.10
    assert json.loads((out / "fit-friction.json").read_text()) == fit
    assert (out / "fit-friction.png").stat().st_size > 10_000


def test_freq_sweep_and_ts_scan_in_process_against_the_exact_plant(tmp_path: Path) -> None:
    """The partial loop at t_s = 1/(2f), and at each t_s: the measured frequency and speed
    beside the exact plant's from rest (the same t_s, same force)."""
    assert (
        main(
            [
                "experiment",
                "freq-sweep",
                "--sim",
                "--strategy",
                "partial",
                "--freq-min",
                "12",
                "--freq-max",
                "17",
                "--points",
                "3",
                "--current",
                "12",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    sweep = json.loads((tmp_path / "freq-sweep.json").read_text())
    assert [s["freq_hz_set"] for s in sweep["steps"]] == [12.0, 14.5, 17.0]
    for step, model in zip(sweep["steps"], sweep["model"]["exact"], strict=True):
        assert step["t_s"] == pytest.approx(1 / (2 * step["freq_hz_set"]), rel=1e-9)
        assert step["freq_hz"] == pytest.approx(model["freq_hz"], rel=1e-3)
    assert (
        main(
            [
                "experiment",
                "ts-scan",
                "--sim",
                "--ts-min",
                "0.025",
                "--ts-max",
                "0.035",
                "--points",
                "3",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    scan = json.loads((tmp_path / "ts-scan.json").read_text())
    assert [s["t_s_set"] for s in scan["steps"]] == pytest.approx([0.025, 0.03, 0.035])
    for step, model in zip(scan["steps"], scan["model"]["exact"], strict=True):
        assert step["settled"] and step["freq_hz"] == pytest.approx(model["freq_hz"], rel=1e-3)
    # the manual tuning curve peaks inside the scan, near the ideal loop's t_s (28.5 ms)
    best = max(scan["steps"], key=lambda s: s["freq_hz"])
    assert best["t_s_set"] == pytest.approx(0.03)
    # an open loop: the square drive at the frequency the plan set (its state records say)
    out = tmp_path / "open"
    # (15 s: ~2.5 impacts/s, and the microphone hears a chatter of quick rebounds as one)
    argv = ["--freq-min", "7.8", "--freq-max", "7.8", "--points", "1", "--settle-timeout", "15"]
    argv += ["--no-model", "--out", str(out)]
    assert main(["experiment", "freq-sweep", "--sim", "--strategy", "open-square", *argv]) == 0
    (step,) = json.loads((out / "freq-sweep.json").read_text())["steps"]
    assert step["impacts"] == 30 and step["freq_hz"] > 0
    states = read(out / "freq-sweep.mcap").docs("state")
    driving = [d for d in states if d["driving"]]
    assert driving and all(d["mode"] == "open-square" and d["freq_hz"] == 7.8 for d in driving)
    assert step["t_s"] is None  # no switching time in an open loop


def test_a_users_plan_in_a_few_lines(tmp_path: Path) -> None:
    """The README's own plan: the API a user writes against."""
    bench = SimBench(DaemonConfig())
    run = Run(bench, "my-plan", tmp_path)
    try:
        run.set(mode="auto", current_A=12.0)
        run.start()
        for current in (12.0, 15.0):
            run.set(current_A=current)
            settled = run.wait_steady(20)
            run.record({"current_A": current, "settled": settled, **run.measure(30).as_json()})
        run.stop()
    finally:
        run.close()
        bench.close()
    doc = json.loads((tmp_path / "my-plan.json").read_text())
    assert [s["current_A"] for s in doc["steps"]] == [12.0, 15.0]
    for s in doc["steps"]:
        assert abs(s["freq_hz"] / _closed_form_hz(s["current_A"]) - 1) < 0.01
    assert bench.summary is not None and bench.summary["coils_off_at_exit"] is True
    lines = (tmp_path / "my-plan.impacts.jsonl").read_text().splitlines()
    assert len(lines) >= 100 and all(json.loads(x)["schema"] == 1 for x in lines)


def test_manual_tuning_finds_the_tuners_t_s(tmp_path: Path) -> None:
    """§5.5 by hand beside the tuner: the t_s of the highest frequency within one scan
    step (of 5 across ±10 %) of the tuner's."""
    bench = SimBench(DaemonConfig())
    run = Run(bench, "current-sweep", tmp_path, keep_impacts=False)
    try:
        plans.current_sweep(
            run, [15.0], plans.StepSettings(measure_impacts=10), manual_points=5, manual_span=0.1
        )
    finally:
        run.close()
        bench.close()
    (step,) = run.steps
    assert len(step["manual_scan"]) == 5
    assert abs(step["manual_t_s"] - step["t_s"]) <= 0.05 * step["t_s"] + 1e-12
    assert step["manual_freq_hz"] == max(s["freq_hz"] for s in step["manual_scan"])


def test_sigint_stops_a_simulated_plan_with_the_steps_so_far(tmp_path: Path) -> None:
    argv = ["--sim", "--measure-impacts", "400", "--out", str(tmp_path), "--json"]
    plan = _plan_after_one_step(argv, tmp_path, timeout=120)
    try:
        plan.send_signal(signal.SIGINT)
        out, err = plan.communicate(timeout=60)
    finally:
        plan.kill()
    assert plan.returncode == 130, err[-2000:]
    result = json.loads(out)
    assert result["aborted"] == "SIGINT" and 1 <= len(result["steps"]) < 11
    assert json.loads((tmp_path / "current-sweep.json").read_text()) == result
    (summary,) = read(tmp_path / "current-sweep.mcap").docs("summary")
    assert summary["coils_off_at_exit"] is True
    assert "Traceback" not in err


# --- bad input: refused before anything is commanded --------------------------------------


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["current-sweep", "--currents", ""], "no currents"),
        (["current-sweep", "--currents", "15,10"], "10 A after 15 A, they must ascend"),
        (["current-sweep", "--currents", "5:16:3"], "16 A: above the daemon's [safety] i_max_A"),
        (["current-sweep", "--currents", "5,x"], "not A:B:N or a comma-separated list"),
        (
            [
                "freq-sweep",
                "--strategy",
                "open-square",
                "--freq-min",
                "0",
                "--freq-max",
                "5",
                "--points",
                "3",
            ],
            "--freq-min: '0': must be > 0",
        ),
        (
            [
                "freq-sweep",
                "--strategy",
                "partial",
                "--freq-min",
                "5",
                "--freq-max",
                "120",
                "--points",
                "3",
            ],
            "--freq-max 120: must be in (0, 100] Hz",
        ),
        (["ts-scan", "--ts-min", "0.05", "--ts-max", "0.02", "--points", "3"], "below --ts-min"),
    ],
)
def test_bad_input_is_refused_with_the_value_named(
    argv: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["experiment", *argv, "--sim", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not (tmp_path / f"{argv[0]}.json").exists()  # nothing ran


def test_fit_friction_refuses_what_is_not_a_current_sweep(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "x.json"
    for text, needle in (
        ("{", "not JSON"),
        ('{"plan": "ts-scan", "steps": []}', "plan = 'ts-scan', not a current-sweep"),
        ('{"plan": "current-sweep", "steps": [], "config": {}}', "0 settled step(s)"),
    ):
        bad.write_text(text)
        assert main(["experiment", "fit-friction", str(bad)]) == 2
        assert needle in capsys.readouterr().err
    assert main(["experiment", "fit-friction", str(tmp_path / "none.json")]) == 2
    assert "no such file" in capsys.readouterr().err


# --- over Zenoh, real time ----------------------------------------------------------------


def _plan_after_one_step(argv: list[str], out: Path, timeout: float = 60) -> subprocess.Popen[str]:
    """`hammer experiment current-sweep ARGV --no-model` as a process, once it has written
    its first step to OUT (killed if it never does)."""
    plan = subprocess.Popen(
        [*HAMMER, "experiment", "current-sweep", *argv, "--no-model"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _steps_written(out / "current-sweep.json", 1, timeout)
    except BaseException:
        plan.kill()
        plan.communicate()
        raise
    return plan


def _steps_written(path: Path, n: int, timeout: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            doc: dict[str, Any] = json.loads(path.read_text())
            if len(doc["steps"]) >= n:
                return doc
        except (OSError, ValueError):
            pass
        time.sleep(0.1)
    raise AssertionError(f"{path}: fewer than {n} steps after {timeout} s")


def test_current_sweep_over_zenoh_in_real_time_then_abort(
    hammer_daemon: Any, tmp_path: Path
) -> None:
    daemon = hammer_daemon(
        clock="real",
        strategy="auto",
        duration=300,
        config={"safety": {"i_max_A": 14.0}, "coils": {"current_A": 14.0}},
    )
    daemon.ready(timeout=120)
    link = ["--connect", daemon.endpoint, "--bench-id", daemon.bench_id]
    short = ["--settle-impacts", "8", "--measure-impacts", "10", "--settle-timeout", "15"]
    # above this daemon's i_max_A: refused before any command reaches it
    proc = _experiment("current-sweep", "--currents", "10,14.5", *link, "--out", str(tmp_path))
    assert proc.returncode == 2 and "i_max_A = 14 A" in proc.stderr
    asked = {d["name"] for d in daemon.log() if d.get("event") == "command"}
    assert asked <= {"status", "config"}  # read-only queries only
    out = tmp_path / "sweep"
    proc = _experiment(
        "current-sweep",
        "--currents",
        "8:14:4",
        *short,
        *link,
        "--out",
        str(out),
        "--json",
        "--no-model",  # the models are the in-process tests'
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout)
    assert result["aborted"] is None and result["out"] == str(out)
    steps = result["steps"]
    assert [s["current_A"] for s in steps] == [8.0, 10.0, 12.0, 14.0]
    freqs = [s["freq_hz"] for s in steps]
    assert all(b > a for a, b in itertools.pairwise(freqs))
    for s in steps:
        assert s["settled"], s
        assert abs(s["freq_hz"] / _closed_form_hz(s["current_A"]) - 1) < 0.01
    assert result["model"] == {}
    assert (out / "current-sweep.mcap").stat().st_size > 1000
    status = daemon.cmd("status")
    assert status["driving"] is False  # the plan's last step: the drive off
    # the frequency sweep over the same link: the partial loop at t_s = 1/(2f)
    sweep = tmp_path / "freq"
    argv = ["--strategy", "partial", "--freq-min", "16", "--freq-max", "17", "--points", "2"]
    proc = _experiment("freq-sweep", *argv, *short, *link, "--out", str(sweep), "--no-model")
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads((sweep / "freq-sweep.json").read_text())
    assert [s["freq_hz_set"] for s in doc["steps"]] == [16.0, 17.0]
    for s in doc["steps"]:
        assert s["impacts"] == 10 and s["t_s"] == pytest.approx(1 / (2 * s["freq_hz_set"]))
    # a plan stopped by SIGTERM mid-way: the drive off, the steps so far written, exit 143
    out = tmp_path / "aborted"
    plan = _plan_after_one_step(["--currents", "8:14:4", *short, *link, "--out", str(out)], out)
    try:
        plan.send_signal(signal.SIGTERM)
        _, err = plan.communicate(timeout=30)
    finally:
        plan.kill()
    assert plan.returncode == 143, err[-2000:]
    doc = json.loads((out / "current-sweep.json").read_text())
    assert doc["aborted"] == "SIGTERM" and 1 <= len(doc["steps"]) < 4
    status = daemon.cmd("status")
    assert status["driving"] is False and status["i_cmd_A"] == 0.0
    time.sleep(0.3)
    assert max(daemon.cmd("status")["i_ant_A"], daemon.cmd("status")["i_post_A"]) < 0.1
    # a daemon that goes away mid-plan: exit 1, the partial result written
    out = tmp_path / "gone"
    plan = _plan_after_one_step(["--currents", "8:14:4", *short, *link, "--out", str(out)], out)
    try:
        daemon.kill()
        _, err = plan.communicate(timeout=60)
    finally:
        plan.kill()
    assert plan.returncode == 1, err[-2000:]
    doc = json.loads((out / "current-sweep.json").read_text())
    assert doc["aborted"] and len(doc["steps"]) >= 1
    assert "stopped:" in err and "Traceback" not in err


def test_no_daemon_is_exit_3(tmp_path: Path) -> None:
    from controller.hil import free_port

    proc = _experiment(
        "ts-scan",
        "--ts-min",
        "0.02",
        "--ts-max",
        "0.03",
        "--points",
        "2",
        "--connect",
        f"tcp/127.0.0.1:{free_port()}",
        "--timeout",
        "1",
        "--out",
        str(tmp_path),
    )
    assert proc.returncode == 3 and "no daemon answers" in proc.stderr
    assert "Traceback" not in proc.stderr


# --- over the serial HIL link ----------------------------------------------------------------


def test_the_plans_over_the_serial_hil_link(
    hammer_board: Any, hammer_daemon: Any, tmp_path: Path
) -> None:
    board = hammer_board(link="serial")
    # the plans, not the link's timing (tests/test_link_hil.py): a board starved 101 ms by a
    # loaded 2-core machine is not what this test is about
    config = {"hal": {"link_timeout_s": 1.0}}
    daemon = hammer_daemon(board=board, strategy="auto", duration=300, config=config)
    daemon.ready(timeout=120)
    # the plans' watch starts here: a heartbeat gap while the daemon came up is not theirs
    trips_at_ready = sum(e.get("event") == "watchdog_trip" for e in board.events())
    link = ["--connect", daemon.endpoint, "--bench-id", daemon.bench_id]
    short = ["--settle-impacts", "8", "--measure-impacts", "10", "--settle-timeout", "15"]
    proc = _experiment(
        "current-sweep",
        "--currents",
        "10,15",
        *short,
        *link,
        "--out",
        str(tmp_path),
        "--json",
        "--no-model",
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    steps = json.loads(proc.stdout)["steps"]
    for s in steps:
        assert s["settled"] and abs(s["freq_hz"] / _closed_form_hz(s["current_A"]) - 1) < 0.01
    proc = _experiment(
        "ts-scan",
        "--ts-min",
        "0.0275",
        "--ts-max",
        "0.0295",
        "--points",
        "2",
        *short,
        *link,
        "--out",
        str(tmp_path),
        "--json",
        "--no-model",
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    scan = json.loads(proc.stdout)
    assert [s["t_s_set"] for s in scan["steps"]] == [0.0275, 0.0295]
    for s in scan["steps"]:
        assert s["settled"] and s["t_s"] == pytest.approx(s["t_s_set"], rel=1e-9)
    # a heartbeat gap on a loaded machine (tests/test_link_hil.py holds the link to its
    # timing) costs a plan a pause: the daemon arms the board again after every trip
    events = board.events()
    trips = [k for k, e in enumerate(events) if e.get("event") == "watchdog_trip"]
    for k in trips[trips_at_ready:]:
        modes = [e["mode"] for e in events[k + 1 :] if e.get("event") == "mode"]
        assert modes[:2] == ["off", "partial"], events[k:]


class _TrippingBench:
    """A bench whose impacts come at 10 Hz, then a watchdog trip, then 20 Hz: a scripted
    daemon for the step logic (which records and faults it sees, in what order)."""

    bench_id = "scripted"

    def __init__(self, trip_at: int) -> None:
        self.k, self.t, self.trip_at = 0, 0.0, trip_at
        self._faults: list[dict[str, Any]] = []

    def command(self, name: str, value: Any = None) -> dict[str, Any]:
        return {"ok": True, "t": self.t}

    def next_impact(self, timeout_s: float) -> dict[str, Any] | None:
        if timeout_s <= 0:  # what is queued only: nothing
            return None
        self.k += 1
        dt = 0.1 if self.k <= self.trip_at else 0.05
        self.t += dt
        if self.k == self.trip_at:  # reported a moment after the impact before it
            self._faults.append({"t": self.t - 0.01, "code": "watchdog_trip"})
        return {"seq": self.k, "t": self.t, "dt": dt, "t_s": 0.03, "v_pre": 1.0}

    def faults(self) -> list[dict[str, Any]]:
        out, self._faults = self._faults, []
        return out

    def now_s(self) -> float:
        return self.t

    def config(self) -> DaemonConfig:
        return DaemonConfig()

    def close(self) -> None:
        pass


@pytest.mark.parametrize("trip_at", [5, 15])  # while settling, while measuring
def test_a_fault_during_a_step_means_settling_and_measuring_again(
    tmp_path: Path, trip_at: int
) -> None:
    run = Run(_TrippingBench(trip_at), "scripted", tmp_path)  # type: ignore[arg-type]
    run.set(mode="partial")
    settings = plans.StepSettings(settle_impacts=8, measure_impacts=10)
    step = plans._step(run, "t_s_set", 0.03, settings)
    # the 10 Hz drive before the trip is never measured: 20 Hz, from impacts after it only
    assert step["freq_hz"] == pytest.approx(20.0) and step["impacts"] == 10
    assert step["disturbances"] == 1 and step["disturbed"] is False and step["settled"]
    assert run.faults == [{"t": pytest.approx(0.1 * trip_at - 0.01), "code": "watchdog_trip"}]
