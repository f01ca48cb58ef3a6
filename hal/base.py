"""The HAL contract and the backend registry (backends picked by name, like python-can)."""

from __future__ import annotations

import asyncio
import importlib
from collections.abc import Callable
from typing import Any, Protocol

from hal.types import ArmedTiming, Command, DeviceInfo, Event


class Hal(Protocol):
    async def open(self) -> DeviceInfo:
        """Connect; the device's version and capabilities."""
        ...

    def drain(self) -> list[Event]:
        """Events since the last call, sorted by device time; across calls each kind comes in
        device-time order (current samples come in batches, so a batch may hold samples
        older than an impact of the previous call)."""
        ...

    async def command(self, command: Command) -> None:
        """Arm a reflex policy (or `off`) on the device, or set the coil currents now or at a
        device time. Returns once it is sent, not when the device has it: a link delivers
        and retries on its own, and reports what it could not deliver as a fault event."""
        ...

    def restart(self, since_seq: int) -> asyncio.Future[bool]:
        """Start a cycle now if the device detected no impact since `since_seq`. Returns at
        once (a tick never waits on the device); the future holds the device's answer."""
        ...

    async def heartbeat(self) -> None:
        """The host is alive (every 5 ms; the device's watchdog zeroes the coils after 50)."""
        ...

    def now(self) -> int:
        """Best estimate of device time, ns."""
        ...

    async def close(self) -> None:
        """Always leaves both coils de-energised."""
        ...

    @property
    def coils_off(self) -> bool:
        """The device reports both coil commands at zero."""
        ...

    def counters(self) -> dict[str, int]:
        """The link's counters (frames, CRC errors, retransmits, reconnects, …; none in-process)."""
        ...

    def impact_to_armed(self) -> list[ArmedTiming]:
        """Impact edges to the device's ack of the t_s computed from each (a `ReflexPolicy`
        naming `after_impact`), with the parts; none in process, where it is armed at once."""
        ...


BACKENDS: dict[str, Callable[..., Hal]] = {}
# imported when first asked for
_MODULES = {"sim": "hal.sim", "serial": "hal.serial", "can": "hal.can", "direct": "hal.direct"}


def register(name: str) -> Callable[[Callable[..., Hal]], Callable[..., Hal]]:
    def add(factory: Callable[..., Hal]) -> Callable[..., Hal]:
        BACKENDS[name] = factory
        return factory

    return add


def open_backend(name: str, **kwargs: Any) -> Hal:
    """A backend by its config name (`[hal] backend`, `--hal`)."""
    if name not in BACKENDS and name in _MODULES:
        importlib.import_module(_MODULES[name])  # registers itself
    if name not in BACKENDS:
        choices = ", ".join(sorted(set(BACKENDS) | set(_MODULES)))
        raise ValueError(f"hal backend = {name!r}: choose one of {choices}")
    return BACKENDS[name](**kwargs)
