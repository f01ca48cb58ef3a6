"""`hammer experiment fit-friction`: μ_k of the rolling/sliding model and, separately, a
Coulomb friction fitted to a current sweep's optimum frequencies (controller/experiments/
models.py), each with its 95 % confidence interval; written as DIR/fit-friction.json and a
PNG of the sweep with both fitted curves."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from controller.config import ConfigError, DaemonConfig, describe
from controller.experiments.models import CurrentModels, fit_friction
from controller.experiments.report import plot

MU_K_GRID = (0.0, 0.001, 0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5)
# the Coulomb grid, in shares of F_mag at the sweep's lowest current (past 1 it holds the
# sphere there)
COULOMB_GRID = (0.0, 0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2)


class FitError(ValueError):
    """The sweep file cannot be fitted; the message says which part and why."""


def _load(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise FitError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise FitError(f"{path}: cannot be read ({err})") from None
    except json.JSONDecodeError as err:
        raise FitError(f"{path}: not JSON ({err.msg}, line {err.lineno})") from None
    if not isinstance(doc, dict) or doc.get("plan") != "current-sweep":
        plan = doc.get("plan") if isinstance(doc, dict) else None
        raise FitError(f"{path}: plan = {plan!r}, not a current-sweep result")
    if not isinstance(doc.get("steps"), list):
        raise FitError(f"{path}: no 'steps' list")
    if not isinstance(doc.get("config"), dict):
        raise FitError(f"{path}: no 'config' (the daemon's [robot] and [coils]) to model it")
    return doc


def _config(path: Path, doc: dict[str, Any]) -> DaemonConfig:
    given = doc["config"]
    try:
        return DaemonConfig.model_validate(
            {"robot": given.get("robot", {}), "coils": given.get("coils", {})}, strict=False
        )
    except ValidationError as err:
        raise FitError(describe(err, f"{path}: config")) from None
    except ConfigError as err:
        raise FitError(f"{path}: config: {err}") from None


def measured_points(steps: list[Any]) -> tuple[list[float], list[float], list[dict[str, Any]]]:
    """(currents, frequencies) of the settled steps; the others, and why they are left out."""
    currents: list[float] = []
    freqs: list[float] = []
    skipped: list[dict[str, Any]] = []
    for i, step in enumerate(steps):
        if not isinstance(step, dict):
            raise FitError(f"steps[{i}]: not an object")
        current, freq = step.get("current_A"), step.get("freq_hz")
        if not isinstance(current, int | float) or isinstance(current, bool) or current <= 0:
            raise FitError(f"steps[{i}].current_A = {current!r}: must be a current > 0 A")
        if not step.get("settled"):
            skipped.append({"current_A": current, "why": "not settled"})
        elif not isinstance(freq, int | float) or isinstance(freq, bool) or freq <= 0:
            skipped.append({"current_A": current, "why": f"freq_hz = {freq!r}"})
        else:
            currents.append(float(current))
            freqs.append(float(freq))
    return currents, freqs, skipped


def fit_sweep(
    path: Path, out: Path, progress: Callable[[int], None] | None = None
) -> dict[str, Any]:
    doc = _load(path)
    cfg = _config(path, doc)
    currents, freqs, skipped = measured_points(doc["steps"])
    if len(currents) < 2:
        raise FitError(
            f"{path}: {len(currents)} settled step(s) with a frequency; the fit needs >= 2"
        )
    models = CurrentModels(cfg)
    evaluations = [0]

    def counted(n: int) -> None:
        if progress is not None:
            progress(evaluations[0] + n)

    rolling = fit_friction(
        currents,
        freqs,
        lambda mu: models.rolling(currents, mu),
        name="mu_k",
        grid=MU_K_GRID,
        progress=counted,
    )
    evaluations[0] += rolling.evaluations
    f_min = models.params(min(currents)).force
    coulomb = fit_friction(
        currents,
        freqs,
        lambda fc: models.coulomb(currents, fc),
        name="friction_N",
        grid=[share * f_min for share in COULOMB_GRID],
        progress=counted,
    )
    result = {
        "sweep": str(path),
        "measured": [{"current_A": c, "freq_hz": f} for c, f in zip(currents, freqs, strict=True)],
        "steps_skipped": skipped,
        "rolling": rolling.as_json(),
        "coulomb": coulomb.as_json(),
    }
    (out / "fit-friction.json").write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
    figure = {
        "plan": "fit-friction",
        "steps": doc["steps"],
        "model": {
            "no_friction": doc.get("model", {}).get("no_friction", []),
            "rolling": rolling.as_json()["model"],
            "coulomb": coulomb.as_json()["model"],
        },
    }
    labels = {
        "rolling": f"rolling/sliding, fitted μk = {rolling.value:.3g}",
        "coulomb": f"Coulomb, fitted {coulomb.value * 1e3:.3g} mN",
    }
    plot(figure, out / "fit-friction.png", labels)
    return result
