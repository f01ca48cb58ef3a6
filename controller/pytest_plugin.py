"""pytest plugin `hammer` (installed with the package; `pytest -p hammer`): the HIL kit of
`controller/hil.py` as fixtures.

- `hammer_board(link="serial" | "can", seed=0, params=None, **faults)` → a ready `Board`
  (`ready=False`: started, not waited for; call `.ready()`)
- `hammer_daemon(board=None, hal="sim", clock="virtual", strategy="auto", impacts=None,
  duration=None, config=None, **overrides)` → a running `Daemon` (`.ready()` waits for its
  loop; `.summary()` for its end)
- `hammer_telemetry(daemon)` → a `Telemetry` collector on a running daemon's keys (a late
  joiner; each daemon also has its own, subscribed from the start: `daemon.telemetry`)

Each fixture is a factory; what it started is stopped and reaped at teardown, and when a
test fails its report carries the last lines of every board and daemon it used.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from controller.hil import WARM_UP_S, Board, Daemon, Process, Telemetry

_STARTED = pytest.StashKey[list[Any]]()


def _remember(request: pytest.FixtureRequest, handle: Any) -> None:
    request.node.stash.setdefault(_STARTED, []).append(handle)


@pytest.fixture
def hammer_board(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Callable[..., Board]]:
    started: list[Board] = []

    def start(
        link: str = "serial",
        seed: int = 0,
        params: Any = None,
        *,
        ready: bool = True,
        ready_timeout: float = WARM_UP_S,
        **faults: Any,
    ) -> Board:
        board = Board(link, seed=seed, params=params, workdir=tmp_path, **faults)
        started.append(board)
        _remember(request, board)
        # ready=False: several boards compile their plants side by side; call .ready() later
        return board.ready(ready_timeout) if ready else board

    yield start
    for board in reversed(started):
        board.stop()


@pytest.fixture
def hammer_daemon(
    request: pytest.FixtureRequest, tmp_path: Path
) -> Iterator[Callable[..., Daemon]]:
    started: list[Daemon] = []

    def start(board: Board | None = None, **kw: Any) -> Daemon:
        daemon = Daemon(board=board, workdir=tmp_path, **kw)
        started.append(daemon)
        _remember(request, daemon)
        return daemon

    yield start
    for daemon in reversed(started):  # before the boards: a daemon's goodbye turns coils off
        daemon.stop()


@pytest.fixture
def hammer_telemetry(request: pytest.FixtureRequest) -> Iterator[Callable[..., Telemetry]]:
    started: list[Telemetry] = []

    def start(daemon: Daemon) -> Telemetry:
        collector = Telemetry(daemon.bench_id, connect=[daemon.endpoint])
        started.append(collector)
        return collector

    yield start
    for collector in started:
        collector.close()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Any:
    report = yield
    if report.failed:
        started: list[Any] = item.stash.get(_STARTED, [])
        used = [v for v in getattr(item, "funcargs", {}).values() if isinstance(v, Process)]
        handles = [*started, *used]
        seen: set[int] = set()
        for handle in handles:
            if isinstance(handle, Process) and id(handle) not in seen:
                seen.add(id(handle))
                report.sections.append((f"hammer: {handle.name}", handle.tail()))
    return report
