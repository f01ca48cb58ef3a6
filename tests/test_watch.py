"""Watching and keeping a run: the dashboard in a real headless Chromium, the recorder (a
process, and inside the daemon), report and replay of its files, and the Foxglove bridge
spoken to by a plain WebSocket client. Every daemon, recorder, server and browser is started
by the test, on 127.0.0.1."""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import struct
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from controller.cli import main
from controller.hil import Process, free_port, loopback
from controller.recording import read
from controller.watch import report
from controller.watch.browser import FLAGS, chromium_path

HAMMER = [sys.executable, "-m", "controller.cli"]
SUMMARY_KEYS = ("impacts", "v_avg_last100", "t_s_final", "faults", "exit_reason")


@pytest.fixture
def spawn() -> Iterator[Callable[..., Process]]:
    """Processes (recorders, replays) stopped at teardown, whatever the test did."""
    started: list[Process] = []

    def start(name: str, argv: list[str], **kwargs: Any) -> Process:
        started.append(Process(name, argv, **kwargs))
        return started[-1]

    yield start
    for proc in reversed(started):
        proc.stop()


def _server(argv: list[str], marker: str) -> tuple[Process, str]:
    """A `hammer dash` / `hammer foxglove` process and the URL it says it serves."""
    proc = Process("server", [*HAMMER, *argv], json_from="stdout")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        for line in proc.lines("stderr"):
            found = re.search(marker + r" (\S+)", line)
            if found:
                return proc, found.group(1)
        if not proc.running:
            proc.fail("exited before it served")
        time.sleep(0.05)
    proc.fail("never said where it serves")


# --- the Foxglove bridge --------------------------------------------------------------------------


async def _foxglove_session(url: str, call: str | None) -> dict[str, Any]:
    """Connect as Foxglove does, subscribe to every channel for 3 s, call one service."""
    out: dict[str, Any] = {"channels": {}, "services": {}, "messages": {}, "reply": None}
    async with (
        aiohttp.ClientSession() as http,
        http.ws_connect(url, protocols=["foxglove.sdk.v1"]) as ws,
    ):
        out["protocol"] = ws.protocol
        subs: dict[int, str] = {}
        t_end = time.monotonic() + 3.0
        called = False
        while time.monotonic() < t_end + (5.0 if call else 0.0):
            try:
                msg = await asyncio.wait_for(ws.receive(), 0.5)
            except TimeoutError:
                msg = None
            if msg is not None and msg.type == aiohttp.WSMsgType.TEXT:
                doc = json.loads(msg.data)
                if doc["op"] == "advertise":
                    new = [c for c in doc["channels"] if c["id"] not in out["channels"]]
                    for c in new:
                        out["channels"][c["id"]] = c
                        subs[len(subs) + 1] = c["topic"]
                    await ws.send_str(
                        json.dumps(
                            {
                                "op": "subscribe",
                                "subscriptions": [
                                    {"id": sid, "channelId": c["id"]}
                                    for sid, c in zip(
                                        range(len(subs) - len(new) + 1, len(subs) + 1),
                                        new,
                                        strict=True,
                                    )
                                ],
                            }
                        )
                    )
                elif doc["op"] == "advertiseServices":
                    out["services"] |= {s["name"]: s for s in doc["services"]}
                elif doc["op"] == "serviceCallFailure":
                    out["reply"] = {"failure": doc["message"]}
            elif msg is not None and msg.type == aiohttp.WSMsgType.BINARY:
                op = msg.data[0]
                if op == 1:
                    sub, _ = struct.unpack_from("<IQ", msg.data, 1)
                    payload = json.loads(msg.data[13:])
                    out["messages"].setdefault(subs[sub], []).append(payload)
                elif op == 3:
                    _, _, _, n = struct.unpack_from("<BIII", msg.data, 0)
                    out["reply"] = json.loads(msg.data[13 + n :])
            if call and not called and time.monotonic() > t_end:
                called = True
                service = out["services"].get(call, {"id": 999})
                enc, body = b"json", json.dumps({"value": None}).encode()
                await ws.send_bytes(
                    struct.pack("<BIII", 2, service["id"], 7, len(enc)) + enc + body
                )
            if called and out["reply"] is not None:
                break
    return out


@pytest.mark.parametrize("allow", [True, False])
def test_foxglove_bridge_advertises_plots_and_serves_commands_only_when_allowed(
    allow: bool, hammer_daemon: Any
) -> None:
    daemon = hammer_daemon(clock="real", strategy="auto", duration=60)
    daemon.ready(timeout=120)
    argv = ["foxglove", "--connect", daemon.endpoint, "--bench-id", daemon.bench_id]
    argv += ["--port", "0"] + (["--allow-commands"] if allow else [])
    bridge, url = _server(argv, "hammer foxglove:")
    try:
        bench = daemon.bench_id
        got = asyncio.run(
            _foxglove_session(url.replace("(bench", "").strip(), f"hammer/{bench}/cmd/status")
        )
    finally:
        bridge.stop()
    assert got["protocol"] == "foxglove.sdk.v1"
    topics = {c["topic"]: c for c in got["channels"].values()}
    for kind in ("impact", "fault", "state", "samples/current", "loop", "summary"):
        channel = topics[f"hammer/{bench}/{kind}"]
        assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
        assert channel["schemaName"].startswith("hammer.")
    impacts = got["messages"][f"hammer/{bench}/impact"]
    assert len(impacts) >= 5 and all(isinstance(d["v_pre"], float | None) for d in impacts)
    samples = got["messages"][f"hammer/{bench}/samples/current"]
    assert len(samples) >= 500 and set(samples[0]) == {"t_ns", "i_ant_A", "i_post_A"}
    assert all(isinstance(s["i_post_A"], float) for s in samples)  # scalars, one per message
    if allow:
        assert f"hammer/{bench}/cmd/estop" in got["services"]
        assert got["reply"]["ok"] is True and got["reply"]["mode"] == "auto"
    else:
        assert got["services"] == {}
        assert "failure" in got["reply"]  # there is nothing to call


# --- recording, report, replay --------------------------------------------------------------------


def _same_summary(recorded: dict[str, Any], daemon: dict[str, Any]) -> None:
    for key in SUMMARY_KEYS:
        assert recorded[key] == daemon[key], (key, recorded[key], daemon[key])


def test_record_and_run_record_keep_every_impact_and_report_gives_the_daemons_summary(
    tmp_path: Path, hammer_daemon: Any, spawn: Callable[..., Process]
) -> None:
    inside = tmp_path / "inside.mcap"
    outside = tmp_path / "outside.mcap"
    daemon = hammer_daemon(clock="real", strategy="auto", duration=8.0, record=inside)
    daemon.ready(timeout=120)
    time.sleep(2.0)  # the recorder joins mid-run: the history brings the first impacts
    recorder = spawn(
        "recorder",
        [
            *HAMMER,
            "record",
            "--out",
            str(outside),
            "--connect",
            daemon.endpoint,
            "--bench-id",
            daemon.bench_id,
        ],
        json_from="stdout",
    )
    rc, summary = daemon.finish(timeout=120)
    assert rc == 0 and summary["exit_reason"] == "duration"
    assert recorder.wait(timeout=30) == 0, recorder.tail()
    assert not [x for x in recorder.lines() if "missing" in x], recorder.tail()
    for path in (inside, outside):
        recording = read(path)
        assert recording.complete, path
        seqs = [d["seq"] for d in recording.docs("impact")]
        assert seqs == list(range(1, summary["impacts"] + 1)), path
        _same_summary(report.summary(recording), summary)
        meta = recording.metadata
        config = json.loads(meta.get("hammer.config", meta["hammer"])["config"] or "null")
        assert config["telemetry"]["bench_id"] == daemon.bench_id
        assert meta["hammer"]["version"] and meta["hammer.end"]["exit_reason"] == "duration"
    # the report's own output: the summary JSON and the pictures
    assert main(["report", str(outside), "--out", str(tmp_path / "report"), "--json"]) == 0
    written = json.loads((tmp_path / "report" / "summary.json").read_text())
    _same_summary(written, summary)
    for name in ("impacts.png", "currents.png", "lateness.png"):
        assert (tmp_path / "report" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


class _Sample:
    """What the recorder reads of a Zenoh sample: its payload's bytes."""

    def __init__(self, doc: dict[str, Any]) -> None:
        self.payload = self
        self._bytes = json.dumps(doc).encode()

    def to_bytes(self) -> bytes:
        return self._bytes


def test_a_recording_with_missing_impacts_says_how_many(tmp_path: Path) -> None:
    from controller.watch.record import RemoteRecorder, missing_impacts

    assert missing_impacts(set()) == 0 and missing_impacts({1, 2, 3}) == 0
    assert missing_impacts({4, 5, 6}) == 3 and missing_impacts({1, 3, 7}) == 4
    # the recorder's own count, from the records as they come (no daemon: fed by hand)
    remote = RemoteRecorder(tmp_path / "r.mcap", "holes", [loopback(free_port())])
    take = remote._taker("impact")
    for seq in (79, 80, 81, 83):
        take(_Sample({"schema": 1, "seq": seq, "t": seq * 0.05}))
    take(_Sample({"schema": 1, "seq": "x"}))  # (a seq that is not a number: not counted)
    remote.close("test")
    assert remote.impact_seqs == {79, 80, 81, 83} and missing_impacts(remote.impact_seqs) == 79
    assert [d["seq"] for d in read(tmp_path / "r.mcap").docs("impact")][:4] == [79, 80, 81, 83]


def _wait_for(what: str, ready: Callable[[], bool], timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not ready():
        if time.monotonic() > deadline:
            pytest.fail(f"no {what} within {timeout_s} s")
        time.sleep(0.02)


def test_a_recorder_that_lost_the_history_mends_it_from_the_daemons_cache(
    tmp_path: Path,
) -> None:
    """zenoh-ext's late-join race, made certain: the recorder's record keys subscribed live
    only. The hole below its first impact is filled from the publisher's cache, in order."""
    from controller.telemetry import Telemetry, open_session
    from controller.watch.record import RemoteRecorder

    endpoint = loopback(free_port())
    daemon_side = open_session([endpoint], [])
    telemetry = Telemetry(daemon_side, "mend")  # the daemon's publishers, with their cache

    def impact(seq: int) -> None:
        telemetry.impact({"seq": seq, "t": seq * 0.05, "t_s": 0.028, "mode": "partial"})

    def live_only(session: Any, key: str, callback: Any, *, daemon_there: bool) -> Any:
        return session.declare_subscriber(key, callback)

    out = tmp_path / "mended.mcap"
    remote = None
    try:
        for seq in range(1, 41):
            impact(seq)
        telemetry.fault({"t": 2.01, "code": "before_join", "detail": "in the cache only"})
        _wait_for("publishing", lambda: telemetry.pending() == 0)
        remote = RemoteRecorder(out, "mend", [endpoint], records_subscriber=live_only)
        _wait_for("daemon token", remote._alive.is_set)
        time.sleep(0.3)  # the routes of the live subscriptions
        for seq in range(41, 61):
            impact(seq)
            time.sleep(0.02)
        telemetry.fault({"t": 3.5, "code": "after_join", "detail": "live and in the cache"})
        _wait_for("mended recording", lambda: remote is not None and remote._missing() == 0)
        time.sleep(0.3)  # the faults' answer, after the impacts'
        remote.close("test")
        live = 60 - remote.mended + 1  # (the fault before the join was mended too)
        assert 40 + 1 <= remote.mended <= 60 + 1, remote.mended
    finally:
        if remote is not None and not remote._closed.is_set():
            remote.close("test")
        telemetry.close()
        daemon_side.close()  # type: ignore[no-untyped-call]
    recording = read(out)
    # in log-time order: the mended ones were written last, with the times they would have had
    seqs = [doc["seq"] for doc in recording.docs("impact")]
    assert seqs == list(range(1, 61)), f"{live} came live"
    faults = [doc["code"] for doc in recording.docs("fault")]
    assert faults == ["before_join", "after_join"], faults  # the live copy not written twice
    assert recording.metadata["hammer.end"]["mended"] == str(remote.mended)


def test_the_daemons_documents_are_recorded_as_telemetry_encodes_them_and_nan_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from mcap.reader import make_reader

    from controller.recording import Recorder, RecorderSink
    from controller.telemetry import encode

    path = tmp_path / "docs.mcap"
    recorder = Recorder(path, "nan", batch_s=0.01)
    sink = RecorderSink(recorder)
    good = [{"seq": k, "t": k * 0.05, "v_pre": 0.1 * k, "v0_est": None} for k in (1, 2, 4)]
    sink.impact(good[0])
    sink.impact(good[1])
    sink.impact({"seq": 3, "t": 0.15, "v_pre": math.nan})  # not JSON: refused
    sink.state({"t": 0.16, "v_last": math.inf})
    sink.fault({"t": 0.17, "code": {"a set"}})  # (no JSON for it either)
    sink.impact(good[2])  # the writer lives on past a refused document
    recorder.close("test")
    with path.open("rb") as f:
        written = [(c.topic, m.data) for _, c, m in make_reader(f).iter_messages()]
    assert written == [("hammer/nan/impact", encode(d)) for d in good]
    assert read(path).metadata["hammer.end"]["refused_records"] == "3"
    assert recorder.refused == {"impact": 1, "state": 1, "fault": 1}
    # and the report says so, beside the streams that gave way (none here)
    assert main(["report", str(path), "--out", str(tmp_path / "r"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["refused_records"] == 3 and doc["dropped"] == {"state": 0, "samples": 0, "loop": 0}
    assert doc["impacts"] == 3
    assert main(["report", str(path), "--out", str(tmp_path / "r")]) == 0
    assert re.search(r"refused +3 \(not JSON", capsys.readouterr().out)


def test_a_recorder_killed_loses_at_most_its_last_second(
    tmp_path: Path,
    hammer_daemon: Any,
    capsys: pytest.CaptureFixture[str],
    spawn: Callable[..., Process],
) -> None:
    out = tmp_path / "killed.mcap"
    daemon = hammer_daemon(clock="real", strategy="partial", duration=30.0)
    daemon.ready(timeout=120)
    recorder = spawn(
        "recorder",
        [
            *HAMMER,
            "record",
            "--out",
            str(out),
            "--connect",
            daemon.endpoint,
            "--bench-id",
            daemon.bench_id,
        ],
        json_from="stdout",
    )
    daemon.telemetry.wait_for(lambda t: len(t.impacts()) >= 40, 60.0, "40 impacts")
    killed_ns = time.monotonic_ns()
    recorder.kill()  # SIGKILL: no footer, no summary section
    seen = daemon.telemetry.impacts()
    assert main(["report", str(out), "--out", str(tmp_path / "r"), "--json"]) == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert doc["complete"] is False and "truncated" in captured.err and "recovered" in captured.err
    recovered = {d["seq"] for d in read(out).docs("impact")}
    older = [d["seq"] for d in seen if d["_host_ns"] < killed_ns - 1_000_000_000]
    assert older and set(older) <= recovered  # all but the last second is there
    assert doc["impacts"] == len(recovered) and doc["exit_reason"].startswith("unknown")
    assert doc["refused_records"] is None and set(doc["dropped"].values()) == {None}  # no end


def _wait_until_replayed(endpoint: str, bench_id: str, timeout_s: float = 60.0) -> None:
    """Until the replay at `endpoint` says it has sent every message (cmd/status)."""
    from controller.telemetry import open_client, query

    session = None
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:  # (bounded)
            if session is None:
                try:
                    session = open_client(endpoint)
                except Exception:  # (its listener not up yet)
                    time.sleep(0.1)
                    continue
            reply = query(session, bench_id, "status", timeout_s=0.5)
            if reply is not None and sum(reply["sent"].values()) == reply["of"]:
                return
            time.sleep(0.1)
    finally:
        if session is not None:
            session.close()  # type: ignore[no-untyped-call]
    raise AssertionError(f"the replay at {endpoint} did not finish within {timeout_s} s")


def test_a_replay_into_a_second_recorder_gives_the_same_impact_records(
    tmp_path: Path, spawn: Callable[..., Process]
) -> None:
    first = tmp_path / "first.mcap"
    assert (
        main(
            [
                "run",
                "--clock",
                "virtual",
                "--strategy",
                "auto",
                "--impacts",
                "150",
                "--no-telemetry",
                "--record",
                str(first),
            ]
        )
        == 0
    )
    port = free_port()
    replay = spawn(
        "replay",
        [
            *HAMMER,
            "replay",
            str(first),
            "--speed",
            "4",
            "--listen",
            loopback(port),
            "--bench-id",
            "again",
            "--linger",
            "30",
        ],
        json_from="stdout",
    )
    # the recorder joins once everything is published: a join mid-stream meets zenoh-ext's
    # late-joiner race (declare_records_subscriber), which the recorder reports as
    # impacts_missing; 2 of 4 suite runs here began at seq 143 of 150
    _wait_until_replayed(loopback(port), "again")
    second = tmp_path / "second.mcap"
    recorder = spawn(
        "recorder",
        [
            *HAMMER,
            "record",
            "--out",
            str(second),
            "--connect",
            loopback(port),
            "--bench-id",
            "again",
            "--duration",
            "60",
        ],
        json_from="stdout",
    )
    try:
        assert recorder.wait(timeout=60) == 0, recorder.tail()
        assert replay.terminate() == 0, replay.tail()  # (its linger cut short: a clean end)
    finally:
        replay.stop()
        recorder.stop()
    a, b = read(first), read(second)
    assert len(a.docs("impact")) == 150 and b.docs("impact") == a.docs("impact")
    assert report.summary(b) == report.summary(a)
    assert json.loads(b.metadata["hammer.config"]["config"]) == json.loads(
        a.metadata["hammer"]["config"]
    )


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["record", "--out", "{existing}"], "exists (--force"),
        (["record", "--out", "/proc/run.mcap"], "cannot write there"),
        (["run", "--record", "{existing}", "--clock", "virtual", "--no-telemetry"], "exists"),
        (["report", "README.md", "--out", "{tmp}"], "not an MCAP file"),
        (["report", "/no/such.mcap", "--out", "{tmp}"], "cannot read"),
        (["replay", "README.md"], "not an MCAP file"),
        (["dash", "--connect", "http://x"], "not an endpoint"),
        (["report", "README.md", "--out", "{tmp}", "--window", "5:1"], "T0 must be below T1"),
    ],
)
def test_watching_tools_refuse_bad_input_before_anything_runs(
    argv: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    existing = tmp_path / "x.mcap"
    existing.write_bytes(b"")
    args = [a.format(existing=existing, tmp=tmp_path / "out") for a in argv]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err, err


# --- the dashboard, in a real headless Chromium ---------------------------------------------------


def _browser_or_skip() -> str:
    path = chromium_path()
    if path is None:
        why = "no chromium here (Debian: apt-get install chromium; .ci/run installs it)"
        if os.environ.get("CI") == "true":
            pytest.fail(f"the browser tests must run in CI: {why}")
        pytest.skip(why)
    return path


def _number(page: Any, selector: str) -> float:
    text = page.inner_text(selector)
    return float(text) if text not in ("—", "") else float("nan")


def test_the_dashboard_shows_the_run_live_and_its_estop_stops_the_coils(
    tmp_path: Path, hammer_daemon: Any
) -> None:
    from playwright.sync_api import sync_playwright

    executable = _browser_or_skip()
    bench = f"dash{os.getpid()}"
    port = free_port()
    endpoint = loopback(port)  # the daemons listen here; the dashboard is there first
    from controller.telemetry import open_session

    junk_ep = loopback(free_port())
    junk = open_session([junk_ep], [])  # a peer that publishes what is not ours
    dash, url = _server(
        ["dash", "--connect", endpoint, "--connect", junk_ep, "--port", "0", "--bench-id", bench],
        "hammer dash:",
    )
    requests: list[str] = []
    shots = tmp_path / "dashboard.png"
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=executable, args=FLAGS)
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.on("request", lambda r: requests.append(r.url))
            page.on("websocket", lambda ws: requests.append(ws.url))
            page.goto(url)
            page.wait_for_function(
                "document.getElementById('notice').textContent.includes('no daemon')"
            )
            daemon = hammer_daemon(
                clock="real",
                strategy="partial",
                duration=12.0,
                bench_id=bench,
                zenoh_listen=[endpoint],
            )
            page.wait_for_function(
                "Number(document.getElementById('impacts').textContent) >= 10", timeout=120_000
            )
            assert page.inner_text("#notice") == ""  # the daemon appeared: the notice went
            first = (_number(page, "#impacts"), page.inner_text("#v-last"))
            page.wait_for_function(
                f"Number(document.getElementById('impacts').textContent) > {first[0]}"
            )
            assert page.inner_text("#v-last") != "—"
            # a payload that is not ours: dropped, counted, the page goes on
            junk.put(f"hammer/{bench}/state", b"\xff not json")
            page.wait_for_function(
                "document.getElementById('footer').textContent.includes('dropped: 1')"
            )
            # read-only: no controls, and the server refuses them
            assert page.is_hidden("#controls")
            body = json.dumps({"bench": bench})
            post = "{method: 'POST', headers: {'Content-Type': 'application/json'}, body: '%s'}"
            refused = page.evaluate(f"fetch('/api/cmd/start', {post % body}).then(r => r.status)")
            assert refused == 403
            # a form's text/plain body (another site can post one without asking): refused
            plain = page.evaluate(
                f"fetch('/api/cmd/estop', {{method: 'POST', body: '{body}'}}).then(r => r.status)"
            )
            assert plain == 415 and daemon.cmd("status")["driving"]
            page.click("#estop")
            page.wait_for_function("document.getElementById('reply').textContent.includes('estop')")
            status = daemon.cmd("status")
            assert status["stopped_reason"] == "estop" and status["coils_off"] is True
            page.wait_for_function(
                "document.getElementById('safety').textContent.includes('E-STOP')"
            )
            page.screenshot(path=str(shots), full_page=True)
            _, summary = daemon.finish(timeout=60)
            page.wait_for_function(
                "document.getElementById('notice').textContent.includes('is gone')", timeout=10_000
            )
            shown = _number(page, "#impacts")
            assert abs(shown - summary["impacts"]) <= 1, (shown, summary["impacts"])
            # the daemon restarted under the same id: the page recovers on its own
            again = hammer_daemon(
                clock="real",
                strategy="ideal",
                duration=20.0,
                bench_id=bench,
                zenoh_listen=[endpoint],
            )
            page.wait_for_function(
                "document.getElementById('notice').textContent === ''", timeout=120_000
            )
            page.wait_for_function("document.getElementById('strategy').textContent === 'ideal'")
            again.terminate()
            browser.close()
    finally:
        dash.stop()
        junk.close()  # type: ignore[no-untyped-call]
    origin = url.rstrip("/")
    foreign = [
        u
        for u in requests
        if not (u.startswith(origin) or u.startswith(origin.replace("http", "ws")))
    ]
    assert requests and not foreign, foreign
    print(f"dashboard screenshot: {shots}")
    assert shots.stat().st_size > 20_000


def test_with_allow_commands_a_t_s_set_on_the_page_reaches_the_daemon(hammer_daemon: Any) -> None:
    from playwright.sync_api import sync_playwright

    executable = _browser_or_skip()
    daemon = hammer_daemon(clock="real", strategy="partial", t_s=0.0285, duration=60.0)
    daemon.ready(timeout=120)
    dash, url = _server(
        ["dash", "--connect", daemon.endpoint, "--port", "0", "--allow-commands"], "hammer dash:"
    )
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=executable, args=FLAGS)
            page = browser.new_page()
            page.goto(url)
            page.wait_for_function(
                "Number(document.getElementById('impacts').textContent) >= 3", timeout=60_000
            )
            assert page.is_visible("#controls")
            page.fill("#t_s", "27.000")
            page.click("#set-ts")
            page.wait_for_function("document.getElementById('reply').textContent.includes('t_s')")
            assert '"ok": true' in page.inner_text("#reply").replace('"ok":true', '"ok": true')
            browser.close()
    finally:
        dash.stop()
    assert daemon.cmd("status")["t_s"] == pytest.approx(0.027)


async def _dash_status(url: str, timeout: float) -> dict[str, Any]:
    """The status the dashboard pushes for its bench (a WebSocket client, no browser)."""
    ws_url = url.replace("http://", "ws://").rstrip("/") + "/ws"
    async with aiohttp.ClientSession() as http, http.ws_connect(ws_url) as ws:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = await ws.receive(timeout=timeout)
            doc = json.loads(msg.data)
            view = doc.get("view") or {}
            if view.get("status") and view["status"].get("link"):
                return dict(view["status"])
    raise AssertionError("the dashboard never pushed a status with link counters")


def test_over_the_serial_hil_link_recording_report_and_dashboard_work_alike(
    tmp_path: Path, hammer_board: Any, hammer_daemon: Any, spawn: Callable[..., Process]
) -> None:
    board = hammer_board(link="serial")
    inside, outside = tmp_path / "inside.mcap", tmp_path / "outside.mcap"
    daemon = hammer_daemon(board=board, strategy="auto", duration=10.0, record=inside)
    daemon.ready(timeout=120)
    recorder = spawn(
        "recorder",
        [
            *HAMMER,
            "record",
            "--out",
            str(outside),
            "--connect",
            daemon.endpoint,
            "--bench-id",
            daemon.bench_id,
        ],
        json_from="stdout",
    )
    dash, url = _server(["dash", "--connect", daemon.endpoint, "--port", "0"], "hammer dash:")
    try:
        status = asyncio.run(_dash_status(url, 30.0))
    finally:
        dash.stop()
    assert status["device"]["name"].startswith("board on serial port")
    assert status["link"]["frames"] > 0 and "crc_errors" in status["link"]
    rc, summary = daemon.finish(timeout=120)
    assert rc == 0 and recorder.wait(timeout=30) == 0, recorder.tail()
    for path in (inside, outside):
        _same_summary(report.summary(read(path)), summary)
