"""Where numba keeps its compiled kernels (`cache=True`): beside the sources when they are
writable (a checkout, a user's venv), otherwise a cache directory that is. A sandboxed
service (systemd's ProtectSystem=strict, a read-only install tree and $HOME) would else fail
at import with "cannot cache function …: no locator available". Call before numba loads."""

from __future__ import annotations

import os
from collections.abc import MutableMapping
from pathlib import Path

SOURCES = Path(__file__).resolve().parents[1]  # the rooms whose kernels numba caches
SOURCE_CACHE = SOURCES / "estimator" / "__pycache__"  # one of numba's caches beside them


def check_writable_dir(directory: Path) -> None:
    """The directory, made if missing, takes a new file (one made and removed at once); the
    OSError that says why not otherwise. Without tempfile: with random and shutil it is 6-8 ms
    of every command's start, and every command runs this."""
    directory.mkdir(parents=True, exist_ok=True)
    probe = directory / f".writable-{os.getpid()}-{os.urandom(4).hex()}"
    os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    probe.unlink()


def _writable(directory: Path) -> bool:
    try:
        check_writable_dir(directory)
        return True
    except OSError:
        return False


def candidates(environ: MutableMapping[str, str]) -> list[Path]:
    """Where to cache when the sources are read-only, best first: systemd's CacheDirectory
    of the unit, the user's cache, then a per-user directory under the system's temp."""
    found = []
    if environ.get("CACHE_DIRECTORY"):  # systemd: a colon-separated list
        found.append(Path(environ["CACHE_DIRECTORY"].split(":")[0]) / "numba")
    if environ.get("XDG_CACHE_HOME"):
        found.append(Path(environ["XDG_CACHE_HOME"]) / "magnetic-hammer" / "numba")
    if environ.get("HOME"):
        found.append(Path(environ["HOME"]) / ".cache" / "magnetic-hammer" / "numba")
    import tempfile  # (only here, where the sources are read-only: see check_writable_dir)

    found.append(Path(tempfile.gettempdir()) / f"magnetic-hammer-numba-{os.getuid()}")
    return found


def ensure_writable_cache(environ: MutableMapping[str, str] | None = None) -> str | None:
    """Set NUMBA_CACHE_DIR (unless it is set already) when numba could not cache beside
    the sources; the directory chosen, or None when nothing had to change."""
    env = os.environ if environ is None else environ
    if env.get("NUMBA_CACHE_DIR") or _writable(SOURCE_CACHE):
        return None
    for directory in candidates(env):
        if _writable(directory):
            env["NUMBA_CACHE_DIR"] = str(directory)
            return str(directory)
    return None
