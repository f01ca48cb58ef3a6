"""impact_to_armed: the device time from an impact edge to the device's ack of the t_s
computed from that impact, over the serial pty and over CAN (hammer_tcp) to a firmware_sim
process, the daemon's auto tuner choosing each t_s, with and without the real-time mode.

Baseline, measured in the same run against the same board: a bare host on the same link (the
LinkHal alone, no loop, no tuner, no telemetry) that answers every impact at once with a
fixed t_s, timed by the same code."""

from __future__ import annotations

import asyncio
import os
from collections.abc import Iterator
from typing import Any

from bench import realtime_refused
from controller.hil import REALTIME_ENV, Board, Daemon
from controller.loop import armed_summary
from controller.stall_witness import steal_ms
from hal.can import CanHal
from hal.link import LinkHal
from hal.serial import SerialHal
from hal.types import ImpactEvent, ReflexPolicy

T_S = 0.0286  # the bare host's fixed t_s (about the tuner's)
GOAL = "p99_ms <= 5, max_ms < t_s (stale_t_s_cycles == 0)"


def _bare_host(board: Board, impacts: int) -> dict[str, Any]:
    """The link alone answering each impact with a t_s at once; its impact_to_armed, ms."""
    hal: LinkHal = (
        SerialHal(board.port) if board.link == "serial" else CanHal("hammer_tcp", board.can_channel)
    )

    async def run() -> dict[str, Any]:
        await hal.open()
        await hal.command(ReflexPolicy("partial", T_S))
        seen = 0
        for k in range(impacts * 200):  # bounded: 200 ms an impact at most
            await asyncio.sleep(0.001)
            if k % 10 == 0:
                await hal.heartbeat()
            for event in hal.drain():
                if isinstance(event, ImpactEvent):
                    seen += 1
                    await hal.command(ReflexPolicy("partial", T_S, after_impact=event.seq))
            if seen >= impacts:
                break
        await asyncio.sleep(0.05)  # the last acks
        await hal.close()
        return armed_summary(hal.impact_to_armed(), hal.counters())  # as the daemon's summary

    return asyncio.run(run())


def impact_to_armed(impacts: int = 1000, bare_impacts: int = 300) -> Iterator[dict[str, Any]]:
    """One line per link and mode (normal, then real-time where the privilege allows), each
    as soon as it is measured (a run of 1,000 impacts takes about a minute)."""
    before = os.environ.get(REALTIME_ENV)
    try:
        for realtime in (False, True):
            refused = realtime_refused("impact_to_armed") if realtime else None
            if refused is not None:
                yield refused
                continue
            os.environ[REALTIME_ENV] = "1" if realtime else "0"  # the kit's boards and daemons
            for link in ("serial", "can"):
                yield _one(link, realtime, impacts, bare_impacts)
    finally:
        if before is None:
            os.environ.pop(REALTIME_ENV, None)
        else:
            os.environ[REALTIME_ENV] = before


def _one(link: str, realtime: bool, impacts: int, bare_impacts: int) -> dict[str, Any]:
    stolen0 = steal_ms()
    board = Board.start(link)
    try:
        daemon = Daemon(board=board, strategy="auto", impacts=impacts, telemetry=False)
        try:
            rc, doc = daemon.finish(timeout=60 + impacts * 0.5)
        finally:
            daemon.stop()
        bare = _bare_host(board, bare_impacts)
    finally:
        board.stop()
    armed = doc["impact_to_armed"]
    return {
        "name": "impact_to_armed",
        "link": link,
        "realtime": realtime,
        "value": armed["p99_ms"],
        "unit": "ms",
        "baseline": bare["p99_ms"],
        "ratio": armed["p99_ms"] / bare["p99_ms"] if armed["p99_ms"] and bare["p99_ms"] else None,
        "p50_ms": armed["p50_ms"],
        "p99_ms": armed["p99_ms"],
        "max_ms": armed["max_ms"],
        "stale_t_s_cycles": armed["stale_t_s_cycles"],
        "n": armed["n"],
        "parts_p50_ms": armed.get("parts_p50_ms"),
        "t_s_final_ms": None if doc["t_s_final"] is None else doc["t_s_final"] * 1e3,
        "exit_code": rc,
        "exit_reason": doc["exit_reason"],
        "loop_overruns": doc["loop"]["overruns"],
        "loop_lateness_us": doc["loop"]["lateness_us"],  # the daemon's ticks meanwhile
        "bare_host": bare,
        "steal_ms": steal_ms() - stolen0,  # what the hypervisor took meanwhile (both CPUs)
        "detail": "hammer run --strategy auto over the link to a firmware_sim process; baseline: "
        "the same link's LinkHal alone answering each impact at once (p99)",
        "goal": GOAL,
    }
