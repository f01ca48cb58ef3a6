"""The daemon on the network: Zenoh telemetry, commands, liveliness (loopback only, multicast
scouting off), the status/cmd clients, the systemd unit and its notify protocol. Each test
starts the daemon as a separate process on its own ports."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from procs import REPO, DaemonProcess

from controller.cli import main
from controller.telemetry import Telemetry, open_session, query


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


class Daemon(DaemonProcess):
    """`hammer run` in a subprocess, listening on its own loopback port."""

    def __init__(self, *args: str, connect: str | None = None, env: dict[str, str] | None = None):
        self.port = _free_port()
        self.endpoint = _ep(self.port)
        argv = ["--clock", "real", "--zenoh-listen", self.endpoint, *args]
        if connect:
            argv += ["--zenoh-connect", connect]
        super().__init__(argv, env=env)


@pytest.fixture
def client() -> Iterator[tuple[zenoh.Session, str]]:
    """A session of the test's own, listening on a loopback port for daemons to join."""
    port = _free_port()
    session = open_session([_ep(port)], [])
    yield session, _ep(port)
    session.close()  # type: ignore[no-untyped-call]


def test_every_impact_record_arrives_in_order_and_liveliness_follows_the_daemon(
    client: tuple[zenoh.Session, str],
) -> None:
    session, endpoint = client
    records: list[tuple[int, dict[str, Any]]] = []
    alive: list[str] = []
    sub = session.declare_subscriber(
        "hammer/hil/impact",
        lambda s: records.append((time.monotonic_ns(), json.loads(s.payload.to_bytes()))),
    )
    live = session.liveliness().declare_subscriber(
        "hammer/hil/alive", lambda s: alive.append(str(s.kind))
    )
    daemon = Daemon(
        "--strategy", "ideal", "--impacts", "200", "--bench-id", "hil", connect=endpoint
    )
    try:
        _, doc = daemon.finish(timeout=120)
    finally:
        daemon.kill()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and (len(records) < doc["impacts"] or len(alive) < 2):
        time.sleep(0.05)
    sub.undeclare()  # type: ignore[no-untyped-call]
    live.undeclare()  # type: ignore[no-untyped-call]
    assert doc["exit_reason"] == "impacts" and doc["impacts"] >= 200
    seqs = [r["seq"] for _, r in records]
    assert seqs == list(range(1, doc["impacts"] + 1))  # every one, in order
    first = records[0][1]
    assert first["schema"] == 1 and first["mode"] == "ideal"
    assert set(first) >= {"seq", "t", "dt", "t_s", "v_pre", "v_post", "v0_est", "branch", "mode"}
    latency_us = np.array([(t - r["t_host_ns"]) / 1e3 for t, r in records])
    assert np.all(latency_us > 0)
    print(
        f"impact -> subscriber latency p50 {np.percentile(latency_us, 50):.0f} us, "
        f"p99 {np.percentile(latency_us, 99):.0f} us"
    )
    assert alive[:1] == ["SampleKind.PUT"] and alive[-1] == "SampleKind.DELETE"


def _wait_answering(session: zenoh.Session, bench: str, timeout: float = 90.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        reply = query(session, bench, "status", timeout_s=1.0)
        if reply is not None and reply["ok"]:
            return
        time.sleep(0.2)
    raise AssertionError("the daemon never answered cmd/status")


def test_commands_t_s_estop_start_rearm(client: tuple[zenoh.Session, str]) -> None:
    session, endpoint = client
    records: list[dict[str, Any]] = []
    session.declare_subscriber(
        "hammer/cmds/impact", lambda s: records.append(json.loads(s.payload.to_bytes()))
    )
    daemon = Daemon(
        "--strategy",
        "partial",
        "--ts",
        "0.0285",
        "--duration",
        "60",
        "--bench-id",
        "cmds",
        connect=endpoint,
    )
    try:
        _wait_answering(session, "cmds")
        reply = query(session, "cmds", "t_s", 0.027)
        assert reply == {"schema": 1, "ok": True, "mode": "partial", "t_s": 0.027}
        n_then = len(records)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and len(records) < n_then + 4:
            time.sleep(0.05)
        assert [r["t_s"] for r in records[n_then + 2 : n_then + 4]] == [0.027, 0.027]
        for bad, needle in ((-1, "t_s"), ("fast", "t_s"), (5.0, "(0, 1]")):
            reply = query(session, "cmds", "t_s", bad)
            assert reply is not None and reply["ok"] is False and needle in reply["error"]
        reply = query(session, "cmds", "frobnicate")
        assert reply is not None and not reply["ok"] and "unknown command" in reply["error"]
        assert query(session, "cmds", "estop") == {"schema": 1, "ok": True, "coils_off": True}
        status = query(session, "cmds", "status")
        assert status is not None and status["driving"] is False
        assert status["stopped_reason"] == "estop" and status["coils_off"] is True
        reply = query(session, "cmds", "start")
        assert reply is not None and not reply["ok"] and "rearm" in reply["error"]
        time.sleep(0.5)
        status = query(session, "cmds", "status")
        assert status is not None and max(status["i_ant_A"], status["i_post_A"]) < 0.1
        assert query(session, "cmds", "rearm") == {"schema": 1, "ok": True, "driving": False}
        assert query(session, "cmds", "start") == {"schema": 1, "ok": True, "driving": True}
        config = query(session, "cmds", "config")
        assert config is not None and config["config"]["telemetry"]["bench_id"] == "cmds"
        # and the command-line clients
        args = ["--connect", daemon.endpoint, "--bench-id", "cmds"]
        assert main(["cmd", "t_s", "0.5", *args]) == 0
        assert main(["cmd", "mode", "ideal", *args]) == 0
        assert main(["cmd", "t_s", "0.03", *args]) == 1  # refused: ideal takes no t_s
        assert main(["status", *args]) == 0
        daemon.proc.send_signal(signal.SIGTERM)
        _, doc = daemon.finish()
        assert doc["exit_reason"] == "signal SIGTERM" and doc["coils_off_at_exit"] is True
    finally:
        daemon.kill()
    no_one = ["--connect", _ep(_free_port()), "--bench-id", "cmds", "--timeout", "1"]
    assert main(["status", *no_one]) == 3


STALLED_SUBSCRIBER = """
import sys, time, zenoh
from controller.telemetry import open_session
s = open_session([sys.argv[1]], [])
s.declare_subscriber("hammer/bp/**", lambda sample: time.sleep(60))  # never reads on
print("ready", flush=True)
time.sleep(120)
"""


def test_a_stalled_subscriber_does_not_hold_up_the_loop() -> None:
    def run(connect: str | None) -> dict[str, Any]:
        daemon = Daemon(
            "--strategy", "ideal", "--duration", "8", "--bench-id", "bp", connect=connect
        )
        try:
            return daemon.finish(timeout=120)[1]
        finally:
            daemon.kill()

    alone = run(None)
    port = _free_port()
    stalled = subprocess.Popen(
        [sys.executable, "-c", STALLED_SUBSCRIBER, _ep(port)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    try:
        assert stalled.stdout is not None and stalled.stdout.readline().strip() == "ready"
        with_it = run(_ep(port))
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
    tel = Telemetry(fake, "t", state_queue=8)  # type: ignore[arg-type]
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


# --- systemd ---------------------------------------------------------------------------------


def test_the_unit_renders_and_systemd_accepts_it(tmp_path: Path) -> None:
    hammerd = shutil.which("hammerd", path=str(Path(sys.executable).parent))
    assert hammerd is not None
    unit = (REPO / "deploy" / "hammerd.service").read_text().replace("@HAMMERD@", hammerd)
    path = tmp_path / "hammerd.service"
    path.write_text(unit)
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


def test_notify_messages_reach_the_socket_systemd_would_give(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.5)
    daemon = Daemon(
        "--strategy",
        "ideal",
        "--duration",
        "60",
        "--no-telemetry",
        env={"NOTIFY_SOCKET": str(path)},
    )
    messages: list[str] = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and messages.count("WATCHDOG=1") < 2:
            try:
                messages.append(sock.recv(4096).decode())
            except TimeoutError:
                assert daemon.proc.poll() is None, "".join(daemon.raw)
        daemon.proc.send_signal(signal.SIGTERM)
        _, doc = daemon.finish()
        while True:
            try:
                messages.append(sock.recv(4096).decode())
            except TimeoutError:
                break
    finally:
        daemon.kill()
        sock.close()
    assert messages[0].startswith("READY=1")
    assert messages.count("WATCHDOG=1") >= 2 and messages[-1] == "STOPPING=1"
    assert doc["coils_off_at_exit"] is True
