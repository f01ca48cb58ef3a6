"""Benchmarks of watching and keeping a run: impact → the dashboard page in Chromium, the
recorder's throughput and CPU, and the daemon's loop with and without recording."""

from __future__ import annotations

import json
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from controller.hil import Daemon, Process, free_port, loopback
from controller.recording import Recorder
from controller.watch.browser import FLAGS, chromium_path


def telemetry_to_page_ms(seconds: float = 20.0) -> dict[str, Any]:
    """Device impact time → the page's WebSocket message in Chromium, p50/p99, beside the
    same impacts' latency to a plain Zenoh subscriber (the collector) in the same run."""
    from playwright.sync_api import sync_playwright

    executable = chromium_path()
    if executable is None:
        return {"name": "telemetry_to_page_ms", "value": None, "skipped": "no chromium"}
    endpoint = loopback(free_port())
    daemon = Daemon(clock="real", strategy="partial", duration=seconds, zenoh_listen=[endpoint])
    dash = Process(
        "dash",
        [sys.executable, "-m", "controller.cli", "dash", "--connect", endpoint, "--port", "0"],
        json_from="stdout",
    )
    try:
        url = None
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            for line in dash.lines("stderr"):
                if m := re.search(r"hammer dash: (\S+)", line):
                    url = m.group(1)
            time.sleep(0.05)
        assert url is not None, dash.tail()
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=executable, args=FLAGS)
            page = browser.new_page()
            page.goto(url)
            daemon.wait(timeout=seconds + 120)
            page.wait_for_timeout(500)
            page_ms = np.array(page.evaluate("window.__hammer.latencies"), dtype=float)
            browser.close()
        assert daemon.telemetry is not None
        sub_ms = np.array(
            [(d["_host_ns"] - d["t_host_ns"]) / 1e6 for d in daemon.telemetry.impacts()]
        )
    finally:
        dash.stop()
        daemon.stop()
    p50, p99 = (float(x) for x in np.percentile(page_ms[10:], [50, 99]))  # (past the history)
    b50, b99 = (float(x) for x in np.percentile(sub_ms, [50, 99]))
    return {
        "name": "telemetry_to_page_ms",
        "value": p99,
        "unit": "ms",
        "baseline": b99,
        "ratio": p99 / b99 if b99 else None,
        "p50_ms": p50,
        "p99_ms": p99,
        "subscriber_p50_ms": b50,
        "subscriber_p99_ms": b99,
        "n": int(page_ms.size),
        "goal": "p99 <= 100 ms",
    }


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def record_records_per_s(n: int = 50_000) -> dict[str, Any]:
    """Impact documents through a Recorder (queue, its thread, MCAP chunks, zstd) to disk,
    and the process's CPU for them; beside the bare kernel: the same documents as JSON lines
    written to a file."""
    docs = [
        {
            "seq": k,
            "t": k * 0.07,
            "dt": 0.07,
            "t_s": 0.0285,
            "v_pre": 1.39,
            "v_post": 1.25,
            "v0_est": 1.251,
            "branch": "unique",
            "mode": "auto",
            "t_host_ns": 10**15 + k,
        }
        for k in range(1, n + 1)
    ]
    with tempfile.TemporaryDirectory() as tmp:
        bare = Path(tmp) / "bare.jsonl"
        t0, c0 = time.perf_counter(), _cpu_s()
        with bare.open("w") as fh:
            for doc in docs:
                fh.write(json.dumps(doc) + "\n")
        bare_s, bare_cpu = time.perf_counter() - t0, _cpu_s() - c0
        t0, c0 = time.perf_counter(), _cpu_s()
        recorder = Recorder(Path(tmp) / "run.mcap", "bench0")
        for doc in docs:
            recorder.record_doc("impact", doc)
        recorder.close("done")
        rec_s, rec_cpu = time.perf_counter() - t0, _cpu_s() - c0
        size = (Path(tmp) / "run.mcap").stat().st_size
    return {
        "name": "record_records_per_s",
        "value": n / rec_s,
        "unit": "records/s",
        "baseline": n / bare_s,
        "ratio": (n / rec_s) / (n / bare_s),
        "cpu_us_per_record": 1e6 * rec_cpu / n,
        "bare_cpu_us_per_record": 1e6 * bare_cpu / n,
        "bytes_per_record": size / n,
        "goal": "report",
    }


def _loop_cpu(seconds: float, record: Path | None) -> dict[str, Any]:
    argv = [
        sys.executable,
        "-m",
        "controller.cli",
        "run",
        "--clock",
        "real",
        "--strategy",
        "auto",
        "--duration",
        str(seconds),
        "--summary-json",
        "-",
    ]
    if record is not None:
        argv += ["--record", str(record), "--force"]
    out = subprocess.run(argv, check=True, capture_output=True, text=True)
    loop: dict[str, Any] = json.loads(out.stdout)["loop"]
    return loop


def loop_1khz_record(seconds: float = 15.0, pairs: int = 3) -> dict[str, Any]:
    """The daemon's real-time loop without and with --record, alternated, medians (the
    machine's own noise is a few points of CPU between runs: see the runs)."""
    plain, recorded = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(pairs):
            plain.append(_loop_cpu(seconds, None))
            recorded.append(_loop_cpu(seconds, Path(tmp) / "run.mcap"))
    cpu_plain = statistics.median(r["cpu_percent"] for r in plain)
    cpu_rec = statistics.median(r["cpu_percent"] for r in recorded)
    return {
        "name": "loop_1khz_record",
        "value": cpu_rec - cpu_plain,
        "unit": "percentage points of CPU",
        "baseline": cpu_plain,
        "ratio": cpu_rec / cpu_plain if cpu_plain else None,
        "cpu_percent_recording": cpu_rec,
        "p99_us_plain": statistics.median(r["lateness_us"]["p99"] for r in plain),
        "p99_us_recording": statistics.median(r["lateness_us"]["p99"] for r in recorded),
        "runs": pairs,
        "cpu_percent_each": {
            "plain": [r["cpu_percent"] for r in plain],
            "recording": [r["cpu_percent"] for r in recorded],
        },
        "goal": "value <= 1",
    }
