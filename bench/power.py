"""direct_share: the `direct` backend (the host's reflex and the stages' current loops), on
SyRen stages over their serial line (a pty: `syren`; a loopback TCP port: `syren-tcp`) and on
CiA 402 drives over CAN (hammer_tcp), against the
board's own reflex on the same simulated bench, the auto strategy 10 s each.

Baseline, measured in the same run: the board reflex (`--hal serial` to a firmware_sim board
that drives its coils itself). Each row: the share of its `v_avg_last100`, and the switching
delays the host measured (the event's device time to the stage tick that drove the change:
posterior from the impact edge, anterior from its t_s), per stage and loop rate."""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

from controller.hil import REALTIME_ENV, Board, Daemon
from controller.stall_witness import steal_ms
from firmware_sim.realtime import probe_realtime

GOAL = "share >= 0.95 of the board reflex's v_avg_last100, no trips"
_DELAYS = ("posterior_delay", "anterior_delay")


def _run(board: Board, rate_hz: float, duration_s: float) -> dict[str, Any]:
    steal0 = steal_ms()  # (what the hypervisor took meanwhile: a noisy run says so)
    try:
        daemon = Daemon(
            board=board,
            duration=duration_s,
            strategy="auto",
            telemetry=False,
            config={"loop": {"rate_hz": rate_hz}},
        )
        code, summary = daemon.finish(duration_s + 120)
    finally:
        board.stop()
    link = summary.get("link", {})
    return {
        "exit_code": code,
        "v_avg_last100": summary.get("v_avg_last100"),
        "impacts": summary.get("impacts"),
        "faults": [f["code"] for f in summary.get("faults", [])],
        "delays_us": {
            d: {q: link.get(f"{d}_{q}_us") for q in ("p50", "p99", "max")} for d in _DELAYS
        },
        "stage_max_gap_us": link.get("stage_max_gap_us"),
        "steal_s": round((steal_ms() - steal0) / 1000, 2),
    }


def direct_share(
    rates_hz: tuple[float, ...] = (1000.0, 2000.0),
    duration_s: float = 10.0,
    stages: tuple[str, ...] = ("syren", "syren-tcp", "cia402"),
) -> Iterator[dict[str, Any]]:
    """One row per stage and loop rate, each as soon as it is measured."""
    realtime = probe_realtime(50) is None
    before = os.environ.get(REALTIME_ENV)
    if realtime:  # as a bench runs them, where the machine allows it
        os.environ[REALTIME_ENV] = "1"
    try:
        reflex = _run(Board.start(), 1000.0, duration_s)
        v_board = reflex["v_avg_last100"]
        for stage, rate in ((s, r) for s in stages for r in rates_hz):
            power, _, line = stage.partition("-")  # syren-tcp: the stages on a TCP port
            row = _run(Board.start(power=power, syren_link=line or "pty"), rate, duration_s)
            v = row["v_avg_last100"]
            yield {
                "name": "direct_share",
                "stage": stage,
                "rate_hz": rate,
                "value": None if v is None or not v_board else v / v_board,
                "unit": "share",
                "baseline": v_board,
                "ratio": None if v is None or not v_board else v / v_board,
                "realtime": realtime,
                **row,
                "goal": GOAL,
            }
    finally:
        if before is None:
            os.environ.pop(REALTIME_ENV, None)
        else:
            os.environ[REALTIME_ENV] = before
