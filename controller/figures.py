"""PNG figures reproducing the thesis plots, each with its data beside it as JSON."""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # no display anywhere
import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt

from controller.simulation import (
    BenchDrive,
    average_speed,
    default_t_s,
    linspace,
    run_bench_strategy,
    run_strategy,
    sweep,
)
from estimator import closed_form as cf
from estimator.bench_coils import LENGTH_M, Bench
from estimator.magnetics import MS_STEEL_A_PER_M
from estimator.params import OPEN_LOOP_FREQ_HZ, HammerParams
from estimator.partial_loop import Array, Plant, delta_t, thresholds
from firmware_sim.plant import EventKind

Progress = Callable[[str], None]


def _params_note(p: HammerParams, drawn: dict[str, str] | None = None) -> str:
    """The parameters of a figure's plant; `drawn` names those the figure varies instead."""
    values = {
        "k": f"k = {p.k:g} N/m",
        "e": f"e = {p.e:g}",
        "force": f"F = {p.force:g} N",
        "length": f"L = {p.length:g} m",
        "mass": f"m = {p.mass:g} kg",
        "friction": f"friction = {p.friction:g} N",
    }
    values |= drawn or {}
    return ", ".join(values.values())


def subplots(*args: Any, **kwargs: Any) -> Any:
    """matplotlib's subplots on the Agg backend (for the commands' own plots)."""
    return plt.subplots(*args, **kwargs)


def save_png(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def _save(fig: Any, out: Path, name: str, data: dict[str, Any]) -> Path:
    png = save_png(fig, out / f"{name}.png")
    (out / f"{name}.json").write_text(json.dumps(data, indent=1, allow_nan=False) + "\n")
    return png


def fig_4_1(p: HammerParams, out: Path) -> Path:
    """Ideal closed-loop impact speed over 150 impacts for several e."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    data: dict[str, Any] = {"impact": list(range(1, 151)), "series": []}
    drawn_e = (0.5, 0.6, 0.7, 0.8, 0.9)
    for e in drawn_e:
        q = dataclasses.replace(p, e=e)
        traj = run_strategy(q, "ideal", 150)
        v = traj.impact_speeds
        vres = cf.v_res(q.k, e, q.force, q.length, q.mass, q.friction)
        (line,) = ax.plot(np.arange(1, v.size + 1), v, label=f"e = {e:g}")
        ax.axhline(vres, color=line.get_color(), ls=":", lw=0.8)
        data["series"].append({"e": e, "impact_velocity": v.tolist(), "v_res_eq_4_1": vres})
    ax.set_xlabel("impact number")
    ax.set_ylabel("impact velocity (m/s)")
    ax.set_title("Fig. 4.1: ideal closed loop from rest (dotted: v_res, eq. 4.1)")
    ax.legend(title="coefficient of restitution", loc="center right")
    ax.grid(alpha=0.3)
    e_values = ", ".join(f"{e:g}" for e in drawn_e)
    fig.text(0.01, -0.02, _params_note(p, {"e": f"e = {e_values} (drawn)"}), fontsize=7)
    return _save(fig, out, "fig4_1", data)


def fig_4_2(p: HammerParams, out: Path) -> Path:
    """Ideal closed-loop force (gradient) against time for 50 impacts."""
    traj = run_strategy(p, "ideal", 50, log_events=True)
    kinds = traj.event_kinds
    switch = (kinds == int(EventKind.IMPACT)) | (kinds == int(EventKind.REVERSAL))
    t_sw = traj.event_times[switch]
    level_after = np.where(kinds[switch] == int(EventKind.IMPACT), -1.0, 1.0)
    t = np.concatenate(([0.0], t_sw))
    f_mN = np.concatenate(([-1.0], level_after)) * p.force * 1e3
    fig, ax = plt.subplots(figsize=(8, 3.8))
    ax.step(t, f_mN, where="post", lw=0.9, label="F_mag (+: anterior, toward the plate)")
    ax.plot(traj.impact_times, np.zeros_like(traj.impact_times), "k|", ms=8, label="impacts")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("applied force (mN)")
    ax.set_title("Fig. 4.2: ideal closed-loop input for 50 impacts")
    ax.set_ylim(-1.3 * p.force * 1e3, 1.3 * p.force * 1e3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, fontsize=8)
    ax.grid(alpha=0.3)
    periods = np.diff(traj.impact_times)
    data = {
        "switch_times_s": t.tolist(),
        "force_N": (f_mN / 1e3).tolist(),
        "impact_times_s": traj.impact_times.tolist(),
        "impact_period_s": periods.tolist(),
    }
    return _save(fig, out, "fig4_2", data)


def fig_4_3(p: HammerParams, out: Path, progress: Progress) -> Path:
    """Average impact speed, impacts 100–1100, against driving frequency."""
    freqs = linspace(1.0, 20.0, 40)
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    data: dict[str, Any] = {"freq_hz": freqs, "avg_from": 100, "avg_to": 1100}
    ideal = None
    for strategy, style in (("open-square", "-"), ("open-sine", "--"), ("partial", "-")):
        progress(f"fig4_3: sweeping {strategy}")
        res = sweep(p, strategy, freqs, 100, 1100)
        ax.plot(
            freqs,
            [np.nan if v is None else v for v in res.v_avg],
            style,
            marker=".",
            label=strategy,
        )
        data[strategy] = res.v_avg
        ideal = res.v_avg_ideal
    f_ideal = 1.0 / (2.0 * default_t_s(p))
    ax.plot(
        [f_ideal], [np.nan if ideal is None else ideal], "o", color="green", ms=9, label="ideal"
    )
    data["ideal"] = {"freq_hz": f_ideal, "v_avg": ideal}
    ax.set_xlabel("driving frequency f (Hz); partial loop: t_s = 1/(2f)")
    ax.set_ylabel("mean impact velocity, impacts 100–1100 (m/s)")
    ax.set_title("Fig. 4.3: open loop vs partially vs ideally closed loop")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.text(0.01, -0.02, _params_note(p), fontsize=7)
    return _save(fig, out, "fig4_3", data)


def fig_4_6(p: HammerParams, out: Path, progress: Progress) -> Path:
    """Partial loop, impacts 100–200, for several Coulomb friction forces."""
    freqs = linspace(1.0, 20.0, 40)
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    data: dict[str, Any] = {"freq_hz": freqs, "avg_from": 100, "avg_to": 200, "series": []}
    drawn_shares = (0.0, 0.1, 0.2, 0.3, 0.4)
    for share in drawn_shares:
        q = dataclasses.replace(p, friction=share * p.force)
        progress(f"fig4_6: friction {share:.0%} of F")
        res = sweep(q, "partial", freqs, 100, 200)
        (line,) = ax.plot(
            freqs, [np.nan if v is None else v for v in res.v_avg], label=f"{share:.0%} of F"
        )
        f_ideal = 1.0 / (2.0 * default_t_s(q))
        ideal = np.nan if res.v_avg_ideal is None else res.v_avg_ideal
        ax.plot([f_ideal], [ideal], "o", color=line.get_color(), ms=8)
        data["series"].append(
            {
                "friction_N": q.friction,
                "v_avg": res.v_avg,
                "ideal": {"freq_hz": f_ideal, "v_avg": res.v_avg_ideal},
            }
        )
    ax.set_xlabel("driving frequency f = 1/(2 t_s) (Hz)")
    ax.set_ylabel("mean impact velocity, impacts 100–200 (m/s)")
    ax.set_title("Fig. 4.6: partial loop with Coulomb friction (circles: ideal loop)")
    ax.legend(title="friction")
    ax.grid(alpha=0.3)
    shares = ", ".join(f"{100 * share:g}" for share in drawn_shares) + " % of F (drawn)"
    fig.text(0.01, -0.02, _params_note(p, {"friction": f"friction = {shares}"}), fontsize=7)
    return _save(fig, out, "fig4_6", data)


CASE_COLOURS = {
    1: "#4c72b0",
    2: "#55a868",
    3: "#c44e52",
    4: "#000000",
    5: "#8172b2",
    6: "#ccb974",
    7: "#64b5cd",
}
CASE_NAMES = {
    1: "i: turns before the spring",
    2: "ii: switch before the spring",
    3: "iii: switch while compressing",
    5: "v: switch during the rebound",
    6: "vi: switch after the spring",
    7: "vii: no switch before impact",
}


def fig_4_5(p: HammerParams, out: Path) -> Path:
    """Δt against t_s for several v0+, the regions of eq. 4.9 shaded."""
    plant = Plant.from_params(p)
    ts = np.linspace(1e-4, 0.3, 1500)[:, None]
    v_dense = np.linspace(0.0, 1.5, 151)[None, :]
    dense = delta_t(ts, v_dense, plant)
    fig, ax = plt.subplots(figsize=(8, 5.2))
    for case, colour in CASE_COLOURS.items():
        if case == 4:
            continue
        d = np.where(dense.case == case, dense.dt, np.nan)
        ax.plot(ts[:, 0], d, color=colour, lw=0.6, alpha=0.35)
        ax.plot([], [], color=colour, lw=6, alpha=0.5, label=CASE_NAMES[case])
    highlight = [0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5]
    data: dict[str, Any] = {"t_s": ts[:, 0].tolist(), "curves": []}
    ends: list[tuple[float, float]] = []  # (Δt at the right edge, v0+) of each black curve
    for v0 in highlight:
        cyc = delta_t(ts[:, 0], v0, plant)
        ax.plot(ts[:, 0], cyc.dt, color="k", lw=1.0)
        ends.append((float(cyc.dt[-1]), v0))
        tc3 = float(thresholds(np.array(v0), plant).t_c3)
        ax.plot([tc3], [float(delta_t(tc3, v0, plant).dt)], "ko", ms=3)
        data["curves"].append({"v0": v0, "dt": cyc.dt.tolist(), "case": cyc.case.tolist()})
    # labels beside the right edge, pushed apart where the curves crowd (fast v0+ bunch up)
    gap, floor = 0.016, -1.0
    for y_end, v0 in sorted(ends):
        y_text = max(y_end, floor + gap)
        floor = y_text
        ax.annotate(
            f"{v0:g} m/s",
            (ts[-1, 0], y_end),
            xytext=(ts[-1, 0] + 0.006, y_text),
            fontsize=7,
            va="center",
            annotation_clip=False,
            arrowprops={"arrowstyle": "-", "lw": 0.5, "color": "0.4"},
        )
    ax.plot(ts[:, 0], (2 + np.sqrt(2)) * ts[:, 0], "k--", lw=0.8, label="Δt = (2 + √2)·t_s")
    ax.plot([], [], "ko", ms=3, label="iv: t_s = t_c3 (ideal switch)")
    ax.set_xlim(0, 0.3)
    ax.set_ylim(0, 0.45)
    ax.set_xlabel("posterior switching time t_s (s)")
    ax.set_ylabel("time between impacts Δt (s)")
    ax.set_title("Fig. 4.5: Δt against t_s; black: v0+ = 0 … 1.5 m/s")
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(alpha=0.3)
    fig.text(0.01, -0.02, _params_note(p), fontsize=7)
    return _save(fig, out, "fig4_5", data)


def solution_count(t_s: Array, dt_levels: Array, v0: Array, p: Plant) -> npt.NDArray[np.int64]:
    """How many v0+ in the sampled range give each (t_s, Δt): 0, 1 (region B), 2+ (A)."""
    surf = delta_t(t_s[:, None], v0[None, :], p).dt  # (n_ts, n_v0)
    diff = surf[:, None, :] - dt_levels[None, :, None]  # (n_ts, n_levels, n_v0)
    sign = np.sign(diff)
    crossings: npt.NDArray[np.int64] = np.sum(sign[:, :, 1:] * sign[:, :, :-1] < 0, axis=2)
    return crossings.T  # (n_levels, n_ts)


def fig_4_7_4_8(p: HammerParams, out: Path) -> list[Path]:
    """The Δt surface over (t_s, v0+) and its side view with regions A (two v0+) and B."""
    plant = Plant.from_params(p)
    ts = np.linspace(2e-3, 0.2, 160)
    v0 = np.linspace(0.0, 1.5, 121)
    cyc = delta_t(ts[:, None], v0[None, :], plant)
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection="3d")
    T, V = np.meshgrid(ts, v0, indexing="ij")
    colours = np.vectorize(lambda c: CASE_COLOURS.get(int(c), "#999999"))(cyc.case)
    ax.plot_surface(
        T,
        V,
        cyc.dt,
        facecolors=colours,
        rstride=2,
        cstride=2,
        linewidth=0,
        antialiased=False,
        shade=False,
    )
    ax.set_xlabel("t_s (s)")
    ax.set_ylabel("v0+ (m/s)")
    ax.set_zlabel("Δt (s)")
    ax.set_title("Fig. 4.7: Δt(t_s, v0+), coloured by case of eq. 4.9")
    for case in (1, 2, 3, 5, 6, 7):
        ax.plot([], [], color=CASE_COLOURS[case], lw=6, label=CASE_NAMES[case])
    ax.legend(fontsize=7, loc="upper left")
    ax.view_init(elev=28, azim=-135)
    data = {"t_s": ts.tolist(), "v0": v0.tolist(), "dt": cyc.dt.tolist(), "case": cyc.case.tolist()}
    surface_png = _save(fig, out, "fig4_7", data)

    levels = np.linspace(0.02, 0.45, 260)
    count = solution_count(ts, levels, np.linspace(0.0, 1.5, 601), plant)
    fig, ax = plt.subplots(figsize=(8, 5.2))
    cmap = matplotlib.colors.ListedColormap(["#ffffff", "#b7d7e8", "#f4b6b6"])
    ax.imshow(
        np.minimum(count, 2),
        origin="lower",
        aspect="auto",
        cmap=cmap,
        vmin=0,
        vmax=2,
        extent=(ts[0], ts[-1], levels[0], levels[-1]),
    )
    cs = ax.contour(T, cyc.dt, V, levels=[0.25, 0.5, 0.75, 1.0, 1.25], colors="k", linewidths=0.6)
    ax.clabel(cs, fmt="%.2f m/s", fontsize=7)
    ax.plot([], [], color="#b7d7e8", lw=8, label="B: one v0+ (unique estimate)")
    ax.plot([], [], color="#f4b6b6", lw=8, label="A: two v0+ (spring contact decides)")
    ax.set_xlabel("t_s (s)")
    ax.set_ylabel("Δt (s)")
    ax.set_title("Fig. 4.8: side view; lines: v0+ along the surface")
    ax.legend(fontsize=8, loc="upper left")
    side = {"t_s": ts.tolist(), "dt_levels": levels.tolist(), "solutions": count.tolist()}
    return [surface_png, _save(fig, out, "fig4_8", side)]


def fig_force_law(p: HammerParams, out: Path, n_impacts: int = 30) -> Path:
    """Ideal closed loop from rest: constant F_mag against the bench force law with coils."""
    drive = BenchDrive()
    eq = drive.equivalent_params(p)
    bench = run_bench_strategy(p, "ideal", n_impacts, drive).impact_speeds
    const = run_strategy(eq, "ideal", n_impacts).impact_speeds
    law = drive.force_law(p).law
    x = np.linspace(-0.01, p.length, 200)
    fig, (ax_f, ax_v) = plt.subplots(1, 2, figsize=(11, 4.2))
    ax_f.plot(x * 1e3, law.force(x, 15.0, 0.0) * 1e3, label="anterior coil, 15 A")
    ax_f.plot(x * 1e3, law.force(x, 0.0, 15.0) * 1e3, label="posterior coil, 15 A")
    for f in (eq.force, -eq.force):
        ax_f.axhline(f * 1e3, color="grey", ls=":", lw=0.8)
    ax_f.axvspan(x[0] * 1e3, 0, color="green", alpha=0.1, label="spring")
    ax_f.set_xlabel("tube position x (mm); plate at L, toward the anterior coil")
    ax_f.set_ylabel("force on the sphere (mN)")
    ax_f.set_title("Bench force law along the tube (dotted: the constant F)")
    ax_f.legend(fontsize=8)
    ax_f.grid(alpha=0.3)
    n = np.arange(1, n_impacts + 1)
    ax_v.plot(n[: const.size], const, label=f"constant F = {eq.force * 1e3:.3f} mN (exact)")
    ax_v.plot(n[: bench.size], bench, label="bench law, coil transients (numeric)")
    ax_v.set_xlabel("impact number")
    ax_v.set_ylabel("impact velocity (m/s)")
    ax_v.set_title("Ideal closed loop from rest")
    ax_v.legend(fontsize=8)
    ax_v.grid(alpha=0.3)
    data = {
        "x": x.tolist(),
        "force_anterior_15A": law.force(x, 15.0, 0.0).tolist(),
        "force_posterior_15A": law.force(x, 0.0, 15.0).tolist(),
        "constant_force_N": eq.force,
        "impact_velocity_constant": const.tolist(),
        "impact_velocity_bench": bench.tolist(),
    }
    return _save(fig, out, "force_law", data)


def coil_axis_figure(out: Path, sphere_radius: float) -> Path:
    """The force-along-axis plot of `hammer coil --axis-plot` at the defaults."""
    args = argparse.Namespace(
        energised="posterior",
        current=15.0,
        sphere_radius=sphere_radius,
        mu_r=1000.0,
        ms=MS_STEEL_A_PER_M,
    )
    return coil_axis_plot(Bench(), args, out / "coil_axis.png")


def write_all(p: HammerParams, out: Path, progress: Progress) -> list[Path]:
    paths = [fig_4_1(p, out), fig_4_2(p, out)]
    paths.append(fig_4_3(p, out, progress))
    progress("fig4_5, fig4_7, fig4_8: closed-form Δt")
    paths.append(fig_4_5(p, out))
    paths.append(fig_4_6(p, out, progress))
    paths += fig_4_7_4_8(p, out)
    progress("coil_axis, force_law: the bench coils (numeric plant, about 10 s)")
    paths.append(coil_axis_figure(out, p.sphere_radius))
    paths.append(fig_force_law(p, out))
    return paths


def demo(p: HammerParams, out: Path, n_impacts: int) -> tuple[str, Path]:
    """Ideal, partial and open loop on the same plant: a table and a picture."""
    first = max(1, n_impacts // 10)
    runs = [
        ("ideal", "ideal closed loop"),
        ("partial", f"partial, t_s = {default_t_s(p) * 1e3:.2f} ms"),
        ("open-square", f"open loop square, {OPEN_LOOP_FREQ_HZ:g} Hz"),
        ("open-sine", f"open loop sine, {OPEN_LOOP_FREQ_HZ:g} Hz"),
    ]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    lines = [
        f"{'strategy':<30} {'impacts':>7} {f'mean v {first}-{n_impacts}':>16} "
        f"{'last v':>9} {'rate':>9}",
    ]
    data: dict[str, Any] = {}
    for name, label in runs:
        traj = run_strategy(p, name, n_impacts, freq=OPEN_LOOP_FREQ_HZ)
        v = traj.impact_speeds
        mean = average_speed(traj, first, n_impacts)
        rate = v.size / traj.final_time if traj.final_time > 0 else 0.0
        lines.append(
            f"{label:<30} {v.size:>7} {'-' if mean is None else f'{mean:.4f} m/s':>16} "
            f"{(f'{v[-1]:.4f}' if v.size else '-'):>9} {rate:>6.2f} Hz"
        )
        ax.plot(np.arange(1, v.size + 1), v, lw=0.8, label=label)
        data[name] = {"impact_velocity": v.tolist(), "mean": mean}
    ax.set_xlabel("impact number")
    ax.set_ylabel("impact velocity (m/s)")
    ax.set_title("Strategies on the simulated bench, from rest")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    png = _save(fig, out, "demo_strategies", data)
    return "\n".join(lines), png


def coil_axis_plot(bench: Bench, args: Any, path: Path) -> Path:
    """B, dB/dz and the force on the sphere along the bench axis."""
    i_ant, i_post = bench.currents(args.energised, args.current)
    half = bench.gap / 2 + LENGTH_M + 0.03
    z = np.linspace(-half, half, 801)
    b, g = bench.axis_field(i_ant, i_post, z)
    f, _ = bench.force(z, i_ant, i_post, args.sphere_radius, args.mu_r, args.ms)
    fig, axes = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    for ax, y, label in zip(
        axes,
        (b * 1e3, g, f * 1e3),
        ("B_z (mT)", "dB_z/dz (T/m)", "force on sphere (mN)"),
        strict=True,
    ):
        ax.plot(z * 1e3, y)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        for coil in (bench.posterior, bench.anterior):
            lo = (coil.z_center - coil.length / 2) * 1e3
            ax.axvspan(lo, lo + coil.length * 1e3, color="orange", alpha=0.15)
    axes[-1].set_xlabel("z along the axis (mm); shaded: windings; + toward the anterior coil")
    axes[0].set_title(
        f"Bench coils ({args.energised}, {args.current:g} A, gap {bench.gap * 1e3:g} mm, "
        f"{bench.turns:g} turns); sphere r = {args.sphere_radius * 1e3:g} mm"
    )
    data = {
        "z_m": z.tolist(),
        "B_z_T": np.asarray(b).tolist(),
        "dBz_dz_T_per_m": np.asarray(g).tolist(),
        "force_N": np.asarray(f).tolist(),
        "energised": args.energised,
        "current_A": args.current,
        "gap_m": bench.gap,
        "sphere_radius_m": args.sphere_radius,
        "mu_r": args.mu_r,
        "ms_A_per_m": args.ms,
    }
    png = save_png(fig, path)
    path.with_suffix(".json").write_text(json.dumps(data, indent=1, allow_nan=False) + "\n")
    return png
