"""Numeric mode (adaptive DOP853 + event location) against the exact mode, same policies."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import assume, example, given
from hypothesis import strategies as st

from controller.simulation import default_t_s
from controller.strategies import (
    IdealClosedLoop,
    OpenLoopSine,
    OpenLoopSquare,
    PartiallyClosedLoop,
)
from estimator.params import HammerParams
from firmware_sim.numeric import simulate_numeric
from firmware_sim.plant import EventKind, FloatArray, Start, Trajectory, simulate_exact

P = HammerParams()


def _max_rel(a: np.ndarray, b: np.ndarray) -> float:
    assert a.shape == b.shape
    return float(np.max(np.abs(a / b - 1.0)))


# Where the plate is only touched, the runs cannot be compared digit by digit: an event
# time is good to δx/v, so below V_FLOOR an impact speed carries a·δx/v² of relative error
# (2e-9 at 1e-3 m/s for δx = 1e-15 m, 2e-5 at 1e-5 m/s), and a zero-speed touch (a rest,
# or a turn right at the plate) is timed only to √(2·δx/a) ≈ 3e-8 s and may resolve
# either way. Such touches happen when a low-e run dies out, or when the sphere returns
# from rest under a constant force (t_s ≥ t_c5). Impacts before the first touch in
# either run are compared.
V_FLOOR_M_PER_S = 1e-3


def _first_touch(traj: Trajectory, length: float) -> float:
    slow = traj.impact_times[traj.impact_speeds < V_FLOOR_M_PER_S]
    rests = traj.events_of(EventKind.REST_ON_PLATE)
    turns = traj.event_kinds == EventKind.REVERSAL
    at_plate = traj.event_times[turns & (traj.event_x > length - 1e-9)]
    return float(min(np.min(x, initial=np.inf) for x in (slow, rests, at_plate)))


def _compare(p: HammerParams, make: object, n: int) -> tuple[float, float, int]:
    """Largest relative differences of the impact intervals and speeds, and how many
    impacts were compared."""
    exact = simulate_exact(p, make(), n)  # type: ignore[operator]
    numeric = simulate_numeric(p, make(), n)  # type: ignore[operator]
    touch = min(_first_touch(exact, p.length), _first_touch(numeric, p.length))
    n_ok = int(np.searchsorted(exact.impact_times, touch - 1e-6))
    if n_ok < 3:
        return 0.0, 0.0, n_ok
    assert numeric.impact_times.size >= n_ok
    t_e, t_n = exact.impact_times[:n_ok], numeric.impact_times[:n_ok]
    intervals = _max_rel(np.diff(t_e), np.diff(t_n))
    first = abs(t_e[0] / t_n[0] - 1.0)
    speeds = _max_rel(exact.impact_speeds[:n_ok], numeric.impact_speeds[:n_ok])
    return max(intervals, first), speeds, n_ok


@pytest.mark.parametrize("friction_share", [0.0, 0.3])
@pytest.mark.parametrize("strategy", ["ideal", "partial"])
def test_first_100_impacts_agree(strategy: str, friction_share: float) -> None:
    p = dataclasses.replace(P, friction=friction_share * P.force)
    t_s = default_t_s(p)
    make = IdealClosedLoop if strategy == "ideal" else (lambda: PartiallyClosedLoop(t_s))
    dt_err, v_err, n_ok = _compare(p, make, 100)
    assert n_ok == 100
    assert dt_err <= 1e-8
    assert v_err <= 1e-8


@pytest.mark.parametrize("make", [lambda: OpenLoopSquare(7.5), lambda: OpenLoopSine(7.5)])
def test_open_loop_drives_agree_and_converge(make: object) -> None:
    # open loop is chaotic (docs/closed_form.md, errata): a 1e-15 m change of the start
    # moves a later impact by orders of magnitude more. Compare to 1e-8 where the plant
    # itself is insensitive (< 1e-9 for that nudge), and require convergence with the
    # tolerance beyond.
    n = 6
    exact = simulate_exact(P, make(), n).impact_times  # type: ignore[operator]
    nudged = simulate_exact(P, make(), n, start=Start(P.length - 1e-15, 0.0, True)).impact_times  # type: ignore[operator]
    sensitivity = np.abs(nudged / exact - 1.0)
    calm = sensitivity < 1e-9
    assert 2 <= calm.sum() < n
    errs = []
    for rtol in (1e-10, 1e-12):
        num = simulate_numeric(P, make(), n, rtol=rtol, atol=1e-16).impact_times  # type: ignore[operator]
        errs.append(np.abs(num / exact - 1.0))
    assert np.max(errs[1][calm]) <= 1e-8
    assert np.all(errs[1][~calm] < errs[0][~calm] / 10)


@given(
    k=st.floats(1.0, 5000.0),
    e=st.floats(0.05, 0.98),
    force=st.floats(2e-4, 1e-2),
    length=st.floats(0.005, 0.08),
    mass=st.floats(1e-4, 5e-3),
    friction_share=st.sampled_from([0.0, 0.1, 0.45]),
    ts_scale=st.one_of(st.none(), st.floats(0.3, 2.5)),
)
# found on a clean checkout: t_s = t_c3 to 1e-14, the switch just before the velocity zero
@example(
    k=1.0,
    e=0.125,
    force=0.0078125,
    length=0.0625,
    mass=0.00390625,
    friction_share=0.1,
    ts_scale=1.0,
)
def test_random_plants_agree(
    k: float,
    e: float,
    force: float,
    length: float,
    mass: float,
    friction_share: float,
    ts_scale: float | None,
) -> None:
    p = HammerParams(
        k=k, e=e, force=force, length=length, mass=mass, friction=friction_share * force
    )
    if ts_scale is None:
        make: object = IdealClosedLoop
    else:
        t_s = ts_scale * default_t_s(p)
        make = lambda: PartiallyClosedLoop(t_s)  # noqa: E731
    dt_err, v_err, n_ok = _compare(p, make, 12)
    assume(n_ok >= 3)
    assert dt_err <= 1e-8
    assert v_err <= 1e-8


@dataclass(frozen=True)
class LaggedForce:
    """F = F_mag·z with dz/dt = (level − z)/τ: a first-order coil-like state."""

    force: float
    tau_s: float

    @property
    def n_states(self) -> int:
        return 1

    def initial_states(self) -> FloatArray:
        return np.array([-1.0])

    def evaluate(
        self, t: float, x: float, v: float, z: FloatArray, level: float
    ) -> tuple[float, FloatArray]:
        return self.force * float(z[0]), np.array([(level - z[0]) / self.tau_s])


def test_state_dependent_force_law_runs_and_tends_to_the_exact_plant() -> None:
    # a lag delays every switch by ~τ: the loss of speed must shrink with τ
    exact = simulate_exact(P, IdealClosedLoop(), 10).impact_speeds
    losses = []
    for tau in (1e-3, 1e-4):
        lag = simulate_numeric(P, IdealClosedLoop(), 10, force_law=LaggedForce(P.force, tau))
        losses.append(float(np.max(np.abs(lag.impact_speeds / exact - 1.0))))
    assert losses[1] < losses[0] / 5
    assert 0 < losses[1] < 2e-2
    assert math.isfinite(losses[0])


@pytest.mark.parametrize(
    ("strategy", "mu_k"), [("partial", 0.2), ("ideal", 0.2), ("partial", 0.05)]
)
def test_the_rolling_model_agrees_with_the_exact_plant(strategy: str, mu_k: float) -> None:
    """The rolling/sliding model of §5.5.1 in the numeric plant (an ODE per segment, the
    transitions located as events) against the exact plant's closed-form segments."""
    p = dataclasses.replace(P, friction_model="rolling", mu_k=mu_k)
    policy = (lambda: PartiallyClosedLoop(0.05)) if strategy == "partial" else IdealClosedLoop
    exact = simulate_exact(p, policy(), 40)
    numeric = simulate_numeric(p, policy(), 40, rtol=1e-11, atol=1e-14)
    assert exact.impact_speeds.size == numeric.impact_speeds.size == 40
    assert _max_rel(numeric.impact_times, exact.impact_times) < 1e-7
    assert _max_rel(numeric.impact_speeds, exact.impact_speeds) < 1e-6
    # the same events in the same order: every rolling-model transition taken alike
    np.testing.assert_array_equal(numeric.event_kinds, exact.event_kinds)
    frictionless = simulate_exact(P, policy(), 40).impact_speeds
    assert np.all(numeric.impact_speeds[5:] < frictionless[5:])
