"""The t_s tuner against the exact plant it cannot see (issue acceptance, every case)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from controller.cli import main
from controller.strategies import PartiallyClosedLoop
from controller.tune_sim import (
    TuneSimConfig,
    best_fixed_t_s,
    ideal_impacts_to_99,
    impacts_to_fraction,
    run_tune_sim,
)
from controller.tuner import ImpactRecord, Tuner, TunerSettings
from estimator.params import HammerParams
from firmware_sim.plant import simulate_exact

NOMINAL = HammerParams()  # what the controller is told: no friction


@pytest.fixture(scope="module")
def references() -> dict[float, tuple[float, float, int]]:
    """friction share → (v_best, ts_best, N_ideal) on that plant."""
    out = {}
    for share in (0.0, 0.2):
        plant = HammerParams(friction=share * NOMINAL.force)
        v_best, ts_best = best_fixed_t_s(plant)
        n_ideal = ideal_impacts_to_99(plant, v_best)
        assert n_ideal is not None
        out[share] = (v_best, ts_best, n_ideal)
    return out


def test_references_match_the_thesis_build_up(
    references: dict[float, tuple[float, float, int]],
) -> None:
    """The numbers the issue quotes: ~23 impacts for the ideal loop, ~34 for ts_best."""
    v_best, ts_best, n_ideal = references[0.0]
    assert n_ideal == 23
    fixed = simulate_exact(NOMINAL, PartiallyClosedLoop(ts_best), 300).impact_speeds
    assert impacts_to_fraction(fixed, v_best) == 34
    assert v_best == pytest.approx(1.396020, rel=1e-5)  # = v_res of eq. 4.1 (friction 0)


@pytest.mark.parametrize(
    ("share", "laser"),
    [(0.0, False), (0.2, True)],  # the first: Δt and t_s only, the thesis' minimal sensing
)
@pytest.mark.parametrize("ts_factor", [0.5, 2.0])
def test_tuner_reaches_99_percent_by_n_ideal_plus_5(
    references: dict[float, tuple[float, float, int]], share: float, laser: bool, ts_factor: float
) -> None:
    v_best, ts_best, n_ideal = references[share]
    plant = HammerParams(friction=share * NOMINAL.force)
    cfg = TuneSimConfig(plant=plant, nominal=NOMINAL, t_s0=ts_factor * ts_best, laser=laser)
    result = run_tune_sim(cfg)
    n99 = impacts_to_fraction(result.impact_velocities, v_best)
    assert n99 is not None and n99 <= n_ideal + 5


def test_timing_noise_and_lost_records(references: dict[float, tuple[float, float, int]]) -> None:
    v_best, ts_best, _ = references[0.0]
    for laser in (True, False):
        cfg = TuneSimConfig(
            plant=NOMINAL,
            nominal=NOMINAL,
            t_s0=0.5 * ts_best,
            laser=laser,
            timing_noise_s=100e-6,
            lost_rate=0.05,
            seed=3,
        )
        result = run_tune_sim(cfg)
        assert len(result.lost) >= 5  # the faults did happen
        mean = float(np.mean(result.impact_velocities[49:300]))
        assert mean >= 0.97 * v_best


def test_missed_impacts_are_recovered(references: dict[float, tuple[float, float, int]]) -> None:
    v_best, ts_best, n_ideal = references[0.0]
    cfg = TuneSimConfig(plant=NOMINAL, nominal=NOMINAL, t_s0=ts_best, miss_rate=0.02, seed=1)
    result = run_tune_sim(cfg)
    assert len(result.missed) >= 2
    # a miss loses the sphere's energy (the anterior force holds it at the plate); the
    # restart must rebuild it no slower than the ideal loop from rest, plus the margin
    assert all(r is not None and r <= n_ideal + 10 for r in result.recovery)
    assert float(np.mean(result.impact_velocities[49:300])) >= 0.9 * v_best


def test_force_step_is_followed(references: dict[float, tuple[float, float, int]]) -> None:
    _, ts_best, _ = references[0.0]
    stepped = dataclasses.replace(NOMINAL, force=0.8 * NOMINAL.force)
    v_after, ts_after = best_fixed_t_s(stepped)
    cfg = TuneSimConfig(
        plant=NOMINAL, nominal=NOMINAL, t_s0=ts_best, force_step_at=150, force_step=0.8
    )
    result = run_tune_sim(cfg)
    back = impacts_to_fraction(result.impact_velocities, v_after, start=151)
    assert back is not None and back - 150 <= 25
    # and it settles at the new optimum, not merely above 99 % on the way down
    assert float(np.mean(result.impact_velocities[-20:])) == pytest.approx(v_after, rel=1e-3)
    assert float(np.mean(result.t_s[-20:])) == pytest.approx(ts_after, rel=0.02)


def test_tuner_climbs_out_of_the_friction_cut_off(
    references: dict[float, tuple[float, float, int]],
) -> None:
    """A t_s far below the cut-off (Fig. 4.6: the velocity collapses) is left at once."""
    v_best, ts_best, n_ideal = references[0.2]
    plant = HammerParams(friction=0.2 * NOMINAL.force)
    stuck = simulate_exact(plant, PartiallyClosedLoop(0.15 * ts_best), 300).impact_speeds
    assert stuck.size == 0 or float(np.mean(stuck[-20:])) < 0.5 * v_best
    result = run_tune_sim(TuneSimConfig(plant=plant, nominal=NOMINAL, t_s0=0.15 * ts_best))
    n99 = impacts_to_fraction(result.impact_velocities, v_best)
    assert n99 is not None and n99 <= n_ideal + 5


def test_extremum_seeking_corrects_a_wrong_model(
    references: dict[float, tuple[float, float, int]],
) -> None:
    """The controller is told k = 35 N/m (the plant has 50); identification cannot fix k,
    the dither on t_s can: the steady speed gets closer to v_best with it than without."""
    v_best, ts_best, _ = references[0.0]
    wrong = dataclasses.replace(NOMINAL, k=35.0)
    means = []
    for amplitude in (0.0, 0.004):
        cfg = TuneSimConfig(
            plant=NOMINAL,
            nominal=wrong,
            t_s0=ts_best,
            impacts=500,
            settings=TunerSettings(es_amplitude=amplitude),
        )
        means.append(float(np.mean(run_tune_sim(cfg).impact_velocities[399:])))
    assert means[0] < 0.998 * v_best  # the model alone is off
    assert means[1] >= 0.999 * v_best


def test_tuner_rejects_bad_records_and_keeps_t_s_without_information() -> None:
    tuner = Tuner(NOMINAL, 0.02, TunerSettings())
    assert tuner.on_impact(ImpactRecord(seq=1, dt=None, t_s=0.02)) == 0.02
    with pytest.raises(ValueError, match="t_s"):
        tuner.on_impact(ImpactRecord(seq=2, dt=0.05, t_s=float("nan")))
    with pytest.raises(ValueError, match="t_s0"):
        Tuner(NOMINAL, 0.0, TunerSettings())
    assert tuner.deadline_s() > tuner.expected_dt() > 0


def test_tune_sim_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plot = tmp_path / "tune.png"
    args = ["tune-sim", "--impacts", "60", "--no-laser", "--plot", str(plot), "--json"]
    assert main(args) == 0
    doc = json.loads(capsys.readouterr().out)
    for key in (
        "t_s",
        "impact_velocities",
        "v_best",
        "ts_best",
        "impacts_to_99pct",
        "ideal_impacts_to_99pct",
    ):
        assert key in doc
    assert len(doc["t_s"]) == len(doc["impact_velocities"]) == 60
    assert doc["ideal_impacts_to_99pct"] == 23
    assert plot.stat().st_size > 10_000
    assert main(["tune-sim", "--force-step", "0.8"]) == 2
    assert "--force-step-at" in capsys.readouterr().err
    assert main(["tune-sim", "--lost-rate", "1.5"]) == 2
    assert "--lost-rate" in capsys.readouterr().err


def test_the_fits_own_linear_algebra_against_numpys() -> None:
    """The fit's normal equations, its small solve and its clip (loops, for a cheap compile)
    against numpy's matmul, LAPACK's solve and np.minimum/np.maximum, a zero leading pivot
    among the systems and a NaN among the steps."""
    from estimator.identification import _clip, _normal_equations, _solve

    rng = np.random.default_rng(7)
    for n in (1, 2, 3):
        for _ in range(20):
            jac, r = rng.normal(size=(12, n)), rng.normal(size=12)
            a, g = _normal_equations(jac, r)
            np.testing.assert_allclose(a, jac.T @ jac, rtol=1e-13, atol=1e-13)
            np.testing.assert_allclose(g, jac.T @ r, rtol=1e-13, atol=1e-13)
            m, b = rng.normal(size=(n, n)) + n * np.eye(n), rng.normal(size=n)
            np.testing.assert_allclose(_solve(m, b), np.linalg.solve(m, b), rtol=1e-12)
    swap = np.array([[0.0, 2.0], [3.0, 1.0]])  # no pivot without the row exchange
    np.testing.assert_allclose(_solve(swap, np.array([4.0, 5.0])), [1.0, 2.0], rtol=1e-15)
    # the bounds as np.clip sets them, a NaN (a singular step) kept for the cost to refuse
    x = np.array([np.nan, -5.0, 5.0, 0.5])
    lo, hi = np.zeros(4), np.ones(4)
    np.testing.assert_array_equal(_clip(x, lo, hi), np.minimum(np.maximum(x, lo), hi))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_force_fit_finds_scipys_least_squares_minimum(seed: int) -> None:
    """The identification's own Levenberg–Marquardt against scipy's trust-region solver on
    the same residual (noisy cycles of a plant with 20 % friction): the same minimum."""
    from scipy.optimize import least_squares

    from estimator.identification import fit_force_friction
    from estimator.partial_loop import Plant, delta_t

    p = NOMINAL
    rng = np.random.default_rng(seed)
    true = Plant(p.k, p.force, p.length, p.mass, 0.2 * p.force)
    ts, v0 = rng.uniform(0.02, 0.04, 10), rng.uniform(0.5, 1.2, 10)
    cyc = delta_t(ts, v0, true)
    dt = cyc.dt + rng.normal(0.0, 20e-6, 10)
    vi = cyc.v_impact * (1.0 + rng.normal(0.0, 1e-3, 10))
    fit = fit_force_friction(
        ts, v0, dt, vi, k=p.k, length=p.length, mass=p.mass, guess=(p.force, 0.0)
    )
    assert fit is not None
    scale_v = float(np.mean(dt) / np.mean(vi))

    def residual(theta: np.ndarray) -> np.ndarray:
        force, friction = 0.5 * (theta[0] + theta[1]), 0.5 * (theta[1] - theta[0])
        c = delta_t(ts, v0, Plant(p.k, force, p.length, p.mass, max(friction, 0.0)))
        return np.concatenate([c.dt - dt, scale_v * (c.v_impact - vi)])

    ref = least_squares(
        residual, [0.8 * p.force, 1.2 * p.force], xtol=1e-14, ftol=1e-14, gtol=1e-14
    )
    f_ref, fr_ref = 0.5 * (ref.x[0] + ref.x[1]), 0.5 * (ref.x[1] - ref.x[0])
    assert fit.force == pytest.approx(f_ref, rel=1e-6)
    assert fit.friction == pytest.approx(fr_ref, rel=1e-5)
    assert abs(fit.force / p.force - 1.0) < 0.05  # and it is near the truth, as data allow
