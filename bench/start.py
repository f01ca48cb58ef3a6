"""Start-up where users feel it: `hammer status`/`hammer cmd` to their first Zenoh call, and
the daemon to its `ready` record, warm and with an empty numba cache; each beside the bare
interpreter's start measured in the same run."""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench import proc_status_kb, realtime_refused
from controller.hil import Process, free_port, loopback
from controller.stall_witness import steal_ms
from controller.telemetry import open_session

HAMMER = [sys.executable, "-m", "controller.cli"]
_PLANT_ONCE = (
    "from estimator.params import HammerParams; "
    "from firmware_sim.plant import simulate_exact; "
    "from firmware_sim.policies import IdealClosedLoop; "
    "simulate_exact(HammerParams(), IdealClosedLoop(), 1, log_events=False)"
)
# the least a process that runs the plant pays: numba, and one cached kernel loaded
NUMBA_FLOOR = [sys.executable, "-c", _PLANT_ONCE]
# and the daemon's other chosen dependencies imported (config, logs, loop, telemetry): what
# of a start is above this is ours
DEPS_FLOOR = [sys.executable, "-c", "import asyncio, pydantic, structlog, zenoh; " + _PLANT_ONCE]


def _once(argv: list[str], env: dict[str, str] | None = None) -> float:
    """The wall time of one run of a command."""
    t0 = time.perf_counter()
    subprocess.run(argv, capture_output=True, timeout=120, env=env, check=False)
    return time.perf_counter() - t0


def _wall(argv: list[str], repeats: int, env: dict[str, str] | None = None) -> float:
    """The median wall time of a command, run `repeats` times after one warm-up run."""
    _once(argv, env)
    return statistics.median(_once(argv, env) for _ in range(repeats))


def client_start_s(repeats: int = 7) -> dict[str, Any]:
    """`hammer status` and `hammer cmd status` against a Zenoh listener with no daemon behind
    it (the query finds no queryable and returns at once: no timeout is waited)."""
    endpoint = loopback(free_port())
    listener = open_session([endpoint], [])
    try:
        base = ["--connect", endpoint, "--timeout", "0.2"]
        status = _wall([*HAMMER, "status", *base], repeats)
        cmd = _wall([*HAMMER, "cmd", "status", *base], repeats)
    finally:
        listener.close()  # type: ignore[no-untyped-call]
    floor = _wall([sys.executable, "-c", "pass"], repeats)
    return {
        "name": "client_start_s",
        "value": status,
        "unit": "s (median wall, hammer status to its answer from an empty network)",
        "baseline": floor,
        "ratio": status / floor,
        "cmd_s": cmd,
        "detail": "baseline: the bare interpreter's start (python -c pass)",
        "goal": "value <= 0.3 s",
    }


def _memory_mb(pid: int, top: int = 5) -> dict[str, Any]:
    """A running process's peak RSS (VmHWM), its resident anonymous and file-backed parts,
    and the `top` mappings holding the most of it (anonymous ones together), in MB. The
    file-backed part is shared libraries' pages, shared with every process that maps them;
    how much of a library is resident varies with the machine's page cache (llvmlite's: 111 MB
    in the first minutes after a boot and `make setup`, 69 MB later that hour, same code)."""
    status = proc_status_kb(pid)
    by_mapping: dict[str, int] = {}
    name = "[anon]"
    for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
        fields = line.split()
        if "-" in fields[0]:  # a mapping's header: range perms offset dev inode [path]
            name = Path(fields[5]).name if len(fields) > 5 and fields[5][0] == "/" else "[anon]"
        elif fields[0] == "Rss:":
            by_mapping[name] = by_mapping.get(name, 0) + int(fields[1])
    largest = sorted(by_mapping.items(), key=lambda kv: -kv[1])[:top]
    return {
        "peak": status["VmHWM"] / 1024,
        "anon": status["RssAnon"] / 1024,
        "file": (status["RssFile"] + status["RssShmem"]) / 1024,
        "top": {k: round(v / 1024, 1) for k, v in largest},
    }


def _to_ready(env: dict[str, str] | None = None) -> tuple[float, dict[str, Any]]:
    """Process start → the daemon's `ready` record (sim backend, real clock, telemetry on),
    and its memory (`_memory_mb`) a second after, running."""
    argv = [*HAMMER, "run", "--clock", "real", "--strategy", "auto", "--duration", "3"]
    argv += ["--zenoh-listen", loopback(free_port()), "--bench-id", f"start{os.getpid()}"]
    t0 = time.monotonic_ns()
    daemon = Process("daemon", argv, json_from="stderr", env=env)
    try:
        ready = daemon.wait_for(lambda d: d.get("event") == "ready", 120.0, "'ready'")
        time.sleep(1.0)
        return (int(ready["_host_ns"]) - t0) / 1e9, _memory_mb(daemon.pid)
    finally:
        daemon.stop()


def daemon_start_s(repeats: int = 5) -> dict[str, Any]:
    """Warm (numba's cache filled) and cold (an empty cache directory) starts to `ready`; each
    warm start beside a start of numba's floor and of the dependencies' floor, alternated (the
    machine's speed drifts within a run: with the floor's runs minutes after the warm ones, the
    ratio of the two medians was 1.04 in one run and 1.43 in the next)."""
    _to_ready()  # fill the cache
    _once(NUMBA_FLOOR)
    runs, floors, deps = [], [], []
    for _ in range(repeats):
        runs.append(_to_ready())
        floors.append(_once(NUMBA_FLOOR))
        deps.append(_once(DEPS_FLOOR))
    warm = statistics.median(t for t, _ in runs)
    memory = sorted((m for _, m in runs), key=lambda m: float(m["peak"]))[len(runs) // 2]
    numba_floor = statistics.median(floors)
    pair_ratios = [t / f for (t, _), f in zip(runs, floors, strict=True)]
    over_deps = [t - f for (t, _), f in zip(runs, deps, strict=True)]
    with tempfile.TemporaryDirectory(prefix="hammer-cold-") as cache:
        cold, _ = _to_ready({"NUMBA_CACHE_DIR": cache})
    with tempfile.TemporaryDirectory(prefix="hammer-ahead-") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "controller.precompile"], env=env, timeout=600, check=True
        )
        precompile = time.perf_counter() - t0
        after_precompile, _ = _to_ready({"NUMBA_CACHE_DIR": cache})
    floor = _wall([sys.executable, "-c", "pass"], repeats)
    return {
        "name": "daemon_start_s",
        "value": warm,
        "unit": "s (process start to the 'ready' record)",
        "baseline": floor,
        "ratio": warm / floor,
        "warm_s": warm,
        "cold_s": cold,
        "daemon_rss_mb": memory["peak"],
        "daemon_rss_anon_mb": memory["anon"],
        "daemon_rss_file_mb": memory["file"],
        "daemon_rss_top_mb": memory["top"],
        "numba_floor_s": numba_floor,
        "precompile_s": precompile,
        "first_start_after_precompile_s": after_precompile,
        "warm_over_numba_floor": statistics.median(pair_ratios),
        "warm_over_numba_floor_pairs": pair_ratios,
        "deps_floor_s": statistics.median(deps),
        "warm_minus_deps_floor_s": statistics.median(over_deps),
        "detail": "baseline: the bare interpreter's start; cold: an empty NUMBA_CACHE_DIR (the "
        "daemon runs the precompile into it first); "
        "daemon_rss_mb: peak RSS (VmHWM) a second after ready, of the median warm start, "
        "with its resident anonymous and file-backed parts and the mappings holding the most "
        "(the file-backed part is shared libraries' pages, llvmlite's the most, and varies "
        "with the machine's page cache); numba_floor_s: a process "
        "that only loads the plant's cached kernel and runs it once (numba's own start: its "
        "typing registries and scipy's BLAS, which it imports then), run after each warm "
        "start; warm_over_numba_floor: the median of those pairs' ratios; deps_floor_s: numba's "
        "floor that also imports asyncio, pydantic, structlog and zenoh, run after each, and "
        "warm_minus_deps_floor_s the median of what each warm start took beyond it (ours); "
        "precompile_s: `python -m controller.precompile` (what `make setup` runs) into an "
        "empty cache, and the first start after it",
        "goal": "warm_s <= 1.0, cold_s <= 10, daemon_rss_mb <= 200",
    }


def cli_virtual_1000_s(repeats: int = 3) -> dict[str, Any]:
    """`hammer run --clock virtual --impacts 1000` as a user types it (the default config:
    auto tuner, the microphone detector, telemetry on a loopback port), and with
    `--no-telemetry`; beside numba's floor and the same run's loop in process (what the
    command adds to them is its start-up and its exit), all measured in this run."""
    from bench.virtual import in_process_run_s

    argv = [*HAMMER, "run", "--clock", "virtual", "--impacts", "1000"]
    tel = [*argv, "--zenoh-listen", loopback(free_port()), "--bench-id", f"cli{os.getpid()}"]
    wall = _wall(tel, repeats)
    no_tel = _wall([*argv, "--no-telemetry"], repeats)
    numba_floor = _wall(NUMBA_FLOOR, repeats)
    loop_s = in_process_run_s("microphone", repeats)
    return {
        "name": "cli_virtual_1000_s",
        "value": wall,
        "unit": "s (median wall, process start to exit)",
        "baseline": numba_floor,
        "ratio": wall / numba_floor,
        "no_telemetry_s": no_tel,
        "numba_floor_s": numba_floor,
        "in_process_loop_s": loop_s,
        "start_and_exit_s": no_tel - loop_s,
        "detail": "baseline: numba's floor (a process that loads the plant's cached kernel and "
        "runs it once); in_process_loop_s: the same loop (auto tuner, microphone detector, "
        "no telemetry) in this process, warm; start_and_exit_s: no_telemetry_s minus it",
        "goal": "value <= 2 s",
    }


def _overruns_with_calls(calls: int, seconds: float, realtime: bool) -> dict[str, Any]:
    """A real-clock daemon (sim backend, auto tuner, telemetry on; `--realtime` if asked) for
    `seconds`; from its ready record on, `calls` `hammer cmd status` processes one after the
    other, as a shell loop runs them (none with calls=0); its summary's overruns and
    lateness, and beside them those of the C loop (bench.wakeup's floor) run in the same
    seconds under the loop's scheduling (in real-time mode one priority below it, so that it
    never holds the loop up): what the calls did to a loop that does nothing else."""
    from bench.wakeup import Floor
    from controller.config import LoopConfig
    from controller.hil import Daemon

    flags = {"realtime": True} if realtime else {}
    with Floor(rt_priority=LoopConfig().rt_priority - 1 if realtime else 0) as beside:
        daemon = Daemon(clock="real", strategy="auto", duration=seconds, **flags)
        stolen0 = steal_ms()
        try:
            daemon.ready()
            beside.start(seconds - 1.0)  # (ends before the loop does)
            t0 = time.monotonic()
            answered = 0
            for _ in range(calls):
                argv = [*HAMMER, "cmd", "status", "--connect", daemon.endpoint]
                argv += ["--bench-id", daemon.bench_id]
                done = subprocess.run(argv, capture_output=True, timeout=60, check=False)
                answered += done.returncode == 0
            calls_s = time.monotonic() - t0
            doc = daemon.summary(timeout=seconds + 60)
            c = beside.result()
        finally:
            daemon.stop()
    loop = doc["loop"]
    return {
        "steal_ms": steal_ms() - stolen0,  # what the hypervisor took meanwhile (both CPUs)
        "overruns": loop["overruns"],
        "lateness_us": loop["lateness_us"],
        "c_floor": {
            k: c.get(k)
            for k in ("late_by_a_period", "overruns", "p99", "max", "rt_priority", "error")
        },
        "answered": answered,
        "calls_s": calls_s,
        "exit_reason": doc["exit_reason"],
    }


def cmd_calls_overruns(calls: int = 40, seconds: float = 20.0) -> list[dict[str, Any]]:
    """40 `hammer cmd status` calls in a shell loop against a running daemon: its overruns,
    beside the same daemon's run with no calls measured right before (the baseline); one
    row per mode (normal, then `--realtime`, skipped with the reason without the
    privilege)."""
    rows: list[dict[str, Any]] = []
    for realtime in (False, True):
        refused = realtime_refused("cmd_calls_overruns") if realtime else None
        if refused is not None:
            rows.append(refused)
            continue
        quiet = _overruns_with_calls(0, seconds, realtime)
        busy = _overruns_with_calls(calls, seconds, realtime)
        rows.append(
            {
                "name": "cmd_calls_overruns",
                "realtime": realtime,
                "value": busy["overruns"],
                "unit": f"overruns in {seconds:g} s with {calls} hammer cmd calls",
                "baseline": quiet["overruns"],
                "ratio": None,
                "with_calls": busy,
                "without_calls": quiet,
                # the same calls' share on the bare C loop beside the daemon: the machine's
                "c_floor_overruns": busy["c_floor"]["overruns"],
                "c_floor_overruns_baseline": quiet["c_floor"]["overruns"],
                "detail": "hammer run --clock real --strategy auto (sim backend, telemetry on"
                "; --realtime in the realtime row); baseline: the same run with no calls, "
                "right before; c_floor_overruns: the C loop's beside the daemon in the same "
                "seconds (in the baseline's: c_floor_overruns_baseline)",
                "goal": "value == 0 (no more than the baseline)",
            }
        )
    return rows
