"""The daemon on the network: Zenoh telemetry, commands, liveliness (loopback only, multicast
scouting off), the status/cmd clients, the systemd unit and its notify protocol. Each test
starts the daemon as a separate process on its own ports."""

from __future__ import annotations

import json
import math
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.cli import main
from controller.config import LoopConfig
from controller.hil import Daemon, HilError, free_port, loopback
from controller.telemetry import Telemetry, encode

REPO = Path(__file__).resolve().parents[1]


def test_every_impact_record_arrives_in_order_and_liveliness_follows_the_daemon(
    hammer_daemon: Any,
) -> None:
    daemon = hammer_daemon(clock="real", strategy="ideal", impacts=200)
    _, doc = daemon.finish(timeout=120)
    tel = daemon.telemetry
    tel.wait_for(
        lambda t: len(t.impacts()) >= doc["impacts"] and t.alive_events[-1:] == ["DELETE"],
        5.0,
        "every impact record and the token's withdrawal",
    )
    assert doc["exit_reason"] == "impacts" and doc["impacts"] >= 200
    records = tel.impacts()
    assert [r["seq"] for r in records] == list(range(1, doc["impacts"] + 1))  # every one, in order
    first = records[0]
    assert first["schema"] == 1 and first["mode"] == "ideal"
    assert set(first) >= {"seq", "t", "dt", "t_s", "v_pre", "v_post", "v0_est", "branch", "mode"}
    latency_us = np.array([(r["_host_ns"] - r["t_host_ns"]) / 1e3 for r in records])
    assert np.all(latency_us > 0)
    print(
        f"impact -> subscriber latency p50 {np.percentile(latency_us, 50):.0f} us, "
        f"p99 {np.percentile(latency_us, 99):.0f} us"
    )
    assert tel.alive_events[:1] == ["PUT"] and tel.alive_events[-1] == "DELETE"


def _wait_answering(daemon: Daemon, timeout: float = 90.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if daemon.cmd("status", timeout=1.0)["ok"]:
                return
        except HilError:
            pass  # not there yet
        time.sleep(0.2)
    daemon.fail("never answered cmd/status")


def test_commands_t_s_estop_start_rearm(hammer_daemon: Any) -> None:
    daemon = hammer_daemon(clock="real", strategy="partial", t_s=0.0285, duration=60)
    tel = daemon.telemetry
    _wait_answering(daemon)
    reply = daemon.cmd("t_s", 0.027)
    assert reply == {
        "schema": 1,
        "ok": True,
        "mode": "partial",
        "t_s": 0.027,
        "current_A": 15.0,
        "freq_hz": None,
    }
    n_then = len(tel.impacts())
    tel.wait_for(lambda t: len(t.impacts()) >= n_then + 4, 10.0, "four more impacts")
    assert [r["t_s"] for r in tel.impacts()[n_then + 2 : n_then + 4]] == [0.027, 0.027]
    for bad, needle in ((-1, "t_s"), ("fast", "t_s"), (5.0, "(0, 1]")):
        reply = daemon.cmd("t_s", bad)
        assert reply["ok"] is False and needle in reply["error"]
    for name, bad, needle in (
        ("current", 15.5, "(0, 15] A"),
        ("current", 0, "(0, 15] A"),
        ("current", "max", "current"),
        ("freq", 10.0, "mode is partial"),
    ):
        reply = daemon.cmd(name, bad)
        assert reply["ok"] is False and needle in reply["error"], reply
    assert daemon.cmd("status")["current_A"] == 15.0  # nothing changed
    reply = daemon.cmd("current", 7.5)
    assert reply["ok"] and reply["current_A"] == 7.5 and reply["t_s"] == 0.027
    n_then = len(tel.samples())
    tel.wait_for(lambda t: len(t.samples()) >= n_then + 10, 10.0, "current samples at 7.5 A")
    status = daemon.cmd("status")
    assert status["current_A"] == 7.5 and status["i_cmd_A"] == 7.5
    # the board's coil currents: up to the new level, never above it (from the next cycle)
    later = tel.samples()[n_then + 5 :]
    peaks = [max(max(s["i_ant_A"]), max(s["i_post_A"])) for s in later]
    assert abs(max(peaks) - 7.5) < 1e-9, peaks
    reply = daemon.cmd("frobnicate")
    assert not reply["ok"] and "unknown command" in reply["error"]
    assert daemon.cmd("estop") == {"schema": 1, "ok": True, "coils_off": True}
    status = daemon.cmd("status")
    assert status["driving"] is False
    assert status["stopped_reason"] == "estop" and status["coils_off"] is True
    reply = daemon.cmd("start")
    assert not reply["ok"] and "rearm" in reply["error"]
    time.sleep(0.5)
    status = daemon.cmd("status")
    assert max(status["i_ant_A"], status["i_post_A"]) < 0.1
    assert daemon.cmd("rearm") == {"schema": 1, "ok": True, "driving": False}
    assert daemon.cmd("start") == {"schema": 1, "ok": True, "driving": True}
    config = daemon.cmd("config")
    assert config["config"]["telemetry"]["bench_id"] == daemon.bench_id
    # and the command-line clients
    args = ["--connect", daemon.endpoint, "--bench-id", daemon.bench_id]
    assert main(["cmd", "t_s", "0.5", *args]) == 0
    assert main(["cmd", "mode", "ideal", *args]) == 0
    assert main(["cmd", "t_s", "0.03", *args]) == 1  # refused: ideal takes no t_s
    assert main(["status", *args]) == 0
    daemon.signal(signal.SIGTERM)
    _, doc = daemon.finish(timeout=60)
    assert doc["exit_reason"] == "signal SIGTERM" and doc["coils_off_at_exit"] is True
    no_one = ["--connect", loopback(free_port()), "--bench-id", "cmds", "--timeout", "1"]
    assert main(["status", *no_one]) == 3


STALLED_SUBSCRIBER = """
import sys, time, zenoh
from controller.telemetry import open_session
s = open_session([sys.argv[1]], [])
s.declare_subscriber("hammer/bp/**", lambda sample: time.sleep(60))  # never reads on
print("ready", flush=True)
time.sleep(120)
"""


@pytest.mark.realtime  # two real-clock runs' lateness compared: judged against host stalls
def test_a_stalled_subscriber_does_not_hold_up_the_loop(hammer_daemon: Any) -> None:
    def run(connect: list[str]) -> dict[str, Any]:
        daemon = hammer_daemon(
            clock="real", strategy="ideal", duration=8, bench_id="bp", zenoh_connect=connect
        )
        return daemon.summary(timeout=120)

    alone = run([])
    port = free_port()
    stalled = subprocess.Popen(
        [sys.executable, "-c", STALLED_SUBSCRIBER, loopback(port)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert stalled.stdout is not None and stalled.stdout.readline().strip() == "ready"
        with_it = run([loopback(port)])
    finally:
        stalled.kill()
        stalled.wait(10)
    for doc in (alone, with_it):
        assert doc["exit_reason"] == "duration" and doc["coils_off_at_exit"] is True
    p99_alone, p99_with = alone["loop"]["lateness_us"]["p99"], with_it["loop"]["lateness_us"]["p99"]
    print(f"p99 lateness alone {p99_alone:.0f} us, with a stalled subscriber {p99_with:.0f} us")
    # a publisher that blocked the loop would cost whole seconds; the VM's own noise is ~ms
    assert p99_with <= max(3.0 * p99_alone, p99_alone + 2000.0)
    assert with_it["impacts"] >= 0.9 * alone["impacts"]


class _BlockedPublisher:
    def __init__(self, gate: threading.Event) -> None:
        self.gate, self.payloads = gate, []

    def put(self, payload: bytes) -> None:
        self.gate.wait(30)  # a network that takes nothing
        self.payloads.append(payload)

    def undeclare(self) -> None:
        pass


class _FakeSession:
    def __init__(self) -> None:
        self.gate = threading.Event()
        self.pubs: dict[str, _BlockedPublisher] = {}

    def declare_publisher(self, key: str, **_: Any) -> _BlockedPublisher:
        self.pubs[key] = _BlockedPublisher(self.gate)
        return self.pubs[key]

    def liveliness(self) -> _FakeSession:
        return self

    def declare_token(self, key: str) -> _BlockedPublisher:
        return _BlockedPublisher(self.gate)


def test_telemetry_queues_records_and_drops_only_state_when_the_network_blocks() -> None:
    fake = _FakeSession()
    tel = Telemetry(fake, "t", state_queue=8, history=0)  # type: ignore[arg-type]
    t0 = time.perf_counter()
    for k in range(500):
        tel.impact({"seq": k})
        tel.state({"k": k})
    elapsed = time.perf_counter() - t0
    assert elapsed < 1.0  # nothing waited on the blocked publisher
    assert tel.drops.state >= 500 - 8 - 1 and tel.pending() >= 498
    fake.gate.set()  # the network takes again
    tel.close(flush_s=10)
    impacts = [json.loads(p)["seq"] for p in fake.pubs["hammer/t/impact"].payloads]
    assert impacts == list(range(500))  # none lost, in order
    assert len(fake.pubs["hammer/t/state"].payloads) <= 10


def test_a_payload_is_compact_json_with_its_schema_first_and_refuses_nan() -> None:
    rng = np.random.default_rng(7)
    doc = {
        "t0_ns": 7,
        "i_ant_A": [15.0, 0.1, -2.5e-7, *rng.normal(0.0, 15.0, 20).tolist(), 1e300, 5e-324],
        "mode": "auto",
        "v": None,
        "ok": True,
        "message": "50 ms without a heartbeat (1.2 µs late)",
        "lateness_us": {"p50": 27.5, "max": 3565.396},
        "t_host_ns": 2**62 + 1,
    }
    payload = encode(doc)
    assert json.loads(payload) == {"schema": 1, **doc}  # every float back to its last bit
    assert payload.startswith(b'{"schema":1,"t0_ns":7,')
    assert b", " not in payload and b": " not in payload  # compact separators
    # what the fast encoder leaves to the standard library: numpy floats, integer keys,
    # integers past 64 bits; and a set is no JSON at all
    odd = {"v": np.float64(0.1), "counts": {3: 1}, "big": 2**70}
    assert json.loads(encode(odd)) == {"schema": 1, "v": 0.1, "counts": {"3": 1}, "big": 2**70}
    with pytest.raises(TypeError):
        encode({"code": {"a set"}})
    # NaN and ±inf refused, naming where they are, however deep (never written as null)
    for bad in (math.nan, math.inf, -math.inf, np.float64(math.nan)):
        with pytest.raises(ValueError, match=r"^v_last = .*: NaN and ±inf are not JSON compliant"):
            encode({"v_last": bad})
        with pytest.raises(ValueError, match=r"^i_post_A\[2\] = "):
            encode({"t0_ns": 1, "i_post_A": [0.5, 1.0, bad, 2.0]})
        with pytest.raises(ValueError, match=r"^lateness_us\.p99 = "):
            encode({"lateness_us": {"p50": 1.0, "p99": bad}, "rows": [[1.0, None]]})
    # a null of its own, or a word, is no NaN
    assert json.loads(encode({"note": "null", "v": None, "w": 1.0}))["note"] == "null"
    # a finite list whose sum overflows is still finite
    assert json.loads(encode({"x": [1e308, 1e308]}))["x"] == [1e308, 1e308]


# --- systemd ---------------------------------------------------------------------------------


def test_install_unit_renders_it_and_systemd_accepts_it(tmp_path: Path) -> None:
    hammerd = shutil.which("hammerd", path=str(Path(sys.executable).parent))
    assert hammerd is not None
    assert main(["install-unit", "--dest", str(tmp_path)]) == 0
    path = tmp_path / "hammerd.service"
    unit = path.read_text()
    assert f"ExecStart={hammerd} --config /etc/hammer/hammerd.toml" in unit
    assert (REPO / "deploy" / "hammerd.service").read_text().replace("@HAMMERD@", hammerd) == unit
    for directive in ("CacheDirectory=", "NUMBA_CACHE_DIR=", "LogsDirectory=", "StateDirectory="):
        assert directive in unit
    # [loop] realtime without root: SCHED_FIFO up to the limit, any amount of memory locked
    # (raising the limits needs CAP_SYS_RESOURCE, which these containers withhold, so the
    # daemon cannot be started under them here: the probe's refusals are tested instead)
    limits = dict(line.split("=", 1) for line in unit.splitlines() if line.startswith("Limit"))
    assert int(limits["LimitRTPRIO"]) >= LoopConfig().rt_priority, limits
    assert limits["LimitMEMLOCK"] == "infinity", limits
    assert not [x for x in unit.splitlines() if x.startswith("CPUSchedulingPolicy")]
    assert main(["install-unit", "--prefix", str(tmp_path / "nowhere"), "--dry-run"]) == 2
    check = subprocess.run(
        ["systemd-analyze", "verify", str(path)], capture_output=True, text=True, timeout=60
    )
    assert check.returncode == 0, check.stderr
    assert "Type=notify" in unit and "WatchdogSec=" in unit and "Restart=on-failure" in unit
    broken = tmp_path / "broken.service"
    broken.write_text(unit.replace(hammerd, str(tmp_path / "no-such-hammerd")))
    bad = subprocess.run(
        ["systemd-analyze", "verify", str(broken)], capture_output=True, text=True, timeout=60
    )
    assert bad.returncode != 0  # the check can fail


def test_notify_messages_reach_the_socket_systemd_would_give(
    tmp_path: Path, hammer_daemon: Any
) -> None:
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.5)
    daemon = hammer_daemon(
        clock="real",
        strategy="ideal",
        duration=60,
        telemetry=False,
        env={"NOTIFY_SOCKET": str(path)},
    )
    messages: list[str] = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and messages.count("WATCHDOG=1") < 2:
            try:
                messages.append(sock.recv(4096).decode())
            except TimeoutError:
                assert daemon.running, daemon.tail()
        daemon.signal(signal.SIGTERM)
        _, doc = daemon.finish(timeout=60)
        while True:
            try:
                messages.append(sock.recv(4096).decode())
            except TimeoutError:
                break
    finally:
        sock.close()
    assert messages[0].startswith("READY=1")
    assert messages.count("WATCHDOG=1") >= 2 and messages[-1] == "STOPPING=1"
    assert doc["coils_off_at_exit"] is True
