"""Closed forms (ideal loop, partial-loop Δt in all seven cases, thresholds) against the
exact simulator, over wide random plants, with and without Coulomb friction."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, example, given
from hypothesis import strategies as st

from controller.strategies import IdealClosedLoop, PartiallyClosedLoop
from estimator import closed_form as cf
from estimator.params import HammerParams
from estimator.partial_loop import Plant, delta_t, thresholds
from firmware_sim.plant import EventKind, Start, simulate_exact

REL = 1e-9
P = HammerParams()

plants = st.fixed_dictionaries(
    {
        # stiff and soft springs, light and heavy spheres, short and long tubes
        "k": st.floats(0.5, 20000.0),
        "force": st.floats(1e-4, 2e-2),
        "length": st.floats(0.003, 0.1),
        "mass": st.floats(5e-5, 1e-2),
        "e": st.floats(0.05, 0.98),
    }
)


def _plant(d: dict[str, float], friction_share: float) -> tuple[HammerParams, Plant]:
    hp = HammerParams(**d, friction=friction_share * d["force"])
    return hp, Plant(hp.k, hp.force, hp.length, hp.mass, hp.friction)


def _one_cycle(hp: HammerParams, t_s: float, v0: float) -> tuple[float, float, np.ndarray]:
    traj = simulate_exact(hp, PartiallyClosedLoop(t_s), 1, start=Start.after_impact(hp, v0))
    assert traj.impact_times.size == 1
    return float(traj.impact_times[0]), float(traj.impact_speeds[0]), traj.event_kinds


def _pick_ts(case: int, th: object, frac: float, near: int | None, side: float) -> float | None:
    """A t_s inside the case's interval; `near`: 10^-near relative from one of its ends."""
    g = {n: float(getattr(th, f"t_c{n}")) for n in range(1, 6)}
    t_end = float(th.t_end)  # type: ignore[attr-defined]
    lo, hi = {
        1: (0.0, g[1]),
        2: (0.0 if math.isnan(g[1]) else g[1], g[2]),
        3: (g[2], g[3]),
        4: (g[3], g[3]),
        5: (g[3], t_end if math.isnan(g[4]) else g[4]),
        6: (g[4], t_end),
        7: (g[5], 2.0 * g[5]),
    }[case]
    if math.isnan(lo) or math.isnan(hi) or not hi >= lo:
        return None
    if case == 4:
        return lo
    if near is None:
        return lo + frac * (hi - lo)
    edge = hi if side > 0 and math.isfinite(hi) else lo
    if edge == 0.0:
        return None
    t = edge * (1.0 - 10.0**-near) if edge == hi else edge * (1.0 + 10.0**-near)
    return t if lo <= t <= hi else None


@given(
    d=plants,
    friction_share=st.sampled_from([0.0, 0.0, 0.1, 0.45]),
    v_scale=st.floats(0.0, 4.0),
    case=st.integers(1, 7),
    frac=st.floats(0.0, 1.0),
    near=st.one_of(st.none(), st.integers(3, 11)),
    side=st.sampled_from([-1.0, 1.0]),
)
@example(
    d={"k": 50.0, "force": 1.5e-3, "length": 0.03, "mass": 5.58e-4, "e": 0.9},
    friction_share=0.0,
    v_scale=1.0,
    case=4,
    frac=0.0,
    near=None,
    side=1.0,
)
def test_delta_t_matches_the_simulator(
    d: dict[str, float],
    friction_share: float,
    v_scale: float,
    case: int,
    frac: float,
    near: int | None,
    side: float,
) -> None:
    hp, p = _plant(d, friction_share)
    # v0 on the scale of the speed the force gives over L: the seven cases all occur
    v0 = v_scale * math.sqrt(2.0 * p.a_along * p.length)
    if case == 7:
        assume(v0 > 1e-2 * math.sqrt(2.0 * p.a_along * p.length))  # else a zero-speed touch
    th = thresholds(np.array(v0), p)
    t_s = _pick_ts(case, th, frac, near, side)
    assume(t_s is not None and t_s > 0.0)
    assert t_s is not None
    cyc = delta_t(t_s, v0, p)
    got_case = int(cyc.case)
    assert got_case in (case, case - 1, case + 1) or (near is None and got_case == case)
    assert got_case != 0 or friction_share > 0
    assume(got_case != 0)
    t_imp, v_imp, kinds = _one_cycle(hp, t_s, v0)
    assert float(cyc.dt) == pytest.approx(t_imp, rel=REL)
    assert float(cyc.v_impact) == pytest.approx(v_imp, rel=REL)
    if got_case == 1:
        assert EventKind.SPRING_CONTACT not in kinds.tolist()


@given(d=plants, friction_share=st.sampled_from([0.0, 0.1, 0.45]), v_scale=st.floats(0.05, 4.0))
def test_thresholds_are_the_simulated_events(
    d: dict[str, float], friction_share: float, v_scale: float
) -> None:
    hp, p = _plant(d, friction_share)
    v0 = v_scale * math.sqrt(2.0 * p.a_along * p.length)
    th = thresholds(np.array(v0), p)
    # no switch at all: contact at t_c2, maximum compression at t_c3, release at t_c4,
    # back on the plate at t_c5 (when they exist)
    t_far = 10.0 * float(th.t_end) if math.isfinite(float(th.t_end)) else 100.0
    traj = simulate_exact(
        hp, PartiallyClosedLoop(t_far), 1, start=Start.after_impact(hp, v0), t_max=t_far
    )
    contact = traj.events_of(EventKind.SPRING_CONTACT)
    assert contact[0] == pytest.approx(float(th.t_c2), rel=REL)
    turn = traj.events_of(EventKind.REVERSAL)
    assert turn[0] == pytest.approx(float(th.t_c3), rel=REL)
    x_turn = traj.event_x[traj.event_kinds == EventKind.REVERSAL][0]
    assert -x_turn == pytest.approx(float(th.x_cs), rel=REL)
    if not math.isnan(float(th.t_c4)):
        assert traj.events_of(EventKind.SPRING_RELEASE)[0] == pytest.approx(float(th.t_c4), rel=REL)
    if not math.isnan(float(th.t_c5)):
        assert traj.impact_times[0] == pytest.approx(float(th.t_c5), rel=REL)
        assert traj.impact_speeds[0] == pytest.approx(float(th.v_return), rel=REL)
    if not math.isnan(float(th.t_c1)):
        # switching at t_c1 turns the sphere exactly at the spring's free end
        # a touch: contact, turn and release coincide within rounding (depth ~1e-19 m,
        # contact speed ~√(2a·δx) ~ 1e-9 m/s) and may be logged in any order
        at = simulate_exact(
            hp, PartiallyClosedLoop(float(th.t_c1)), 1, start=Start.after_impact(hp, v0)
        )
        before = at.event_times < at.impact_times[0]
        assert np.all(at.event_x[before] >= -1e-9 * p.length)
        touch_kinds = (EventKind.REVERSAL, EventKind.SPRING_CONTACT, EventKind.SPRING_RELEASE)
        touch = before & np.isin(at.event_kinds, touch_kinds)
        touch &= np.abs(at.event_v) <= 1e-6 * math.sqrt(2.0 * p.a_along * p.length)
        assert np.min(np.abs(at.event_x[touch]), initial=np.inf) <= 1e-9 * p.length


def test_t_c1_exists_only_below_2aL() -> None:
    p = Plant(P.k, P.force, P.length, P.mass)
    v_crit = math.sqrt(2 * p.a_along * p.length)
    th = thresholds(np.array([0.5 * v_crit, 0.999 * v_crit, 1.001 * v_crit, 2 * v_crit]), p)
    assert np.isfinite(th.t_c1[:2]).all()
    assert np.isnan(th.t_c1[2:]).all()


def test_frictionless_thresholds_follow_the_thesis() -> None:
    # eqs. 4.10 (as corrected), 4.11–4.14 typed from the thesis
    p = Plant(P.k, P.force, P.length, P.mass)
    a, k, m, L = p.a_along, P.k, P.mass, P.length
    v = np.array([0.0, 0.1, 0.3, 0.9, 1.5])
    th = thresholds(v, p)
    tc1 = (np.sqrt(4 * a * L + 2 * v**2) - 2 * v) / (2 * a)
    tc2 = (np.sqrt(2 * a * L + v**2) - v) / a
    tc3 = (np.pi - np.arctan(k * np.sqrt(2 * a * L + v**2) / (a * np.sqrt(k * m)))) / np.sqrt(
        k / m
    ) + tc2
    tc4 = (
        2
        * (np.pi - np.arctan(k * np.sqrt(2 * a * L + v**2) / (a * np.sqrt(k * m))))
        / np.sqrt(k / m)
        + tc2
    )
    has1 = v**2 < 2 * a * L
    np.testing.assert_allclose(th.t_c1[has1], tc1[has1], rtol=1e-13)
    np.testing.assert_allclose(th.t_c2, tc2, rtol=1e-13)
    np.testing.assert_allclose(th.t_c3, tc3, rtol=1e-13)
    np.testing.assert_allclose(th.t_c4, tc4, rtol=1e-13)
    np.testing.assert_allclose(th.t_c5, 2 * tc3, rtol=1e-13)


def test_case_1_is_the_thesis_line_and_eq_4_17() -> None:
    p = Plant(P.k, P.force, P.length, P.mass)
    a = p.a_along
    ts = np.linspace(0.001, 0.05, 30)
    np.testing.assert_allclose(delta_t(ts, 0.0, p).dt, (2 + math.sqrt(2)) * ts, rtol=1e-14)
    v = 0.1
    cyc = delta_t(ts, v, p)
    mask = cyc.case == 1
    assert mask.sum() > 10
    eq_4_17 = np.sqrt(2 * ((v / a + ts) ** 2 - v**2 / (2 * a**2))) + v / a + 2 * ts
    np.testing.assert_allclose(cyc.dt[mask], eq_4_17[mask], rtol=1e-13)


def test_grid_broadcasts_and_cases_are_ordered() -> None:
    p = Plant(P.k, P.force, P.length, P.mass)
    ts = np.linspace(1e-4, 0.3, 400)[:, None]
    v0 = np.linspace(0.0, 1.5, 50)[None, :]
    cyc = delta_t(ts, v0, p)
    assert cyc.dt.shape == (400, 50)
    assert np.all(np.diff(cyc.case, axis=0) >= 0)  # cases follow t_s in order
    assert set(np.unique(cyc.case)) == {1, 2, 3, 5, 6, 7}


@pytest.mark.parametrize("friction", [0.0, 0.3e-3])
def test_ideal_loop_closed_forms_against_simulation(friction: float) -> None:
    hp = HammerParams(friction=friction)
    args = (hp.k, hp.e, hp.force, hp.length, hp.mass, friction)
    traj = simulate_exact(hp, IdealClosedLoop(), 400, log_events=True)
    v_res = cf.v_res(*args)
    assert traj.impact_speeds[-1] == pytest.approx(v_res, rel=1e-12)
    # the impact-to-impact map gives the whole build-up from rest
    v, seq = 0.0, []
    for _ in range(60):
        v = float(cf.next_impact_speed(v, *args))
        seq.append(v)
    np.testing.assert_allclose(seq, traj.impact_speeds[:60], rtol=1e-12)
    # the four phases of the last cycle
    t0, t1 = traj.impact_times[-2], traj.impact_times[-1]
    ev = {
        kind: traj.event_times[
            (traj.event_kinds == kind) & (traj.event_times > t0) & (traj.event_times < t1)
        ][0]
        for kind in (EventKind.SPRING_CONTACT, EventKind.REVERSAL, EventKind.SPRING_RELEASE)
    }
    vp = hp.e * v_res
    xcs = cf.x_cs(vp, hp.k, hp.force, hp.length, hp.mass, friction)
    assert ev[EventKind.SPRING_CONTACT] - t0 == pytest.approx(
        cf.t_pos1(vp, hp.force, hp.length, hp.mass, friction), rel=1e-10
    )
    assert ev[EventKind.REVERSAL] - ev[EventKind.SPRING_CONTACT] == pytest.approx(
        cf.t_pos2(vp, hp.k, hp.force, hp.length, hp.mass, friction), rel=1e-10
    )
    assert ev[EventKind.SPRING_RELEASE] - ev[EventKind.REVERSAL] == pytest.approx(
        cf.t_ant1(xcs, hp.k, hp.force, hp.mass, friction), rel=1e-10
    )
    assert t1 - ev[EventKind.SPRING_RELEASE] == pytest.approx(
        cf.t_ant2(v_res, hp.force, hp.length, hp.mass, friction), rel=1e-10
    )
    assert t1 - t0 == pytest.approx(cf.t_res(*args), rel=1e-10)
    assert cf.omega(hp.k, hp.mass) == pytest.approx(hp.omega)


def test_partial_loop_at_t_c3_is_the_ideal_loop() -> None:
    # eq. 4.9 case iv: switching at maximum compression reproduces the ideal cycle
    p = Plant(P.k, P.force, P.length, P.mass)
    v_res = cf.v_res(P.k, P.e, P.force, P.length, P.mass)
    v0 = P.e * v_res
    th = thresholds(np.array(v0), p)
    cyc = delta_t(float(th.t_c3), v0, p)
    assert int(cyc.case) == 4
    assert float(cyc.dt) == pytest.approx(cf.t_res(P.k, P.e, P.force, P.length, P.mass), rel=1e-13)
    assert float(cyc.v_impact) == pytest.approx(v_res, rel=1e-13)


@given(d=plants, friction_share=st.sampled_from([0.0, 0.1, 0.45]))
def test_ideal_loop_resonance_and_map_over_random_plants(
    d: dict[str, float], friction_share: float
) -> None:
    hp, _ = _plant(d, friction_share)
    args = (hp.k, hp.e, hp.force, hp.length, hp.mass, hp.friction)
    v_res = cf.v_res(*args)
    # eq. 4.1 is the fixed point of the impact-to-impact map
    assert float(cf.next_impact_speed(v_res, *args)) == pytest.approx(v_res, rel=1e-12)
    # one ideal cycle from e·v_res ends at v_res after t_res
    one = simulate_exact(hp, IdealClosedLoop(), 1, start=Start.after_impact(hp, hp.e * v_res))
    assert one.impact_speeds[0] == pytest.approx(v_res, rel=REL)
    assert one.impact_times[0] == pytest.approx(cf.t_res(*args), rel=REL)
    # the map reproduces the build-up from rest
    run = simulate_exact(hp, IdealClosedLoop(), 15).impact_speeds
    v, seq = 0.0, []
    for _ in range(15):
        v = float(cf.next_impact_speed(v, *args))
        seq.append(v)
    np.testing.assert_allclose(seq, run, rtol=REL)
