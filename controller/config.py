"""Validated configuration: the daemon's TOML file (`hammer run --config`) section by section,
the flags on top of it, and the `[robot]` section the analysis commands read (`--params`).

One path for every error: a `ConfigError` whose message names the file and key
(`hammerd.toml: loop.rate_hz = 0.5: …`) or the flag (`--rate = 0.5: …`). The `[robot]` section
is validated by the physics (`HammerParams.from_mapping`), so its bounds live in one place for
the daemon, the analysis commands and the simulated board. Values are strict: a bool or a
string is not a number.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    ValidationError,
    model_validator,
)

from controller.network import (
    BENCH_ID_PATTERN,
    DEFAULT_LISTEN,
    DEFAULT_ROUTER_LISTEN,
    ENDPOINT_PATTERN,
)
from estimator.params import OPEN_LOOP_FREQ_HZ, HammerParams, ParamsError
from firmware_sim.config_file import ConfigError, read_toml
from firmware_sim.position import PositionSettings
from firmware_sim.sensors import SensorSettings, beam_positions

__all__ = [
    "ConfigError",
    "DaemonConfig",
    "RouterConfig",
    "load_config",
    "load_router_config",
    "read_toml",
    "robot_config",
]


def _robot_section(value: Any) -> HammerParams:
    if isinstance(value, HammerParams):
        return value
    if not isinstance(value, Mapping):
        raise ValueError("[robot] must be a table")
    return HammerParams.from_mapping(value)


Robot = Annotated[HammerParams, PlainValidator(_robot_section), PlainSerializer(dataclasses.asdict)]

_Strict = ConfigDict(extra="forbid", frozen=True, strict=True)


class CoilsConfig(BaseModel):
    """The drive current and the coil law: F_mag against the current (`induced` (I/15 A)²,
    the bench's; `saturated` I/15 A) and along the tube (`constant`, or `bench`, the Table 5.1
    force, which the sim device cannot simulate)."""

    model_config = _Strict
    current_A: Annotated[float, Field(gt=0, le=15.0, description="drive current, A")] = 15.0
    force_scaling: Literal["induced", "saturated"] = "induced"
    force_law: Literal["constant", "bench"] = "constant"


class SensorsConfig(BaseModel):
    """The sensors and the impact detector (firmware_sim.sensors.SensorSettings has each
    key's meaning); timing_noise_s applies to the `exact` detector only."""

    model_config = _Strict
    laser: bool = True
    timing_noise_s: Annotated[float, Field(ge=0, le=0.01)] = 0.0
    lost_rate: Annotated[float, Field(ge=0, lt=1)] = 0.0
    miss_rate: Annotated[float, Field(ge=0, lt=1)] = 0.0
    impact_detector: Literal["microphone", "laser", "both", "exact"] = "microphone"
    mic_rate_hz: Annotated[float, Field(ge=8_000, le=384_000)] = 48_000.0
    ring_per_m_s: Annotated[float, Field(ge=0, le=10)] = 0.3
    click_per_m_s: Annotated[float, Field(ge=0, le=10)] = 0.008
    switch_noise: Annotated[float, Field(ge=0, le=10)] = 0.01
    noise_rms: Annotated[float, Field(ge=0, le=10)] = 0.004
    hum: Annotated[float, Field(ge=0, le=10)] = 0.02
    hum_hz: Annotated[float, Field(gt=0, le=1000)] = 50.0
    l_s_m: Annotated[float, Field(gt=0, le=1)] = 5.5e-3
    l_b_m: Annotated[float, Field(gt=0, le=1)] = 5.5e-3
    laser_jitter_s: Annotated[float, Field(ge=0, le=1e-3)] = 2e-6
    laser_rise_s: Annotated[float, Field(ge=0, le=1e-3)] = 1e-6
    agree_window_s: Annotated[float, Field(gt=0, le=0.1)] = 0.01

    def settings(self, seed: int) -> SensorSettings:
        """The board's view of this section."""
        keys = SensorSettings.__dataclass_fields__.keys() - {"seed"}
        return SensorSettings(**{k: getattr(self, k) for k in keys}, seed=seed)


class PositionConfig(BaseModel):
    """The Hall-probe row (firmware_sim.position.PositionSettings has each key's meaning):
    with it the board reports positions and its ideal loop switches at the reversal it sees
    in them."""

    model_config = _Strict
    enabled: bool = False
    rate_hz: Annotated[int, Field(ge=100, le=100_000)] = 10_000
    probes: Annotated[int, Field(ge=2, le=64)] = 20
    r_p_m: Annotated[float, Field(gt=0, le=0.05)] = 0.005
    span_m: Annotated[float, Field(gt=0, le=0.05)] = 0.010
    noise_T: Annotated[float, Field(ge=0, le=0.1)] = 0.0
    drift_T_per_s: Annotated[float, Field(ge=0, le=0.01)] = 0.0
    average: Annotated[int, Field(ge=1, le=1000)] = 1
    latency_s: Annotated[float, Field(ge=0, le=0.01)] = 50e-6
    report_every: Annotated[int, Field(ge=1, le=1000)] = 10

    def settings(self, seed: int) -> PositionSettings:
        """The board's view of this section."""
        keys = PositionSettings.__dataclass_fields__.keys() - {"seed", "rate_hz"}
        values = {k: getattr(self, k) for k in keys}
        return PositionSettings(**values, rate_hz=float(self.rate_hz), seed=seed)


class LoopConfig(BaseModel):
    model_config = _Strict
    rate_hz: Annotated[float, Field(ge=1, le=20_000)] = 1000.0
    clock: Literal["real", "virtual"] = "real"
    wake: Literal["sleep", "timerfd", "asyncio"] = "sleep"  # real clock: how the loop is woken
    spin_us: Annotated[float, Field(ge=0, le=1000)] = 0.0  # real clock: spin before a tick
    strategy: Literal["ideal", "partial", "auto", "open-square", "open-sine"] = "auto"
    t_s: Annotated[float | None, Field(gt=0, le=10)] = None
    freq_hz: Annotated[float, Field(gt=0, le=100, description="open loop: drive frequency")] = (
        OPEN_LOOP_FREQ_HZ
    )
    seed: Annotated[int, Field(ge=0)] = 0
    autostart: bool = True  # drive from the start (False: wait for cmd/start)
    # the loop's thread under SCHED_FIFO at rt_priority, the memory locked, optionally on one
    # CPU (firmware_sim/realtime.py); without the privilege: exit 2 naming it
    realtime: bool = False
    rt_priority: Annotated[int, Field(ge=1, le=99)] = 50
    cpu: Annotated[int | None, Field(ge=0)] = None
    # real-time: the interpreter's switch interval, µs: a thread holding the GIL when the loop
    # wakes hands it over within this (Python's own is 5000: five periods at 1 kHz)
    rt_switch_interval_us: Annotated[float, Field(ge=10, le=5000)] = 100.0
    # real-time: spin this long before each tick instead of `spin_us`; the thread then wakes
    # under FIFO early enough to return on the deadline (bare wake-up p50 33 -> 1 us)
    rt_spin_us: Annotated[float, Field(ge=0, le=1000)] = 40.0

    @property
    def tick_spin_us(self) -> float:
        """The spin the loop runs with before each tick: rt_spin_us in real-time mode."""
        return self.rt_spin_us if self.realtime else self.spin_us

    @model_validator(mode="after")
    def _spin_within_the_period(self) -> LoopConfig:
        # a spin as long as the period would busy-wait the whole loop: a core gone, no tick
        # earlier for it
        half_period_us = 0.5e6 / self.rate_hz
        spins = [("spin_us", self.spin_us)] + (
            [("rt_spin_us", self.rt_spin_us)] if self.realtime else []
        )
        for key, spin_us in spins:
            if spin_us >= half_period_us:
                raise ValueError(
                    f"loop.{key} = {spin_us:g}: must be under half the loop's period "
                    f"({half_period_us:g} µs at rate_hz = {self.rate_hz:g})"
                )
        return self


class SafetyConfig(BaseModel):
    model_config = _Strict
    i_max_A: Annotated[float, Field(gt=0, le=15.0)] = 15.0
    i2t_limit_A: Annotated[float, Field(gt=0, le=15.0)] = 15.0
    thermal_tau_s: Annotated[float, Field(gt=0, le=3600)] = 60.0
    stall_s: Annotated[float, Field(gt=0, le=60)] = 2.0
    max_overrun_share: Annotated[float, Field(gt=0, le=1)] = 0.2
    watchdog_ms: Annotated[float, Field(gt=0, le=1000)] = 50.0
    # a safety stop kept here until cmd/rearm, across restarts (None: not kept)
    latch_file: Annotated[Path | None, Field(strict=False)] = None


CAN_LOG_SUFFIXES = (".blf", ".asc", ".log", ".csv", ".trc")  # python-can's loggers, by suffix


class PowerConfig(BaseModel):
    """`[hal.power]`: the power stages the direct backend drives — `kind = "syren"`: SyRen 25
    stages on one serial line (`port`; address 128 the anterior coil, 129 the posterior);
    `kind = "cia402"`: CiA 402 drives on a CAN bus (`interface`, `channel`, `node_ids` the
    anterior's and the posterior's, the host's own `host_node_id` for its heartbeat)."""

    model_config = _Strict
    kind: Literal["syren", "cia402"] = "syren"
    port: str | None = None  # syren
    interface: str | None = None  # cia402: python-can interface (socketcan, hammer_tcp, …)
    channel: str | None = None  # cia402: its channel
    node_ids: tuple[Annotated[int, Field(ge=1, le=127)], Annotated[int, Field(ge=1, le=127)]] = (
        10,
        11,
    )
    host_node_id: Annotated[int, Field(ge=1, le=127)] = 1
    bitrate: Annotated[int, Field(ge=10_000, le=1_000_000)] = 1_000_000
    supply_V: Annotated[float, Field(gt=0, le=60)] = 25.0
    # the stages' dead-man: the SyRen's serial timeout, the drives' consumer heartbeat time
    timeout_s: Annotated[float, Field(ge=0.1, le=12.7)] = 0.1
    # syren: the volts sent stay safe (within I_max) if the next packet comes this late: the
    # host's worst tick gap and the line's delay (hal/direct.py; shorter: faster switches,
    # and trips)
    hold_s: Annotated[float, Field(ge=1e-3, le=0.05)] = 6e-3

    @model_validator(mode="after")
    def _where(self) -> PowerConfig:
        if self.kind == "syren" and not self.port:
            raise ValueError("port: kind 'syren' needs the stages' serial port (--power-port)")
        if self.kind == "cia402" and not (self.interface and self.channel):
            raise ValueError(
                "interface, channel: kind 'cia402' needs the drives' CAN bus "
                "(--power-interface NAME --power-channel CH)"
            )
        if self.kind == "cia402" and (
            self.node_ids[0] == self.node_ids[1] or self.host_node_id in self.node_ids
        ):
            raise ValueError(
                f"node_ids = {list(self.node_ids)}, host_node_id = {self.host_node_id}: "
                "three different node ids"
            )
        return self


class SensorLinkConfig(BaseModel):
    """`[hal.sensors]`: the sensor-only board the direct backend reads (its serial port)."""

    model_config = _Strict
    port: str


class HalConfig(BaseModel):
    model_config = _Strict
    backend: Literal["sim", "serial", "can", "direct"] = "sim"
    power: PowerConfig | None = None  # direct: the power stages
    sensors: SensorLinkConfig | None = None  # direct: the sensor board
    port: str | None = None  # serial: the board's port (a path, or a pyserial URL)
    baud: Annotated[int, Field(ge=1200, le=12_000_000)] = 115200
    can_interface: str | None = None  # can: python-can interface (socketcan, virtual, …)
    can_channel: str | None = None  # can: its channel (can0, 127.0.0.1:PORT for hammer_tcp)
    bitrate: Annotated[int, Field(ge=10_000, le=1_000_000)] = 500_000
    # can: capture every frame (.blf, .asc, … by suffix); a TOML string becomes a Path
    can_log: Annotated[Path | None, Field(strict=False)] = None
    link_timeout_s: Annotated[float, Field(ge=0.02, le=10)] = 0.1
    on_link_loss: Literal["stop", "wait"] = "stop"
    open_timeout_s: Annotated[float, Field(gt=0, le=600)] = 5.0

    @model_validator(mode="after")
    def _port_for_serial(self) -> HalConfig:
        if self.backend == "serial" and not self.port:
            raise ValueError("hal.port: backend 'serial' needs a port (--port PORT)")
        if self.backend == "direct" and (self.power is None or self.sensors is None):
            raise ValueError(
                "hal.power, hal.sensors: backend 'direct' needs both ([hal.power] kind and "
                "port, or interface and channel; [hal.sensors] port)"
            )
        if self.backend == "can" and not (self.can_interface and self.can_channel):
            raise ValueError(
                "hal.can_interface, hal.can_channel: backend 'can' needs both "
                "(--can-interface NAME --can-channel CH)"
            )
        if self.can_log is not None and self.can_log.suffix.lower() not in CAN_LOG_SUFFIXES:
            raise ValueError(
                f"hal.can_log = '{self.can_log}': choose a suffix of {', '.join(CAN_LOG_SUFFIXES)}"
            )
        return self


Endpoint = Annotated[str, Field(pattern=ENDPOINT_PATTERN)]


UserName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.@-]{1,64}$")]
FilePath = Annotated[Path, Field(strict=False)]


class AuthConfig(BaseModel):
    """Who may reach the daemon (controller/network.py): the users of a Zenoh `user:password`
    dictionary, all viewers, and the operators among them (with mutual TLS: certificates'
    common names)."""

    model_config = _Strict
    users_file: FilePath | None = None
    operators: list[UserName] = []
    # the daemon's own name and password, where it joins a router that asks for them
    user: UserName | None = None
    password_file: FilePath | None = None

    @model_validator(mode="after")
    def _pair(self) -> AuthConfig:
        if (self.user is None) != (self.password_file is None):
            raise ValueError("telemetry.auth.user and password_file: both or neither")
        return self


class TlsConfig(BaseModel):
    """The CA, the daemon's certificate and key (PEM); `mutual`: clients show a certificate
    of that CA too, and its common name is their name for the roles."""

    model_config = _Strict
    ca: FilePath
    # the daemon's own pair: needed to listen on tls/, and for mutual TLS; a daemon that only
    # connects to a router checks the router's certificate against `ca` and needs none
    cert: FilePath | None = None
    key: FilePath | None = None
    mutual: bool = False

    @model_validator(mode="after")
    def _pair(self) -> TlsConfig:
        if (self.cert is None) != (self.key is None):
            raise ValueError("cert and key: both or neither")
        if self.mutual and self.cert is None:
            raise ValueError("mutual = true: needs this side's cert and key")
        return self


class TelemetryConfig(BaseModel):
    model_config = _Strict
    enabled: bool = True
    bench_id: Annotated[str, Field(pattern=BENCH_ID_PATTERN)] = "bench0"
    # "client": behind a router (`hammer router`), which routes between its clients but not
    # between peers (those it expects to reach each other); a client listens nowhere
    mode: Literal["peer", "client"] = "peer"
    listen: list[Endpoint] = [DEFAULT_LISTEN]
    connect: list[Endpoint] = []
    # impact and fault records kept for late joiners (zenoh-ext's advanced publisher)
    history: Annotated[int, Field(ge=0, le=1_000_000)] = 10_000
    auth: AuthConfig | None = None
    tls: TlsConfig | None = None
    # endpoints off this machine without auth and TLS: refused unless this is set (and then
    # a warning at every start)
    insecure_network: bool = False

    @model_validator(mode="after")
    def _client_listens_nowhere(self) -> TelemetryConfig:
        if self.mode == "client" and self.listen:
            raise ValueError(
                f"telemetry.listen = {self.listen!r}: a client listens nowhere (listen = [])"
            )
        if self.mode == "client" and not self.connect:
            raise ValueError("telemetry.connect: a client needs a router to connect to")
        return self


class RecordingConfig(BaseModel):
    model_config = _Strict
    path: Annotated[Path | None, Field(strict=False)] = None  # an MCAP file of the whole run
    force: bool = False  # overwrite an existing file


class DaemonConfig(BaseModel):
    model_config = _Strict
    robot: Robot = HammerParams()
    coils: CoilsConfig = CoilsConfig()
    sensors: SensorsConfig = SensorsConfig()
    position: PositionConfig = PositionConfig()
    loop: LoopConfig = LoopConfig()
    safety: SafetyConfig = SafetyConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    hal: HalConfig = HalConfig()
    recording: RecordingConfig = RecordingConfig()

    @model_validator(mode="after")
    def _consistent(self) -> DaemonConfig:
        if self.hal.backend == "direct" and self.loop.strategy not in ("auto", "partial"):
            raise ValueError(
                f"loop.strategy = {self.loop.strategy!r}: the direct backend runs the partial "
                "reflex on the host (auto or partial)"
            )
        if self.hal.backend != "sim" and self.loop.clock == "virtual":
            raise ValueError(
                f"loop.clock = 'virtual': the {self.hal.backend} board runs in real time (use real)"
            )
        if self.hal.backend == "sim" and self.coils.force_law == "bench":
            raise ValueError(
                "coils.force_law = 'bench': the sim device cannot simulate it (its exact plant "
                "holds F_mag constant along the tube; `hammer sim --force-law bench` runs the "
                "Table 5.1 force offline): use 'constant'"
            )
        if self.coils.current_A > self.safety.i_max_A:
            raise ValueError(
                f"coils.current_A = {self.coils.current_A!r}: above safety.i_max_A = "
                f"{self.safety.i_max_A!r} A"
            )
        if self.sensors.impact_detector != "exact":
            beam_positions(self.robot, self.sensors.settings(0))  # the §5.3.1 beam geometry
        if self.position.enabled and self.hal.backend == "can":
            raise ValueError(
                "position.enabled = true: the CAN protocol carries no positions (the sim and "
                "serial boards do); the board's own [position] comes from its --params file"
            )
        self.position.settings(0)  # (what the dataclass checks beyond the bounds)
        if not self.loop.autostart and not self.telemetry.enabled:
            raise ValueError(
                "loop.autostart = false with telemetry.enabled = false: nothing could send "
                "cmd/start"
            )
        return self


class RouterAuthConfig(BaseModel):
    """The router's users (a Zenoh `user:password` dictionary; every person in it a viewer)
    and the operators among them (with mutual TLS: certificates' common names)."""

    model_config = _Strict
    users_file: FilePath | None = None
    operators: list[UserName] = []


BenchId = Annotated[str, Field(pattern=BENCH_ID_PATTERN)]


class RouterConfig(BaseModel):
    """`hammer router`'s TOML (controller/router.py): a Zenoh router for a lab's benches that
    carries their access control; `benches` names each bench's daemon (bench id → the user,
    or the certificate's common name, it joins with)."""

    model_config = _Strict
    listen: Annotated[list[Endpoint], Field(min_length=1)] = [DEFAULT_ROUTER_LISTEN]
    benches: Annotated[dict[BenchId, UserName], Field(min_length=1)]
    auth: RouterAuthConfig
    tls: TlsConfig | None = None
    insecure_network: bool = False

    @model_validator(mode="after")
    def _consistent(self) -> RouterConfig:
        daemons = list(self.benches.values())
        for name in self.auth.operators:
            if name in daemons:
                raise ValueError(f"auth.operators: {name!r} is a bench's daemon (benches)")
        if len(set(daemons)) != len(daemons):
            raise ValueError("benches: one daemon user per bench (a user is named twice)")
        return self


def load_router_config(path: Path, listen: list[str] | None = None) -> RouterConfig:
    """The router's TOML, `--listen` on top; errors name the file and key or the flag."""
    doc: dict[str, Any] = read_toml(path)
    origin: dict[tuple[str, ...], str] = {}
    if listen is not None:
        doc["listen"] = listen
    try:
        return RouterConfig(**doc)
    except ValidationError as err:
        if listen is not None and err.errors()[0]["loc"][:1] == ("listen",):
            origin = {("listen", str(err.errors()[0]["loc"][1])): "--listen"}
        raise ConfigError(describe(err, str(path), origin, RouterConfig)) from None


Flags = Mapping[str, tuple[str, str]]  # an argparse dest → (section, key)

# `hammer run`'s flags
RUN_FLAGS: Flags = {
    "clock": ("loop", "clock"),
    "strategy": ("loop", "strategy"),
    "t_s": ("loop", "t_s"),
    "freq": ("loop", "freq_hz"),
    "rate": ("loop", "rate_hz"),
    "seed": ("loop", "seed"),
    "hal": ("hal", "backend"),
    "port": ("hal", "port"),
    "power_kind": ("hal.power", "kind"),
    "power_port": ("hal.power", "port"),
    "power_interface": ("hal.power", "interface"),
    "power_channel": ("hal.power", "channel"),
    "sensors_port": ("hal.sensors", "port"),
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
    "realtime": ("loop", "realtime"),
    "record": ("recording", "path"),
    "force": ("recording", "force"),
}

# the analysis commands' robot flags: --k, --sphere-radius, … (dest = the [robot] key)
ROBOT_FLAGS: Flags = {key: ("robot", key) for key in HammerParams.__dataclass_fields__}


def flag_name(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def load_config(
    path: Path | None, overrides: Mapping[str, Any], flags: Flags = RUN_FLAGS
) -> DaemonConfig:
    """The TOML file (if any) with the given flags on top (None: not given); errors name the
    field or the flag."""
    doc: dict[str, Any] = read_toml(path) if path is not None else {}
    where = str(path) if path is not None else "config"
    origin: dict[tuple[str, ...], str] = {}
    for dest, value in overrides.items():
        if value is None:
            continue
        section, key = flags[dest]
        table = doc
        for name in section.split("."):  # ("hal.power": [hal.power], a table in [hal])
            table = table.setdefault(name, {})
            if not isinstance(table, dict):
                raise ConfigError(f"{where}: [{section}] must be a table")
        table[key] = value
        origin[(*section.split("."), key)] = flag_name(dest)
    try:
        return DaemonConfig(**doc)
    except ValidationError as err:
        raise ConfigError(describe(err, where, origin)) from None


def robot_config(path: Path | None, overrides: Mapping[str, Any]) -> HammerParams:
    """`--params FILE` and the robot flags: the file is checked as strictly as `--config`
    (every section and key), and its `[robot]` section, with the flags on top, is returned."""
    return load_config(path, overrides, ROBOT_FLAGS).robot


def describe(
    err: ValidationError,
    where: str,
    origin: Mapping[tuple[str, ...], str] | None = None,
    model: type[BaseModel] = DaemonConfig,
) -> str:
    """The first error of a validation, naming the flag that set the value, or the file and
    key (`where: section.key`)."""
    origin = origin or {}
    first = err.errors()[0]
    loc = tuple(str(p) for p in first["loc"])
    cause = first.get("ctx", {}).get("error")
    if isinstance(cause, ParamsError):  # the physics' own check of a [robot] key
        section = loc[0] if loc else "robot"
        flag = origin.get((section, cause.key))
        return cause.named(flag or f"{where}: {section}.{cause.key}")
    flag = next((origin[loc[:n]] for n in range(len(loc), 1, -1) if loc[:n] in origin), None)
    name = flag or f"{where}: {'.'.join(loc)}"
    if first["type"] == "extra_forbidden":
        if len(loc) == 1:
            if model is not DaemonConfig:  # (its top-level keys are not all sections)
                return f"{name}: unknown key (known: {', '.join(model.model_fields)})"
            known = ", ".join(f"[{s}]" for s in model.model_fields)
            return f"{name}: unknown section or key (sections: {known})"
        return f"{name}: unknown key"
    if first["type"] == "missing":
        return f"{name}: missing (a required key)"
    message = str(first["msg"]).removeprefix("Value error, ")
    if first["type"] == "value_error" and not flag:  # a check across fields names them
        section = ".".join(loc)
        named = not section or message.startswith(section)
        return f"{where}: {message}" if named else f"{where}: {section}: {message}"
    value = first.get("input")
    shown = repr(value) if len(repr(value)) <= 80 else repr(value)[:77] + "..."
    return f"{name} = {shown}: {message}"
