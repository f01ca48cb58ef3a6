"""`soak_faults`: the daemon left running (10 minutes by default) over the serial HIL link,
with a fault injected every 20 s in rotation (corrupt, drop, delay, disconnect, stuck laser,
power trip) and 100 hostile queries a minute. After a power trip the daemon stops, as it
must; the soak restarts it as systemd would, and it comes back latched, coils off, until the
soak (the operator) rearms and starts it.

Figures: loop overruns (and per minute against the first, fault-free minute: the baseline),
watchdog trips that no injected fault explains (goal 0), impacts published against impacts
recorded by a subscriber that joined a minute late (goal equal), the daemon's RSS growth
after its first minute (goal < 10 MB).
"""

from __future__ import annotations

import contextlib
import json
import random
import tempfile
import time
from pathlib import Path
from typing import Any

from bench import proc_status_kb
from controller.hil import Board, Daemon, Telemetry
from controller.telemetry import open_client

FAULT_EVERY_S = 20.0
HOSTILE_PER_MIN = 100
ROTATION: list[tuple[str, float, float]] = [  # (injection, value, how long it stays, s)
    ("corrupt_rate", 0.01, 5.0),
    ("drop_rate", 0.005, 5.0),
    ("delay_ms", 30.0, 5.0),
    ("disconnect_s", 0.5, 0.0),
    ("stuck_laser", 1.0, 5.0),
    ("power_trip", 1.0, 0.0),
]
# after a disconnect the board may trip (no host can reach it): this long counts as its doing
DISCONNECT_TRIP_WINDOW_S = 2.0


def _hostile_payloads(rng: random.Random) -> tuple[str, bytes]:
    """A command name and a payload nobody should send."""
    choices: list[tuple[str, bytes]] = [
        ("t_s", json.dumps({"value": list(range(200_000))}).encode()),
        ("mode", json.dumps({"value": "x" * 1_000_000}).encode()),
        ("t_s", b'{"value": ' + b"[" * 1900 + b"]" * 1900 + b"}"),
        ("t_s", b'{"value": ' + b"9" * 4000 + b"}"),
        ("mode", bytes(rng.getrandbits(8) for _ in range(64))),
        ("t_s", b'{"value": "0.03"}'),
        ("t_s", b'{"value": 1e308}'),
        ("t_s", b'{"value": -1}'),
        ("mode", b'{"value": "warp-drive"}'),
        ("start", b'{"value": 1}'),
        ("x" * 300, b""),
        ("status", b'{"extra": 1}'),
    ]
    return rng.choice(choices)


def _rss_kb(pid: int) -> int | None:
    try:
        return proc_status_kb(pid).get("VmRSS")
    except OSError:
        return None


class _Session:
    """One daemon on the board, with its late-joining subscriber."""

    def __init__(self, board: Board, config: dict[str, Any], first: bool) -> None:
        self.daemon = Daemon(board=board, strategy="auto", config=config)
        self.daemon.ready(timeout=300)
        if not first:  # restarted after a safety stop: latched until the operator acts
            status = self.daemon.cmd("status")
            assert status["stopped_reason"] == "latched", status
            assert self.daemon.cmd("rearm")["ok"] and self.daemon.cmd("start")["ok"]
        self.started = time.monotonic()
        self.late: Telemetry | None = None
        self.rss: list[tuple[float, int]] = []

    def tick(self) -> None:
        now = time.monotonic()
        if self.late is None and now - self.started > 60.0:
            self.late = Telemetry(self.daemon.bench_id, connect=[self.daemon.endpoint])
        rss = _rss_kb(self.daemon.pid)
        if rss is not None and (not self.rss or now - self.rss[-1][0] >= 10.0):
            self.rss.append((now - self.started, rss))

    def finish(self) -> dict[str, Any]:
        if self.daemon.running:
            self.daemon.terminate()
        code, summary = self.daemon.finish(timeout=60)
        published = summary["impacts"]
        late = 0
        if self.late is not None:
            with contextlib.suppress(AssertionError):  # what it has is the figure
                self.late.wait_for(lambda t: len(t.impacts()) >= published, 10.0, "all impacts")
            late = len(self.late.impacts())
            self.late.close()
        after_minute = [kb for t, kb in self.rss if t >= 60.0]
        growth_mb = (max(after_minute) - after_minute[0]) / 1024 if len(after_minute) > 1 else 0.0
        self.daemon.stop()
        return {
            "exit_code": code,
            "exit_reason": summary["exit_reason"],
            "impacts_published": published,
            "impacts_late_subscriber": late if self.late is not None else None,
            "overruns": summary["loop"]["overruns"],
            "seconds": time.monotonic() - self.started,
            "rss_growth_mb": growth_mb,
            "faults": sorted({f["code"] for f in summary["faults"]}),
        }


def soak_faults(minutes: float = 10.0, seed: int = 0) -> dict[str, Any]:
    rng = random.Random(seed)
    work = Path(tempfile.mkdtemp(prefix="hammer-soak-"))
    config = {
        "hal": {"on_link_loss": "wait"},
        "safety": {"latch_file": str(work / "latch.json")},
    }
    board = Board.start("serial", workdir=work)
    sessions: list[dict[str, Any]] = []
    disconnects: list[float] = []  # device s
    injected: list[str] = []
    queries = refused = unanswered = 0
    try:
        session = _Session(board, config, first=True)
        client = open_client(session.daemon.endpoint)
        t_end = time.monotonic() + minutes * 60.0
        next_fault = time.monotonic() + 60.0  # the first minute is clean: the baseline
        next_query = time.monotonic()
        clearing: list[tuple[float, str]] = []
        k = 0
        first_minute_overruns: int | None = None
        while time.monotonic() < t_end:
            now = time.monotonic()
            session.tick()
            if first_minute_overruns is None and now - session.started > 60.0:
                first_minute_overruns = int(session.daemon.cmd("status")["loop"]["overruns"])
            for at, name in [c for c in clearing if c[0] <= now]:
                board.inject(name, 0.0)
                clearing.remove((at, name))
            if now >= next_fault:
                name, value, hold = ROTATION[k % len(ROTATION)]
                k += 1
                if name == "disconnect_s":
                    disconnects.append(board.device_s(time.monotonic_ns()))
                board.inject(name, value)
                injected.append(name)
                if hold:
                    clearing.append((now + hold, name))
                next_fault = now + FAULT_EVERY_S
            if now >= next_query:
                key, payload = _hostile_payloads(rng)
                replies = client.get(
                    f"hammer/{session.daemon.bench_id}/cmd/{key}", payload=payload, timeout=3.0
                )
                texts = [r.ok.payload.to_bytes() for r in replies if r.ok is not None]
                queries += 1
                if not texts and session.daemon.running:  # (one stopping meanwhile: not counted)
                    unanswered += 1
                refused += sum(not json.loads(t)["ok"] for t in texts)
                next_query = now + 60.0 / HOSTILE_PER_MIN
            if not session.daemon.running:  # a power trip stopped it: restart it, as systemd
                sessions.append(session.finish())
                client.close()  # type: ignore[no-untyped-call]
                session = _Session(board, config, first=False)
                client = open_client(session.daemon.endpoint)
            time.sleep(0.02)
        sessions.append(session.finish())
        client.close()  # type: ignore[no-untyped-call]
    finally:
        board.stop()
    trips = [e for e in board.events() if e.get("event") == "watchdog_trip"]
    explained = [
        e for e in trips if any(0 <= e["t"] - d <= DISCONNECT_TRIP_WINDOW_S for d in disconnects)
    ]
    overruns = sum(s["overruns"] for s in sessions)
    base = first_minute_overruns if first_minute_overruns is not None else 0
    per_min = overruns / max(sum(s["seconds"] for s in sessions) / 60.0, 1e-9)
    late_ok = all(s["impacts_late_subscriber"] in (None, s["impacts_published"]) for s in sessions)
    return {
        "name": "soak_faults",
        "value": len(trips) - len(explained),
        "unit": "unexplained watchdog trips",
        "baseline": base,
        "ratio": per_min / base if base else None,
        "minutes": minutes,
        "overruns": overruns,
        "overruns_first_minute": base,
        "overruns_per_minute": per_min,
        "watchdog_trips": len(trips),
        "watchdog_trips_after_disconnects": len(explained),
        "injected": injected,
        "hostile_queries": queries,
        "hostile_refused": refused,
        "hostile_unanswered": unanswered,
        "late_subscriber_complete": late_ok,
        "max_rss_growth_mb": max(s["rss_growth_mb"] for s in sessions),
        "sessions": sessions,
        "goal": "unexplained trips 0, late subscriber complete, RSS growth < 10 MB",
    }
