"""Compile ahead: every kernel the daemon and the board load at start, compiled into numba's
on-disk cache in parallel processes, so that the first `hammer run` (and every test process)
starts warm. `make setup` runs it after installing; `python -m controller.precompile`.

A cold start would compile every kernel in one process, one after another; here the
groups compile side by side (one process each, up to --jobs at once) and the daemon then only
loads them. A finished run leaves a stamp in the cache (what it was compiled from: the
interpreter, numba, the size and mtime of every source file that defines a kernel); a daemon
that finds it missing or outdated runs this first (`stale`).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path

from firmware_sim.numba_cache import SOURCE_CACHE, SOURCES, ensure_writable_cache

# where the kernels are defined, the files numba's cache keys them on (controller and hal have
# none: an edit there leaves every cached kernel good, and needs no compile ahead)
PACKAGES = ("estimator", "firmware_sim")
STAMP = "hammer-precompiled"


def _plant() -> None:
    """The plant's cached kernel for the reflexes, the coil-current samples, the drives'
    current loop, the coils' inductances."""
    from estimator.params import HammerParams
    from firmware_sim.device import DeviceSettings, SimDevice

    SimDevice(HammerParams(), DeviceSettings()).warm_up()  # (the exact detector: no signals)
    import numpy as np

    from firmware_sim.coils import pid_pair_advance  # the simulated CiA 402 drives' loop

    pid_pair_advance(np.ones(8), 1.0, np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2), 0.0, 0.0)
    from estimator.bench_coils import Bench  # the coils' inductances (the direct backend, the
    # boards with power stages)

    Bench().mutual_inductance(2)


def _signals() -> None:
    """The microphone's stream and the board's detectors."""
    from firmware_sim.senses import Senses
    from firmware_sim.sensors import SensorSettings

    Senses(SensorSettings(), 0).warm_up()


def _host() -> None:
    """What the daemon's loop compiles before its first tick: the tuner, the supervisor's
    I²t, the impact records' v0 estimate."""
    from controller.config import DaemonConfig
    from controller.daemon import compose_loop
    from hal.clock import VirtualClock

    cfg = DaemonConfig.model_validate(
        {"loop": {"clock": "virtual"}, "telemetry": {"enabled": False}}
    )
    compose_loop(cfg, VirtualClock(), None)._warm_up()


GROUPS: dict[str, Callable[[], None]] = {"plant": _plant, "signals": _signals, "host": _host}


def _timed(name: str) -> tuple[str, float]:
    t0 = time.perf_counter()
    GROUPS[name]()
    return name, time.perf_counter() - t0


def compiled_from(sources: Path = SOURCES, packages: tuple[str, ...] = PACKAGES) -> str:
    """The interpreter, numba, and each source file's path, size and mtime (what numba's own
    index checks a file by), one per line; os.walk and no hash: 0.7 ms of a start."""
    import numba

    lines = [sys.version.replace("\n", " "), f"numba {numba.__version__}"]
    for package in packages:
        for folder, subfolders, files in os.walk(sources / package):
            subfolders[:] = sorted(d for d in subfolders if d != "__pycache__")
            for name in sorted(f for f in files if f.endswith(".py")):
                path = Path(folder) / name
                st = path.stat()
                lines.append(f"{path.relative_to(sources)} {st.st_size} {st.st_mtime_ns}")
    return "\n".join(lines) + "\n"


def stamp_path(environ: Mapping[str, str] = os.environ) -> Path:
    """Where the stamp lives: numba's cache directory, or beside the sources' own caches."""
    cache = environ.get("NUMBA_CACHE_DIR")
    return (Path(cache) if cache else SOURCE_CACHE) / STAMP


def stale(stamp: Path | None = None, now: str | None = None) -> str | None:
    """Why the cache should be compiled ahead before a start (no stamp there, or one of other
    sources), or None when the last precompile's stamp matches."""
    stamp = stamp_path() if stamp is None else stamp
    try:
        then = stamp.read_text()
    except OSError:
        return f"no precompiled kernels in {stamp.parent}"
    if then != (compiled_from() if now is None else now):
        return f"the sources or numba changed since the kernels in {stamp.parent} were compiled"
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m controller.precompile", description=__doc__)
    ap.add_argument("--jobs", type=int, default=2, help="processes at once (2)")
    args = ap.parse_args(argv)
    # (here, not at the top: a daemon imports this module for `stale` at every start, and
    # the pool's multiprocessing costs it 6-11 ms)
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if args.jobs < 1:
        ap.error(f"--jobs {args.jobs}: at least 1")
    # before the workers start: they inherit it, and the stamp goes where their kernels go
    ensure_writable_cache()
    t0 = time.perf_counter()
    now = compiled_from()
    with ProcessPoolExecutor(max_workers=min(args.jobs, len(GROUPS))) as pool:
        for done in as_completed([pool.submit(_timed, name) for name in GROUPS]):
            name, seconds = done.result()
            print(f"precompile: {name} in {seconds:.1f} s", file=sys.stderr, flush=True)
    stamp = stamp_path()
    stamp.parent.mkdir(parents=True, exist_ok=True)
    stamp.write_text(now)
    print(f"precompile: done in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
