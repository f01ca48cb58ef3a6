"""A daemon you can leave running: each finding of the hostile and clumsy trials (issue 16),
numbered as there, tested on the sim backend and over the HIL links."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from controller.cli import main
from controller.config import load_config
from controller.daemon import run_daemon
from controller.telemetry import open_client
from firmware_sim import protocol as p

REPO = Path(__file__).resolve().parents[1]
HAMMER = [sys.executable, "-m", "controller.cli"]


def _raw_query(endpoint: str, key: str, payload: bytes, timeout: float = 5.0) -> list[str]:
    """A query with any payload at all; the replies' texts."""
    session = open_client(endpoint)
    try:
        replies = session.get(key, payload=payload, timeout=timeout)
        return [r.ok.payload.to_bytes().decode() for r in replies if r.ok is not None]
    finally:
        session.close()  # type: ignore[no-untyped-call]


# --- 1, 2, 9. commands: sized, parsed off the loop, one reply each; one daemon per bench id --


@pytest.mark.realtime  # a real-clock loop that must not stall: judged against the host's stalls
def test_1_2_9_hostile_commands_get_one_reply_and_never_reach_the_tick(
    hammer_daemon: Any,
) -> None:
    daemon = hammer_daemon(clock="real", strategy="partial", duration=60)
    daemon.ready(timeout=120)
    base = f"hammer/{daemon.bench_id}/cmd/"
    huge = json.dumps({"value": list(range(10**6))}).encode()  # 7.9 MB
    for key, payload, needle in (
        ("t_s", huge, "refused unread"),
        ("mode", json.dumps({"value": "x" * 10_000_000}).encode(), "refused unread"),
        ("t_s", b'{"value": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "refused unread"),
        ("t_s", b'{"value": ' + b"9" * 5000 + b"}", "refused unread"),
        ("t_s", b'{"value": ' + b"[" * 1900 + b"]" * 1900 + b"}", "nested too deep"),
        ("t_s", b'{"value": ' + b"9" * 4000 + b"}", "finite number"),
        ("mode", b"\xff\xfe", "not JSON"),
        ("x" * 5000, b"", "unknown command"),
    ):
        t0 = time.monotonic()
        replies = _raw_query(daemon.endpoint, base + key, payload)
        assert len(replies) == 1, (key[:10], payload[:20], replies)
        doc = json.loads(replies[0])
        assert doc["ok"] is False and needle in doc["error"], doc
        assert len(replies[0]) < 300  # the value is never echoed back
        assert time.monotonic() - t0 < 3.0
    assert daemon.cmd("status")["ok"]  # and it takes ordinary commands still
    # 9: a second daemon on the same bench id, on the same network, refuses to start
    twin = hammer_daemon(
        clock="real", strategy="ideal", bench_id=daemon.bench_id, zenoh_connect=[daemon.endpoint]
    )
    code = twin.wait(timeout=120)
    assert code == 2 and f"bench id {daemon.bench_id!r} is held by another daemon" in twin.tail()
    daemon.signal(signal.SIGTERM)
    rc, doc = daemon.finish(timeout=60)
    assert rc == 0, daemon.tail()
    assert not [f for f in doc["faults"] if f["code"] == "watchdog_trip"], doc["faults"]
    assert doc["loop"]["lateness_us"]["max"] < 50_000, doc["loop"]  # no 97 ms stall
    log_bytes = sum(len(line) for line in daemon.lines("stderr"))
    assert log_bytes < 100_000, log_bytes  # (35 MB once: the values were logged)
    refused = [d for d in daemon.log() if d.get("event") == "command refused"]
    assert len(refused) >= 8


# --- 4. signals are honoured in every phase ---------------------------------------------------


def test_4_sigterm_while_the_link_opens_ends_at_once_with_a_summary(hammer_daemon: Any) -> None:
    daemon = hammer_daemon(
        hal="serial",
        clock="real",
        port="/dev/no-such-board",
        telemetry=False,
        config={"hal": {"open_timeout_s": 60.0}},
    )
    daemon.wait_for(lambda d: d.get("event") == "start", 60.0, "the start record")
    time.sleep(0.5)
    t0 = time.monotonic()
    daemon.signal(signal.SIGTERM)
    rc, doc = daemon.finish(timeout=10)
    assert time.monotonic() - t0 < 1.0
    assert rc == 0 and doc["exit_reason"] == "signal SIGTERM" and doc["impacts"] == 0


def test_4_sigterm_during_the_warm_up_and_sighup_mid_run(hammer_daemon: Any) -> None:
    early = hammer_daemon(clock="real", strategy="auto", duration=60, telemetry=False)
    early.wait_for(lambda d: d.get("event") == "start", 60.0, "the start record")
    t0 = time.monotonic()
    early.signal(signal.SIGTERM)  # the warm-up (compiling, loading) is under way
    rc, doc = early.finish(timeout=10)
    assert time.monotonic() - t0 < 1.0 and rc == 0 and doc["exit_reason"] == "signal SIGTERM"
    late = hammer_daemon(clock="real", strategy="partial", duration=60, telemetry=False)
    late.ready(timeout=120)
    time.sleep(1.0)
    late.signal(signal.SIGHUP)  # the terminal went away: a clean stop, coils off
    rc, doc = late.finish(timeout=10)
    assert rc == 0 and doc["exit_reason"] == "signal SIGHUP" and doc["coils_off_at_exit"]


def _mapped(pid: int, name: str, timeout_s: float = 60.0) -> None:
    """Until the process has `name` (a shared library's path part) mapped: its imports are
    that far along."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError):
            if name in Path(f"/proc/{pid}/maps").read_text():
                return
        time.sleep(0.005)
    raise AssertionError(f"pid {pid}: {name} not loaded within {timeout_s} s")


# the signal lands inside our imports (numpy's, then numba's extension loading), not inside
# the interpreter's own start-up (site), where no program can catch it: a fixed delay of
# 50 ms landed there once on a loaded machine
@pytest.mark.parametrize("loading", ["_multiarray_umath", "numba/_helperlib"])
def test_4_sigint_while_loading_is_no_traceback(loading: str) -> None:
    proc = subprocess.Popen(
        [*HAMMER, "run", "--clock", "virtual", "--duration", "600", "--no-telemetry"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _mapped(proc.pid, loading)
    finally:
        proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert "Traceback" not in err, err
    # interrupted while loading (130, or -2 when the interpreter itself ends by the signal),
    # or a clean stop once the loop had its handlers
    assert proc.returncode in (0, 130, -signal.SIGINT), err


def test_4_sigint_ends_a_long_offline_run_within_a_second() -> None:
    proc = subprocess.Popen(
        [*HAMMER, "sim", "--impacts", "10000000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(4.0)  # in the compiled kernel by now
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert time.monotonic() - t0 < 1.0 and proc.returncode == 130, err
    assert err.strip() == "hammer sim: interrupted"


# --- 5. the tuner takes any t_s the config accepts ----------------------------------------------


def _virtual_auto(t_s: float | None) -> dict[str, Any]:
    overrides = {"clock": "virtual", "strategy": "auto", "telemetry": False, "t_s": t_s}
    cfg = load_config(None, overrides)
    return asyncio.run(run_daemon(cfg, duration_s=20.0, impacts=None))


def test_5_auto_from_any_first_t_s_reaches_the_default_run() -> None:
    reference = _virtual_auto(None)["v_avg_last100"]
    for t_s in (0.001, 0.4, 1.0, 10.0):  # 0.4 s and above divided by zero
        doc = _virtual_auto(t_s)
        assert doc["exit_reason"] == "duration", (t_s, doc["exit_reason"])
        assert doc["v_avg_last100"] >= 0.999 * reference, (t_s, doc["v_avg_last100"])


# --- 6. the unit starts under its sandbox -------------------------------------------------------


def _can_make_read_only_mounts() -> str | None:
    """Why the sandbox test cannot run here (None: it can)."""
    if os.geteuid() != 0:
        return "needs root for a mount namespace (CI runs as root)"
    if shutil.which("unshare") is None:
        return "no unshare(1) here"
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True, timeout=30)
    return None if probe.returncode == 0 else "unshare -m is not permitted here"


def test_6_hammerd_reaches_ready_with_its_tree_and_home_read_only(tmp_path: Path) -> None:
    why = _can_make_read_only_mounts()
    if why is not None:
        if os.environ.get("CI") == "true":
            pytest.fail(f"the sandbox test must run in CI: {why}")
        pytest.skip(why)
    hammerd = Path(sys.executable).parent / "hammerd"
    home = Path.home()
    ro = " && ".join(f"mount --bind {d} {d} && mount -o remount,bind,ro {d}" for d in (REPO, home))
    script = (
        f"{ro} && ! touch {REPO}/.probe 2>/dev/null && exec {hammerd} --clock virtual "
        "--strategy ideal --impacts 20 --no-telemetry --summary-json -"
    )
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["TMPDIR"] = str(tmp_path)  # a cold cache: everything compiles under the sandbox
    proc = subprocess.run(
        ["unshare", "-m", "sh", "-c", script],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
        check=False,
    )
    assert "no locator available" not in proc.stderr
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert '"event": "ready"' in proc.stderr
    assert json.loads(proc.stdout)["impacts"] == 20
    assert any(tmp_path.glob("magnetic-hammer-numba-*/**/*.nbi"))  # it cached there


# --- 7. faults reach the log when they happen -------------------------------------------------


def test_7_a_fault_is_logged_when_it_happens(hammer_daemon: Any) -> None:
    daemon = hammer_daemon(clock="real", strategy="partial", duration=60)
    daemon.ready(timeout=120)
    time.sleep(0.5)
    assert daemon.cmd("estop")["ok"]
    replied = time.monotonic_ns()  # from the reply: opening a session is not the log's delay
    record = daemon.wait_for(
        lambda d: d.get("event") == "fault" and d.get("code") == "estop", 2.0, "the estop record"
    )
    assert record["level"] == "error" and record["stops"] is True
    assert (record["_host_ns"] - replied) / 1e9 < 0.5  # not at exit, 12 s later
    assert daemon.running


# --- 8. late joiners get the history ------------------------------------------------------------


def test_8_a_subscriber_started_after_200_impacts_receives_all_of_them(
    hammer_daemon: Any, hammer_telemetry: Any
) -> None:
    daemon = hammer_daemon(clock="virtual", strategy="ideal", duration=400.0)
    early = daemon.telemetry
    early.wait_for(lambda t: len(t.impacts()) >= 200, 120.0, "200 impacts")
    late = hammer_telemetry(daemon)  # joins now, with the daemon running on
    late.wait_for(lambda t: len(t.impacts()) >= 200, 10.0, "the first 200 impacts, late")
    assert [r["seq"] for r in late.impacts()[:200]] == list(range(1, 201))
    _, doc = daemon.finish(timeout=120)
    late.wait_for(lambda t: len(t.impacts()) >= doc["impacts"], 10.0, "every impact")
    assert [r["seq"] for r in late.impacts()] == list(range(1, doc["impacts"] + 1))
    assert late.misses == 0 and early.misses == 0


def test_8_five_late_joiners_each_get_the_history_from_the_first_impact(
    hammer_daemon: Any, hammer_telemetry: Any
) -> None:
    """zenoh-ext 1.10.2 raced a second query (late-publisher detection, recovery) against a
    late joiner's initial one, and a live record that came between their ends dropped the
    history: 2 of 6 joins began at seq 634 or 887 (controller/telemetry.py,
    declare_records_subscriber). Five joins into one fast virtual-time run: all from seq 1."""
    daemon = hammer_daemon(clock="virtual", strategy="ideal", duration=400.0)
    daemon.telemetry.wait_for(lambda t: len(t.impacts()) >= 200, 120.0, "200 impacts")
    firsts = []
    for _ in range(5):
        late = hammer_telemetry(daemon)
        late.wait_for(lambda t: len(t.impacts()) >= 200, 10.0, "200 impacts, late")
        firsts.append([r["seq"] for r in late.impacts()[:3]])
    assert firsts == [[1, 2, 3]] * 5, firsts
    daemon.terminate()


# --- 10. paths, params and flags, checked before the work -------------------------------------


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["run", "--clock", "virtual", "--summary-json", "/proc/x.json"], "--summary-json"),
        (["figures", "--out", "/proc/f"], "--out /proc/f"),
        (["figures", "--out", "README.md"], "not a directory"),
        (["tune-sim", "--plot", "/proc/x.png"], "--plot"),
        (["tune-sim", "--plot", "docs"], "docs: a directory"),
        (["coil", "--axis-plot", "/proc/x.png"], "--axis-plot"),
        (["status", "--bench-id", ""], "--bench-id"),
        (["run", "--strategy", "open-square", "--t-s", "0.03"], "--t-s"),
        (["run", "--wait-start", "--no-telemetry"], "--wait-start"),
        (["sim", "--strategy", "ideal", "--t-s", "0.03"], "--t-s"),
        (["sim", "--sphere-radius", "1"], "--sphere-radius"),
    ],
)
def test_10_bad_paths_and_contradictions_stop_before_the_work(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    t0 = time.monotonic()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err, err
    assert time.monotonic() - t0 < 5.0  # refused up front, not after a run


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("k = 5\n[robot]\n", "k: unknown section or key"),
        ("[robot]\nk = true\n", "robot.k = True: must be a number"),
        ("[robot]\nk = '50'\n", "must be a number"),
        ("[robot]\nmass = 5.58e-4\nspeed = 2\n", "robot.speed: unknown key"),
        ("[robo]\nk = 50.0\n", "robo: unknown section or key"),
    ],
)
def test_10_params_files_are_as_strict_as_configs(
    text: str, needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "robot.toml"
    path.write_text(text)
    for argv in (["model", "--params", str(path)], ["run", "--config", str(path)]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert needle in err and str(path) in err, err


def test_10_a_binary_params_file_is_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "robot.toml"
    path.write_bytes(b"\xff\xfe\x00binary")
    assert main(["model", "--params", str(path)]) == 2
    assert f"{path}: not a text file" in capsys.readouterr().err


# --- 11. a safety stop stays latched across restarts ------------------------------------------


def test_11_a_safety_stop_is_latched_until_an_operator_rearms(
    tmp_path: Path, hammer_daemon: Any
) -> None:
    latch = tmp_path / "latch.json"
    hot = {"safety": {"i2t_limit_A": 5.0, "thermal_tau_s": 1.0, "latch_file": str(latch)}}
    first = hammer_daemon(clock="virtual", strategy="partial", duration=60, config=hot)
    rc, doc = first.finish(timeout=120)
    assert rc == 1 and doc["exit_reason"] == "fault: i2t" and doc["coils_off_at_exit"]
    assert json.loads(latch.read_text())["code"] == "i2t"
    # restarted (as systemd would) with autostart on: it must not drive
    again = hammer_daemon(clock="real", strategy="partial", duration=60, config=hot)
    again.ready(timeout=120)
    time.sleep(0.5)
    status = again.cmd("status")
    assert status["stopped_reason"] == "latched" and status["driving"] is False
    assert status["coils_off"] is True and "i2t" in status["faults"][0]["detail"]
    reply = again.cmd("start")
    assert reply["ok"] is False and "rearm" in reply["error"]
    assert again.cmd("rearm")["ok"] and not latch.exists()
    assert again.cmd("start") == {"schema": 1, "ok": True, "driving": True}
    assert again.running


# --- 3. the tick never waits on the link -------------------------------------------------------


def test_3_commands_are_pipelined_over_a_slow_link(hammer_board: Any, hammer_daemon: Any) -> None:
    """Every frame to the host held 30 ms: an ack awaited inside the tick (up to 4 × 20 ms)
    stopped the heartbeats past the 50 ms watchdog (109 overruns, trips); now the tick hands
    commands to the link and goes on."""
    board = hammer_board(link="serial", delay_ms=30.0)
    daemon = hammer_daemon(board=board, strategy="auto", duration=6.0, telemetry=False)
    rc, doc = daemon.finish(timeout=120)
    assert rc == 0 and doc["exit_reason"] == "duration", doc["faults"]
    trips = [e for e in board.events() if e.get("event") == "watchdog_trip"]
    assert trips == [], trips
    assert doc["impacts"] >= 50
    # a tick that waited for one ack would be ≥ 30 ms late
    assert doc["loop"]["lateness_us"]["max"] < 25_000, doc["loop"]
    assert not [f for f in doc["faults"] if f["code"] == "unacked"]
    # every impact reached the host 30 ms late: a new t_s came after its cycle's switch
    # unless the tuner had that t_s above the latency (the rule itself: test_link_hil.py)
    armed = doc["impact_to_armed"]
    assert armed["n"] >= doc["impacts"] - 2 and armed["p50_ms"] >= 30.0, armed
    assert armed["n"] // 2 < armed["stale_t_s_cycles"] <= armed["n"], armed


def test_3_a_silent_board_is_lost_within_link_timeout_and_a_tick(
    hammer_board: Any, hammer_daemon: Any
) -> None:
    """auto sends a command after every impact: one that awaited its ack inside the tick held
    up the silence check too (lost after 230–261 ms with link_timeout_s = 0.1)."""
    board = hammer_board(link="serial")
    daemon = hammer_daemon(board=board, strategy="auto", duration=60, telemetry=False)
    board.wait_for(lambda d: d.get("mode") == "partial", 60.0, "the partial reflex")
    time.sleep(1.0)
    stop_ns = time.monotonic_ns()
    board.signal(signal.SIGSTOP)  # the port stays open, nothing comes
    try:
        rc, doc = daemon.finish(timeout=30)
    finally:
        board.signal(signal.SIGCONT)
    lost = next(f for f in doc["faults"] if f["code"] == "link_lost")
    silent_s = lost["t"] - board.device_s(stop_ns)
    # the timeout runs from the last frame, which came at most one heartbeat ack (5 ms) before
    assert 0.1 - 0.006 <= silent_s <= 0.1 + 0.005, silent_s
    assert rc == 1 and doc["exit_reason"] == "fault: link_lost"


# --- 12. firmware_sim's own figures --------------------------------------------------------


def test_12_since_heartbeat_is_the_silence_not_the_detection(
    hammer_board: Any, hammer_daemon: Any
) -> None:
    """A board stopped for 0.3 s finds the host's heartbeats queued when it runs again: it
    reported since_heartbeat_s 0.00002 (measured after reading them), not the silence."""
    board = hammer_board(link="serial")
    daemon = hammer_daemon(
        board=board,
        strategy="partial",
        duration=60,
        telemetry=False,
        config={"hal": {"link_timeout_s": 2.0, "on_link_loss": "wait"}},
    )
    board.wait_for(lambda d: d.get("mode") == "partial", 60.0, "the partial reflex")
    mark = len(board.docs())
    board.signal(signal.SIGSTOP)
    time.sleep(0.3)
    board.signal(signal.SIGCONT)
    trip = board.wait_for(lambda d: d.get("event") == "watchdog_trip", 5.0, "a trip", after=mark)
    assert 0.3 <= trip["since_heartbeat_s"] < 1.0, trip
    daemon.terminate()


def test_12_a_late_frame_is_reordered_not_lost() -> None:
    from hal.link import LinkHal

    class Pty:  # the transport as far as counting goes
        name, seq_mask, counts_frames = "serial port test", 0xFFFF, True

        def counters(self) -> dict[str, int]:
            return {}

    hal = LinkHal(Pty())  # type: ignore[arg-type]
    for k, seq in enumerate((41, 43, 42, 44, 47)):  # 42 comes late; 45, 46 never
        hal._on_message(p.Ack(seq, 0, 1_000 * seq), 10_000 * k)
    counts = hal.counters()
    assert counts["frames_lost"] == 2 and counts["reordered"] == 1 and counts["repeats"] == 0


# --- left running: memory that does not grow with the run -------------------------------------


def test_the_loop_keeps_bounded_records_of_a_long_run() -> None:
    """The soak found the loop keeping every tick's lateness in a list (2.4 MB a minute at
    1 kHz); now a histogram and the last second, with the same percentiles to the µs."""
    import numpy as np

    from controller.loop import Lateness

    rng = np.random.default_rng(0)
    values = (rng.lognormal(np.log(30_000), 0.6, 200_000)).astype(np.int64)  # ns, ~30 µs
    values[::10_000] = 250_000_000  # a few beyond the histogram
    lateness = Lateness(recent=1000)
    for v in values.tolist():
        lateness.add(v)
    got = lateness.percentiles_us()
    want = np.percentile(values / 1e3, [50, 99, 99.9])
    for key, w in zip(("p50", "p99", "p999"), want, strict=True):
        assert abs(got[key] - w) <= 1.0, (key, got[key], w)
    assert got["max"] == values.max() / 1e3
    assert len(lateness.recent) == 1000 and len(lateness._unbinned) < 256
    assert lateness.recent_us()["max"] == pytest.approx(values[-1000:].max() / 1e3)
