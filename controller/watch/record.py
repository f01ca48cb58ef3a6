"""`hammer record`: one bench's telemetry off Zenoh into an MCAP file (controller/recording.py).

Impact, fault and summary records come through zenoh-ext's advanced subscriber with history,
so a recorder started mid-run still records from the daemon's first impact. The daemon's
validated config (`cmd/config`) goes into the file's metadata as soon as it answers. The
recording ends after `duration_s`, on a stop request, or when the daemon says its run is over
(its summary record, or its liveliness token withdrawn).

The impacts are numbered from 1: a recording whose numbers have holes (its start among them,
when the history did not arrive) says how many are missing, never silently.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import zenoh

from controller import package_version
from controller.recording import RECORDS, STREAMS, Recorder, device_time_ns
from controller.telemetry import (
    declare_records_subscriber,
    open_session,
    query,
)

GONE_GRACE_S = 1.0  # after the summary or the token's withdrawal: the last records in flight


def missing_impacts(seqs: set[int]) -> int:
    """How many impact numbers up to the highest recorded (they count from 1) are absent."""
    return max(seqs) - len(seqs) if seqs else 0


class RemoteRecorder:
    """Subscribers on `hammer/<bench_id>/…` feeding a Recorder."""

    def __init__(
        self,
        out: Path,
        bench_id: str,
        connect: list[str],
        settings: Mapping[str, Any] | None = None,
    ) -> None:
        self.bench_id = bench_id
        self.session = open_session([], connect, settings)
        self.recorder = Recorder(out, bench_id, version=package_version())
        self.malformed = 0
        self.ended_at: float | None = None  # monotonic: the daemon said its run is over
        self.exit_reason = ""
        self.impact_seqs: set[int] = set()
        self._config_asked = threading.Event()
        prefix = f"hammer/{bench_id}/"
        # detection and recovery even when joining a run (daemon_there=False): a recording
        # must not have a hole, and history alone left one (seq 30 of a real-time run, joined
        # right after `ready`, under heavy steal); the late-join race is warned of at the end
        self._subs: list[Any] = [
            declare_records_subscriber(
                self.session, prefix + kind, self._taker(kind), daemon_there=False
            )
            for kind in RECORDS
        ]
        self._subs += [
            self.session.declare_subscriber(prefix + kind, self._taker(kind)) for kind in STREAMS
        ]
        self._live = self.session.liveliness().declare_subscriber(
            prefix + "alive", self._on_alive, history=True
        )

    def _taker(self, kind: str) -> Callable[[zenoh.Sample], None]:
        def take(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            try:
                doc = json.loads(payload)
                if not isinstance(doc, dict):
                    raise ValueError("not an object")
            except ValueError:
                self.malformed += 1
                return
            self.recorder.record(kind, payload, device_time_ns(kind, doc))
            seq = doc.get("seq")
            if kind == "impact" and isinstance(seq, int) and seq >= 1:
                self.impact_seqs.add(seq)
            if kind == "summary":
                self.exit_reason = str(doc.get("exit_reason", ""))
                self.ended_at = time.monotonic()

        return take

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT and not self._config_asked.is_set():
            self._config_asked.set()
            threading.Thread(target=self._ask_config, name="config", daemon=True).start()
        elif sample.kind == zenoh.SampleKind.DELETE and self.ended_at is None:
            self.ended_at = time.monotonic()

    def _ask_config(self) -> None:
        reply = query(self.session, self.bench_id, "config", timeout_s=3.0)
        if reply is not None and reply.get("ok"):
            self.recorder.add_metadata("hammer.config", {"config": json.dumps(reply["config"])})

    def done(self) -> bool:
        return self.ended_at is not None and time.monotonic() - self.ended_at > GONE_GRACE_S

    def close(self, why: str) -> dict[str, int]:
        for sub in self._subs:
            sub.undeclare()
        self._live.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]
        self.recorder.close(self.exit_reason or why, malformed=str(self.malformed), ended_by=why)
        return dict(self.recorder.written)


def record(
    out: Path,
    bench_id: str,
    connect: list[str],
    duration_s: float | None,
    stop: Callable[[], bool],
    progress: Callable[[dict[str, int]], None] | None = None,
    settings: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Record until the duration, a stop, or the daemon's end; what was written."""
    remote = RemoteRecorder(out, bench_id, connect, settings)
    t_end = None if duration_s is None else time.monotonic() + duration_s
    why = "stopped"
    try:
        while True:
            if stop():
                why = "signal"
                break
            if remote.done():
                why = "the daemon's run ended"
                break
            if t_end is not None and time.monotonic() >= t_end:
                why = "duration"
                break
            if progress is not None:
                progress(dict(remote.recorder.written))
            time.sleep(0.1)
    finally:
        written = remote.close(why)
    seqs = remote.impact_seqs
    return {
        "written": written,
        "ended_by": why,
        "exit_reason": remote.exit_reason,
        "first_impact_seq": min(seqs) if seqs else None,
        "impacts_missing": missing_impacts(seqs),
    }
