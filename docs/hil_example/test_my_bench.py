"""A HIL test of your own: the simulated board on a pty with 1 % of its bytes corrupted, the
daemon with your config for 300 impacts over it; no watchdog trip, and at least 97 % of the
speed the same bench reaches without a link. Run it with `pytest -p hammer`."""


def test_my_bench_keeps_up_over_a_noisy_link(hammer_board, hammer_daemon):
    config = {"safety": {"stall_s": 2.0}}  # your [sections], or a path to your TOML file
    board = hammer_board(link="serial", corrupt_rate=0.01)
    daemon = hammer_daemon(board=board, strategy="auto", impacts=300, config=config)
    run = daemon.summary(timeout=300)
    # the same bench in-process and in virtual time; after the run, not beside it on the cores
    reference = hammer_daemon(strategy="auto", impacts=300, config=config).summary(timeout=300)
    assert run["exit_reason"] == "impacts", run["faults"]
    assert not [e for e in board.events() if e.get("event") == "watchdog_trip"]
    assert run["v_avg_last100"] >= 0.97 * reference["v_avg_last100"]
