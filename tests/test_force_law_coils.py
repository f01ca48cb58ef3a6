"""The bench force law against magpylib, its inverse, the constant-force scaling rule, and the
coil electrical model against the closed-form responses of RL circuits and of the loop."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import magpylib as magpy
import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp
from scipy.optimize import brentq

from controller.cli import main
from controller.simulation import BenchDrive, run_bench_strategy
from controller.strategies import plant_policy
from estimator.bench_coils import I_MAX_A, Bench, rise_time
from estimator.force_law import BenchForceLaw, scaled_constant_force
from estimator.magnetics import MU0, effective_susceptibility
from estimator.params import HammerParams
from firmware_sim.coils import CoilDriver, CoilParams, coil_derivatives, regulated_rise_time
from firmware_sim.numeric import simulate_numeric

BENCH = Bench()
LAW = BenchForceLaw(BENCH, 0.03)


def _magpylib_axis_bz(
    coil_nodes: tuple[np.ndarray, np.ndarray, np.ndarray], z: np.ndarray
) -> np.ndarray:
    radii, zs, turns = coil_nodes
    loops = [
        magpy.current.Circle(current=float(t), diameter=2 * float(a), position=(0, 0, float(zc)))
        for a, zc, t in zip(radii, zs, turns, strict=True)
    ]
    obs = np.column_stack([np.zeros_like(z), np.zeros_like(z), z])
    return np.asarray(magpy.getB(magpy.Collection(*loops), obs))[:, 2]


def test_force_law_matches_a_magpylib_field_and_its_finite_difference_gradient() -> None:
    """F = χ_eff·V/μ0·B·dB/dz from magpylib loops at 20×20 Gauss–Legendre nodes per coil."""
    x = np.linspace(-0.01, 0.04, 11)  # spring side, free region, beyond the plate
    z = LAW.bench_z(x)
    i_ant, i_post = 9.0, -6.0
    h = 1e-6

    def bz(zz: np.ndarray) -> np.ndarray:
        return i_ant * _magpylib_axis_bz(BENCH.anterior.nodes(20, 20), zz) + i_post * (
            _magpylib_axis_bz(BENCH.posterior.nodes(20, 20), zz)
        )

    b = bz(z)
    g = (bz(z + h) - bz(z - h)) / (2 * h)
    volume = 4 / 3 * math.pi * 0.0025**3
    reference = effective_susceptibility(1000.0) * volume / MU0 * b * g
    ours = LAW.force(x, i_ant, i_post)
    assert np.max(np.abs(ours - reference) / np.abs(reference)) <= 1e-5


def test_scalar_path_equals_vectorised_path() -> None:
    rng = np.random.default_rng(7)
    x = rng.uniform(-0.02, 0.05, 500)
    ia, ip = rng.uniform(-15, 15, 500), rng.uniform(-15, 15, 500)
    vec = LAW.force(x, ia, ip)
    scal = np.array([LAW.force_scalar(*map(float, t)) for t in zip(x, ia, ip, strict=True)])
    scale = np.abs(LAW.force(x, np.abs(ia) + np.abs(ip), np.abs(ia) + np.abs(ip)))
    assert np.max(np.abs(vec - scal) / scale) <= 1e-12


def test_force_is_toward_the_energised_coil_and_position_moves_the_robot() -> None:
    x = np.linspace(0.0, 0.03, 7)
    assert np.all(LAW.force(x, 15.0, 0.0) > 0)  # anterior coil: toward the plate
    assert np.all(LAW.force(x, 0.0, 15.0) < 0)
    moved = BenchForceLaw(BENCH, 0.03, position=0.005)
    # moving the robot 5 mm toward the anterior coil = evaluating 5 mm further along the tube
    assert moved.force_scalar(0.01, 15.0, 0.0) == pytest.approx(
        LAW.force_scalar(0.015, 15.0, 0.0), rel=1e-13
    )


@pytest.mark.parametrize("wanted", [2e-4, -3e-4, 8.0e-4, -1e-4])
def test_inverse_gives_the_current_for_the_wanted_force(wanted: float) -> None:
    sol = LAW.current_for_force(wanted, 0.015)
    assert not sol.limited
    assert sol.coil == ("anterior" if wanted > 0 else "posterior")
    assert 0 < sol.current_A <= I_MAX_A
    ia, ip = (sol.current_A, 0.0) if wanted > 0 else (0.0, sol.current_A)
    assert LAW.force_scalar(0.015, ia, ip) == pytest.approx(wanted, rel=1e-12)


def test_inverse_saturates_at_the_coil_limit() -> None:
    sol = LAW.current_for_force(1e-2, 0.015)  # 10 mN: far above the 0.83 mN the bench gives
    assert sol.limited and sol.current_A == I_MAX_A
    assert sol.force_N == pytest.approx(LAW.force_scalar(0.015, I_MAX_A, 0.0), rel=1e-15)
    with pytest.raises(ValueError, match="force"):
        LAW.current_for_force(math.nan, 0.015)


def test_inverse_in_the_saturated_regime() -> None:
    soft = BenchForceLaw(BENCH, 0.03, ms=2e4)  # saturates below 15 A at the centre
    assert soft.force(0.015, 15.0, 0.0) < LAW.force(0.015, 15.0, 0.0)
    wanted = 0.9 * float(soft.force(0.015, 15.0, 0.0))
    sol = soft.current_for_force(wanted, 0.015)
    assert soft.force_scalar(0.015, sol.current_A, 0.0) == pytest.approx(wanted, rel=1e-12)


def test_constant_force_scaling_matches_the_field_physics() -> None:
    """(I/I_max)² where the moment is induced, linear where it is saturated."""
    for law, moment in ((LAW, "induced"), (BenchForceLaw(BENCH, 0.03, ms=10.0), "saturated")):
        full = (
            LAW.force_scalar(0.015, 15.0, 0.0) if law is LAW else law.force_scalar(0.015, 15.0, 0.0)
        )
        for current in (3.0, 7.5, 12.0):
            expected = scaled_constant_force(full, current, 15.0, moment)  # type: ignore[arg-type]
            assert law.force_scalar(0.015, current, 0.0) == pytest.approx(expected, rel=1e-12)
    with pytest.raises(ValueError, match="current"):
        scaled_constant_force(1e-3, -1.0, 15.0, "induced")


# --- the coil electrical model ---------------------------------------------------------------

COILS = CoilParams.from_bench(BENCH)


def _integrate(p: CoilParams, sp: tuple[float, float], t_end: float) -> object:
    return solve_ivp(
        lambda t, y: coil_derivatives(p, y, sp),
        (0.0, t_end),
        np.zeros(6),
        method="DOP853",
        rtol=1e-11,
        atol=1e-13,
        dense_output=True,
    )


def test_unsaturated_loop_follows_its_closed_form() -> None:
    """M = 0, no clamp: L·E'' + (R + Kp)·E' + Ki·E = 0 for the error E = I_set − i."""
    p = CoilParams(COILS.resistance_ohm, COILS.inductance_H, 0.0, v_max_V=1e6)
    r, ind, kp, ki, target = p.resistance_ohm, p.inductance_H, p.kp, p.ki, 15.0
    s1, s2 = np.roots([ind, r + kp, ki])
    # E(0) = target, E'(0) = −(R + Kp)·target/L
    e_dot0 = -(r + kp) * target / ind
    b = (e_dot0 - s1 * target) / (s2 - s1)
    a = target - b
    t = np.linspace(0.0, 0.02, 201)
    sol = _integrate(p, (0.0, target), 0.02)
    error = target - sol.sol(t)[1]  # type: ignore[attr-defined]
    closed = np.real(a * np.exp(s1 * t) + b * np.exp(s2 * t))
    assert np.max(np.abs(error - closed)) <= 1e-9 * target


def test_saturated_rise_follows_the_rl_charge_curve_with_mutual_coupling() -> None:
    """Both coils driven the same way at the clamp: the common mode charges through L + M."""
    sol = _integrate(COILS, (15.0, 15.0), 8e-4)  # still clamped at 25 V (i < 12 A)
    t = np.linspace(0.0, 8e-4, 81)
    i = sol.sol(t)  # type: ignore[attr-defined]
    r, ind, m = COILS.resistance_ohm, COILS.inductance_H, COILS.mutual_H
    closed = 25.0 / r * (1 - np.exp(-t * r / (ind + m)))
    assert np.max(np.abs(i[0] - closed)) <= 1e-9 * 15
    assert np.max(np.abs(i[1] - closed)) <= 1e-9 * 15
    single = _integrate(COILS, (0.0, 15.0), 8e-4).sol(t)  # type: ignore[attr-defined]
    assert np.all(single[0] <= 1e-12)  # the mutual coupling drives the idle coil negative
    assert single[0][-1] < -0.01


def test_device_samples_follow_the_saturated_rl_curve_and_switch_on_time() -> None:
    """The sim device's samples (1 kHz): each coil charges along V/R·(1 − e^(−tR/L)) at the
    full 25 V until it holds its setpoint, and discharges at −25 V after the switch, which
    takes effect at the first sample switch_s or more into the cycle; against solve_ivp of
    L·di/dt = ±V − R·i."""
    from firmware_sim.coils import saturated_samples

    r, ind, v, on = COILS.resistance_ohm, COILS.inductance_H, 25.0, 15.0
    start_ns, switch_s, n = 3_000_000, 0.0105, 30  # switch between the samples at 10 and 11 ms
    times, ant, post = saturated_samples(
        start_ns,
        n,
        1_000_000,
        start_ns,
        switch_s,
        0.0,
        on,
        0.0,
        on,
        on,
        0.0,
        math.exp(-r * 1e-3 / ind),
        v / r,
    )
    assert times.tolist() == [start_ns + 1_000_000 * k for k in range(n)]

    def charge(i0: float, target: float, t_s: np.ndarray) -> np.ndarray:
        volts = v if target > i0 else -v
        hit = solve_ivp(
            lambda _, i: [(volts - r * i[0]) / ind],
            (0.0, t_s[-1]),
            [i0],
            t_eval=t_s,
            rtol=1e-11,
            atol=1e-12,
        )
        clipped = np.minimum(hit.y[0], target) if volts > 0 else np.maximum(hit.y[0], target)
        return np.asarray(clipped)

    before = times < start_ns + switch_s * 1e9  # the samples 0..10 ms
    assert before.sum() == 11
    t_before = (times[before] - start_ns) / 1e9
    assert np.allclose(ant[before], charge(0.0, 0.0, t_before + 1e-3), atol=1e-12)
    assert np.allclose(post[before], on, atol=1e-9)  # held at 15 A from the start
    # after the switch the sample k ms later has k ms of ±25 V behind it
    t_after = 1e-3 * np.arange(1, n - 10)
    assert np.allclose(ant[~before], charge(0.0, on, t_after), rtol=1e-8, atol=1e-9)
    assert np.allclose(post[~before], charge(on, 0.0, t_after), rtol=1e-8, atol=1e-9)
    assert ant[-1] == on and post[-1] == 0.0  # reached and held (τ = L/R ≪ 19 ms)


def test_discrete_driver_agrees_with_the_continuous_loop() -> None:
    """Zero noise, a fast PID: the board's ZOH loop converges on the continuous one."""
    p = CoilParams.from_bench(BENCH, noise_A=0.0, pid_rate_Hz=400_000.0)
    driver = CoilDriver(p, np.random.default_rng(0))
    driver.command(0.0, 15.0)
    ts = np.arange(1, 41) * 1e-4
    seen = []
    for _ in ts:
        driver.step(1e-4)
        seen.append(driver.currents_A.copy())
    ref = _integrate(p, (0.0, 15.0), float(ts[-1])).sol(ts).T[:, :2]  # type: ignore[attr-defined]
    assert np.max(np.abs(np.array(seen) - ref)) <= 0.02  # A: O(1/f_pid) sample-and-hold lag


def test_rise_time_is_bounded_below_by_full_voltage_and_settles_without_windup() -> None:
    bound = rise_time(COILS.resistance_ohm, COILS.inductance_H)
    regulated = regulated_rise_time(COILS)  # 20 kHz PID, 30 mA Hall noise
    assert bound <= regulated <= 1.3 * bound
    sol = _integrate(COILS, (0.0, 15.0), 0.05)
    peak = float(np.max(sol.sol(np.linspace(0, 0.05, 5001))[1]))  # type: ignore[attr-defined]
    assert peak <= 15.0 * 1.01  # conditional integration: no overshoot after saturation


def test_driver_clamps_commands_to_the_coil_limit() -> None:
    driver = CoilDriver(COILS, np.random.default_rng(1))
    driver.command(40.0, -40.0)
    assert driver.setpoints_A == (15.0, -15.0)
    driver.step(0.02)
    assert np.all(np.abs(driver.currents_A) <= 15.0 * 1.01)
    driver.off()
    driver.step(0.02)
    assert np.all(np.abs(driver.currents_A) <= 0.05)


# --- the plant with the bench law --------------------------------------------------------------


@dataclass(frozen=True)
class _InstantBenchLaw:
    """The bench force law with currents that follow the policy at once (no coil states)."""

    law: BenchForceLaw

    @property
    def n_states(self) -> int:
        return 0

    def initial_states(self) -> np.ndarray:
        return np.zeros(0)

    def evaluate(
        self, t: float, x: float, v: float, z: np.ndarray, level: float
    ) -> tuple[float, np.ndarray]:
        ia, ip = (15.0 * level, 0.0) if level >= 0 else (0.0, -15.0 * level)
        return self.law.force_scalar(x, ia, ip), np.zeros(0)


def _work(law: BenchForceLaw, k: float, a: float, b: float, coil: str) -> float:
    """Work of the magnetic force and the spring from x = a to x = b, J."""
    ia, ip = (15.0, 0.0) if coil == "anterior" else (0.0, 15.0)

    def f(x: float) -> float:
        return law.force_scalar(x, ia, ip) - (k * x if x < 0 else 0.0)

    kink = [0.0] if min(a, b) < 0 < max(a, b) else []
    return float(quad(f, a, b, points=kink, epsabs=1e-16, epsrel=1e-13, limit=200)[0])


def _ideal_map(law: BenchForceLaw, p: HammerParams, v_after: float) -> float:
    """Impact speed after leaving the plate at v_after under the ideal loop, by energy:
    back under the posterior pull to the turning point, forward under the anterior one."""
    ke = 0.5 * p.mass * v_after**2
    x_turn = brentq(
        lambda x: ke + _work(law, p.k, p.length, x, "posterior"), -0.02, p.length - 1e-9, xtol=1e-15
    )
    return math.sqrt(2.0 * _work(law, p.k, x_turn, p.length, "anterior") / p.mass)


def test_numeric_plant_with_the_position_dependent_law_matches_the_energy_map() -> None:
    """Without coil transients the ideal loop's impact speeds follow from the work integrals
    of the bench force (quadrature, independent of the integrator)."""
    p = HammerParams()
    law = BenchForceLaw(BENCH, p.length)
    traj = simulate_numeric(
        p, plant_policy("ideal", t_s=0.02, freq=7.5), 12, force_law=_InstantBenchLaw(law)
    )
    expected, v_after = [], 0.0
    for _ in range(12):
        v = _ideal_map(law, p, v_after)
        expected.append(v)
        v_after = p.e * v
    np.testing.assert_allclose(traj.impact_speeds, expected, rtol=1e-10)


def test_coil_transients_cost_little_at_the_bench_rise_time() -> None:
    """1.3 ms current rise in a ~60 ms cycle: the impact speed stays within 1.5 % of the run
    with instant currents (0.9 % measured), and below it (the force arrives late)."""
    p = HammerParams()
    drive = BenchDrive()
    slow = run_bench_strategy(p, "ideal", 15, drive).impact_speeds
    instant = simulate_numeric(
        p,
        plant_policy("ideal", t_s=0.02, freq=7.5),
        15,
        force_law=_InstantBenchLaw(drive.force_law(p).law),
        rtol=1e-8,
        atol=1e-11,
    ).impact_speeds
    assert np.all(slow < instant)
    assert np.max(1 - slow / instant) <= 0.015


def test_cli_sim_with_the_bench_force_law(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--force-law", "bench", "--impacts", "5", "--current", "12", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["force_law"] == "bench" and doc["current_A"] == 12.0
    assert len(doc["impact_velocities"]) == 5
    assert main(["sim", "--position", "0.01"]) == 2
    assert "--position needs --force-law bench" in capsys.readouterr().err
    assert main(["sim", "--force-law", "bench", "--current", "20"]) == 2
    assert "--current 20.0" in capsys.readouterr().err


def test_cli_constant_force_scales_with_current(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--impacts", "3", "--json", "--force", "1.2e-3"]) == 0
    full = json.loads(capsys.readouterr().out)["impact_velocities"]
    args = ["sim", "--impacts", "3", "--json", "--force", "4.8e-3", "--current", "7.5"]
    assert main(args) == 0
    quarter = json.loads(capsys.readouterr().out)["impact_velocities"]  # 4.8 mN · (1/2)²
    np.testing.assert_allclose(quarter, full, rtol=1e-12)


def test_cli_sim_bench_with_the_rolling_friction_model(capsys: pytest.CaptureFixture[str]) -> None:
    """§5.5.1 on the bench force law: the rolling/sliding model costs impact speed."""
    base = ["sim", "--force-law", "bench", "--impacts", "6", "--current", "12", "--json"]
    assert main(base) == 0
    free = json.loads(capsys.readouterr().out)["impact_velocities"]
    assert main([*base, "--friction-model", "rolling", "--mu-k", "0.2"]) == 0
    rolled = json.loads(capsys.readouterr().out)["impact_velocities"]
    assert len(free) == len(rolled) == 6
    assert all(r < f for r, f in zip(rolled, free, strict=True))
