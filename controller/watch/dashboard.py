"""`hammer dash`: the live dashboard. One page (controller/watch/static/) served by aiohttp on
127.0.0.1, pushed the telemetry of every bench on the Zenoh network over a WebSocket,
coalesced at 25 Hz. The server only subscribes: the daemons' loops never notice it.

aiohttp (not starlette + uvicorn): one well-kept package does the HTTP, the WebSocket and the
asyncio server the page needs, and its test client covers it without a second library.

What the page gets, per bench: impact records (history from the first, through zenoh-ext's
advanced subscriber), state, current samples, loop statistics, faults, the status reply every
second (link counters, device, coils), the `[robot]` parameters from `cmd/config` with the
closed-form v_res and the best fixed-t_s speed, and whether the daemon is alive. Malformed
payloads are dropped and counted; nothing a daemon sends can stop the server. Commands: the
E-STOP always; start, stop, rearm, mode and t_s only with `allow_commands`.

Who may use it: a request from another site's page (an `Origin` not the dashboard's own: a
form posted at it, a WebSocket opened from elsewhere) is refused, and a command must be JSON
(a cross-site page cannot send that without asking first). With a token (`--token-file`,
required off this machine, with TLS) every request shows it: `?token=` once (it becomes a
cookie), the cookie, or `Authorization: Bearer`.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import hmac
import json
import ssl
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

import zenoh
from aiohttp import WSMsgType, web
from aiohttp.typedefs import Handler

from controller.commands import COMMANDS, MAX_PAYLOAD_BYTES
from controller.telemetry import declare_records_subscriber, open_session, query

PUSH_S = 0.04  # 25 Hz
STATUS_S = 1.0
KEEP_IMPACTS = 20_000
KEEP_SAMPLES = 5_000  # per coil: 5 s at 1 kHz
READ_ONLY = ("status", "config")
ALWAYS = ("estop",)
TOKEN_COOKIE = "hammer_dash_token"


@dataclass
class BenchView:
    """What the dashboard knows of one bench (touched by Zenoh's threads: under `lock`)."""

    bench_id: str
    alive: bool = False
    alive_changed_ns: int = 0
    impacts: collections.deque[dict[str, Any]] = field(
        default_factory=lambda: collections.deque(maxlen=KEEP_IMPACTS)
    )
    faults: collections.deque[dict[str, Any]] = field(
        default_factory=lambda: collections.deque(maxlen=500)
    )
    samples: collections.deque[tuple[int, float, float]] = field(
        default_factory=lambda: collections.deque(maxlen=KEEP_SAMPLES)
    )
    state: dict[str, Any] | None = None
    loop: dict[str, Any] | None = None
    status: dict[str, Any] | None = None
    summary: dict[str, Any] | None = None
    refs: dict[str, Any] = field(default_factory=dict)  # robot, v_res, v_best, t_s_best
    run: int = 0  # counts the runs seen: a new one (impact counts start again) resets the page
    refs_pending: bool = False  # a thread is computing the references
    # what the pushers have sent so far (counts of the deques above, with their drops)
    added: collections.Counter[str] = field(default_factory=collections.Counter)
    lock: threading.Lock = field(default_factory=threading.Lock)


def references(config: dict[str, Any]) -> dict[str, Any]:
    """v_res (closed form) and the best fixed-t_s speed of a daemon's config: the force is
    F_mag at the drive current, (I/15 A)² of the [robot] force (the sim device's law)."""
    from controller.tune_sim import best_fixed_t_s
    from estimator import closed_form as cf
    from estimator.params import HammerParams

    robot = HammerParams.from_mapping(config["robot"])
    current = float(config.get("coils", {}).get("current_A", 15.0))
    p = dataclasses.replace(robot, force=robot.force * (current / 15.0) ** 2)
    friction = p.friction if p.friction < p.force else 0.0
    v_res = cf.v_res(p.k, p.e, p.force, p.length, p.mass, friction)
    v_best, t_s_best = best_fixed_t_s(p)
    return {
        "robot": dataclasses.asdict(robot),
        "current_A": current,
        "v_res": v_res,
        "v_best": v_best,
        "t_s_best": t_s_best,
    }


class Watcher:
    """The Zenoh side: subscribers on every bench, the status poll, the config fetch."""

    def __init__(
        self, connect: list[str], preselect: str | None, settings: Mapping[str, Any] | None = None
    ) -> None:
        self.session = open_session([], connect, settings)
        self.benches: dict[str, BenchView] = {}
        self.malformed = 0
        self.preselect = preselect
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._subs: list[Any] = [
            # any bench, some of them started later: late-publisher detection on
            declare_records_subscriber(
                self.session, f"hammer/*/{kind}", self._on_sample, daemon_there=False
            )
            for kind in ("impact", "fault", "summary")
        ]
        self._subs += [
            self.session.declare_subscriber(f"hammer/*/{kind}", self._on_sample)
            for kind in ("state", "samples/current", "loop")
        ]
        self._live = self.session.liveliness().declare_subscriber(
            "hammer/*/alive", self._on_alive, history=True
        )
        self._poller = threading.Thread(target=self._poll, name="status", daemon=True)
        self._poller.start()

    def view(self, bench_id: str) -> BenchView:
        with self._lock:
            if bench_id not in self.benches:
                self.benches[bench_id] = BenchView(bench_id)
            return self.benches[bench_id]

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) != 3:
            return
        view = self.view(parts[1])
        with view.lock:
            view.alive = sample.kind == zenoh.SampleKind.PUT
            view.alive_changed_ns = time.time_ns()
            if view.alive:  # a daemon (re)started: its references may have changed
                view.refs = {}

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            _, bench, kind = str(sample.key_expr).split("/", 2)
            doc = json.loads(sample.payload.to_bytes())
            if not isinstance(doc, dict):
                raise ValueError("not an object")
            self._take(self.view(bench), kind, doc)
        except Exception:  # a payload that is not ours: counted, dropped
            with self._lock:
                self.malformed += 1

    def _take(self, view: BenchView, kind: str, doc: dict[str, Any]) -> None:
        with view.lock:
            if kind == "impact":
                if view.impacts and doc.get("seq", 0) <= view.impacts[-1].get("seq", 0):
                    view.impacts.clear()  # a new run: impact counts start again
                    view.added["impact"] = 0
                    view.run += 1
                view.impacts.append(doc)
                view.added["impact"] += 1
            elif kind == "fault":
                view.faults.append(doc)
                view.added["fault"] += 1
            elif kind == "samples/current":
                rows = zip(doc["times_ns"], doc["i_ant_A"], doc["i_post_A"], strict=True)
                for t, a, b in rows:
                    view.samples.append((int(t), float(a), float(b)))
                    view.added["sample"] += 1
            elif kind == "state":
                view.state = doc
            elif kind == "loop":
                view.loop = doc
                view.added["loop"] += 1
            elif kind == "summary":
                view.summary = doc

    def _poll(self) -> None:
        """Each alive bench's status once a second; its references once per daemon."""
        while not self._closed.wait(STATUS_S):
            with self._lock:
                views = list(self.benches.values())
            for view in views:
                if not view.alive:
                    continue
                try:
                    reply = query(self.session, view.bench_id, "status", timeout_s=1.0)
                    with view.lock:
                        view.status = reply if reply and reply.get("ok") else None
                        needs_refs = not view.refs and not view.refs_pending
                        view.refs_pending = view.refs_pending or needs_refs
                    if needs_refs:  # seconds of simulation: not in the way of the poll
                        threading.Thread(
                            target=self._references, args=(view,), name="refs", daemon=True
                        ).start()
                except Exception:  # a daemon that answers oddly must not stop the poll
                    with self._lock:
                        self.malformed += 1

    def _references(self, view: BenchView) -> None:
        try:
            config = query(self.session, view.bench_id, "config", timeout_s=1.0)
            refs = references(config["config"]) if config and config.get("ok") else {}
        except Exception:  # a config we cannot read: no reference lines, no stop
            refs = {}
            with self._lock:
                self.malformed += 1
        with view.lock:
            view.refs, view.refs_pending = refs, False

    def command(self, bench_id: str, name: str, value: Any) -> dict[str, Any]:
        reply = query(self.session, bench_id, name, value, timeout_s=3.0)
        if reply is None:
            return {"ok": False, "error": f"{name}: no daemon answered (bench {bench_id})"}
        return reply

    def close(self) -> None:
        self._closed.set()
        for sub in self._subs:
            sub.undeclare()
        self._live.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]


def _benches(watcher: Watcher) -> list[dict[str, Any]]:
    with watcher._lock:
        views = sorted(watcher.benches.values(), key=lambda v: v.bench_id)
    return [{"id": v.bench_id, "alive": v.alive} for v in views]


def _update(view: BenchView, sent: dict[str, int], full: bool) -> dict[str, Any]:
    """What the page has not had yet of one bench (all of it when `full`)."""
    with view.lock:
        full = full or sent.get("run") != view.run
        sent["run"] = view.run
        out: dict[str, Any] = {"type": "snapshot" if full else "update", "bench": view.bench_id}
        for key, items in (("impact", view.impacts), ("fault", view.faults)):
            new = view.added[key] - (0 if full else sent.get(key, 0))
            out[key + "s"] = list(items)[-new:] if new > 0 else []
            sent[key] = view.added[key]
        new = view.added["sample"] - (0 if full else sent.get("sample", 0))
        out["samples"] = list(view.samples)[-new:] if new > 0 else []
        sent["sample"] = view.added["sample"]
        out |= {
            "state": view.state,
            "loop": view.loop,
            "loop_n": view.added["loop"],
            "status": view.status,
            "summary": view.summary,
            "refs": view.refs,
            "alive": view.alive,
        }
    return out


class Dashboard:
    """The aiohttp application over a Watcher."""

    def __init__(self, watcher: Watcher, allow_commands: bool, token: str | None = None) -> None:
        self.watcher = watcher
        self.allow_commands = allow_commands
        self.token = token
        self.app = web.Application(client_max_size=MAX_PAYLOAD_BYTES, middlewares=[self._guard])
        self.app.add_routes(
            [
                web.get("/", self.index),
                web.get("/static/{name}", self.static),
                web.get("/ws", self.socket),
                web.post("/api/cmd/{name}", self.command),
            ]
        )

    @web.middleware
    async def _guard(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        """Another site's page, a command that is not JSON, a missing or wrong token: refused
        before any handler runs."""
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"{request.scheme}://{request.host}":
            return _refusal(403, f"a request from another site's page ({origin[:80]})")
        if request.method == "POST" and request.content_type != "application/json":
            return _refusal(415, "a command is sent as application/json")
        if self.token is None:
            return await handler(request)
        given = request.query.get("token")
        if given is not None:
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                return _refusal(401, "wrong token")
            # into a cookie, and off the address bar (and out of the browser's history)
            rest = {k: v for k, v in request.query.items() if k != "token"}
            response = web.HTTPSeeOther(request.rel_url.with_query(rest))
            response.set_cookie(
                TOKEN_COOKIE,
                self.token,
                httponly=True,
                samesite="Strict",
                secure=request.secure,
                path="/",
            )
            return response
        header = request.headers.get("Authorization", "")
        shown = header.removeprefix("Bearer ") if header.startswith("Bearer ") else None
        shown = shown if shown is not None else request.cookies.get(TOKEN_COOKIE)
        if shown is None or not hmac.compare_digest(shown.encode(), self.token.encode()):
            return _refusal(401, "a token is needed (open the page as ?token=<the token>)")
        return await handler(request)

    async def index(self, request: web.Request) -> web.Response:
        return web.Response(text=_static("index.html"), content_type="text/html")

    async def static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in ("dash.js", "dash.css"):
            raise web.HTTPNotFound()
        kind = "text/javascript" if name.endswith(".js") else "text/css"
        return web.Response(text=_static(name), content_type=kind)

    async def socket(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=MAX_PAYLOAD_BYTES)
        await ws.prepare(request)
        bench = request.query.get("bench") or self.watcher.preselect
        sent: dict[str, int] = {}
        full = True
        hello = {
            "type": "hello",
            "allow_commands": self.allow_commands,
            "commands": [c for c in COMMANDS if c not in READ_ONLY],
            "preselect": self.watcher.preselect,
        }
        await ws.send_str(json.dumps(hello))
        reader = asyncio.ensure_future(self._read_choice(ws))
        try:
            while not ws.closed:
                benches = _benches(self.watcher)
                if bench is None and benches:
                    bench = benches[0]["id"]
                if reader.done():  # the page picked another bench
                    choice = reader.result()
                    if choice is None:
                        break
                    bench, sent, full = choice, {}, True
                    reader = asyncio.ensure_future(self._read_choice(ws))
                doc: dict[str, Any] = {
                    "type": "tick",
                    "benches": benches,
                    "selected": bench,
                    "malformed": self.watcher.malformed,
                    "server_mono_ns": time.monotonic_ns(),
                    "server_wall_ns": time.time_ns(),
                }
                if bench is not None and bench in self.watcher.benches:
                    doc["view"] = _update(self.watcher.view(bench), sent, full)
                    full = False
                try:
                    text = json.dumps(doc, allow_nan=False)
                except ValueError:  # a NaN from somewhere: that tick is skipped, counted
                    self.watcher.malformed += 1
                    text = json.dumps({k: v for k, v in doc.items() if k != "view"})
                await ws.send_str(text)
                await asyncio.sleep(PUSH_S)
        except (ConnectionResetError, RuntimeError):
            pass  # the page went away
        finally:
            reader.cancel()
        return ws

    async def _read_choice(self, ws: web.WebSocketResponse) -> str | None:
        """The bench the page asks for next ({"select": ID}); None when it closes."""
        async for msg in ws:
            if msg.type != WSMsgType.TEXT:
                continue
            try:
                doc = json.loads(msg.data)
                if isinstance(doc, dict) and isinstance(doc.get("select"), str):
                    return str(doc["select"])[:64]
            except ValueError:
                continue
        return None

    async def command(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in COMMANDS:
            return web.json_response({"ok": False, "error": f"unknown command {name[:32]!r}"})
        if name not in ALWAYS and name not in READ_ONLY and not self.allow_commands:
            return web.json_response(
                {"ok": False, "error": f"{name}: this dashboard is read-only (--allow-commands)"},
                status=403,
            )
        try:
            body = await request.json() if request.can_read_body else {}
        except ValueError:
            return web.json_response({"ok": False, "error": "the body is not JSON"}, status=400)
        bench = body.get("bench") if isinstance(body, dict) else None
        if not isinstance(bench, str) or bench not in self.watcher.benches:
            return web.json_response({"ok": False, "error": "no such bench"}, status=400)
        value = body.get("value")
        reply = await asyncio.to_thread(self.watcher.command, bench, name, value)
        return web.json_response(reply)


def _refusal(status: int, why: str) -> web.Response:
    return web.json_response({"ok": False, "error": f"refused: {why}"}, status=status)


def _static(name: str) -> str:
    return resources.files("controller.watch").joinpath("static", name).read_text()


async def serve(
    connect: list[str],
    host: str,
    port: int,
    *,
    preselect: str | None,
    allow_commands: bool,
    ready: Any = None,
    stop: asyncio.Event | None = None,
    settings: Mapping[str, Any] | None = None,
    tls: ssl.SSLContext | None = None,
    token: str | None = None,
) -> None:
    """Serve until `stop` is set (or forever); over HTTPS with `tls`, to the holders of
    `token` only when it is given."""
    watcher = Watcher(connect, preselect, settings)
    dashboard = Dashboard(watcher, allow_commands, token)
    runner = web.AppRunner(dashboard.app, access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, host, port, ssl_context=tls)
    try:
        await site.start()
        if ready is not None:
            ready(runner.addresses)
        await (stop or asyncio.Event()).wait()
    finally:
        await runner.cleanup()
        watcher.close()
