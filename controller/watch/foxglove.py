"""`hammer foxglove`: one bench's telemetry to Foxglove through foxglove-sdk's WebSocket server
(subprotocol `foxglove.sdk.v1`), so the tools robotics people already have open show the run.

One channel per telemetry key, named like the Zenoh key, JSON with a named JSON Schema.
Scalars are fields, not arrays, so that Foxglove's Plot panel plots them per field: a batch of
current samples goes out as one message per sample. With `allow_commands`, the daemon's
commands are Foxglove services (`hammer/<id>/cmd/<name>`, request `{"value": …}`, the reply as
the daemon gave it); without, there are none to call.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Mapping
from typing import Any

import foxglove
import zenoh
from foxglove.websocket import Capability

from controller.commands import COMMANDS
from controller.recording import SCHEMAS
from controller.telemetry import declare_records_subscriber, open_session, query

SAMPLE_SCHEMA = {
    "title": "hammer.CurrentSample",
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer"},
        "i_ant_A": {"type": "number"},
        "i_post_A": {"type": "number"},
    },
}
COMMAND_SCHEMA = {"title": "hammer.Command", "type": "object", "properties": {"value": {}}}
KINDS = ("impact", "fault", "state", "samples/current", "loop", "summary")


def _schema(doc: dict[str, Any]) -> foxglove.Schema:
    return foxglove.Schema(name=doc["title"], encoding="jsonschema", data=json.dumps(doc).encode())


class Bridge:
    def __init__(
        self,
        connect: list[str],
        bench_id: str,
        host: str,
        port: int,
        allow_commands: bool,
        settings: Mapping[str, Any] | None = None,
    ) -> None:
        self.bench_id = bench_id
        self.session = open_session([], connect, settings)
        self.context = foxglove.Context()
        self.malformed = 0
        self.forwarded = 0
        self._lock = threading.Lock()
        prefix = f"hammer/{bench_id}/"
        self.channels = {
            kind: foxglove.Channel(
                prefix + kind,
                schema=_schema(SAMPLE_SCHEMA if kind == "samples/current" else SCHEMAS[kind]),
                message_encoding="json",
                context=self.context,
            )
            for kind in KINDS
        }
        services = [self._service(name) for name in COMMANDS] if allow_commands else []
        self.server = foxglove.start_server(
            name=f"hammer {bench_id}",
            host=host,
            port=port,
            capabilities=[Capability.Services] if services else [],
            supported_encodings=["json"],
            services=services,
            context=self.context,
        )
        self._subs: list[Any] = [
            # as the recorder: detection and recovery, so that what it forwards has no hole
            declare_records_subscriber(
                self.session, prefix + kind, self._taker(kind), daemon_there=False
            )
            for kind in ("impact", "fault", "summary")
        ]
        self._subs += [
            self.session.declare_subscriber(prefix + kind, self._taker(kind))
            for kind in ("state", "samples/current", "loop")
        ]

    @property
    def port(self) -> int:
        return int(self.server.port)

    def _service(self, name: str) -> foxglove.Service:
        schema = foxglove.MessageSchema(encoding="json", schema=_schema(COMMAND_SCHEMA))

        def handle(request: foxglove.ServiceRequest) -> bytes:
            try:
                doc = json.loads(request.payload) if request.payload else {}
                value = doc.get("value") if isinstance(doc, dict) else None
            except ValueError:
                return json.dumps({"ok": False, "error": "the request is not JSON"}).encode()
            reply = query(self.session, self.bench_id, name, value, timeout_s=3.0)
            if reply is None:
                reply = {"ok": False, "error": f"{name}: no daemon answered"}
            return json.dumps(reply).encode()

        return foxglove.Service(
            name=f"hammer/{self.bench_id}/cmd/{name}",
            schema=foxglove.ServiceSchema(
                name=f"hammer.cmd.{name}", request=schema, response=schema
            ),
            handler=handle,
        )

    def _taker(self, kind: str) -> Any:
        channel = self.channels[kind]

        def take(sample: zenoh.Sample) -> None:
            now = time.time_ns()
            try:
                doc = json.loads(sample.payload.to_bytes())
                if not isinstance(doc, dict):
                    raise ValueError("not an object")
                if kind == "samples/current":
                    times = doc["times_ns"]
                    last = times[-1]
                    rows = zip(times, doc["i_ant_A"], doc["i_post_A"], strict=True)
                    for t, a, b in rows:
                        msg = {"t_ns": t, "i_ant_A": a, "i_post_A": b}
                        channel.log(msg, log_time=now - (last - t))
                else:
                    channel.log(doc, log_time=now)
            except Exception:  # not ours: counted, dropped, never the bridge's end
                with self._lock:
                    self.malformed += 1
                return
            with self._lock:
                self.forwarded += 1

        return take

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.server.stop()
        self.session.close()  # type: ignore[no-untyped-call]
