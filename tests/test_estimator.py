"""The v0+ estimator against the exact simulator and the closed form; infeasible input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.cli import main
from controller.strategies import PartiallyClosedLoop
from estimator.params import HammerParams
from estimator.partial_loop import Plant, delta_t, thresholds
from estimator.velocity import estimate_v0, estimate_v0_many
from firmware_sim.plant import EventKind, Start, simulate_exact

THESIS = Plant(50.0, 1.5e-3, 0.03, 5.58e-4)


def _well_conditioned(ts: float, v0: float, p: Plant) -> bool:
    """|d ln Δt / d ln v0| ≥ 1e-3: away from the fold of Δt(v0+), where any inversion
    amplifies the simulator's 1e-12 s into more than 1e-9 of v0+."""
    h = 1e-6 * max(v0, 1e-3)
    lo, hi = delta_t(ts, max(v0 - h, 0.0), p).dt, delta_t(ts, v0 + h, p).dt
    slope = (float(hi) - float(lo)) / (v0 + h - max(v0 - h, 0.0))
    return abs(slope) * max(v0, 1e-3) / float(delta_t(ts, v0, p).dt) >= 1e-3


@settings(deadline=None)
@given(
    k=st.floats(0.5, 2e4),
    force=st.floats(1e-4, 2e-2),
    length=st.floats(0.003, 0.1),
    mass=st.floats(5e-5, 1e-2),
    friction_share=st.sampled_from([0.0, 0.2, 0.4]),
    v_share=st.floats(0.02, 4.0),
    ts_share=st.floats(0.01, 1.3),
)
def test_estimate_inverts_the_exact_simulator(
    k: float,
    force: float,
    length: float,
    mass: float,
    friction_share: float,
    v_share: float,
    ts_share: float,
) -> None:
    hp = HammerParams(k=k, force=force, length=length, mass=mass, friction=friction_share * force)
    plant = Plant(k, force, length, mass, hp.friction)
    v0 = v_share * math.sqrt(2 * plant.a_along * length)
    th = thresholds(np.array(v0), plant)
    t_end = float(th.t_end) if math.isfinite(float(th.t_end)) else float(th.t_c3)
    ts = ts_share * t_end
    if ts <= 0 or int(delta_t(ts, v0, plant).case) == 0 or not _well_conditioned(ts, v0, plant):
        return
    traj = simulate_exact(
        hp, PartiallyClosedLoop(ts), 1, start=Start.after_impact(hp, v0), log_events=True
    )
    if traj.impact_times.size == 0:
        return
    contact = bool(np.any(traj.event_kinds == EventKind.SPRING_CONTACT))
    # with long t_s and strong friction Δt(v0+) can take one value at several speeds on the
    # spring side; the tuner's prediction (here 20 % off) picks the root, as in operation
    prior = 1.2 * v0
    est = estimate_v0(float(traj.impact_times[0]), ts, plant, spring_contact=contact, prior=prior)
    assert est.feasible
    assert est.v0 == pytest.approx(v0, rel=1e-9)
    assert (est.case == 1) == (not contact)


def test_vectorised_estimates_invert_the_closed_form_everywhere() -> None:
    rng = np.random.default_rng(11)
    for share in (0.0, 0.2, 0.4):
        p = Plant(50.0, 1.5e-3, 0.03, 5.58e-4, share * 1.5e-3)
        ts = rng.uniform(1e-4, 0.12, 50_000)
        v0 = rng.uniform(0.0, 2.5, 50_000)
        cyc = delta_t(ts, v0, p)
        keep = np.isfinite(cyc.dt)
        est = estimate_v0_many(cyc.dt[keep], ts[keep], p, np.where(cyc.case[keep] == 1, 0, 1))
        assert np.all(est.feasible)
        rel = np.abs(est.v0 - v0[keep]) / np.maximum(v0[keep], 1e-9)
        assert np.quantile(rel, 0.999) <= 1e-9
        assert np.all(np.abs(est.v0 - v0[keep]) <= 1e-9 * np.maximum(v0[keep], 1e-3))


def test_region_a_has_two_roots_and_the_flag_or_prior_picks_one() -> None:
    ts = 0.02
    v_low, v_high = 0.05, 1.2
    th = thresholds(np.array(v_low), THESIS)
    assert ts < float(th.t_c1)  # the low speed turns before the spring
    dt_low = float(delta_t(ts, v_low, THESIS).dt)
    # find the spring-side speed with the same Δt
    grid = np.linspace(0.3, 3.0, 20001)
    dts = delta_t(ts, grid, THESIS).dt
    v_high = float(grid[np.argmin(np.abs(dts - dt_low))])
    low = estimate_v0(dt_low, ts, THESIS, spring_contact=False)
    high = estimate_v0(dt_low, ts, THESIS, spring_contact=True)
    assert (low.branch, high.branch) == ("low", "high")
    assert low.v0 == pytest.approx(v_low, rel=1e-9)
    assert high.v0 == pytest.approx(v_high, rel=1e-3)
    assert high.case >= 2 and low.case == 1
    assert estimate_v0(dt_low, ts, THESIS, prior=0.0).branch == "low"
    assert estimate_v0(dt_low, ts, THESIS, prior=2.0).branch == "high"
    assert estimate_v0(dt_low, ts, THESIS).branch == "high"  # no flag, no prior


def test_region_b_is_unique() -> None:
    ts, v0 = 0.028, 1.26  # near resonance: only the spring branch gives this Δt
    dt = float(delta_t(ts, v0, THESIS).dt)
    est = estimate_v0(dt, ts, THESIS)
    assert est.branch == "unique" and est.v0 == pytest.approx(v0, rel=1e-9)


@pytest.mark.parametrize(
    ("dt", "ts", "contact"),
    [
        (1e-5, 0.02, None),  # shorter than any cycle
        (10.0, 0.02, None),  # longer than any cycle
        (10.0, 0.02, True),
        (math.nan, 0.02, None),
        (0.05, math.inf, False),
        (-1.0, -1.0, True),
    ],
)
def test_infeasible_input_gives_the_nearest_feasible_estimate(
    dt: float, ts: float, contact: bool | None
) -> None:
    est = estimate_v0(dt, ts, THESIS, spring_contact=contact)
    assert not est.feasible
    assert math.isfinite(est.v0) and est.v0 >= 0
    assert est.case in range(0, 8)


def test_noisy_dt_just_past_the_feasible_range_lands_on_its_edge() -> None:
    ts = 0.02
    th_v = np.linspace(0.0, 1.5, 15001)
    dt_max = float(np.max(delta_t(ts, th_v, THESIS).dt))  # the fold: the longest cycle
    est = estimate_v0(dt_max + 2e-4, ts, THESIS, spring_contact=False)
    assert not est.feasible
    v_fold = float(th_v[np.argmax(delta_t(ts, th_v, THESIS).dt)])
    assert est.v0 == pytest.approx(v_fold, abs=2e-4)
    # the fold is v*, where t_c1(v*) = t_s: the last speed that turns before the spring
    assert float(thresholds(np.array(est.v0), THESIS).t_c1) == pytest.approx(ts, rel=1e-9)


def test_estimate_cli(capsys: pytest.CaptureFixture[str]) -> None:
    dt = float(delta_t(0.028, 1.26, THESIS).dt)
    assert main(["estimate", "--dt", repr(dt), "--ts", "0.028", "--spring-contact", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) >= {"v0", "case", "branch", "feasible"}
    assert doc["v0"] == pytest.approx(1.26, rel=1e-9)
    assert doc["branch"] == "unique" and doc["feasible"] is True
    assert main(["estimate", "--dt", "1e-5", "--ts", "0.02", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["feasible"] is False
    assert main(["estimate", "--dt", "-1", "--ts", "0.02"]) == 2
    assert "--dt" in capsys.readouterr().err
    assert main(["estimate", "--dt", "0.05", "--ts", "0.02", "--friction", "2e-3"]) == 2
    assert "--friction" in capsys.readouterr().err
