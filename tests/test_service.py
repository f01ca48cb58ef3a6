"""A daemon you can leave running: each finding of the hostile and clumsy trials (issue 16),
numbered as there, tested on the sim backend and over the HIL links."""

from __future__ import annotations

import signal
import time
from typing import Any

from firmware_sim import protocol as p

# --- 3. the tick never waits on the link -------------------------------------------------------


def test_3_commands_are_pipelined_over_a_slow_link(hammer_board: Any, hammer_daemon: Any) -> None:
    """Every frame to the host held 30 ms: an ack awaited inside the tick (up to 4 × 20 ms)
    stopped the heartbeats past the 50 ms watchdog (109 overruns, trips); now the tick hands
    commands to the link and goes on."""
    board = hammer_board(link="serial", delay_ms=30.0)
    daemon = hammer_daemon(board=board, strategy="auto", duration=6.0, telemetry=False)
    rc, doc = daemon.finish(timeout=120)
    assert rc == 0 and doc["exit_reason"] == "duration", doc["faults"]
    trips = [e for e in board.events() if e.get("event") == "watchdog_trip"]
    assert trips == [], trips
    assert doc["impacts"] >= 50
    # a tick that waited for one ack would be ≥ 30 ms late
    assert doc["loop"]["lateness_us"]["max"] < 25_000, doc["loop"]
    assert not [f for f in doc["faults"] if f["code"] == "unacked"]


def test_3_a_silent_board_is_lost_within_link_timeout_and_a_tick(
    hammer_board: Any, hammer_daemon: Any
) -> None:
    """auto sends a command after every impact: one that awaited its ack inside the tick held
    up the silence check too (lost after 230–261 ms with link_timeout_s = 0.1)."""
    board = hammer_board(link="serial")
    daemon = hammer_daemon(board=board, strategy="auto", duration=60, telemetry=False)
    board.wait_for(lambda d: d.get("mode") == "partial", 60.0, "the partial reflex")
    time.sleep(1.0)
    stop_ns = time.monotonic_ns()
    board.signal(signal.SIGSTOP)  # the port stays open, nothing comes
    try:
        rc, doc = daemon.finish(timeout=30)
    finally:
        board.signal(signal.SIGCONT)
    lost = next(f for f in doc["faults"] if f["code"] == "link_lost")
    silent_s = lost["t"] - board.device_s(stop_ns)
    # the timeout runs from the last frame, which came at most one heartbeat ack (5 ms) before
    assert 0.1 - 0.006 <= silent_s <= 0.1 + 0.005, silent_s
    assert rc == 1 and doc["exit_reason"] == "fault: link_lost"


# --- 12. firmware_sim's own figures --------------------------------------------------------


def test_12_since_heartbeat_is_the_silence_not_the_detection(
    hammer_board: Any, hammer_daemon: Any
) -> None:
    """A board stopped for 0.3 s finds the host's heartbeats queued when it runs again: it
    reported since_heartbeat_s 0.00002 (measured after reading them), not the silence."""
    board = hammer_board(link="serial")
    daemon = hammer_daemon(
        board=board,
        strategy="partial",
        duration=60,
        telemetry=False,
        config={"hal": {"link_timeout_s": 2.0, "on_link_loss": "wait"}},
    )
    board.wait_for(lambda d: d.get("mode") == "partial", 60.0, "the partial reflex")
    mark = len(board.docs())
    board.signal(signal.SIGSTOP)
    time.sleep(0.3)
    board.signal(signal.SIGCONT)
    trip = board.wait_for(lambda d: d.get("event") == "watchdog_trip", 5.0, "a trip", after=mark)
    assert 0.3 <= trip["since_heartbeat_s"] < 1.0, trip
    daemon.terminate()


def test_12_a_late_frame_is_reordered_not_lost() -> None:
    from hal.link import LinkHal

    class Pty:  # the transport as far as counting goes
        name, seq_mask, counts_frames = "serial port test", 0xFFFF, True

        def counters(self) -> dict[str, int]:
            return {}

    hal = LinkHal(Pty())  # type: ignore[arg-type]
    for k, seq in enumerate((41, 43, 42, 44, 47)):  # 42 comes late; 45, 46 never
        hal._on_message(p.Ack(seq, 0, 1_000 * seq), 10_000 * k)
    counts = hal.counters()
    assert counts["frames_lost"] == 2 and counts["reordered"] == 1 and counts["repeats"] == 0
