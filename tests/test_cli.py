"""The command line: `hammer sim`, `sweep`, `model`, … contracts (JSON keys, defaults), errors
(exit 2, one line), and what a newcomer meets (help, versions, the status line)."""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from controller.cli import main
from controller.simulation import default_t_s
from estimator.params import HammerParams


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_sim_json_contract(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "sim", "--strategy", "ideal", "--impacts", "30", "--json")
    assert code == 0
    doc = json.loads(out)
    assert {"impact_times", "impact_velocities"} <= doc.keys()
    assert len(doc["impact_times"]) == len(doc["impact_velocities"]) == 30
    assert np.all(np.diff(doc["impact_times"]) > 0)


def test_sim_partial_defaults_to_ideal_t_s(capsys: pytest.CaptureFixture[str]) -> None:
    _, out, _ = run(capsys, "sim", "--strategy", "partial", "--impacts", "5", "--json")
    explicit_ts = default_t_s(HammerParams())
    _, out2, _ = run(
        capsys,
        "sim",
        "--strategy",
        "partial",
        "--impacts",
        "5",
        "--ts",
        repr(explicit_ts),
        "--json",
    )
    assert json.loads(out)["t_s"] == explicit_ts
    assert json.loads(out)["impact_times"] == json.loads(out2)["impact_times"]


def test_sim_flags_change_the_physics(capsys: pytest.CaptureFixture[str]) -> None:
    _, base, _ = run(capsys, "sim", "--impacts", "400", "--json")
    _, stiff, _ = run(capsys, "sim", "--impacts", "400", "--k", "200", "--json")
    _, friction, _ = run(capsys, "sim", "--impacts", "400", "--friction", "3e-4", "--json")
    v = [json.loads(o)["impact_velocities"][-1] for o in (base, stiff, friction)]
    assert v[1] < v[0]
    assert v[2] < v[0]


def test_sim_open_loop_frequency_matters(capsys: pytest.CaptureFixture[str]) -> None:
    outs = [
        run(capsys, "sim", "--strategy", "open-square", "--freq", f, "--impacts", "50", "--json")[1]
        for f in ("5", "7.5")
    ]
    a, b = (json.loads(o)["impact_times"] for o in outs)
    assert a != b


def test_sim_table_without_json(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "sim", "--impacts", "20")
    assert code == 0
    assert "last impact speed" in out


def test_params_file_and_flag_override(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "robot.toml"
    f.write_text("[robot]\nk = 80.0\ne = 0.8\n")
    _, from_file, _ = run(capsys, "sim", "--impacts", "10", "--params", str(f), "--json")
    _, flags, _ = run(capsys, "sim", "--impacts", "10", "--k", "80", "--e", "0.8", "--json")
    _, override, _ = run(
        capsys, "sim", "--impacts", "10", "--params", str(f), "--e", "0.9", "--k", "50", "--json"
    )
    _, default, _ = run(capsys, "sim", "--impacts", "10", "--json")
    assert json.loads(from_file) == json.loads(flags)
    assert json.loads(override) == json.loads(default)


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["sim", "--mass", "-1"], "--mass"),
        (["sim", "--e", "1.0"], "--e"),
        (["sim", "--e", "-0.1"], "--e"),
        (["sim", "--length", "0"], "--length"),
        (["sim", "--k", "abc"], "--k"),
        (["sim", "--force", "nan"], "--force"),
        (["sim", "--friction", "-1"], "--friction"),
        (["sim", "--ts", "-0.1", "--strategy", "partial"], "--ts"),
        (["sim", "--impacts", "0"], "--impacts"),
        (["sim", "--strategy", "bogus"], "--strategy"),
        (["sim", "--friction-model", "viscous"], "--friction-model"),
        (
            [
                "sweep",
                "--strategy",
                "partial",
                "--freq-min",
                "5",
                "--freq-max",
                "1",
                "--points",
                "3",
                "--avg-from",
                "1",
                "--avg-to",
                "2",
            ],
            "--freq-max",
        ),
        (
            [
                "sweep",
                "--strategy",
                "partial",
                "--freq-min",
                "1",
                "--freq-max",
                "5",
                "--points",
                "3",
                "--avg-from",
                "9",
                "--avg-to",
                "2",
            ],
            "--avg-to",
        ),
        (
            [
                "sweep",
                "--strategy",
                "ideal",
                "--freq-min",
                "1",
                "--freq-max",
                "5",
                "--points",
                "3",
                "--avg-from",
                "1",
                "--avg-to",
                "2",
            ],
            "--strategy",
        ),
        (["sim", "--params", "/nonexistent/robot.toml"], "/nonexistent/robot.toml"),
        (["sim", "--sine-freq", "3"], "--sine-freq"),
    ],
)
def test_bad_input_one_line_exit_2(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = run(capsys, *argv)
    assert code == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert needle in lines[0]
    assert "Traceback" not in err


def test_unknown_key_in_params_file_is_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "robot.toml"
    f.write_text("[robot]\nmas = 1e-3\n")
    code, _, err = run(capsys, "sim", "--params", str(f))
    assert code == 2
    assert "robot.mas" in err and "unknown key" in err


def test_bad_value_in_params_file_names_file_and_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "robot.toml"
    f.write_text("[robot]\nmass = -2.0\n")
    code, _, err = run(capsys, "sim", "--params", str(f))
    assert code == 2
    assert f"{f}: robot.mass" in err


def test_sweep_contract_and_consistency_with_sim(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(
        capsys,
        "sweep",
        "--strategy",
        "partial",
        "--freq-min",
        "8",
        "--freq-max",
        "16",
        "--points",
        "5",
        "--avg-from",
        "10",
        "--avg-to",
        "40",
        "--json",
    )
    assert code == 0
    doc = json.loads(out)
    assert {"freq", "v_avg", "v_avg_ideal"} <= doc.keys()
    assert doc["freq"] == [8.0, 10.0, 12.0, 14.0, 16.0]
    # each point is the partial loop at t_s = 1/(2f), averaged over impacts 10..40 inclusive
    _, sim_out, _ = run(
        capsys, "sim", "--strategy", "partial", "--ts", repr(1 / 32), "--impacts", "40", "--json"
    )
    v = json.loads(sim_out)["impact_velocities"]
    assert doc["v_avg"][-1] == pytest.approx(float(np.mean(v[9:40])), rel=1e-15)
    _, ideal_out, _ = run(capsys, "sim", "--strategy", "ideal", "--impacts", "40", "--json")
    vi = json.loads(ideal_out)["impact_velocities"]
    assert doc["v_avg_ideal"] == pytest.approx(float(np.mean(vi[9:40])), rel=1e-15)


def test_installed_entry_point_runs() -> None:
    exe = Path(sys.executable).with_name("hammer")
    proc = subprocess.run(
        [str(exe), "sim", "--impacts", "3", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert len(json.loads(proc.stdout)["impact_times"]) == 3
    bad = subprocess.run(
        [str(exe), "sim", "--mass", "0"], capture_output=True, text=True, timeout=120, check=False
    )
    assert bad.returncode == 2
    assert "--mass" in bad.stderr and "Traceback" not in bad.stderr
    assert math.isfinite(json.loads(proc.stdout)["impact_velocities"][0])


def test_deploy_example_params_are_the_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    example = Path(__file__).parent.parent / "deploy" / "thesis-robot.toml"
    _, from_file, _ = run(capsys, "sim", "--impacts", "20", "--params", str(example), "--json")
    _, default, _ = run(capsys, "sim", "--impacts", "20", "--json")
    assert json.loads(from_file) == json.loads(default)


def test_model_json_contract(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "model", "--json")
    assert code == 0
    doc = json.loads(out)
    keys = {"v_res", "t_res", "t_pos1", "t_pos2", "t_ant1", "t_ant2", "x_cs", "omega"}
    assert keys <= doc.keys()
    assert doc["t_res"] == pytest.approx(
        doc["t_pos1"] + doc["t_pos2"] + doc["t_ant1"] + doc["t_ant2"]
    )
    # against the simulator: the ideal loop settles at v_res with period t_res
    _, sim, _ = run(capsys, "sim", "--impacts", "300", "--json")
    times = json.loads(sim)["impact_times"]
    assert json.loads(sim)["impact_velocities"][-1] == pytest.approx(doc["v_res"], rel=1e-12)
    assert times[-1] - times[-2] == pytest.approx(doc["t_res"], rel=1e-10)


def test_model_thresholds_and_dt(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "model", "--v0", "0.3", "--ts", "0.01,0.05,0.1,0.2", "--json")
    assert code == 0
    doc = json.loads(out)
    assert len(doc["t_c"]) == 5 and all(t is not None for t in doc["t_c"])
    assert doc["ts"] == [0.01, 0.05, 0.1, 0.2]
    assert doc["case"] == [1, 2, 6, 7]
    assert len(doc["dt"]) == len(doc["v_impact"]) == 4
    assert doc["dt"][-1] == pytest.approx(doc["t_c"][4])  # case vii: Δt = t_c5
    # t_c1 is null when v0+² ≥ 2aL
    _, fast, _ = run(capsys, "model", "--v0", "1.0", "--json")
    assert json.loads(fast)["t_c"][0] is None


def test_model_friction_gives_absent_thresholds_and_case_0(
    capsys: pytest.CaptureFixture[str],
) -> None:
    code, out, _ = run(
        capsys, "model", "--friction", "7e-4", "--v0", "0.05", "--ts", "0.02,0.3", "--json"
    )
    assert code == 0
    doc = json.loads(out)
    assert doc["t_c"][4] is None  # never back on the plate under the posterior force
    assert doc["case"][1] == 0 and doc["dt"][1] is None


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["model", "--ts", "0.1"], "--t-s needs --v0"),
        (["model", "--v0", "-1"], "--v0"),
        (["model", "--v0", "0.3", "--ts", "0.1,x"], "--ts"),
        (["model", "--friction", "2e-3"], "--friction"),
        (["model", "--friction-model", "rolling"], "--friction-model"),
    ],
)
def test_model_bad_input(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and needle in err


def test_model_table(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "model", "--v0", "0.3", "--ts", "0.05")
    assert code == 0
    assert "v_res" in out and "t_c5" in out and "case" in out


def test_sim_beam_times_give_the_laser_speed(capsys: pytest.CaptureFixture[str]) -> None:
    # thesis §5.3: the beam is interrupted for t_i = 2·r_s/v; under the constant force in the
    # free region 2·r_s/t_i is exactly the mean of the speeds at the two edges
    _, out, _ = run(capsys, "sim", "--impacts", "200", "--beam", "0.015", "--events", "--json")
    doc = json.loads(out)
    assert len(doc["beam_block_times"]) == len(doc["beam_clear_times"]) == 1  # one beam
    block, clear = np.array(doc["beam_block_times"][0]), np.array(doc["beam_clear_times"][0])
    assert block.size == clear.size == 400
    speed = {e["t"]: abs(e["v"]) for e in doc["events"] if e["kind"].startswith("beam")}
    mean = np.array([(speed[b] + speed[c]) / 2 for b, c in zip(block, clear, strict=True)])
    np.testing.assert_allclose(2 * 0.0025 / (clear - block), mean, rtol=1e-9)


def test_sim_keeps_one_list_of_edges_per_beam(capsys: pytest.CaptureFixture[str]) -> None:
    beams = (0.012, 0.027)
    argv = ["sim", "--impacts", "30", "--beam", str(beams[0]), "--beam", str(beams[1])]
    _, out, _ = run(capsys, *argv, "--events", "--json")
    doc = json.loads(out)
    assert len(doc["beam_block_times"]) == len(doc["beam_clear_times"]) == 2
    edges = {e["t"]: e["x"] for e in doc["events"] if e["kind"].startswith("beam")}
    for xb, block, clear in zip(
        beams, doc["beam_block_times"], doc["beam_clear_times"], strict=True
    ):
        assert len(block) > 0 and len(block) == len(clear)
        # each edge of this beam's lists lies r_s from this beam, not the other
        for t in block + clear:
            assert abs(abs(edges[t] - xb) - 0.0025) < 1e-9
    logged = sorted(e["t"] for e in doc["events"] if e["kind"] == "beam_block")
    assert sorted(doc["beam_block_times"][0] + doc["beam_block_times"][1]) == logged


# --- the command line as a newcomer meets it ---------------------------------------------------


def _parsers() -> list[tuple[str, argparse.ArgumentParser]]:
    from controller.cli import build_parser, daemon_parser

    top = build_parser()
    found: list[tuple[str, argparse.ArgumentParser]] = [
        ("hammer", top),
        ("hammerd", daemon_parser()),
    ]
    for action in top._actions:
        if isinstance(action, argparse._SubParsersAction):
            found += sorted(action.choices.items())
    return found


def test_every_option_has_a_help_text_and_shows_its_default() -> None:
    skip = (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction)
    for name, parser in _parsers():
        text = parser.format_help()
        for action in parser._actions:
            if isinstance(action, skip):
                continue
            flag = "/".join(action.option_strings) or action.dest
            assert action.help, f"{name} {flag}: no help text"
            default = action.default
            if default not in (None, False, argparse.SUPPRESS, []):
                assert str(default) in text, f"{name} {flag}: the help does not show {default}"


@pytest.mark.parametrize("prog", ["hammer", "hammerd"])
def test_version_and_the_name_in_the_help(prog: str) -> None:
    from importlib import metadata

    exe = Path(sys.executable).parent / prog
    version = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=60)
    assert version.returncode == 0
    assert version.stdout.strip() == f"{prog} {metadata.version('magnetic-hammer')}"
    usage = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60)
    assert usage.returncode == 0 and usage.stdout.startswith(f"usage: {prog} ")


@pytest.mark.parametrize(
    "argv",
    [
        ["sim", "--freq", "0"],
        ["sim", "--freq", "1e12"],
        ["sim", "--impacts", "0"],
        [
            "sweep",
            "--strategy",
            "partial",
            "--freq-min",
            "5",
            "--freq-max",
            "1",
            "--points",
            "3",
            "--avg-from",
            "1",
            "--avg-to",
            "2",
        ],
        ["sim", "--params", "/no/such/file.toml"],
        ["model", "--k", "-5"],
        ["buoyancy", "--volume", "1e-300", "--mass", "1e300", "--json"],
    ],
)
def test_errors_are_one_line_named_after_the_command(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"hammer {argv[0]}: error: "), err


def test_the_old_flag_names_still_work(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["sim", "--strategy", "partial", "--impacts", "5", "--json"]
    _, old, _ = run(capsys, *args, "--ts", "0.03")
    _, new, _ = run(capsys, *args, "--t-s", "0.03")
    assert json.loads(old) == json.loads(new) and json.loads(new)["t_s"] == 0.03


def _policy_at_exit(argv: list[str]) -> tuple[int, int]:
    """(the scheduling policy a `hammer` command ended under, its exit code), read from
    /proc while the exited child is still unreaped."""
    proc = subprocess.Popen([sys.executable, "-m", "controller.cli", *argv])
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:  # (bounded)
            if os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOWAIT | os.WNOHANG):
                break
            time.sleep(0.01)
        stat = Path(f"/proc/{proc.pid}/stat").read_text()
        policy = int(stat[stat.rindex(")") + 2 :].split()[38])  # field 41, after the name
    finally:
        proc.kill()
        code = proc.wait(timeout=10)
    return policy, code


def test_commands_that_only_ask_run_idle_and_those_that_act_keep_normal_priority() -> None:
    from controller.cli.client import EXIT_NO_DAEMON
    from controller.hil import free_port, loopback
    from controller.telemetry import open_session

    endpoint = loopback(free_port())
    listener = open_session([endpoint], [])  # no daemon behind it: each ends with exit 3
    try:
        flags = ["--connect", endpoint, "--timeout", "0.2"]
        cases = {
            ("status",): os.SCHED_IDLE,
            ("cmd", "status"): os.SCHED_IDLE,
            ("cmd", "config"): os.SCHED_IDLE,
            ("cmd", "stop"): os.SCHED_OTHER,
            ("cmd", "estop"): os.SCHED_OTHER,
            ("cmd", "t_s", "0.03"): os.SCHED_OTHER,
            ("status", "--normal-priority"): os.SCHED_OTHER,
            ("cmd", "status", "--normal-priority"): os.SCHED_OTHER,
        }
        for words, expected in cases.items():
            assert _policy_at_exit([*words, *flags]) == (expected, EXIT_NO_DAEMON), words
        # a name after a flag is not looked for: taken to act (the flag's value may be "status")
        late = ["cmd", "--bench-id", "status", "stop", *flags]
        assert _policy_at_exit(late) == (os.SCHED_OTHER, EXIT_NO_DAEMON)
        # main() given its argv by a caller (a test, a tool) leaves the caller's scheduling be
        code = f"from controller.cli import main; main(['status', *{flags!r}]); import os; "
        code += "print(os.sched_getscheduler(0))"
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
        assert done.stdout.split() == [str(os.SCHED_OTHER).encode()], done
    finally:
        listener.close()  # type: ignore[no-untyped-call]


def test_status_rounds_to_sensible_digits() -> None:
    from controller.cli.client import status_rows

    reply = {
        "ok": True,
        "mode": "auto",
        "driving": True,
        "stopped_reason": None,
        "impacts": 12,
        "t_s": 0.028612345678,
        "v_last": 1.23456789,
        "coils_off": False,
        "uptime_s": 3.14159,
        "loop": {"lateness_us": {"p50": 27.4, "p99": 151.2}, "overruns": 0},
        "device": {"name": "firmware_sim", "protocol_version": 1},
    }
    rows = dict(status_rows(reply, "bench0"))
    assert rows["t_s [ms]"] == "28.612" and rows["v_last [m/s]"] == "1.235"
    assert rows["uptime [s]"] == "3.1" and rows["lateness p50/p99 [us]"] == "27 / 151"
    assert rows["protocol version"] == "1"


def _terminal(text: str) -> list[str]:
    """What a terminal shows after `text`: \\r returns to the line's start, ESC[K clears to its
    end, \\n starts a new line."""
    lines, col = [""], 0
    k = 0
    while k < len(text):
        if text.startswith("\x1b[K", k):
            lines[-1] = lines[-1][:col]
            k += 3
            continue
        ch = text[k]
        if ch == "\r":
            col = 0
        elif ch == "\n":
            lines.append("")
            col = 0
        else:
            line = lines[-1]
            lines[-1] = line[:col] + ch + line[col + 1 :]
            col += 1
        k += 1
    return lines


def test_the_status_line_and_the_log_lines_do_not_overwrite_each_other() -> None:
    import io

    from controller.service import StatusLine

    stream = io.StringIO()
    status = StatusLine(stream)
    status.log("start")
    status.show("impacts     1  v_last  0.100 m/s")
    status.log("a much longer log line than the status line that was drawn before it")
    status.show("impacts     2")  # shorter than the last one: nothing of it may remain
    status.log("fault")
    status.end()
    status.log("stop")
    assert _terminal(stream.getvalue()) == [
        "start",
        "a much longer log line than the status line that was drawn before it",
        "fault",
        "impacts     2",
        "stop",
        "",
    ]


def test_an_import_that_a_ctrl_c_broke_is_the_interrupt_not_a_traceback() -> None:
    """A C extension's import can swallow the KeyboardInterrupt and fail with an ImportError
    of its own (numpy's datetime capsule, seen once in CI): after a SIGINT that is exit 130;
    an ImportError with no SIGINT before it stays an error."""
    import os
    import signal

    from controller.cli import EXIT_INTERRUPTED, _guarded

    def broken_by_ctrl_c() -> int:
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)  # (the handler runs here)
        except KeyboardInterrupt:
            raise ImportError("PyCapsule_Import could not import module 'datetime'") from None
        return 0

    def broken() -> int:
        raise ImportError("no module named nothing")

    before = signal.getsignal(signal.SIGINT)
    try:
        assert _guarded("hammer", broken_by_ctrl_c) == EXIT_INTERRUPTED
        with pytest.raises(ImportError, match="nothing"):
            _guarded("hammer", broken)
    finally:
        signal.signal(signal.SIGINT, before)


def test_a_ctrl_c_raised_inside_a_callback_is_delivered_again_not_lost() -> None:
    """A SIGINT handled inside a weakref callback (as an import lock's, while numba loads: a
    clean-clone run lost one so, and the daemon ran on): the interrupt, exit 130, and no
    "Exception ignored" traceback. In a child: the handlers are the process's."""
    code = """if True:
        import gc, signal, sys, time, weakref
        from controller.cli import _guarded

        class Thing:
            pass

        def run():
            def callback(ref):
                signal.raise_signal(signal.SIGINT)
                sum(range(1000))  # (the handler runs here, inside the callback)
            thing = Thing()
            keep = weakref.ref(thing, callback)
            del thing
            gc.collect()
            time.sleep(0.2)
            return 0

        sys.exit(_guarded("hammer", run))
    """
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 130 and "interrupted" in done.stderr, done
    assert "Traceback" not in done.stderr and "Exception ignored" not in done.stderr, done


def _modules_after(probe: str) -> set[str]:
    """The modules a fresh interpreter holds after running `probe`."""
    code = f"import sys; {probe}; print(sorted(sys.modules))"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    return set(json.loads(run.stdout.replace("'", '"')))


def test_the_command_line_loads_no_numerics_before_a_command_needs_them() -> None:
    """`hammer status` and `hammer cmd` start in tenths of a second (bench client_start_s):
    the parsers of every family, and the numba cache check every command makes first, load
    without numpy, scipy, numba or zenoh, nor the package's metadata (importlib.metadata,
    20-40 ms: `--version` looks it up when asked) or tempfile (with random and shutil)."""
    loaded = _modules_after(
        "import controller.cli.app as a; a.ensure_writable_cache(); a.build_parser()"
    )
    refused = {"numpy", "scipy", "numba", "zenoh", "matplotlib", "importlib.metadata", "tempfile"}
    assert not refused & loaded


def test_a_daemon_that_records_nothing_loads_no_mcap() -> None:
    """The recorder (mcap's reader and writer, 20 ms) loads with `--record` only."""
    loaded = _modules_after("import controller.daemon")
    assert "controller.daemon" in loaded and not {"mcap", "controller.recording"} & loaded
