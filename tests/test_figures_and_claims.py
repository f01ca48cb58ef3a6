"""`hammer figures` and `hammer demo` write real pictures, and the data behind them shows
what thesis §4.3 claims (or how far it departs)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.cli import main
from controller.simulation import default_t_s
from controller.strategies import IdealClosedLoop, PartiallyClosedLoop
from estimator import closed_form as cf
from estimator.params import HammerParams
from firmware_sim.plant import simulate_exact

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def figures(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("figs")
    assert main(["figures", "--out", str(out)]) == 0
    return out


def _data(figures: Path, name: str) -> dict[str, Any]:
    png = figures / f"{name}.png"
    assert png.read_bytes()[:8] == PNG_MAGIC
    assert png.stat().st_size > 20_000
    doc: dict[str, Any] = json.loads((figures / f"{name}.json").read_text())
    return doc


def test_fig_4_1_saturates_at_v_res_for_every_e(figures: Path) -> None:
    doc = _data(figures, "fig4_1")
    es = [s["e"] for s in doc["series"]]
    assert es == sorted(es)
    finals = []
    for s in doc["series"]:
        v = np.array(s["impact_velocity"])
        assert np.all(np.diff(v) >= -1e-15)  # rises, then saturates
        assert v[-1] == pytest.approx(s["v_res_eq_4_1"], rel=1e-9)
        finals.append(v[-1])
    assert np.all(np.diff(finals) > 0)  # higher e, higher speed


def test_fig_4_2_switches_twice_per_impact_and_settles(figures: Path) -> None:
    doc = _data(figures, "fig4_2")
    assert len(doc["impact_times_s"]) == 50
    assert len(doc["switch_times_s"]) == 1 + 2 * 50  # the start, then impact + reversal each
    period = np.array(doc["impact_period_s"])
    # "the frequency initially varies until it settles": the period falls toward t_res
    p = HammerParams()
    t_res = cf.t_res(p.k, p.e, p.force, p.length, p.mass)
    assert np.all(np.diff(period) < 0)
    assert np.all(period > t_res)
    assert period[-1] / t_res - 1 < 1e-4 < period[0] / t_res - 1


def test_fig_4_3_open_loop_peak_and_partial_tuned_to_ideal(figures: Path) -> None:
    doc = _data(figures, "fig4_3")
    f = np.array(doc["freq_hz"])
    ideal = doc["ideal"]["v_avg"]
    past_transient = f > 2.5
    peaks = {}
    for strategy in ("open-square", "open-sine"):
        v = np.array(doc[strategy], dtype=float)
        i = int(np.nanargmax(np.where(past_transient, v, np.nan)))
        peaks[strategy] = (f[i], v[i])
        assert 5.0 <= f[i] <= 10.0  # "a maximum between 5 and 10 Hz"
    best_open = max(v for _, v in peaks.values())
    # thesis: "about 3 times lower"; these parameters give 2.4x (see the closing note)
    assert 2.0 <= ideal / best_open <= 3.5
    partial = np.array(doc["partial"], dtype=float)
    assert np.nanmax(partial) == pytest.approx(ideal, rel=5e-3)
    assert f[int(np.nanargmax(partial))] == pytest.approx(doc["ideal"]["freq_hz"], abs=f[1] - f[0])


def test_partial_at_ideal_t_s_reaches_the_ideal_steady_state() -> None:
    p = HammerParams()
    partial = simulate_exact(p, PartiallyClosedLoop(default_t_s(p)), 400).impact_speeds
    ideal = simulate_exact(p, IdealClosedLoop(), 400).impact_speeds
    np.testing.assert_allclose(partial[-100:], ideal[-100:], rtol=1e-9)


def test_fig_4_6_cut_off_frequency_falls_with_friction(figures: Path) -> None:
    doc = _data(figures, "fig4_6")
    f = np.array(doc["freq_hz"])
    cutoffs = []
    for s in doc["series"]:
        v = np.array(s["v_avg"], dtype=float)
        mid = f > 5.0
        drops = -np.diff(v) / v[:-1]
        drops[~mid[:-1]] = 0.0
        j = int(np.argmax(drops))
        cutoffs.append((s["friction_N"], drops[j], f[j]))
        # the ideal loop has no cut-off: its value beats the partial loop's best
        assert s["ideal"]["v_avg"] >= np.nanmax(v[mid]) * (1 - 1e-9)
    no_friction = cutoffs[0]
    assert no_friction[1] < 0.1  # no sudden drop without friction
    heavy = [c for c in cutoffs if c[0] >= 0.29 * 1.5e-3]
    assert all(c[1] > 0.5 for c in heavy)  # a sudden drop with friction...
    assert heavy[-1][2] < heavy[0][2]  # ...at a lower frequency the higher the friction


def test_fig_4_5_shows_all_cases_and_the_region_i_line(figures: Path) -> None:
    doc = _data(figures, "fig4_5")
    ts = np.array(doc["t_s"])
    seen = set()
    for curve in doc["curves"]:
        seen |= set(curve["case"])
        if curve["v0"] == 0.0:
            dt, case = np.array(curve["dt"]), np.array(curve["case"])
            np.testing.assert_allclose(dt[case == 1], (2 + np.sqrt(2)) * ts[case == 1], rtol=1e-13)
    assert {1, 2, 3, 5, 6, 7} <= seen


def test_fig_4_8_regions_a_and_b(figures: Path) -> None:
    _data(figures, "fig4_7")
    doc = _data(figures, "fig4_8")
    count = np.array(doc["solutions"])  # (levels, t_s)
    ts = np.array(doc["t_s"])
    levels = np.array(doc["dt_levels"])
    # thesis §4.2.3: two v0+ for high Δt at low t_s (A), one for low Δt at high t_s (B)
    low_ts, high_ts = ts < 0.02, ts > 0.12
    high_dt, low_dt = levels > 0.25, (levels > 0.06) & (levels < 0.2)
    assert np.any(count[np.ix_(high_dt, low_ts)] >= 2)
    assert np.all(count[np.ix_(low_dt, high_ts)] == 1)


def test_demo_prints_table_and_picture(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--out", str(tmp_path), "--impacts", "200"]) == 0
    out = capsys.readouterr().out
    for label in ("ideal closed loop", "partial", "open loop square", "open loop sine"):
        assert label in out
    png = Path(out.strip().splitlines()[-1].split("picture: ")[1])
    assert png.read_bytes()[:8] == PNG_MAGIC


def test_force_law_figure_shows_the_pull_growing_toward_each_coil(figures: Path) -> None:
    doc = _data(figures, "force_law")
    ant, post = np.array(doc["force_anterior_15A"]), np.array(doc["force_posterior_15A"])
    assert np.all(ant > 0) and np.all(np.diff(ant) > 0)  # toward the plate, growing
    assert np.all(post < 0) and np.all(np.diff(post) > 0)  # toward the spring, growing there
    bench = np.array(doc["impact_velocity_bench"])
    const = np.array(doc["impact_velocity_constant"])
    assert bench.size == const.size == 30
    assert np.all(np.diff(bench) > 0)
    # the stroke ends sit closer to the coils, where the pull is several times the mean
    assert bench[-1] > const[-1]
    assert (figures / "coil_axis.png").stat().st_size > 10_000


def test_coil_axis_figure_has_its_data_and_the_field_peaks_in_the_posterior_winding(
    figures: Path,
) -> None:
    from estimator.bench_coils import Bench

    doc = _data(figures, "coil_axis")
    z, bz = np.array(doc["z_m"]), np.array(doc["B_z_T"])
    coil = Bench(gap=doc["gap_m"]).posterior
    peak = z[np.argmax(np.abs(bz))]
    assert abs(peak - coil.z_center) <= coil.length / 2  # posterior energised: its winding
    # the pull points toward the energised coil on both sides of the midpoint
    assert np.all(np.array(doc["force_N"])[(z > coil.z_center + coil.length) & (z < 0.05)] < 0)
