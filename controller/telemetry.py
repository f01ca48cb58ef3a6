"""The daemon on the network: telemetry publishers, the liveliness token and the command
queryables over Zenoh, under `hammer/<bench_id>/`.

Publishing never blocks a tick: the loop only appends to in-memory queues, and a writer
thread does the putting. Impact and fault records are never dropped (an unbounded queue,
reliable, congestion control BLOCK: a stalled subscriber holds up the writer thread, not the
loop) and wake the writer at once; `state` and `samples/current` sit in bounded queues whose
oldest entries give way (the drops are counted and published in `loop`) and go out every
`flush_s`: waking the thread for each of their ~125 documents a second cost 0.6 % of a core
more here, a put without subscribers ~1 µs. Payloads are JSON with `"schema": 1`, SI units
except names ending in `_us` / `_ns`.

Defaults (see `TelemetryConfig`): peer mode, multicast scouting off, listening on
tcp/127.0.0.1:7448 only (7447 is a router's); `connect` joins a router.
"""

from __future__ import annotations

import collections
import json
import math
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import orjson
import zenoh
import zenoh.ext as ze

from controller.commands import MAX_PAYLOAD_BYTES, Command, CommandError, oversize, parse

SCHEMA = 1
RELIABLE_KINDS = ("impact", "fault", "summary", "audit")
DROPPABLE_KINDS = ("state", "samples/current", "samples/position", "loop")


def zenoh_config(
    listen: Sequence[str],
    connect: Sequence[str],
    settings: Mapping[str, Any] | None = None,
    mode: str = "peer",
) -> zenoh.Config:
    """Peer mode, no scouting: the daemon is found only where it is told to be, and a peer
    never learns of another from it (gossip off: a client would connect to a stranger's
    endpoint directly, past the daemon's access control). `settings`: more entries by their
    paths (controller/network.py: auth, TLS, access control); `mode` "router" for
    `hammer router`."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    # a peer not there yet (a recorder started before its daemon) is found within a second
    conf.insert_json5(
        "connect/retry",
        '{"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}',
    )
    for path, value in (settings or {}).items():
        conf.insert_json5(path, json.dumps(value))
    return conf


def open_session(
    listen: Sequence[str],
    connect: Sequence[str],
    settings: Mapping[str, Any] | None = None,
    mode: str = "peer",
) -> zenoh.Session:
    """A session, or a clear error naming the endpoints."""
    try:
        return zenoh.open(zenoh_config(listen, connect, settings, mode))
    except Exception as exc:  # zenoh raises ZError with the cause in its text
        raise OSError(
            f"zenoh: cannot open a session listening on {list(listen)} and connecting to "
            f"{list(connect)}: {exc}"
        ) from None


def open_client(connect: str, settings: Mapping[str, Any] | None = None) -> zenoh.Session:
    """A client-side session that listens nowhere and connects to one endpoint."""
    return open_session([], [connect], settings)


# the standard library's, for what orjson leaves to it (built once: json.dumps given options
# builds an encoder for every call)
_ENCODER = json.JSONEncoder(allow_nan=False, separators=(",", ":"))


def encode(doc: dict[str, Any]) -> bytes:
    """The payload of a document: compact JSON (UTF-8) with "schema" first; NaN and ±inf
    refused with a ValueError naming where (orjson would write them as null)."""
    full = {"schema": SCHEMA, **doc}
    try:
        payload: bytes | None = orjson.dumps(full)
    except TypeError:  # what orjson leaves to the standard library: numpy floats, int keys,
        payload = None  # integers past 64 bits (or not JSON at all)
    if payload is None or b"null" in payload:  # (no null written: no NaN among the floats)
        where = _non_finite(doc, "")
        if where is not None:
            raise ValueError(f"{where}: NaN and ±inf are not JSON compliant")
        if payload is None:
            payload = _ENCODER.encode(full).encode()
    return payload


def _non_finite(value: Any, where: str) -> str | None:
    """Where in a document the first NaN or ±inf is ("key", "key[3]", "key.sub"), or None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else f"{where} = {value!r}"
    if isinstance(value, dict):
        for key, item in value.items():
            found = _non_finite(item, f"{where}.{key}" if where else str(key))
            if found is not None:
                return found
    elif isinstance(value, list | tuple):
        try:  # a finite sum: every item finite (the common case, at C speed)
            if math.isfinite(sum(value)):
                return None
        except (TypeError, OverflowError):  # items that do not add up (None, str, lists)
            pass
        for k, item in enumerate(value):
            found = _non_finite(item, f"{where}[{k}]")
            if found is not None:
                return found
    return None


Tap = Callable[[str, bytes, dict[str, Any]], None]  # (kind, payload, its document)


@dataclass
class Drops:
    state: int = 0
    samples: int = 0


class Telemetry:
    """Publishers on hammer/<bench_id>/{impact, fault, state, samples/current,
    samples/position, loop} and the
    token hammer/<bench_id>/alive; `close()` flushes the records still queued (bounded).

    Impact and fault records go out through zenoh-ext's advanced publisher: the last
    `history` of each are kept for late joiners (a recorder, a dashboard started mid-run),
    numbered so that a subscriber detects a gap and asks for what it missed (`history = 0`:
    plain publishers, as in the tests that fake the network)."""

    def __init__(
        self,
        session: zenoh.Session,
        bench_id: str,
        *,
        state_queue: int = 64,
        samples_queue: int = 64,
        flush_s: float = 0.04,
        history: int = 10_000,
        tap: Tap | None = None,
    ) -> None:
        self.session = session
        self.tap = tap  # every payload as it is made (a recording: the bytes, encoded once)
        self.flush_s = flush_s
        self.prefix = f"hammer/{bench_id}"
        drop = zenoh.CongestionControl.DROP
        self._pubs: dict[str, Any] = {
            kind: self._reliable_publisher(f"{self.prefix}/{kind}", history)
            for kind in RELIABLE_KINDS
        }
        self._pubs |= {
            kind: session.declare_publisher(
                f"{self.prefix}/{kind}",
                reliability=zenoh.Reliability.RELIABLE,
                congestion_control=drop,
            )
            for kind in DROPPABLE_KINDS
        }
        self._reliable: collections.deque[tuple[str, bytes]] = collections.deque()
        self._droppable: dict[str, collections.deque[bytes]] = {
            "state": collections.deque(maxlen=state_queue),
            "samples/current": collections.deque(maxlen=samples_queue),
            "samples/position": collections.deque(maxlen=samples_queue),
            "loop": collections.deque(maxlen=4),
        }
        self.drops = Drops()
        self.published = collections.Counter[str]()
        self._wake = threading.Event()
        self._closing = False
        self._token = session.liveliness().declare_token(f"{self.prefix}/alive")
        self._writer = threading.Thread(target=self._write, name="telemetry", daemon=True)
        self._writer.start()

    # --- from the loop: O(1), never blocks --------------------------------------------------

    def impact(self, doc: dict[str, Any]) -> None:
        self._record("impact", doc)

    def fault(self, doc: dict[str, Any]) -> None:
        self._record("fault", doc)

    def summary(self, doc: dict[str, Any]) -> None:
        """The run's end: impacts, v_avg_last100, t_s_final, exit_reason."""
        self._record("summary", doc)

    def audit(self, doc: dict[str, Any]) -> None:
        """A command and its outcome (thread-safe: from Zenoh's thread)."""
        self._record("audit", doc)

    def _record(self, kind: str, doc: dict[str, Any]) -> None:
        payload = encode(doc)
        self._reliable.append((kind, payload))
        self._wake.set()
        if self.tap is not None:
            self.tap(kind, payload, doc)

    def state(self, doc: dict[str, Any]) -> None:
        self._offer("state", doc)

    def samples(self, doc: dict[str, Any]) -> None:
        self._offer("samples/current", doc)

    def positions(self, doc: dict[str, Any]) -> None:
        self._offer("samples/position", doc)

    def loop_stats(self, doc: dict[str, Any]) -> None:
        drops = {"state": self.drops.state, "samples": self.drops.samples}
        self._offer("loop", {**doc, "drops": drops})

    def _offer(self, kind: str, doc: dict[str, Any]) -> None:
        queue = self._droppable[kind]
        if len(queue) == queue.maxlen:  # the oldest gives way
            if kind == "state":
                self.drops.state += 1
            elif kind in ("samples/current", "samples/position"):
                self.drops.samples += 1
        payload = encode(doc)
        queue.append(payload)  # the writer takes it within flush_s
        if self.tap is not None:
            self.tap(kind, payload, doc)

    # --- the writer thread ------------------------------------------------------------------

    def _write(self) -> None:
        while True:
            self._wake.wait(self.flush_s)
            self._wake.clear()
            while self._reliable:
                kind, payload = self._reliable.popleft()
                self._pubs[kind].put(payload)
                self.published[kind] += 1
            for kind, queue in self._droppable.items():
                while queue and not self._reliable:  # records first, always
                    try:
                        payload = queue.popleft()
                    except IndexError:
                        break
                    self._pubs[kind].put(payload)
                    self.published[kind] += 1
            if self._closing and not self._reliable:
                return

    def _reliable_publisher(self, key: str, history: int) -> Any:
        """Reliable, blocking (a stalled subscriber holds up the writer thread, never the
        loop), with a cache of the last `history` records for late joiners."""
        block, reliable = zenoh.CongestionControl.BLOCK, zenoh.Reliability.RELIABLE
        if history <= 0:
            return self.session.declare_publisher(
                key, reliability=reliable, congestion_control=block
            )
        return ze.declare_advanced_publisher(
            self.session,
            key,
            reliability=reliable,
            congestion_control=block,
            cache=ze.CacheConfig(history),
            # the last record's number every 0.5 s, when it changed: a subscriber that lost
            # the last ones learns of it and asks
            sample_miss_detection=ze.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=0.5),
            publisher_detection=True,
        )

    def pending(self) -> int:
        return len(self._reliable)

    def close(self, flush_s: float = 2.0) -> None:
        """Flush the queued records (at most flush_s), withdraw the token, undeclare."""
        self._closing = True
        self._wake.set()
        self._writer.join(flush_s)
        self._token.undeclare()  # type: ignore[no-untyped-call]
        for pub in self._pubs.values():
            pub.undeclare()


Handler = Callable[[Command], dict[str, Any]]
# (command name, its value or None, the reply, the sender's Zenoh id when its query says it)
Audit = Callable[[str, Any, dict[str, Any], str | None], None]


class CommandServer:
    """Queryables on hammer/<bench_id>/cmd/<name>. The payload is checked here, on Zenoh's
    thread (controller/commands.py: at most 4 KiB, `{"value": …}` or empty, a value of the
    command's kind); `handle(command)` gets only what passed, and answers `{"ok": true, …}` or
    `{"ok": false, "error": …}`. Every query gets exactly one reply, whatever happens, and then
    `audit` hears of it. `handle` must be thread-safe (the daemon hands it to its loop)."""

    def __init__(
        self,
        session: zenoh.Session,
        bench_id: str,
        handle: Handler,
        refused: Callable[[str, str], None] | None = None,
        audit: Audit | None = None,
    ) -> None:
        self.prefix = f"hammer/{bench_id}/cmd"
        self._handle = handle
        self._refused = refused  # (name, why) of each command refused here
        self._audit = audit
        self._queryable = session.declare_queryable(f"{self.prefix}/*", self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        name, value = str(query.key_expr).removeprefix(self.prefix + "/")[:32], None
        try:
            command, reply = self._answer(name, query.payload)
            value = command.value if command is not None else None
            text = json.dumps({"schema": SCHEMA, **reply}, allow_nan=False)
        except Exception as exc:  # one reply, whatever went wrong (never the value back)
            reply = {"ok": False, "error": type(exc).__name__}
            text = json.dumps({"schema": SCHEMA, **reply})
        query.reply(query.key_expr, text.encode())
        if self._audit is not None:
            info = query.source_info  # set by the sender, if at all: a claim, not a proof
            self._audit(name, value, reply, str(info.source_id.zid) if info else None)

    def _answer(
        self, name: str, payload: zenoh.ZBytes | None
    ) -> tuple[Command | None, dict[str, Any]]:
        size = len(payload) if payload is not None else 0
        try:
            if size > MAX_PAYLOAD_BYTES:  # refused by its length, never copied out
                raise oversize(name, size)
            command = parse(name, payload.to_bytes() if payload is not None else b"")
        except CommandError as exc:
            if self._refused is not None:
                self._refused(name, str(exc))
            return None, {"ok": False, "error": str(exc)}
        try:
            return command, self._handle(command)
        except Exception as exc:  # a command must answer, whatever went wrong
            return command, {"ok": False, "error": f"{command.name}: {type(exc).__name__}"}

    def close(self) -> None:
        self._queryable.undeclare()  # type: ignore[no-untyped-call]


def query(
    session: zenoh.Session, bench_id: str, name: str, value: Any = None, timeout_s: float = 2.0
) -> dict[str, Any] | None:
    """Send one command; its reply, or None when no daemon answered within timeout_s."""
    payload = json.dumps({"value": value}).encode() if value is not None else b""
    # the replies channel ends by itself after timeout_s
    for reply in session.get(f"hammer/{bench_id}/cmd/{name}", payload=payload, timeout=timeout_s):
        if reply.ok is not None:
            doc: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
            return doc
    return None


def record_of(sample: zenoh.Sample) -> dict[str, Any] | None:
    """A sample's JSON object (a record), or None if it is not one."""
    try:
        doc = json.loads(sample.payload.to_bytes())
    except ValueError:
        return None
    return doc if isinstance(doc, dict) else None


def declare_records_subscriber(
    session: zenoh.Session,
    key: str,
    callback: Callable[[zenoh.Sample], None],
    *,
    daemon_there: bool,
    max_samples: int | None = None,
) -> Any:
    """zenoh-ext's advanced subscriber on a record key (impact, fault, summary) with the
    daemon's history from its first record.

    `daemon_there`: the publisher is on the network already (its liveliness token seen):
    history alone. zenoh-ext 1.10.2 starts a second query beside the initial one for a
    publisher it detects as late and, with recovery on, for the first live sample it buffers
    meanwhile; a live sample that comes between the two queries' ends is delivered at once and
    the history buffered before it is then dropped as old. Against a virtual-time daemon a late
    joiner got seq 216… instead of 1…: 3–4 joins in 16 with either, 0 in 16 with history alone.
    Otherwise (a daemon that may come later, or any bench of a wildcard): late-publisher
    detection and heartbeat recovery, whose queries then race only what a new daemon publishes
    before the routes to it exist."""
    history = ze.HistoryConfig(detect_late_publishers=not daemon_there, max_samples=max_samples)
    recovery = None if daemon_there else ze.RecoveryConfig(periodic_queries=None, heartbeat=True)
    return ze.declare_advanced_subscriber(
        session, key, callback, history=history, recovery=recovery, subscriber_detection=True
    )


def recent_records(
    session: zenoh.Session, bench_id: str, kind: str, n: int, timeout_s: float = 0.5
) -> list[dict[str, Any]]:
    """The last n records of `kind` (impact, fault) from the daemon's history, oldest first:
    zenoh-ext's advanced subscriber asks the daemon's cache for them."""
    got: list[dict[str, Any]] = []
    done = threading.Event()

    def take(sample: zenoh.Sample) -> None:
        doc = record_of(sample)
        if doc is not None:
            got.append(doc)
            if len(got) >= n:
                done.set()

    there = bench_id_taken(session, bench_id, timeout_s)
    key = f"hammer/{bench_id}/{kind}"
    sub = declare_records_subscriber(session, key, take, daemon_there=there, max_samples=n)
    try:
        done.wait(timeout_s)
    finally:
        sub.undeclare()
    return got[-n:]


def bench_id_taken(session: zenoh.Session, bench_id: str, timeout_s: float = 0.5) -> bool:
    """Another daemon's liveliness token for this bench id is on the network."""
    replies = session.liveliness().get(f"hammer/{bench_id}/alive", timeout=timeout_s)
    return any(reply.ok is not None for reply in replies)
