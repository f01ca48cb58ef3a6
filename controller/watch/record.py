"""`hammer record`: one bench's telemetry off Zenoh into an MCAP file (controller/recording.py).

Impact, fault and summary records come through zenoh-ext's advanced subscriber with history,
so a recorder started mid-run still records from the daemon's first impact. The daemon's
validated config (`cmd/config`) goes into the file's metadata as soon as it answers. The
recording ends after `duration_s`, on a stop request, or when the daemon says its run is over
(its summary record, or its liveliness token withdrawn).

The impacts are numbered from 1. zenoh-ext 1.10.2 can drop a joiner's history when a live
record comes between its two history queries (controller/telemetry.py), so a hole that lasts
`HOLE_GRACE_S` is mended: a history-only subscriber asks the daemon's cache again, and what the
recording lacks is written with the log time it would have had. A recording whose numbers
still have holes (the daemon gone, or its cache past them) says how many are missing, never
silently.
"""

from __future__ import annotations

import collections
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
HOLE_GRACE_S = 0.5  # a hole older than this is not history still on its way
MEND_WAIT_S = 2.0  # for the cache's answer, per try
MEND_TRIES = 3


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
        records_subscriber: Callable[..., Any] = declare_records_subscriber,
    ) -> None:
        """`records_subscriber`: how the record keys are subscribed (a test gives one that
        loses the history, as the race does)."""
        self.bench_id = bench_id
        self.session = open_session([], connect, settings)
        self.recorder = Recorder(out, bench_id, version=package_version())
        self.malformed = 0
        self.ended_at: float | None = None  # monotonic: the daemon said its run is over
        self.exit_reason = ""
        self.impact_seqs: set[int] = set()
        self.mended = 0  # records the cache gave after a hole
        self._max_seq = 0
        self._lock = threading.Lock()  # live and mending callbacks come on Zenoh's threads
        self._seen = {kind: collections.Counter[int]() for kind in RECORDS if kind != "impact"}
        self._log_minus_device_ns: int | None = None  # of the live records: for mended ones
        self._alive = threading.Event()
        self._closed = threading.Event()
        self._mender: threading.Thread | None = None
        self._tries_left = MEND_TRIES  # each asks for the whole cache: a hole it cannot fill
        self._config_asked = threading.Event()
        self._prefix = prefix = f"hammer/{bench_id}/"
        # detection and recovery even when joining a run (daemon_there=False): history alone
        # left a hole (seq 30 of a real-time run, joined right after `ready`, under heavy
        # steal); the late-join race this opens is mended (`_mend`)
        self._subs: list[Any] = [
            records_subscriber(self.session, prefix + kind, self._taker(kind), daemon_there=False)
            for kind in RECORDS
        ]
        self._subs += [
            self.session.declare_subscriber(prefix + kind, self._stream_taker(kind))
            for kind in STREAMS
        ]
        self._live = self.session.liveliness().declare_subscriber(
            prefix + "alive", self._on_alive, history=True
        )

    def _parsed(self, sample: zenoh.Sample, counted: bool) -> tuple[bytes, dict[str, Any]] | None:
        """A sample's payload and its JSON object; None for one that is not (counted as
        malformed if `counted`)."""
        payload = sample.payload.to_bytes()
        try:
            doc = json.loads(payload)
            if not isinstance(doc, dict):
                raise ValueError("not an object")
        except ValueError:
            if counted:
                self.malformed += 1
            return None
        return payload, doc

    def _stream_taker(self, kind: str) -> Callable[[zenoh.Sample], None]:
        """State, samples and loop records: written as they come (no numbers, no mending)."""

        def take(sample: zenoh.Sample) -> None:
            parsed = self._parsed(sample, counted=True)
            if parsed is not None:
                self.recorder.record(kind, parsed[0], device_time_ns(kind, parsed[1]))

        return take

    def _taker(self, kind: str, mending: bool = False) -> Callable[[zenoh.Sample], None]:
        """Impact, fault, summary and audit records, live or (`mending`) from the cache."""

        def take(sample: zenoh.Sample) -> None:
            parsed = self._parsed(sample, counted=not mending)
            if parsed is None:
                return
            payload, doc = parsed
            device_ns = device_time_ns(kind, doc)
            with self._lock:
                if not self._is_new(kind, payload, doc, mending):
                    return
                log_ns = time.time_ns()
                if mending:
                    self.mended += 1
                    if self._log_minus_device_ns is not None and device_ns > 0:
                        log_ns = device_ns + self._log_minus_device_ns
                elif device_ns > 0:
                    offset = log_ns - device_ns  # the smallest: the least delayed record
                    if self._log_minus_device_ns is None or offset < self._log_minus_device_ns:
                        self._log_minus_device_ns = offset
                self.recorder.record(kind, payload, device_ns, log_ns)
                if self._missing() and self._mender is None and self._tries_left > 0:
                    self._mender = threading.Thread(target=self._mend, name="mend", daemon=True)
                    self._mender.start()
            if kind == "summary" and not mending:
                self.exit_reason = str(doc.get("exit_reason", ""))
                self.ended_at = time.monotonic()

        return take

    def _is_new(self, kind: str, payload: bytes, doc: dict[str, Any], mending: bool) -> bool:
        """Not recorded yet (under the lock): impacts by number, the other records by their
        bytes, the cache's copies counted off against what came live."""
        if kind == "impact":
            seq = doc.get("seq")
            if not isinstance(seq, int) or seq < 1:
                return not mending
            if seq in self.impact_seqs:
                return False
            self.impact_seqs.add(seq)
            self._max_seq = max(self._max_seq, seq)
            return True
        # + a copy that came live, - one the cache gave: whichever comes second is dropped
        seen, key, step = self._seen[kind], hash(payload), -1 if mending else 1
        first = seen[key] * step >= 0
        seen[key] += step
        return first

    def _missing(self) -> int:
        """missing_impacts(self.impact_seqs), in O(1)."""
        return self._max_seq - len(self.impact_seqs)

    def _mend(self) -> None:
        """Ask the daemon's cache for the records a hole lacks while its token is there, once
        the hole is HOLE_GRACE_S old: MEND_TRIES times in all, over the recording."""
        try:
            while self._tries_left > 0:
                if self._closed.wait(HOLE_GRACE_S) or not self._missing():
                    return
                if self._alive.is_set():
                    self._tries_left -= 1
                    self._ask_cache()
        finally:
            with self._lock:
                self._mender = None  # a later hole starts another

    def _ask_cache(self) -> None:
        subs = [
            declare_records_subscriber(
                self.session, self._prefix + kind, self._taker(kind, True), daemon_there=True
            )
            for kind in RECORDS
        ]
        try:
            t_end = time.monotonic() + MEND_WAIT_S
            while time.monotonic() < t_end and self._missing():
                if self._closed.wait(0.05):
                    return
            self._closed.wait(0.1)  # the other keys' answers, sent beside the impacts'
        finally:
            for sub in subs:
                sub.undeclare()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._alive.set()
            if not self._config_asked.is_set():
                self._config_asked.set()
                threading.Thread(target=self._ask_config, name="config", daemon=True).start()
        elif sample.kind == zenoh.SampleKind.DELETE:
            self._alive.clear()
            if self.ended_at is None:
                self.ended_at = time.monotonic()

    def _ask_config(self) -> None:
        reply = query(self.session, self.bench_id, "config", timeout_s=3.0)
        if reply is not None and reply.get("ok"):
            self.recorder.add_metadata("hammer.config", {"config": json.dumps(reply["config"])})

    def done(self) -> bool:
        return self.ended_at is not None and time.monotonic() - self.ended_at > GONE_GRACE_S

    def close(self, why: str) -> dict[str, int]:
        self._closed.set()
        mender = self._mender
        if mender is not None:
            mender.join(MEND_WAIT_S + 1.0)
        for sub in self._subs:
            sub.undeclare()
        self._live.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]
        self.recorder.close(
            self.exit_reason or why,
            malformed=str(self.malformed),
            ended_by=why,
            mended=str(self.mended),
        )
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
