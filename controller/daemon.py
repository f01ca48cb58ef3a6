"""`hammer run` / `hammerd`: the bench daemon on one machine: the loop composed from the
validated config (controller/config.py), logs, signals, the Zenoh session, the summary.

Logs are structlog JSON lines on stderr (readable console lines on a terminal); stdout stays
free for `--summary-json -`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

from controller import package_version, precompile
from controller.commands import Command, preview
from controller.config import DaemonConfig, LoopConfig, TelemetryConfig
from controller.loop import BenchLoop, Sink
from controller.network import (
    Credentials,
    NetworkConfigError,
    Tls,
    check_tls_listeners,
    daemon_settings,
    open_doors,
    read_password,
    refuse_open_doors,
)
from controller.sdnotify import Notifier
from controller.service import STOP_SIGNALS, StatusLine, configure_logging
from controller.strategies.online import DaemonStrategies
from controller.supervisor import SafetyLatch, SafetyLimits, Supervisor
from controller.telemetry import CommandServer, Telemetry, bench_id_taken, open_session
from firmware_sim.device import DeviceSettings
from firmware_sim.realtime import enter_realtime, leave_realtime, probe_realtime
from hal.base import open_backend
from hal.clock import RealClock, VirtualClock, Wakeup

if TYPE_CHECKING:
    from controller.recording import Recorder


def network_settings(tcfg: TelemetryConfig) -> tuple[dict[str, Any], list[str]]:
    """The Zenoh settings of `[telemetry.auth]` and `[telemetry.tls]`, and the endpoints off
    this machine that lack them (allowed only with `insecure_network`: a NetworkConfigError
    names them otherwise)."""
    auth, tls = tcfg.auth, tcfg.tls
    mutual = tls is not None and tls.mutual
    doors = open_doors(
        tcfg.listen,
        tcfg.connect,
        auth=auth is not None and (auth.users_file is not None or mutual),
        connect_auth=auth is not None and (auth.user is not None or mutual),
        tls=tls is not None,
    )
    refuse_open_doors(doors, tcfg.insecure_network, "[telemetry] insecure_network")
    if tls is not None and auth is None:
        raise NetworkConfigError(
            "telemetry.tls without telemetry.auth: who may command? (add [telemetry.auth])"
        )
    files = Tls(tls.ca, tls.cert, tls.key, tls.mutual) if tls is not None else None
    check_tls_listeners(tcfg.listen, files, "telemetry.")
    if auth is None:
        return {}, doors
    own = None
    if auth.user is not None and auth.password_file is not None:
        password = read_password("telemetry.auth.password_file", auth.password_file)
        own = Credentials(auth.user, password)
    settings = daemon_settings(tcfg.bench_id, auth.users_file, auth.operators, files, own)
    return settings, doors


async def run_daemon(
    cfg: DaemonConfig,
    *,
    duration_s: float | None,
    impacts: int | None,
    status_line: bool = False,
) -> dict[str, Any]:
    status = StatusLine(sys.stderr)
    log = configure_logging(status)
    if cfg.loop.realtime:  # refused before anything starts, naming the missing privilege
        probe_realtime(cfg.loop.rt_priority, cfg.loop.cpu)
    clock = loop_clock(cfg.loop)
    telemetry: Telemetry | None = None
    server: CommandServer | None = None
    session = None
    running = asyncio.get_running_loop()
    if cfg.telemetry.enabled:
        settings, doors = network_settings(cfg.telemetry)
        if doors:
            log.warning("insecure network", endpoints=doors)
        session = open_session(
            cfg.telemetry.listen, cfg.telemetry.connect, settings, cfg.telemetry.mode
        )
        if bench_id_taken(session, cfg.telemetry.bench_id):
            session.close()  # type: ignore[no-untyped-call]
            raise OSError(
                f"bench id {cfg.telemetry.bench_id!r} is held by another daemon on this Zenoh "
                f"network (hammer/{cfg.telemetry.bench_id}/alive): stop it, or choose another "
                "--bench-id"
            )
        telemetry = Telemetry(session, cfg.telemetry.bench_id, history=cfg.telemetry.history)
    sink: Sink | None = telemetry
    recorder: Recorder | None = None
    if cfg.recording.path is not None:  # (its path was checked before anything ran)
        # (here: mcap's reader and writer are 20 ms of every start that records nothing)
        from controller.recording import Recorder, RecorderSink

        recorder = Recorder(
            cfg.recording.path,
            cfg.telemetry.bench_id,
            config=cfg.model_dump(mode="json"),
            version=package_version(),
        )
        if telemetry is not None:  # the recording takes telemetry's bytes
            telemetry.tap = recorder.tap
        else:
            sink = RecorderSink(recorder)
    loop = compose_loop(cfg, clock, sink, on_fault=lambda fault: log_fault(log, loop, fault))
    strategy = loop.strategy
    if session is not None:

        def handle(command: Command) -> dict[str, Any]:
            name, value = command.name, command.value
            if name == "config":
                return {"ok": True, "config": cfg.model_dump(mode="json")}
            if not loop.running:
                return {
                    "ok": False,
                    "error": f"{name}: the loop is not running (starting or stopped)",
                }
            log.info("command", name=name, value=preview(value))
            future = asyncio.run_coroutine_threadsafe(loop.execute(name, value), running)
            reply = future.result(timeout=2.0)
            if not reply["ok"]:
                log.warning("command refused", name=name, error=reply["error"])
            return reply

        def refused(name: str, why: str) -> None:
            log.warning("command refused", name=name, error=why)

        def audit(name: str, value: Any, reply: dict[str, Any], source: str | None) -> None:
            doc = {
                "command": name,
                "value": preview(value) if value is not None else None,
                "ok": bool(reply.get("ok")),
                "error": reply.get("error"),
                # who: the sender's Zenoh id if its query carries one; the authenticated user
                # is the access control's business and Zenoh does not hand it to a queryable
                "source_zid": source,
            }
            if telemetry is not None and not running.is_closed():  # from the loop's thread,
                running.call_soon_threadsafe(publish_audit, doc)  # as every record

        def publish_audit(doc: dict[str, Any]) -> None:
            if telemetry is not None:  # (device time: on the loop's thread only)
                telemetry.audit({"t": loop.hal.now() / 1e9 if loop.running else None, **doc})

        server = CommandServer(session, cfg.telemetry.bench_id, handle, refused, audit)
    notifier = Notifier()

    def ready() -> None:
        if cfg.loop.realtime:  # the loop's thread only: the workers so far stay normal, and
            # the executor's (the tuner's fits) leave it as they start
            running.set_default_executor(ThreadPoolExecutor(initializer=leave_realtime))
            enter_realtime(cfg.loop.rt_priority, cfg.loop.cpu)
        log.info("ready", device=cfg.hal.backend)
        notifier.ready("loop running")

    for sig in STOP_SIGNALS:
        running.add_signal_handler(sig, loop.request_stop, f"signal {signal.Signals(sig).name}")

    def show(lp: BenchLoop) -> None:
        notifier.watchdog()  # once a second, from the loop itself
        if status_line:
            v = lp.speeds[-1] if lp.speeds else math.nan
            t_s_ms = math.nan if lp.strategy.t_s is None else lp.strategy.t_s * 1e3
            p99 = lp.lateness.recent_us()["p99"]
            status.show(
                f"impacts {lp.impacts:5d}  v_last {v:6.3f} m/s  t_s {t_s_ms:7.3f} ms  "
                f"loop p99 {p99:7.1f} µs"
            )

    wake = clock.wake if isinstance(clock, RealClock) else "virtual"
    log.info(
        "start",
        strategy=strategy.name,
        clock=cfg.loop.clock,
        wake=wake,
        rate_hz=cfg.loop.rate_hz,
        hal=cfg.hal.backend,
        t_s0=strategy.t_s,
        telemetry=cfg.telemetry.listen if cfg.telemetry.enabled else None,
    )
    exit_reason = "exception"
    try:
        summary = await loop.run(
            duration_s=duration_s,
            impacts=impacts,
            on_status=show,
            on_ready=ready,
            ahead=lambda: compile_ahead(log),
        )
        doc = summary.as_json()
        exit_reason = doc["exit_reason"]
        record = {k: doc[k] for k in ("impacts", "v_avg_last100", "t_s_final", "exit_reason")}
        if telemetry is not None:  # the run's end, for recorders and dashboards (and our own)
            telemetry.summary(record)
        elif recorder is not None:
            recorder.record_doc("summary", record)
    finally:
        if cfg.loop.realtime:
            # the loop has ended, coils off: the shutdown (Zenoh, the recording, the
            # interpreter's exit) at FIFO would starve the real-time processes beside it on
            # this CPU for as long as it takes
            leave_realtime()
        notifier.stopping()
        if server is not None:
            server.close()
        if telemetry is not None:
            telemetry.close()
        if recorder is not None:
            recorder.close(exit_reason)
        if session is not None:
            session.close()  # type: ignore[no-untyped-call]
        for sig in STOP_SIGNALS:
            running.remove_signal_handler(sig)
        clock.close()
        notifier.close()
    status.end()
    log.info(
        "stop",
        exit_reason=doc["exit_reason"],
        impacts=doc["impacts"],
        coils_off=doc["coils_off_at_exit"],
    )
    return doc


async def compile_ahead(log: structlog.stdlib.BoundLogger) -> None:
    """On an empty or outdated numba cache (`precompile.stale`), `python -m
    controller.precompile` first: its groups side by side (faster than one kernel after
    another in here: docs/loop.md has the figures), in a session of its own, so that a stop
    (the run's task cancelled) kills it and its workers at once. If it fails, the warm-ups
    compile what is missing, as before."""
    reason = precompile.stale()
    if reason is None:
        return
    log.info("precompile", reason=reason)
    t0 = time.monotonic()
    try:
        child = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "controller.precompile",
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE,
            start_new_session=True,
        )
    except OSError as exc:  # (no process to be had: the warm-ups compile)
        log.warning("precompile failed", seconds=0.0, code=None, detail=str(exc))
        return
    try:
        _, err = await child.communicate()
    except asyncio.CancelledError:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.pid, signal.SIGKILL)
        raise
    seconds = round(time.monotonic() - t0, 1)
    if child.returncode == 0:
        log.info("precompiled", seconds=seconds)
    else:
        tail = "\n".join(err.decode(errors="replace").strip().splitlines()[-3:])
        log.warning("precompile failed", seconds=seconds, code=child.returncode, detail=tail)


def loop_clock(cfg: LoopConfig) -> VirtualClock | RealClock:
    """The loop's clock from `[loop]`; in real-time mode with the interpreter's switch interval
    at `rt_switch_interval_us` (a normal-mode loop keeps Python's 5 ms: beside other busy
    processes a shorter one made more overruns, the GIL handed to workers within the ticks)
    and spinning `rt_spin_us` before each tick (`spin_us` in normal mode, where the wake-up's
    tail is the machine's and a spin only costs CPU)."""
    if cfg.clock == "virtual":
        return VirtualClock()
    return RealClock(
        wake=cfg.wake,
        spin_ns=round(cfg.tick_spin_us * 1e3),
        switch_interval_s=cfg.rt_switch_interval_us / 1e6 if cfg.realtime else None,
    )


def compose_loop(
    cfg: DaemonConfig,
    clock: VirtualClock | RealClock,
    sink: Sink | None,
    on_fault: Callable[[dict[str, Any]], None] | None = None,
) -> BenchLoop:
    """The daemon's loop from its validated config: the backend, the strategies at the drive
    of `[coils]`, the supervisor with `[safety]`'s limits (and its latch). The experiments'
    in-process bench is composed here too, so that it is this daemon."""
    wakeup = Wakeup()  # the loop's, set by the tuner's worker and a CAN backend's reader
    hal = open_backend(cfg.hal.backend, **_backend_args(cfg, clock, wakeup))
    strategies = DaemonStrategies(cfg, wakeup)
    drive = strategies.drive()
    supervisor = Supervisor(
        SafetyLimits(
            i_max_A=cfg.safety.i_max_A,
            i2t_limit_A=cfg.safety.i2t_limit_A,
            thermal_tau_s=cfg.safety.thermal_tau_s,
            stall_s=cfg.safety.stall_s,
            max_overrun_share=cfg.safety.max_overrun_share,
            stop_on_link_loss=cfg.hal.on_link_loss == "stop",
        ),
        latch=None if cfg.safety.latch_file is None else SafetyLatch(cfg.safety.latch_file),
    )
    return BenchLoop(
        clock,
        hal,
        strategies.strategy(cfg.loop.strategy, cfg.loop.t_s, drive),
        supervisor,
        rate_hz=cfg.loop.rate_hz,
        sink=sink,
        plant=strategies.plant(drive.current_A),
        strategies=strategies,
        drive=drive,
        autostart=cfg.loop.autostart,
        on_fault=on_fault,
        wakeup=wakeup,
    )


def log_fault(log: structlog.stdlib.BoundLogger, loop: BenchLoop, fault: dict[str, Any]) -> None:
    """A fault as it happens: an error when it stopped the drive, a warning otherwise."""
    stopped = loop.supervisor.stopped_reason == fault["code"]
    (log.error if stopped else log.warning)("fault", **fault, stops=stopped)


def _backend_args(
    cfg: DaemonConfig, clock: VirtualClock | RealClock, wakeup: Wakeup
) -> dict[str, Any]:
    """What the configured backend is built from: the in-process board takes the plant and
    the sensor settings; a real link takes its port (the board has its own settings)."""
    if cfg.hal.backend in ("serial", "can", "direct"):
        from hal.link import LinkSettings

        link = LinkSettings(
            link_timeout_s=cfg.hal.link_timeout_s, open_timeout_s=cfg.hal.open_timeout_s
        )
        if cfg.hal.backend == "direct":
            assert cfg.hal.power is not None and cfg.hal.sensors is not None
            power = cfg.hal.power
            return {
                "sensors_port": cfg.hal.sensors.port,
                "kind": power.kind,
                "power_port": power.port,
                "power_interface": power.interface,
                "power_channel": power.channel,
                "node_ids": power.node_ids,
                "host_node_id": power.host_node_id,
                "power_bitrate": power.bitrate,
                "supply_V": power.supply_V,
                "stage_timeout_s": power.timeout_s,
                "hold_s": power.hold_s,
                "period_s": 1.0 / cfg.loop.rate_hz,
                # the stages' thread above the loop's: its ticks are what keep the coils safe
                "rt_priority": min(cfg.loop.rt_priority + 1, 99) if cfg.loop.realtime else None,
                "link": link,
            }
        if cfg.hal.backend == "serial":
            return {"port": cfg.hal.port, "baud": cfg.hal.baud, "link": link}
        return {
            "interface": cfg.hal.can_interface,
            "channel": cfg.hal.can_channel,
            "bitrate": cfg.hal.bitrate,
            "link": link,
            "log_path": cfg.hal.can_log,
            "wakeup": wakeup,
        }
    device = DeviceSettings(
        timing_noise_s=cfg.sensors.timing_noise_s,
        lost_rate=cfg.sensors.lost_rate,
        miss_rate=cfg.sensors.miss_rate,
        watchdog_ns=int(cfg.safety.watchdog_ms * 1e6),
        seed=cfg.loop.seed,
        force_scaling=cfg.coils.force_scaling,
        sensors=cfg.sensors.settings(cfg.loop.seed),
        position=cfg.position.settings(cfg.loop.seed),
    )
    return {"params": cfg.robot, "clock": clock, "settings": device}


def write_summary(doc: dict[str, Any], target: str | None) -> None:
    if target is None:
        return
    text = json.dumps(doc, allow_nan=False, indent=2) + "\n"  # for people too: make demo
    if target == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        Path(target).write_text(text)
