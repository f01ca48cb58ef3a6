"""The hardware-in-the-loop kit: the simulated board (`python -m firmware_sim`), the daemon
(`hammer run`) and a telemetry collector, started by a test and always stopped. The same
objects are the pytest fixtures of `controller/pytest_plugin.py` (`pytest -p hammer`).

Everything is bounded in time (every wait has a timeout and fails with the process's last
lines), on loopback only (free ports on 127.0.0.1, Zenoh without scouting), and leaves no
process behind (`stop()` terminates, then kills, and reaps).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any, NoReturn, TypeVar

WARM_UP_S = 240.0  # a new process compiles the plant: 10–30 s here, more on a loaded machine
LAST_LINES = 25
BOARD_FAULTS = {  # firmware_sim's fault flags, by keyword
    "timing_noise_s": float,
    "lost_rate": float,
    "watchdog_ms": float,
    "corrupt_rate": float,
    "drop_rate": float,
    "delay_ms": float,
    "miss_rate": float,
    "stuck_laser": bool,
    "impact_detector": str,  # not a fault: which detector reports impacts (exact, microphone, …)
}
T = TypeVar("T")
RECORD_KINDS = ("impact", "fault")  # never dropped, with history for late joiners
STREAM_KINDS = ("state", "samples/current", "samples/position", "loop")


class HilError(AssertionError):
    """A HIL process did not do what the test waited for; the message ends with its last
    lines (an AssertionError, so pytest shows it as a test failure, not an error)."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def loopback(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{value!r}: TOML here takes finite numbers only")
        return repr(value)
    if isinstance(value, str | Path):
        return json.dumps(str(value))  # a JSON string is a TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"{value!r}: not a TOML value this kit writes (bool, number, string, list)")


def write_toml(path: Path, doc: Mapping[str, Mapping[str, Any]]) -> Path:
    """A config file from {section: {key: value}} (the daemon's and the board's files have
    no deeper nesting)."""
    lines = []
    for section, table in doc.items():
        if not isinstance(table, Mapping):
            raise TypeError(f"[{section}]: a section must be a mapping of keys")
        lines.append(f"[{section}]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in table.items()]
        lines.append("")
    path.write_text("\n".join(lines))
    return path


NICE_ENV = "HAMMER_HIL_NICE"
REALTIME_ENV = "HAMMER_HIL_REALTIME"


def realtime_flags() -> list[str]:
    """`--realtime` for the boards and the daemons that drive them when $HAMMER_HIL_REALTIME
    is 1: as a bench runs them (SCHED_FIFO, memory locked; without the privilege they exit 2 saying
    which is missing)."""
    return ["--realtime"] if os.environ.get(REALTIME_ENV) == "1" else []


IN_PROCESS_PRIORITY = 50  # the kit's boards' own (`python -m firmware_sim --realtime`)


@contextlib.contextmanager
def in_process_realtime(priority: int = IN_PROCESS_PRIORITY) -> Iterator[None]:
    """A board run by threads of the test's own process, as `realtime_flags` runs one in a
    subprocess: when $HAMMER_HIL_REALTIME is 1, this thread under SCHED_FIFO at `priority`
    while inside, so that the board's, the links' and the host's threads it starts inherit
    it; back to its own policy after. Every thread of the process, not some: a thread of
    the normal policy holding the GIL while the other tests' processes have the CPU keeps a
    real-time one waiting as long (the stage thread alone under SCHED_FIFO gained nothing)."""
    if os.environ.get(REALTIME_ENV) != "1":
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    try:
        yield
    finally:
        os.sched_setscheduler(0, policy, param)


def _realtime_priority() -> None:
    """In the child, before exec: the niceness $HAMMER_HIL_NICE names (a test session that
    lowers its own priority gives it, so that its CPU-heavy tests never starve the board and
    the daemon it tests). Without the privilege to lower a niceness, the inherited one."""
    nice = os.environ.get(NICE_ENV)
    if nice is None:
        return
    with contextlib.suppress(OSError, ValueError):
        os.setpriority(os.PRIO_PROCESS, 0, int(nice))


class Process:
    """A subprocess whose stdout and stderr are read as they come (lines kept, JSON lines
    of `json_from` parsed), with bounded waits that fail showing its last lines."""

    def __init__(
        self,
        name: str,
        argv: list[str],
        *,
        json_from: str,
        stdin: bool = False,
        env: Mapping[str, str] | None = None,
        cwd: Path | None = None,
        realtime: bool = False,
    ) -> None:
        self.name = name
        self.argv = argv
        self.proc = subprocess.Popen(
            argv,
            preexec_fn=_realtime_priority if realtime else None,
            cwd=cwd,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            env={**os.environ, **(env or {})},
        )
        self._lock = threading.Lock()
        self._lines: dict[str, list[str]] = {"stdout": [], "stderr": []}
        self._docs: list[dict[str, Any]] = []
        self._json_from = json_from
        self._readers = [
            threading.Thread(target=self._read, args=(stream, which), daemon=True)
            for stream, which in ((self.proc.stdout, "stdout"), (self.proc.stderr, "stderr"))
        ]
        for reader in self._readers:
            reader.start()

    def _read(self, stream: IO[str] | None, which: str) -> None:
        assert stream is not None
        for line in stream:
            doc: Any = None
            if which == self._json_from:
                try:
                    doc = json.loads(line)
                except ValueError:
                    doc = None
            with self._lock:
                self._lines[which].append(line.rstrip("\n"))
                if isinstance(doc, dict):
                    doc["_host_ns"] = time.monotonic_ns()  # when the test saw it
                    self._docs.append(doc)

    # --- what it said ---------------------------------------------------------------------

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    def lines(self, which: str = "stderr") -> list[str]:
        with self._lock:
            return list(self._lines[which])

    def docs(self) -> list[dict[str, Any]]:
        """Its JSON lines so far, oldest first."""
        with self._lock:
            return list(self._docs)

    def tail(self, n: int = LAST_LINES) -> str:
        """Its last n lines of stdout and of stderr, for a failure message."""
        with self._lock:
            out, err = self._lines["stdout"][-n:], self._lines["stderr"][-n:]
        code = self.proc.poll()
        state = "running" if code is None else f"exited with code {code}"
        return (
            f"--- {self.name} ({state}), last {len(out)} lines of stdout ---\n"
            + "\n".join(out)
            + f"\n--- {self.name}, last {len(err)} lines of stderr ---\n"
            + "\n".join(err)
        )

    def fail(self, message: str) -> NoReturn:
        raise HilError(f"{self.name}: {message}\n{self.tail()}")

    # --- waiting --------------------------------------------------------------------------

    def wait_for(
        self,
        predicate: Callable[[dict[str, Any]], bool],
        timeout: float,
        what: str = "the line waited for",
        after: int = 0,
    ) -> dict[str, Any]:
        """The first of its JSON lines (from index `after`) that satisfies `predicate`."""
        deadline = time.monotonic() + timeout
        while True:
            exited = self.proc.poll() is not None and not any(r.is_alive() for r in self._readers)
            for doc in self.docs()[after:]:
                if predicate(doc):
                    return doc
            if exited:
                self.fail(f"exited (code {self.proc.returncode}) before {what}")
            if time.monotonic() >= deadline:
                self.fail(f"{what}: not seen within {timeout:g} s")
            time.sleep(0.01)

    def wait(self, timeout: float) -> int:
        """Its exit code, once it has exited and its output is read."""
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.fail(f"still running after {timeout:g} s")
        for reader in self._readers:
            reader.join(5.0)
        return code

    def signal(self, sig: int) -> None:
        if self.running:
            self.proc.send_signal(sig)

    def terminate(self, timeout: float = 10.0) -> int:
        """SIGTERM, its exit code within `timeout`; SIGKILL if it takes longer."""
        self.signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL: no goodbye (the board's watchdog, or the host's link timeout, follows)."""
        if self.running:
            self.proc.kill()
        self.proc.wait(10)

    def stop(self, grace_s: float = 10.0) -> None:
        """Whatever state it is in: terminated (or killed), reaped, its pipes closed."""
        if self.running:
            self.terminate(grace_s)
        for reader in self._readers:
            reader.join(5.0)
        for stream in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            if stream is not None:
                with contextlib.suppress(OSError):
                    stream.close()


class Board(Process):
    """`python -m firmware_sim` on a pty (`link="serial"`, with a stable symlink) or serving a
    `hammer_tcp` CAN bus on a free loopback port (`link="can"`). `params`: a TOML file with a
    `[robot]` section, or the section as a mapping; `power="syren"`: the board sensor-only and
    two SyRen stages on a second pty (`syren_port`; `syren_link="tcp"`: on a loopback TCP port,
    `socket://…`), `power="cia402"`: two CiA 402 drives on a
    hammer_tcp bus of their own (`drive_channel`); `faults`: firmware_sim's fault flags
    (corrupt_rate, drop_rate, delay_ms, miss_rate, stuck_laser, timing_noise_s, lost_rate,
    watchdog_ms). Call `ready()` (or use `Board.start`) before reaching it."""

    def __init__(
        self,
        link: str = "serial",
        *,
        seed: int = 0,
        params: Path | Mapping[str, Any] | None = None,
        workdir: Path | None = None,
        power: str | None = None,
        syren_link: str = "pty",
        **faults: Any,
    ) -> None:
        if link not in ("serial", "can"):
            raise ValueError(f"link = {link!r}: choose serial or can")
        if power not in (None, "syren", "cia402") or (power and link != "serial"):
            raise ValueError(f"power = {power!r}: None, or 'syren' or 'cia402' on the serial link")
        if syren_link not in ("pty", "tcp") or (syren_link == "tcp" and power != "syren"):
            raise ValueError(f"syren_link = {syren_link!r}: 'pty', or 'tcp' with power='syren'")
        unknown = set(faults) - set(BOARD_FAULTS)
        if unknown:
            raise TypeError(
                f"unknown board fault {sorted(unknown)}: choose from {sorted(BOARD_FAULTS)}"
            )
        self.link, self.power = link, power
        self._own_dir = workdir is None
        self.workdir = (
            Path(tempfile.mkdtemp(prefix="hammer-board-")) if workdir is None else workdir
        )
        argv = [sys.executable, "-m", "firmware_sim", "--seed", str(seed)]
        if link == "serial":
            self.symlink = self.workdir / f"board-{uuid.uuid4().hex[:8]}"
            argv += ["--serial-pty", "--symlink", str(self.symlink)]
            if power:
                argv += ["--power", power]
            if syren_link != "pty":
                argv += ["--syren-link", syren_link]
        else:
            argv += ["--can-interface", "hammer_tcp", "--can-channel", "127.0.0.1:0"]
        if params is not None:
            if isinstance(params, Mapping):
                path = self.workdir / f"robot-{uuid.uuid4().hex[:8]}.toml"
                params = write_toml(path, {"robot": params})
            argv += ["--params", str(params)]
        for key, value in faults.items():
            flag = "--" + key.replace("_", "-")
            if BOARD_FAULTS[key] is bool:
                argv += [flag] if value else []
            elif BOARD_FAULTS[key] is str:
                argv += [flag, str(value)]
            else:
                argv += [flag, str(float(value))]
        argv += realtime_flags()
        super().__init__(f"board ({link})", argv, json_from="stdout", stdin=True, realtime=True)
        self.first: dict[str, Any] | None = None

    @classmethod
    def start(cls, link: str = "serial", *, ready_timeout: float = WARM_UP_S, **kw: Any) -> Board:
        """A board, ready to be reached."""
        board = cls(link, **kw)
        try:
            return board.ready(ready_timeout)
        except BaseException:
            board.stop()
            raise

    def ready(self, timeout: float = WARM_UP_S) -> Board:
        """Wait for its first line, which says where it is."""
        key = "port" if self.link == "serial" else "can_channel"
        self.first = self.wait_for(lambda d: key in d, timeout, f"its first line ({key})")
        return self

    def _where(self) -> dict[str, Any]:
        if self.first is None:
            raise RuntimeError(f"{self.name}: not ready yet (call ready())")
        return self.first

    @property
    def port(self) -> str:
        """serial: the stable name of its pty (the symlink, kept across reconnects)."""
        return str(self._where()["port"])

    @property
    def can_channel(self) -> str:
        """can: the hammer_tcp channel HOST:PORT it serves."""
        return str(self._where()["can_channel"])

    @property
    def syren_port(self) -> str:
        """The SyRen stages' line: their pty, or `socket://…` (a board started with
        power="syren")."""
        port = self._where().get("syren_port")
        if port is None:
            raise RuntimeError(f"{self.name}: no SyRen stages (start it with power='syren')")
        return str(port)

    @property
    def drive_channel(self) -> str:
        """The CiA 402 drives' hammer_tcp channel (a board started with power="cia402")."""
        channel = self._where().get("drive_channel")
        if channel is None:
            raise RuntimeError(f"{self.name}: no CiA 402 drives (start it with power='cia402')")
        return str(channel)

    @property
    def protocol_version(self) -> int:
        return int(self._where()["protocol_version"])

    def hal_args(self) -> list[str]:
        """The `hammer run` flags that reach this board (power set: the direct backend, its
        sensor port and the stages' line or bus)."""
        if self.link == "serial" and self.power == "syren":
            return ["--hal", "direct", "--sensors-port", self.port, "--power-port", self.syren_port]
        if self.link == "serial" and self.power == "cia402":
            return [
                *("--hal", "direct", "--power-kind", "cia402", "--sensors-port", self.port),
                *("--power-interface", "hammer_tcp", "--power-channel", self.drive_channel),
            ]
        if self.link == "serial":
            return ["--hal", "serial", "--port", self.port]
        return ["--hal", "can", "--can-interface", "hammer_tcp", "--can-channel", self.can_channel]

    def device_s(self, host_ns: int) -> float:
        """A host CLOCK_MONOTONIC time on the board's clock, s (one machine, one clock)."""
        return float((host_ns - self._where()["t0_monotonic_ns"]) / 1e9)

    def events(self) -> list[dict[str, Any]]:
        """Its JSON lines after the first: host_hello, mode, watchdog_trip, inject, …"""
        docs = self.docs()
        return docs[1:] if docs and docs[0] is self.first else docs

    def inject(self, name: str, value: float = 1.0, timeout: float = 5.0) -> None:
        """A fault from now on (firmware_sim.protocol.INJECTIONS), once the board confirms."""
        if not self.running or self.proc.stdin is None:
            self.fail(f"cannot inject {name}: exited (code {self.proc.poll()})")
        mark = len(self.docs())
        try:
            self.proc.stdin.write(json.dumps({"inject": name, "value": value}) + "\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            self.fail(f"cannot inject {name}: its stdin is closed")
        self.wait_for(
            lambda d: (
                d.get("event") in ("inject", "bad_control")
                and (d.get("kind") == name or name in str(d.get("line", "")))
            ),
            timeout,
            f"the injection {name} = {value}",
            after=mark,
        )
        bad = [d for d in self.docs()[mark:] if d.get("event") == "bad_control"]
        if bad:
            self.fail(f"the board refused the injection {name}: {bad[-1].get('error')}")

    def stop(self, grace_s: float = 10.0) -> None:
        super().stop(grace_s)
        if self._own_dir:
            for path in self.workdir.iterdir():
                path.unlink()
            self.workdir.rmdir()


class Telemetry:
    """A collector on one daemon's keys, `hammer/<bench_id>/…`, and its liveliness token.
    By default it listens on its own loopback port (`endpoint`), so that a daemon told to
    connect there (`--zenoh-connect`) has it subscribed before its first record; `connect`
    joins a running daemon instead (a late joiner). Impact and fault records come through
    zenoh-ext's advanced subscriber: the daemon's history from its first record, and the
    records missed on the way asked for again (`misses` counts those that never came)."""

    def __init__(
        self, bench_id: str, *, listen: str | None = None, connect: Iterable[str] = ()
    ) -> None:
        from controller.telemetry import bench_id_taken, open_session

        self.bench_id = bench_id
        connect = list(connect)
        known = set(threading.enumerate())
        self.endpoint = listen or (None if connect else loopback(free_port()))
        self.session = open_session([self.endpoint] if self.endpoint else [], connect)
        self._lock = threading.Lock()
        self._records: dict[str, list[dict[str, Any]]] = {}
        self.malformed = 0
        self.misses = 0  # records a gap said were sent and recovery did not bring
        self.alive_events: list[str] = []  # "PUT" when the daemon appears, "DELETE" when gone
        prefix = f"hammer/{bench_id}/"
        self._prefix = prefix
        self._miss_listeners: list[Any] = []
        self._closed = False
        there = bool(connect) and bench_id_taken(self.session, bench_id)  # a late joiner
        self._subs: list[Any] = [
            self._records_subscriber(prefix + kind, there) for kind in RECORD_KINDS
        ] + [
            self.session.declare_subscriber(prefix + kind, self._on_sample) for kind in STREAM_KINDS
        ]
        self._live = self.session.liveliness().declare_subscriber(
            prefix + "alive", self._on_alive, history=True
        )
        # zenoh-python runs each callback on a Python thread of its own (not daemonic, named
        # for its pyo3 closure), which ends a moment after its subscriber is undeclared:
        # joined on close, so none outlives it (other threads started meanwhile are not ours)
        self._callback_threads = [
            t
            for t in threading.enumerate()
            if t not in known and not t.daemon and "pyo3-closure" in t.name
        ]

    def _records_subscriber(self, key: str, daemon_there: bool) -> Any:
        from controller.telemetry import declare_records_subscriber

        sub = declare_records_subscriber(
            self.session, key, self._on_sample, daemon_there=daemon_there
        )
        self._miss_listeners.append(sub.sample_miss_listener(self._on_miss))
        return sub

    def _on_miss(self, miss: Any) -> None:
        with self._lock:
            self.misses += int(miss.nb)

    def _on_sample(self, sample: Any) -> None:
        kind = str(sample.key_expr).removeprefix(self._prefix)
        try:
            doc = json.loads(sample.payload.to_bytes())
            if not isinstance(doc, dict):
                raise ValueError("not an object")
        except ValueError:
            with self._lock:
                self.malformed += 1
            return
        doc["_host_ns"] = time.monotonic_ns()
        with self._lock:
            self._records.setdefault(kind, []).append(doc)

    def _on_alive(self, sample: Any) -> None:
        with self._lock:
            self.alive_events.append(str(sample.kind).rsplit(".", 1)[-1])

    def records(self, kind: str) -> list[dict[str, Any]]:
        """The records of one key (`impact`, `fault`, `state`, `samples/current`,
        `samples/position`, `loop`)."""
        with self._lock:
            return list(self._records.get(kind, []))

    def impacts(self) -> list[dict[str, Any]]:
        return self.records("impact")

    def faults(self) -> list[dict[str, Any]]:
        return self.records("fault")

    def states(self) -> list[dict[str, Any]]:
        return self.records("state")

    def samples(self) -> list[dict[str, Any]]:
        return self.records("samples/current")

    def positions(self) -> list[dict[str, Any]]:
        return self.records("samples/position")

    @property
    def alive(self) -> bool:
        """The daemon's liveliness token is there."""
        with self._lock:
            return bool(self.alive_events) and self.alive_events[-1] == "PUT"

    def wait_for(
        self, predicate: Callable[[Telemetry], T], timeout: float, what: str = "the records"
    ) -> T:
        """predicate(self), once it is truthy; a HilError naming `what` after `timeout`."""
        deadline = time.monotonic() + timeout
        while True:
            value = predicate(self)
            if value:
                return value
            if time.monotonic() >= deadline:
                with self._lock:
                    counts = {kind: len(docs) for kind, docs in self._records.items()}
                raise HilError(
                    f"telemetry of {self.bench_id}: {what} not seen within {timeout:g} s "
                    f"(records so far: {counts}, malformed {self.malformed}, "
                    f"liveliness {self.alive_events})"
                )
            time.sleep(0.01)

    def close(self, timeout: float = 5.0) -> None:
        """Undeclare and close the session, and wait (at most `timeout`) for the callbacks'
        threads to end (once: a second call does nothing)."""
        if self._closed:
            return
        self._closed = True
        try:
            for listener in self._miss_listeners:
                listener.undeclare()
            for sub in self._subs:
                sub.undeclare()
            self._live.undeclare()  # type: ignore[no-untyped-call]
        finally:
            self.session.close()  # type: ignore[no-untyped-call]
            deadline = time.monotonic() + timeout
            for thread in self._callback_threads:
                thread.join(max(0.0, deadline - time.monotonic()))


def _run_flags() -> dict[str, tuple[str, Any]]:
    """`hammer run`'s flags by keyword: `t_s` → ("--t-s", action), `wait_start` → …"""
    import argparse

    from controller.cli.run import add_run_arguments

    parser = argparse.ArgumentParser(add_help=False)
    add_run_arguments(parser)
    flags: dict[str, tuple[str, Any]] = {}
    for action in parser._actions:
        for option in action.option_strings:
            flags[option.lstrip("-").replace("-", "_")] = (option, action)
        if action.option_strings:
            flags.setdefault(action.dest, (action.option_strings[0], action))
    return flags


class Daemon(Process):
    """`hammer run … --summary-json -` as a process, with its own bench id and Zenoh port on
    loopback. With a `board` it drives that board in real time; otherwise the in-process
    `sim` backend (virtual clock by default). `config`: a TOML file or {section: {key:
    value}}; `overrides`: any `hammer run` flag by keyword (`t_s=0.03`, `seed=2`,
    `wait_start=True`, …). `telemetry`: a collector subscribed before the first record."""

    def __init__(
        self,
        *,
        board: Board | None = None,
        hal: str = "sim",
        clock: str = "virtual",
        strategy: str = "auto",
        impacts: int | None = None,
        duration: float | None = None,
        config: Path | Mapping[str, Mapping[str, Any]] | None = None,
        telemetry: bool = True,
        bench_id: str | None = None,
        workdir: Path | None = None,
        env: Mapping[str, str] | None = None,
        **overrides: Any,
    ) -> None:
        self.bench_id = bench_id or f"hil{uuid.uuid4().hex[:10]}"
        self.endpoint = loopback(free_port())
        argv = [sys.executable, "-m", "controller.cli", "run", "--summary-json", "-"]
        if board is not None:
            argv += board.hal_args()
            clock = "real"  # a board runs in real time
        else:
            argv += ["--hal", hal]
        argv += ["--clock", clock, "--strategy", strategy, "--bench-id", self.bench_id]
        if impacts is not None:
            argv += ["--impacts", str(impacts)]
        if duration is not None:
            argv += ["--duration", str(duration)]
        if config is not None:
            if isinstance(config, Mapping):
                directory = workdir or Path(tempfile.gettempdir())
                config = write_toml(directory / f"hammerd-{self.bench_id}.toml", config)
            argv += ["--config", str(config)]
        argv += self._flags(overrides)
        self.telemetry: Telemetry | None = None
        if telemetry:
            self.telemetry = Telemetry(self.bench_id)
            assert self.telemetry.endpoint is not None
            argv += ["--zenoh-listen", self.endpoint, "--zenoh-connect", self.telemetry.endpoint]
        else:
            argv += ["--no-telemetry"]
        self.board = board
        try:
            realtime = board is not None or clock == "real"
            if board is not None:  # (sim-backend daemons ran worse under FIFO beside boards)
                argv += realtime_flags()
            super().__init__(
                f"daemon {self.bench_id}", argv, json_from="stderr", env=env, realtime=realtime
            )
        except BaseException:
            if self.telemetry is not None:
                self.telemetry.close()
            raise

    @staticmethod
    def _flags(overrides: Mapping[str, Any]) -> list[str]:
        known = _run_flags()
        argv: list[str] = []
        for key, value in overrides.items():
            if key not in known:
                raise TypeError(f"hammer run has no flag for {key}=: choose from {sorted(known)}")
            option, action = known[key]
            if action.nargs == 0:  # a switch: True sets it
                argv += [option] if value else []
            elif isinstance(value, list | tuple):
                for item in value:
                    argv += [option, str(item)]
            elif value is not None:
                argv += [option, str(value)]
        return argv

    def ready(self, timeout: float = WARM_UP_S) -> dict[str, Any]:
        """Its `ready` log record: the loop runs."""
        return self.wait_for(lambda d: d.get("event") == "ready", timeout, "the 'ready' record")

    def log(self) -> list[dict[str, Any]]:
        """Its structlog records (JSON lines on stderr)."""
        return self.docs()

    def summary(self, timeout: float = 300.0) -> dict[str, Any]:
        """The run's summary (`--summary-json -`), once it has exited; its records stay
        readable, the session that took them is closed (its callback threads, not daemonic,
        held the interpreter's exit otherwise)."""
        self.wait(timeout)
        if self.telemetry is not None:
            self.telemetry.close()
        text = "\n".join(self.lines("stdout"))
        try:
            doc: dict[str, Any] = json.loads(text)
        except ValueError:
            self.fail(f"exited (code {self.proc.returncode}) without a summary on stdout")
        return doc

    def finish(self, timeout: float = 300.0) -> tuple[int, dict[str, Any]]:
        """(exit code, summary), once it has exited."""
        doc = self.summary(timeout)
        return self.proc.returncode, doc

    def cmd(self, name: str, value: Any = None, timeout: float = 3.0) -> dict[str, Any]:
        """A command's reply; a HilError if none came within `timeout`."""
        if self.telemetry is None:
            self.fail(f"cmd {name}: started with telemetry=False, so it takes no commands")
        from controller.telemetry import open_client, query

        session = open_client(self.endpoint)
        try:
            reply = query(session, self.bench_id, name, value, timeout_s=timeout)
        finally:
            session.close()  # type: ignore[no-untyped-call]
        if reply is None:
            self.fail(f"cmd {name}: no reply within {timeout:g} s")
        return reply

    def stop(self, grace_s: float = 10.0) -> None:
        try:
            super().stop(grace_s)
        finally:
            if self.telemetry is not None:
                self.telemetry.close()
