"""A plan's PNG: what was measured, with its spread, and the model curves beside it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from controller.figures import save_png, subplots

# (setpoint key, its axis label, its scale to the axis' unit)
AXES = {
    "current-sweep": ("current_A", "coil current I_max [A]", 1.0),
    "freq-sweep": ("freq_hz_set", "driving frequency [Hz]", 1.0),
    "ts-scan": ("t_s_set", "switching time t_s [ms]", 1e3),
    "fit-friction": ("current_A", "coil current I_max [A]", 1.0),
}
MODEL_STYLE = {
    "no_friction": ("closed form, no friction", "k--"),
    "coulomb": ("simulator, Coulomb friction", "C1-"),
    "rolling": ("simulator, rolling/sliding", "C2-"),
    "exact": ("exact plant", "k--"),
}


def _xy(
    points: list[dict[str, Any]], key: str, y: str, scale: float
) -> tuple[list[float], list[float]]:
    kept = [p for p in points if p.get(y) is not None and p.get(key) is not None]
    return [p[key] * scale for p in kept], [p[y] for p in kept]


def plot(result: dict[str, Any], path: Path, labels: dict[str, str] | None = None) -> Path:
    """Frequency (top) and impact speed (bottom) against the plan's setpoint."""
    key, xlabel, scale = AXES[result["plan"]]
    fig, (ax_f, ax_v) = subplots(2, 1, figsize=(7.5, 7.0), sharex=True)
    steps = result["steps"]
    given = result.get("model_parameters", {})
    labels = {
        **(
            {"rolling": f"simulator, rolling/sliding, μk = {given['mu_k']:g}"}
            if "mu_k" in given
            else {}
        ),
        **(
            {"coulomb": f"simulator, Coulomb {given['coulomb_friction_N'] * 1e3:.3g} mN"}
            if "coulomb_friction_N" in given
            else {}
        ),
        **(labels or {}),
    }
    for ax, y, sd, ylabel in (
        (ax_f, "freq_hz", "freq_sd_hz", "oscillation frequency 1/Δt [Hz]"),
        (ax_v, "v_mean", "v_sd", "impact speed [m/s]"),
    ):
        for settled, marker, label in (
            (True, "o", "measured"),
            (False, "x", "measured, not settled"),
        ):
            got = [s for s in steps if bool(s.get("settled")) == settled and s.get(y) is not None]
            if got:
                ax.errorbar(
                    [s[key] * scale for s in got],
                    [s[y] for s in got],
                    yerr=[s.get(sd) or 0.0 for s in got],
                    fmt=marker,
                    color="C0",
                    capsize=3,
                    label=label,
                )
        for name, points in result.get("model", {}).items():
            text, style = MODEL_STYLE.get(name, (name, "-"))
            text = labels.get(name, text)
            xs, ys = _xy(points, key, "freq_hz" if y == "freq_hz" else "v", scale)
            if xs:
                ax.plot(xs, ys, style, label=text)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    if ax_f.get_legend_handles_labels()[0]:
        ax_f.legend(fontsize=8)
    ax_v.set_xlabel(xlabel)
    title = result["plan"] + (f" (stopped: {result['aborted']})" if result.get("aborted") else "")
    ax_f.set_title(title)
    return save_png(fig, path)
