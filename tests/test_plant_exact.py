"""The exact plant against references it does not share code with: the thesis' eq. 4.1,
hand-solved kinematics of single segments, and energy bookkeeping."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controller.strategies import IdealClosedLoop, OpenLoopSine, OpenLoopSquare, PartiallyClosedLoop
from estimator._jit import float64, jitclass
from estimator.params import HammerParams
from firmware_sim.plant import EndReason, EventKind, Start, simulate_exact

P = HammerParams()


def thesis_v_res(k: float, e: float, F: float, L: float, m: float) -> float:
    # eq. 4.1 typed from the thesis, independently of estimator.closed_form
    inner = (
        (e**2 + 1) * F
        - k * L * (e**2 - 1)
        + math.sqrt((2 - 2 * e**4) * k * L * F + (1 + e**2) ** 2 * F**2)
    )
    return 2 * math.sqrt(F * inner / (k * m)) / (1 - e**2)


@jitclass([("level", float64), ("t_switch", float64), ("after", float64)])
class LevelThenSwitch:
    """Test policy: a constant level, one scheduled switch to another level."""

    def __init__(self, level: float, t_switch: float, after: float) -> None:
        self.level = level
        self.t_switch = t_switch
        self.after = after

    def drive(self, t: float) -> tuple[float, float, float, float]:
        return self.level, 0.0, 0.0, 0.0

    def next_scheduled(self) -> float:
        return self.t_switch

    def on_impact(self, t: float, speed_before: float, speed_after: float) -> None:
        pass

    def on_reversal(self, t: float, x: float) -> None:
        pass

    def on_scheduled(self, t: float) -> None:
        self.level = self.after
        self.t_switch = math.inf


@pytest.mark.parametrize("e", [0.05, 0.5, 0.9, 0.98])
@pytest.mark.parametrize("k", [5.0, 50.0, 5000.0])
def test_ideal_loop_converges_to_thesis_v_res(e: float, k: float) -> None:
    p = dataclasses.replace(P, e=e, k=k)
    n = 3000 if e > 0.95 else 600
    traj = simulate_exact(p, IdealClosedLoop(), n)
    assert traj.end_reason is EndReason.IMPACTS
    ref = thesis_v_res(p.k, p.e, p.force, p.length, p.mass)
    assert traj.impact_speeds[-1] == pytest.approx(ref, rel=1e-11)


def test_first_impact_from_rest_matches_kinematics() -> None:
    # force posterior from rest at L: reach the spring, compress, rebound, fly back
    traj = simulate_exact(P, IdealClosedLoop(), 1)
    a = P.acceleration
    w = P.omega
    t_free = math.sqrt(2 * P.length / a)
    v1 = a * t_free
    # in the spring with −F: x = −F/k + (F/k)cos ωτ − (v1/ω) sin ωτ, v = 0 at tan ωτ = −k·v1/(ωF)
    t_comp = (math.pi - math.atan(P.k * v1 / (w * P.force))) / w
    x_cs = P.force / P.k + math.hypot(P.force / P.k, v1 / w)
    # back with +F: u = x − F/k starts at −x_cs − F/k; x = 0 at cos ωτ = F/(F + k·x_cs)
    t_back = math.acos(P.force / (P.force + P.k * x_cs)) / w
    v2 = w * math.sqrt((x_cs + P.force / P.k) ** 2 - (P.force / P.k) ** 2)
    v_imp = math.sqrt(v2**2 + 2 * a * P.length)
    t_fly = (v_imp - v2) / a
    assert traj.impact_speeds[0] == pytest.approx(v_imp, rel=1e-13)
    assert traj.impact_times[0] == pytest.approx(t_free + t_comp + t_back + t_fly, rel=1e-13)
    contact = traj.events_of(EventKind.SPRING_CONTACT)[0]
    reversal = traj.events_of(EventKind.REVERSAL)[0]
    release = traj.events_of(EventKind.SPRING_RELEASE)[0]
    assert contact == pytest.approx(t_free, abs=1e-12)
    assert reversal - contact == pytest.approx(t_comp, abs=1e-12)
    assert release - reversal == pytest.approx(t_back, abs=1e-12)
    assert traj.event_x[traj.event_kinds == EventKind.REVERSAL][0] == pytest.approx(
        -x_cs, rel=1e-12
    )


def test_frictionless_energy_is_conserved_between_impacts() -> None:
    # ideal loop: from the plate at e·v_n to the plate at v_{n+1} the force does work
    # F·(2L + 2·x_cs) and the spring none (it returns what it stored)
    traj = simulate_exact(P, IdealClosedLoop(), 40)
    x_cs = -traj.event_x[traj.event_kinds == EventKind.REVERSAL]
    v = traj.impact_speeds
    ke_gain = 0.5 * P.mass * (v[1:] ** 2 - (P.e * v[:-1]) ** 2)
    work = P.force * (2 * P.length + 2 * x_cs[1:40])
    np.testing.assert_allclose(ke_gain, work, rtol=1e-11)


def test_partial_first_switch_at_t_s_and_t0_is_not_an_impact() -> None:
    # t = 0 acts as an impact at rest: posterior for t_s, anterior after; with t_s short
    # the sphere turns back before the spring (case i): reversal at 2·t_s, x = L − a·t_s²,
    # and the first impact at (2 + √2)·t_s (the line bounding region i in Fig. 4.5)
    t_s = 0.05
    traj = simulate_exact(P, PartiallyClosedLoop(t_s), 3)
    reversal = traj.events_of(EventKind.REVERSAL)[0]
    assert reversal == pytest.approx(2 * t_s, abs=1e-14)
    x_rev = traj.event_x[traj.event_kinds == EventKind.REVERSAL][0]
    assert x_rev == pytest.approx(P.length - P.acceleration * t_s**2, abs=1e-15)
    assert traj.impact_times[0] == pytest.approx((2 + math.sqrt(2)) * t_s, abs=1e-14)
    assert traj.events_of(EventKind.SPRING_CONTACT).size == 0 or (
        traj.events_of(EventKind.SPRING_CONTACT)[0] > traj.impact_times[0]
    )


def test_open_square_switches_on_the_half_periods() -> None:
    f = 7.5
    pol = OpenLoopSquare(f)
    times = []
    for _ in range(5):
        t = pol.next_scheduled()
        pol.on_scheduled(t)
        times.append((t, pol.drive(t)[0]))
    assert times == [(n / (2 * f), 1.0 if n % 2 else -1.0) for n in range(1, 6)]


def test_open_sine_is_minus_sine() -> None:
    pol = OpenLoopSine(3.0)
    for t in (0.0, 0.01, 0.2, 1.37):
        c, a, om, phi = pol.drive(t)
        assert c + a * math.sin(phi) == pytest.approx(-math.sin(2 * math.pi * 3.0 * t), abs=1e-12)
        # the level over the next segment follows the same law
        dt = 0.004
        assert c + a * math.sin(om * dt + phi) == pytest.approx(
            -math.sin(2 * math.pi * 3.0 * (t + dt)), abs=1e-12
        )


def test_beam_blocked_while_centre_within_radius() -> None:
    xb = 0.02
    traj = simulate_exact(P, IdealClosedLoop(), 30, beams=(xb,))
    blocks = traj.events_of(EventKind.BEAM_BLOCK)
    clears = traj.events_of(EventKind.BEAM_CLEAR)
    assert blocks.size == clears.size == 60
    a = P.acceleration
    r = P.sphere_radius
    # outbound after impact n (force posterior): x = L − v·τ − aτ²/2
    for n in range(1, 29):
        t_imp = traj.impact_times[n - 1]
        v = P.e * traj.impact_speeds[n - 1]
        out_block = next(b for b in blocks if t_imp < b < traj.impact_times[n])
        out_clear = next(c for c in clears if t_imp < c < traj.impact_times[n])

        def reach(d: float, v: float = v) -> float:
            return 2 * d / (v + math.sqrt(v * v + 2 * a * d))

        assert out_block - t_imp == pytest.approx(reach(P.length - xb - r), abs=1e-12)
        assert out_clear - t_imp == pytest.approx(reach(P.length - xb + r), abs=1e-12)
        # t_i ≈ 2·r_s/v at the beam
        v_beam = math.sqrt(v * v + 2 * a * (P.length - xb))
        assert out_clear - out_block == pytest.approx(2 * r / v_beam, rel=1e-3)


def test_slow_contact_rests_on_plate_until_pulled_away() -> None:
    start = Start(P.length - 1e-15, 1e-7, False)
    traj = simulate_exact(P, LevelThenSwitch(1.0, 0.2, -1.0), 1, start=start, t_max=0.5)
    kinds = list(traj.event_kinds)
    assert int(EventKind.REST_ON_PLATE) in kinds
    assert traj.impact_speeds.size == 0
    unstick = traj.events_of(EventKind.UNSTICK)
    assert unstick[0] == pytest.approx(0.2, abs=1e-15)


def test_friction_not_exceeding_force_never_starts() -> None:
    p = dataclasses.replace(P, friction=P.force)
    traj = simulate_exact(p, IdealClosedLoop(), 10)
    assert traj.end_reason is EndReason.STALLED
    assert traj.impact_speeds.size == 0
    assert traj.final_x == P.length


def test_coulomb_sticks_only_where_static_friction_holds() -> None:
    # a long t_s: the sphere rings down on the spring under the posterior force and sticks
    # (static = kinetic friction), then breaks away when the switch to anterior comes
    p = dataclasses.replace(P, friction=0.6 * P.force)
    t_s = 3.0
    traj = simulate_exact(p, PartiallyClosedLoop(t_s), 1, t_max=30)
    stick = traj.event_kinds == EventKind.STICK
    assert stick.sum() >= 1
    for x in traj.event_x[stick]:
        assert x < 0
        # at rest under F = −F_mag and the spring: |net| within the friction
        assert abs(-p.force - p.k * x) <= p.friction * (1 + 1e-9)
    first_stick = traj.event_times[stick][0]
    assert first_stick < t_s
    assert traj.events_of(EventKind.UNSTICK)[1] == pytest.approx(t_s, abs=1e-15)


def test_friction_reduces_ideal_speed_as_an_effective_force() -> None:
    # with the force along the motion, friction f acts like a force F − f throughout
    p = dataclasses.replace(P, friction=0.3 * P.force)
    traj = simulate_exact(p, IdealClosedLoop(), 400)
    ref = thesis_v_res(p.k, p.e, p.force - p.friction, p.length, p.mass)
    assert traj.impact_speeds[-1] == pytest.approx(ref, rel=1e-11)


def test_rolling_model_without_friction_coefficient_is_frictionless() -> None:
    p = dataclasses.replace(P, mu_k=0.0)
    for pol_a, pol_b in (
        (IdealClosedLoop(), IdealClosedLoop()),
        (PartiallyClosedLoop(0.03), PartiallyClosedLoop(0.03)),
    ):
        a = simulate_exact(dataclasses.replace(p, friction_model="rolling"), pol_a, 50)
        b = simulate_exact(p, pol_b, 50)
        np.testing.assert_allclose(a.impact_times, b.impact_times, rtol=1e-12)
        np.testing.assert_allclose(a.impact_speeds, b.impact_speeds, rtol=1e-12)


def test_sine_drive_at_spring_resonance_is_refused() -> None:
    with pytest.raises(ValueError, match="natural frequency"):
        simulate_exact(P, OpenLoopSine(P.omega / (2 * math.pi)), 5)


def test_invalid_parameters_name_the_field() -> None:
    with pytest.raises(ValueError, match="mass"):
        HammerParams(mass=-1.0)
    with pytest.raises(ValueError, match=r"e = 1\.0"):
        HammerParams(e=1.0)


@jitclass([("mode", float64), ("level", float64), ("t_s", float64), ("t_switch", float64)])
class _JitclassReflex:
    """The reflexes as a jitclass of four fields, as they were before the plant took their
    state array through its cached kernel: the reference for that kernel."""

    def __init__(self, mode: float, level: float, t_s: float) -> None:
        self.mode = mode
        self.level = level
        self.t_s = t_s
        self.t_switch = t_s if mode == 1.0 else math.inf

    def drive(self, t: float) -> tuple[float, float, float, float]:
        return self.level, 0.0, 0.0, 0.0

    def next_scheduled(self) -> float:
        return self.t_switch

    def on_impact(self, t: float, speed_before: float, speed_after: float) -> None:
        if self.mode != 0.0:
            self.level = -1.0
        if self.mode == 1.0:
            self.t_switch = t + self.t_s

    def on_reversal(self, t: float, x: float) -> None:
        if self.mode == 2.0:
            self.level = -self.level

    def on_scheduled(self, t: float) -> None:
        if self.mode == 1.0:
            self.level = 1.0
            self.t_switch = math.inf


@pytest.mark.parametrize("friction", ["none", "coulomb", "rolling"])
def test_the_reflexes_cached_kernel_runs_as_the_generic_one(friction: str) -> None:
    from firmware_sim.policies import ConstantLevel

    p = HammerParams()
    if friction == "coulomb":
        p = dataclasses.replace(p, friction=0.1 * p.force)
    elif friction == "rolling":
        p = dataclasses.replace(p, friction_model="rolling", mu_k=0.02)
    beam = 0.5 * p.length
    for cached, reference in (
        (IdealClosedLoop(), _JitclassReflex(2.0, -1.0, 0.0)),
        (PartiallyClosedLoop(0.027), _JitclassReflex(1.0, -1.0, 0.027)),
        (ConstantLevel(0.6), _JitclassReflex(0.0, 0.6, 0.0)),
    ):
        a = simulate_exact(p, cached, 40, beams=(beam,), t_max=3.0)
        b = simulate_exact(p, reference, 40, beams=(beam,), t_max=3.0)
        assert a.end_reason == b.end_reason and a.segments == b.segments
        for field in ("impact_times", "impact_speeds", "event_times", "event_kinds", "event_x"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), (friction, field)
        assert (a.final_time, a.final_x, a.final_v) == (b.final_time, b.final_x, b.final_v)
