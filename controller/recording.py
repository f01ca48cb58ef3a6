"""Runs kept as MCAP files (the `mcap` package: the format's reference writer and reader).

One channel per telemetry key (`hammer/<bench_id>/impact`, …), JSON messages, a JSON Schema
per channel; `log_time` is the host's wall clock when the record was received (or made, in
the daemon; for a record `hammer record` mended from the daemon's cache, when it would have
been received), `publish_time` its device time. A metadata record `hammer` at the start (the
daemon's validated config, the package version, the git commit when there is one, the bench
id, the start time) and `hammer.end` at the end (end time, exit reason, what was dropped).
The daemon's documents are encoded as telemetry encodes them (the same bytes; NaN, ±inf or a
value JSON has no form for refused: such a document is not written, and `hammer.end` counts it
in `refused_records`).

The recorder writes from its own thread: `record()` only queues. Impact, fault and summary
records are never dropped; state, samples and loop records give way under overload (the
drops are counted in `hammer.end`). A chunk is closed and flushed at least once a second, so
a recorder killed with SIGKILL loses at most the last second; `read()` reads such a file as far
as its chunks go.
"""

from __future__ import annotations

import collections
import json
import struct
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from controller.telemetry import encode

RECORDS = ("impact", "fault", "summary", "audit")  # never dropped
STREAMS = ("state", "samples/current", "samples/position", "loop")  # may give way
KINDS = (*RECORDS, *STREAMS)

_NUMBER = {"type": "number"}
_NULLABLE = {"type": ["number", "null"]}
_LATENESS = {
    "type": "object",
    "properties": {k: _NUMBER for k in ("p50", "p99", "p999", "max")},
}
# a JSON Schema per key: what the daemon publishes (telemetry.py), named for tools
SCHEMAS: dict[str, dict[str, Any]] = {
    "impact": {
        "title": "hammer.Impact",
        "type": "object",
        "properties": {
            "seq": {"type": "integer"},
            "t": _NUMBER,
            "dt": _NULLABLE,
            "t_s": _NUMBER,
            "v_pre": _NULLABLE,
            "v_post": _NULLABLE,
            "v0_est": _NULLABLE,
            "branch": {"type": ["string", "null"]},
            "mode": {"type": "string"},
            "t_host_ns": {"type": "integer"},
        },
    },
    "fault": {
        "title": "hammer.Fault",
        "type": "object",
        "properties": {"t": _NUMBER, "code": {"type": "string"}, "detail": {"type": "string"}},
    },
    "audit": {
        "title": "hammer.Audit",
        "type": "object",
        "properties": {
            "t": _NULLABLE,
            "command": {"type": "string"},
            "value": {"type": ["string", "null"]},
            "ok": {"type": "boolean"},
            "error": {"type": ["string", "null"]},
            "source_zid": {"type": ["string", "null"]},
        },
    },
    "state": {
        "title": "hammer.State",
        "type": "object",
        "properties": {
            "t": _NUMBER,
            "mode": {"type": "string"},
            "driving": {"type": "boolean"},
            "impacts": {"type": "integer"},
            "t_s": _NULLABLE,
            "v_last": _NULLABLE,
            "i_ant_A": _NUMBER,
            "i_post_A": _NUMBER,
            "i_cmd_A": _NULLABLE,
            "stopped_reason": {"type": ["string", "null"]},
        },
    },
    "samples/current": {
        "title": "hammer.CurrentSamples",
        "type": "object",
        "properties": {
            "t0_ns": {"type": "integer"},
            "times_ns": {"type": "array", "items": {"type": "integer"}},
            "i_ant_A": {"type": "array", "items": _NUMBER},
            "i_post_A": {"type": "array", "items": _NUMBER},
        },
    },
    "samples/position": {
        "title": "hammer.PositionSamples",
        "type": "object",
        "properties": {
            "t0_ns": {"type": "integer"},
            "times_ns": {"type": "array", "items": {"type": "integer"}},
            "z_m": {"type": "array", "items": _NULLABLE},
            "quality": {"type": "array", "items": {"type": "integer"}},
        },
    },
    "loop": {
        "title": "hammer.Loop",
        "type": "object",
        "properties": {
            "rate_hz": _NUMBER,
            "lateness_us": _LATENESS,
            "overruns": {"type": "integer"},
            "cpu_percent": _NUMBER,
        },
    },
    "summary": {
        "title": "hammer.Summary",
        "type": "object",
        "properties": {
            "impacts": {"type": "integer"},
            "v_avg_last100": _NULLABLE,
            "t_s_final": _NULLABLE,
            "exit_reason": {"type": "string"},
        },
    },
}


def device_time_ns(kind: str, doc: dict[str, Any]) -> int:
    """A record's device time, ns (0 when it has none)."""
    if kind in ("samples/current", "samples/position"):
        return int(doc.get("t0_ns", 0))
    t = doc.get("t")
    return round(t * 1e9) if isinstance(t, int | float) and t >= 0 else 0


def git_commit() -> str | None:
    """The commit of the source tree this runs from, when it is a git checkout."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


_Item = tuple[str, bytes | dict[str, Any], int, int]  # kind, payload, log ns, device ns
_METADATA = "(metadata)"  # an _Item that is a metadata record


@dataclass
class Drops:
    state: int = 0
    samples: int = 0
    loop: int = 0


class Recorder:
    """An MCAP file of one bench's telemetry, written from a thread of its own."""

    def __init__(
        self,
        path: Path,
        bench_id: str,
        *,
        config: dict[str, Any] | None = None,
        version: str = "unknown",
        stream_queue: int = 4096,
        flush_s: float = 1.0,
        batch_s: float = 0.25,
    ) -> None:
        self.path = path
        self.batch_s = batch_s  # the thread writes what came, this often: no wake per record
        self.bench_id = bench_id
        self.flush_s = flush_s
        self._file: BinaryIO = path.open("wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="magnetic-hammer")
        self._channels: dict[str, int] = {}
        for kind in KINDS:
            schema = self._writer.register_schema(
                name=SCHEMAS[kind]["title"],
                encoding="jsonschema",
                data=json.dumps(SCHEMAS[kind]).encode(),
            )
            self._channels[kind] = self._writer.register_channel(
                topic=f"hammer/{bench_id}/{kind}", message_encoding="json", schema_id=schema
            )
        self._writer.add_metadata(
            "hammer",
            {
                "bench_id": bench_id,
                "version": version,
                "git_commit": git_commit() or "",
                "config": json.dumps(config) if config is not None else "",
                "start_time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            },
        )
        self._writer.flush()  # type: ignore[no-untyped-call]
        self.drops = Drops()
        self.written = collections.Counter[str]()
        self.refused = collections.Counter[str]()  # documents that are not JSON (NaN, ±inf, …)
        self._records: collections.deque[_Item] = collections.deque()
        self._streams: collections.deque[_Item] = collections.deque(maxlen=stream_queue)
        self._wake = threading.Event()
        self._closing = False
        self._end: dict[str, str] = {}
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def record(
        self, kind: str, payload: bytes | dict[str, Any], device_ns: int, log_ns: int | None = None
    ) -> None:
        """Queue one message, a JSON payload or a document this thread need not encode;
        returns at once."""
        if kind not in SCHEMAS:  # here, in the caller: the writer thread must never die of it
            raise ValueError(f"recording: no channel for {kind!r} (one of {', '.join(KINDS)})")
        item = (kind, payload, time.time_ns() if log_ns is None else log_ns, device_ns)
        if kind in RECORDS:  # (no wake-up: the thread comes by every `batch_s`)
            self._records.append(item)
            return
        if len(self._streams) == self._streams.maxlen:  # the oldest gives way
            if kind == "state":
                self.drops.state += 1
            elif kind == "loop":
                self.drops.loop += 1
            else:
                self.drops.samples += 1
        self._streams.append(item)

    def tap(self, kind: str, payload: bytes, doc: dict[str, Any]) -> None:
        """Telemetry's payload as it was encoded (controller/telemetry.py: Tap)."""
        self.record(kind, payload, device_time_ns(kind, doc))

    def record_doc(self, kind: str, doc: dict[str, Any]) -> None:
        """Queue a document (encoded by the recorder's thread, not the caller's)."""
        self.record(kind, doc, device_time_ns(kind, doc))

    def _write(self, item: _Item) -> None:
        kind, payload, log_ns, device_ns = item
        if kind == _METADATA:
            assert isinstance(payload, dict)
            self._writer.add_metadata(payload["name"], payload["values"])
            return
        if isinstance(payload, dict):
            try:
                payload = encode(payload)
            except (ValueError, TypeError):  # not JSON (NaN, an object): counted, and on
                self.refused[kind] += 1
                return
        self._writer.add_message(
            channel_id=self._channels[kind],
            log_time=log_ns,
            data=payload,
            publish_time=device_ns,
            sequence=self.written[kind],
        )
        self.written[kind] += 1

    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_s
        while True:
            self._wake.wait(min(self.batch_s, self.flush_s))
            self._wake.clear()
            while self._records:
                self._write(self._records.popleft())
            while self._streams and not self._records:
                try:
                    self._write(self._streams.popleft())
                except IndexError:
                    break
            if time.monotonic() >= next_flush or self._closing:
                self._writer.flush()  # type: ignore[no-untyped-call]  # a chunk a second
                next_flush = time.monotonic() + self.flush_s
            if self._closing and not self._records and not self._streams:
                return

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """A metadata record, in turn (say, the config once a daemon has answered)."""
        self._records.append((_METADATA, {"name": name, "values": values}, 0, 0))
        self._wake.set()

    def close(self, exit_reason: str = "", **end: str) -> None:
        """Write what is queued, the `hammer.end` metadata and the file's summary."""
        self._closing = True
        self._wake.set()
        self._thread.join(10.0)
        self._writer.add_metadata(
            "hammer.end",
            {
                "end_time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "exit_reason": exit_reason,
                "dropped_state": str(self.drops.state),
                "dropped_samples": str(self.drops.samples),
                "dropped_loop": str(self.drops.loop),
                "refused_records": str(self.refused.total()),
                **end,
            },
        )
        self._writer.finish()  # type: ignore[no-untyped-call]
        self._file.close()


class RecorderSink:
    """The daemon loop's records into a Recorder (a Sink of controller/loop.py): queued
    as documents, encoded on the recorder's thread."""

    def __init__(self, recorder: Recorder) -> None:
        self.recorder = recorder

    def impact(self, doc: dict[str, Any]) -> None:
        self.recorder.record_doc("impact", doc)

    def fault(self, doc: dict[str, Any]) -> None:
        self.recorder.record_doc("fault", doc)

    def state(self, doc: dict[str, Any]) -> None:
        self.recorder.record_doc("state", doc)

    def samples(self, doc: dict[str, Any]) -> None:
        self.recorder.record_doc("samples/current", doc)

    def positions(self, doc: dict[str, Any]) -> None:
        self.recorder.record_doc("samples/position", doc)

    def loop_stats(self, doc: dict[str, Any]) -> None:
        self.recorder.record_doc("loop", doc)


@dataclass
class Recording:
    """What a file holds (as far as it could be read)."""

    messages: dict[str, list[tuple[int, int, dict[str, Any]]]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    bench_id: str | None = None
    complete: bool = False  # its footer was read: not truncated
    recovered: int = 0  # messages read
    unreadable: str | None = None  # why the reading stopped early

    def docs(self, kind: str) -> list[dict[str, Any]]:
        return [doc for _, _, doc in self.messages.get(kind, [])]


class NotMcap(ValueError):
    """The file is not an MCAP recording."""


def _records(stream: BinaryIO) -> Iterator[Any]:
    yield from StreamReader(stream, record_size_limit=256 * 2**20).records


def read(path: Path) -> Recording:
    """Every message and metadata record of a recording: the records (impacts, faults, …) of
    each kind in log-time order (a recorder that mended a hole wrote the cache's records late,
    with the log time they would have had), the streams in file order. A truncated file (a
    recorder killed) is read as far as its complete chunks go."""
    out = Recording()
    channels: dict[int, Channel] = {}
    try:
        stream = path.open("rb")
    except OSError as err:
        raise NotMcap(f"{path}: cannot read ({err.strerror})") from None
    with stream:
        if stream.read(8) != b"\x89MCAP0\r\n":
            raise NotMcap(f"{path}: not an MCAP file (no MCAP magic at its start)")
        stream.seek(0)
        try:
            for record in _records(stream):
                if isinstance(record, Schema):
                    continue
                if isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id in channels:
                    topic = channels[record.channel_id].topic
                    _, bench, kind = topic.split("/", 2)
                    out.bench_id = bench
                    try:
                        doc = json.loads(record.data)
                    except ValueError:
                        continue
                    if isinstance(doc, dict):
                        out.messages.setdefault(kind, []).append(
                            (record.log_time, record.publish_time, doc)
                        )
                        out.recovered += 1
                elif isinstance(record, Metadata):
                    out.metadata[record.name] = dict(record.metadata)
            out.complete = True
        except (McapError, EOFError, struct.error, ValueError) as err:
            out.unreadable = f"{type(err).__name__}: {err}"
    for kind in RECORDS:
        if kind in out.messages:
            out.messages[kind].sort(key=lambda message: message[0])  # stable: file order kept
    return out
