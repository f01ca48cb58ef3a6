"""`hammer run` / `hammerd`: the bench daemon on one machine (config, logs, signals, summary).

One TOML file (`--config`), validated section by section; flags override it. Logs are
structlog JSON lines on stderr (readable console lines on a terminal); stdout stays free for
`--summary-json -`.
"""

from __future__ import annotations

import asyncio
import json
import math
import signal
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import structlog
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from controller.config import ConfigError, RobotConfig, read_toml
from controller.loop import (
    AutoStrategy,
    BenchLoop,
    FixedReflex,
    OpenLoop,
    SafetyLimits,
    Strategy,
    Supervisor,
)
from controller.sdnotify import Notifier
from controller.simulation import default_t_s
from controller.telemetry import DEFAULT_LISTEN, CommandServer, Telemetry, open_session
from controller.tuner import Tuner, TunerSettings
from estimator.partial_loop import Plant
from firmware_sim.device import DeviceSettings
from firmware_sim.plant import laser_beam_x
from hal.base import open_backend
from hal.clock import RealClock, VirtualClock

_Strict = ConfigDict(extra="forbid", frozen=True)


class CoilsConfig(BaseModel):
    model_config = _Strict
    current_A: Annotated[float, Field(gt=0, le=15.0, description="drive current, A")] = 15.0


class SensorsConfig(BaseModel):
    model_config = _Strict
    laser: bool = True
    timing_noise_s: Annotated[float, Field(ge=0, le=0.01)] = 0.0
    lost_rate: Annotated[float, Field(ge=0, lt=1)] = 0.0
    miss_rate: Annotated[float, Field(ge=0, lt=1)] = 0.0


class LoopConfig(BaseModel):
    model_config = _Strict
    rate_hz: Annotated[float, Field(ge=1, le=20_000)] = 1000.0
    clock: Literal["real", "virtual"] = "real"
    wake: Literal["sleep", "timerfd", "asyncio"] = "sleep"  # real clock: how the loop is woken
    spin_us: Annotated[float, Field(ge=0, le=1000)] = 0.0  # real clock: spin before a tick
    strategy: Literal["ideal", "partial", "auto", "open-square", "open-sine"] = "auto"
    t_s: Annotated[float | None, Field(gt=0, le=10)] = None
    freq_hz: Annotated[float, Field(gt=0, le=100, description="open loop: drive frequency")] = 7.8
    seed: Annotated[int, Field(ge=0)] = 0
    autostart: bool = True  # drive from the start (False: wait for cmd/start)


class SafetyConfig(BaseModel):
    model_config = _Strict
    i_max_A: Annotated[float, Field(gt=0, le=15.0)] = 15.0
    i2t_limit_A: Annotated[float, Field(gt=0, le=15.0)] = 15.0
    thermal_tau_s: Annotated[float, Field(gt=0, le=3600)] = 60.0
    stall_s: Annotated[float, Field(gt=0, le=60)] = 2.0
    max_overrun_share: Annotated[float, Field(gt=0, le=1)] = 0.2
    watchdog_ms: Annotated[float, Field(gt=0, le=1000)] = 50.0


_CAN_LOGS = (".blf", ".asc", ".log", ".csv", ".trc")  # python-can's loggers, picked by suffix


class HalConfig(BaseModel):
    model_config = _Strict
    backend: Literal["sim", "serial", "can"] = "sim"
    port: str | None = None  # serial: the board's port (a path, or a pyserial URL)
    baud: Annotated[int, Field(ge=1200, le=12_000_000)] = 115200
    can_interface: str | None = None  # can: python-can interface (socketcan, virtual, …)
    can_channel: str | None = None  # can: its channel (can0, 127.0.0.1:PORT for hammer_tcp)
    bitrate: Annotated[int, Field(ge=10_000, le=1_000_000)] = 500_000
    can_log: Path | None = None  # can: capture every frame (.blf, .asc, … by suffix)
    link_timeout_s: Annotated[float, Field(ge=0.02, le=10)] = 0.1
    on_link_loss: Literal["stop", "wait"] = "stop"
    open_timeout_s: Annotated[float, Field(gt=0, le=600)] = 5.0

    @model_validator(mode="after")
    def _port_for_serial(self) -> HalConfig:
        if self.backend == "serial" and not self.port:
            raise ValueError("hal.port: backend 'serial' needs a port (--port PORT)")
        if self.backend == "can" and not (self.can_interface and self.can_channel):
            raise ValueError(
                "hal.can_interface, hal.can_channel: backend 'can' needs both "
                "(--can-interface NAME --can-channel CH)"
            )
        if self.can_log is not None and self.can_log.suffix.lower() not in _CAN_LOGS:
            raise ValueError(
                f"hal.can_log = '{self.can_log}': choose a suffix of {', '.join(_CAN_LOGS)}"
            )
        return self


Endpoint = Annotated[str, Field(pattern=r"^(tcp|udp|tls|quic|unixsock-stream|ws)/.+$")]


class TelemetryConfig(BaseModel):
    model_config = _Strict
    enabled: bool = True
    bench_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")] = "bench0"
    listen: list[Endpoint] = [DEFAULT_LISTEN]
    connect: list[Endpoint] = []


class DaemonConfig(BaseModel):
    model_config = _Strict
    robot: RobotConfig = RobotConfig()
    coils: CoilsConfig = CoilsConfig()
    sensors: SensorsConfig = SensorsConfig()
    loop: LoopConfig = LoopConfig()
    safety: SafetyConfig = SafetyConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    hal: HalConfig = HalConfig()

    @model_validator(mode="after")
    def _real_time_device(self) -> DaemonConfig:
        if self.hal.backend != "sim" and self.loop.clock == "virtual":
            raise ValueError(
                f"loop.clock = 'virtual': the {self.hal.backend} board runs in real time (use real)"
            )
        return self


# flag dest → (section, key)
RUN_FLAGS = {
    "clock": ("loop", "clock"),
    "strategy": ("loop", "strategy"),
    "ts": ("loop", "t_s"),
    "freq": ("loop", "freq_hz"),
    "rate": ("loop", "rate_hz"),
    "seed": ("loop", "seed"),
    "hal": ("hal", "backend"),
    "port": ("hal", "port"),
    "baud": ("hal", "baud"),
    "can_interface": ("hal", "can_interface"),
    "can_channel": ("hal", "can_channel"),
    "bitrate": ("hal", "bitrate"),
    "can_log": ("hal", "can_log"),
    "bench_id": ("telemetry", "bench_id"),
    "zenoh_listen": ("telemetry", "listen"),
    "zenoh_connect": ("telemetry", "connect"),
    "telemetry": ("telemetry", "enabled"),
    "autostart": ("loop", "autostart"),
}


def load_config(path: Path | None, overrides: dict[str, Any]) -> DaemonConfig:
    """The TOML file (if any) with the given flags on top; errors name the field."""
    doc: dict[str, Any] = read_toml(path) if path is not None else {}
    origin = {}
    for dest, value in overrides.items():
        if value is None:
            continue
        section, key = RUN_FLAGS[dest]
        doc.setdefault(section, {})
        if not isinstance(doc[section], dict):
            raise ConfigError(f"{path}: [{section}] must be a table")
        doc[section][key] = value
        origin[(section, key)] = "--" + dest.replace("_", "-")
    try:
        return DaemonConfig(**doc)
    except ValidationError as err:
        first = err.errors()[0]
        loc = tuple(str(p) for p in first["loc"])
        where = origin.get((loc[0], loc[1])) if len(loc) >= 2 else None
        name = where or f"{path or 'config'}: {'.'.join(loc)}"
        if first["type"] == "extra_forbidden":
            raise ConfigError(f"{name}: unknown key") from None
        if first["type"] == "value_error" and not where:  # a check across fields names them
            message = str(first["msg"]).removeprefix("Value error, ")
            raise ConfigError(f"{path or 'config'}: {message}") from None
        raise ConfigError(f"{name} = {first.get('input')!r}: {first['msg']}") from None


def configure_logging() -> structlog.stdlib.BoundLogger:
    renderer: Any = (
        structlog.dev.ConsoleRenderer(colors=False)
        if sys.stderr.isatty()
        else structlog.processors.JSONRenderer()
    )
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso"),
            renderer,
        ],
        logger_factory=structlog.PrintLoggerFactory(file=sys.stderr),
        cache_logger_on_first_use=False,
    )
    log: structlog.stdlib.BoundLogger = structlog.get_logger("hammerd")
    return log


async def run_daemon(
    cfg: DaemonConfig,
    *,
    duration_s: float | None,
    impacts: int | None,
    status_line: bool = False,
) -> dict[str, Any]:
    log = configure_logging()
    params = cfg.robot.params()
    clock: VirtualClock | RealClock = (
        VirtualClock()
        if cfg.loop.clock == "virtual"
        else RealClock(wake=cfg.loop.wake, spin_ns=round(cfg.loop.spin_us * 1e3))
    )
    hal = open_backend(cfg.hal.backend, **_backend_args(cfg, clock))
    strategy = make_strategy(cfg, cfg.loop.strategy, cfg.loop.t_s)
    supervisor = Supervisor(
        SafetyLimits(
            i_max_A=cfg.safety.i_max_A,
            i2t_limit_A=cfg.safety.i2t_limit_A,
            thermal_tau_s=cfg.safety.thermal_tau_s,
            stall_s=cfg.safety.stall_s,
            max_overrun_share=cfg.safety.max_overrun_share,
            stop_on_link_loss=cfg.hal.on_link_loss == "stop",
        )
    )
    telemetry: Telemetry | None = None
    server: CommandServer | None = None
    session = None
    running = asyncio.get_running_loop()
    if cfg.telemetry.enabled:
        session = open_session(cfg.telemetry.listen, cfg.telemetry.connect)
        telemetry = Telemetry(session, cfg.telemetry.bench_id)
    p = params
    loop = BenchLoop(
        clock,
        hal,
        strategy,
        supervisor,
        rate_hz=cfg.loop.rate_hz,
        sink=telemetry,
        plant=Plant(p.k, p.force, p.length, p.mass, min(p.friction, 0.9 * p.force)),
        make_strategy=lambda name, t_s: make_strategy(cfg, name, t_s),
        autostart=cfg.loop.autostart,
    )
    if session is not None:

        def handle(name: str, value: Any) -> dict[str, Any]:
            if name == "config":
                return {"ok": True, "config": cfg.model_dump(mode="json")}
            if not loop.running:
                return {
                    "ok": False,
                    "error": f"{name}: the loop is not running (starting or stopped)",
                }
            log.info("command", name=name, value=value)
            future = asyncio.run_coroutine_threadsafe(loop.execute(name, value), running)
            reply = future.result(timeout=2.0)
            if not reply["ok"]:
                log.warning("command refused", name=name, error=reply["error"])
            return reply

        server = CommandServer(session, cfg.telemetry.bench_id, handle)
    notifier = Notifier()

    def ready() -> None:
        log.info("ready", device=cfg.hal.backend)
        notifier.ready("loop running")

    for sig in (signal.SIGTERM, signal.SIGINT):
        running.add_signal_handler(sig, loop.request_stop, f"signal {signal.Signals(sig).name}")

    def show(lp: BenchLoop) -> None:
        notifier.watchdog()  # once a second, from the loop itself
        if status_line:
            v = lp.speeds[-1] if lp.speeds else math.nan
            t_s_ms = math.nan if lp.strategy.t_s is None else lp.strategy.t_s * 1e3
            recent = lp.lateness[-1000:]
            p99 = float(np.percentile(recent, 99)) / 1e3 if recent else 0.0
            sys.stderr.write(
                f"\rimpacts {lp.impacts:5d}  v_last {v:6.3f} m/s  t_s {t_s_ms:7.3f} ms  "
                f"loop p99 {p99:7.1f} µs "
            )
            sys.stderr.flush()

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
    try:
        summary = await loop.run(
            duration_s=duration_s,
            impacts=impacts,
            on_status=show,
            on_ready=ready,
        )
    finally:
        notifier.stopping()
        if server is not None:
            server.close()
        if telemetry is not None:
            telemetry.close()
        if session is not None:
            session.close()  # type: ignore[no-untyped-call]
        for sig in (signal.SIGTERM, signal.SIGINT):
            running.remove_signal_handler(sig)
        clock.close()
        notifier.close()
    if status_line:
        sys.stderr.write("\n")
    for fault in summary.faults:
        log.warning("fault", **fault)
    doc = summary.as_json()
    log.info(
        "stop",
        exit_reason=doc["exit_reason"],
        impacts=doc["impacts"],
        coils_off=doc["coils_off_at_exit"],
    )
    return doc


def _backend_args(cfg: DaemonConfig, clock: VirtualClock | RealClock) -> dict[str, Any]:
    """What the configured backend is built from: the in-process board takes the plant and
    the sensor settings; a real link takes its port (the board has its own settings)."""
    if cfg.hal.backend in ("serial", "can"):
        from hal.link import LinkSettings

        link = LinkSettings(
            link_timeout_s=cfg.hal.link_timeout_s, open_timeout_s=cfg.hal.open_timeout_s
        )
        if cfg.hal.backend == "serial":
            return {"port": cfg.hal.port, "baud": cfg.hal.baud, "link": link}
        return {
            "interface": cfg.hal.can_interface,
            "channel": cfg.hal.can_channel,
            "bitrate": cfg.hal.bitrate,
            "link": link,
            "log_path": cfg.hal.can_log,
        }
    device = DeviceSettings(
        timing_noise_s=cfg.sensors.timing_noise_s,
        lost_rate=cfg.sensors.lost_rate,
        miss_rate=cfg.sensors.miss_rate,
        watchdog_ns=int(cfg.safety.watchdog_ms * 1e6),
        seed=cfg.loop.seed,
    )
    return {"params": cfg.robot.params(), "clock": clock, "settings": device}


def make_strategy(cfg: DaemonConfig, name: str, t_s: float | None) -> Strategy:
    """A strategy by its config name, with t_s (None: the config's, else the ideal loop's)."""
    params = cfg.robot.params()
    if t_s is None:
        t_s = cfg.loop.t_s if cfg.loop.t_s is not None else default_t_s(params)
    if name == "auto":
        beam = laser_beam_x(params) if cfg.sensors.laser else None
        tuner = Tuner(params, t_s, TunerSettings(laser_x=beam))
        # in real time a fit runs in a worker thread; in virtual time the run is deterministic
        return AutoStrategy(tuner, cfg.coils.current_A, offload=cfg.loop.clock == "real")
    if name in ("open-square", "open-sine"):
        return OpenLoop(
            name.removeprefix("open-"),
            cfg.loop.freq_hz,
            cfg.coils.current_A,
            period_ns=round(1e9 / cfg.loop.rate_hz),
        )
    if name in ("ideal", "partial"):
        return FixedReflex(name, t_s, cfg.coils.current_A)
    raise ValueError(f"strategy = {name!r}: choose ideal, partial, auto, open-square or open-sine")


def write_summary(doc: dict[str, Any], target: str | None) -> None:
    if target is None:
        return
    text = json.dumps(doc, allow_nan=False) + "\n"
    if target == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        Path(target).write_text(text)
