"""`hammer report`: a recording as the pictures a paper needs and the run's summary.

The summary's keys and values are the daemon's own `--summary-json` of that run: `impacts`,
`v_avg_last100` (the mean of the last 100 laser speeds before an impact), `t_s_final` and
`exit_reason` (from the daemon's summary record; without one, as far as the records go), and
`faults`. PNGs: impact speed, t_s and oscillation frequency 1/Δt per impact; the coil currents
over a window of device time; the loop's lateness per second and its distribution.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from controller.recording import Recording


def summary(recording: Recording) -> dict[str, Any]:
    """The run's summary from its records (keys as the daemon's --summary-json)."""
    impacts = recording.docs("impact")
    speeds = [d["v_pre"] for d in impacts if isinstance(d.get("v_pre"), int | float)]
    last = speeds[-100:]
    ends = recording.docs("summary")
    end = ends[-1] if ends else {}
    states = recording.docs("state")
    t_s_final = end.get("t_s_final") if end else (states[-1].get("t_s") if states else None)
    if end:
        exit_reason = end.get("exit_reason")
    elif not recording.complete:
        exit_reason = "unknown: the recording ends before the daemon's summary (truncated)"
    else:
        exit_reason = recording.metadata.get("hammer.end", {}).get("exit_reason") or "unknown"
    return {
        "impacts": len(impacts),
        "v_avg_last100": float(np.mean(last)) if last else None,
        "t_s_final": t_s_final,
        "faults": [
            {"t": f.get("t"), "code": f.get("code"), "detail": f.get("detail")}
            for f in recording.docs("fault")
        ],
        "exit_reason": exit_reason,
    }


def losses(recording: Recording) -> dict[str, Any]:
    """What the recorder did not write, from its `hammer.end` (None each where the file has
    none: a recorder killed, or one older than the key): `dropped` {state, samples, loop}
    (streams that gave way under overload) and `refused_records` (not JSON: NaN, ±inf)."""
    end = recording.metadata.get("hammer.end", {})

    def count(key: str) -> int | None:
        value = end.get(key)
        return int(value) if value is not None and value.isdigit() else None

    return {
        "dropped": {kind: count(f"dropped_{kind}") for kind in ("state", "samples", "loop")},
        "refused_records": count("refused_records"),
    }


def _impacts_figure(recording: Recording, path: Path) -> Path:
    from controller.figures import save_png, subplots

    docs = recording.docs("impact")
    seq = np.array([d.get("seq", k + 1) for k, d in enumerate(docs)], dtype=float)
    v = np.array([np.nan if d.get("v_pre") is None else d["v_pre"] for d in docs], dtype=float)
    t_s = np.array([d.get("t_s", np.nan) for d in docs], dtype=float)
    dt = np.array([np.nan if d.get("dt") is None else d["dt"] for d in docs], dtype=float)
    fig, (ax_v, ax_t, ax_f) = subplots(3, 1, figsize=(9, 8), sharex=True)
    ax_v.plot(seq, v, lw=0.8)
    ax_v.set_ylabel("impact speed (m/s)")
    ax_t.plot(seq, t_s * 1e3, lw=0.8, color="C1")
    ax_t.set_ylabel("t_s (ms)")
    with np.errstate(divide="ignore", invalid="ignore"):
        ax_f.plot(seq, 1.0 / dt, lw=0.8, color="C2")
    ax_f.set_ylabel("1/Δt (Hz)")
    ax_f.set_xlabel("impact")
    for ax in (ax_v, ax_t, ax_f):
        ax.grid(alpha=0.3)
    ax_v.set_title(f"bench {recording.bench_id}: {len(docs)} impacts")
    return save_png(fig, path)


def _currents_figure(
    recording: Recording, path: Path, window_s: tuple[float, float] | None
) -> Path:
    from controller.figures import save_png, subplots

    batches = recording.docs("samples/current")
    times = np.concatenate([np.asarray(b["times_ns"], dtype=float) for b in batches]) / 1e9
    i_ant = np.concatenate([np.asarray(b["i_ant_A"], dtype=float) for b in batches])
    i_post = np.concatenate([np.asarray(b["i_post_A"], dtype=float) for b in batches])
    lo, hi = window_s if window_s is not None else (times.max() - 2.0, times.max())
    keep = (times >= lo) & (times <= hi)
    fig, ax = subplots(figsize=(9, 3.8))
    ax.plot(times[keep], i_ant[keep], lw=0.8, label="anterior coil")
    ax.plot(times[keep], i_post[keep], lw=0.8, label="posterior coil")
    ax.set_xlabel("device time (s)")
    ax.set_ylabel("current (A)")
    ax.set_title(f"coil currents, {lo:.2f}–{hi:.2f} s")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return save_png(fig, path)


def _lateness_figure(recording: Recording, path: Path) -> Path:
    from controller.figures import save_png, subplots

    loops = recording.docs("loop")
    rows = [d["lateness_us"] for d in loops if isinstance(d.get("lateness_us"), dict)]
    fig, (ax_t, ax_h) = subplots(1, 2, figsize=(11, 3.8))
    k = np.arange(1, len(rows) + 1)
    for key in ("p50", "p99", "max"):
        ax_t.plot(k, [r.get(key, np.nan) for r in rows], lw=0.8, label=key)
    ax_t.set_yscale("log")
    ax_t.set_xlabel("second of the run")
    ax_t.set_ylabel("tick lateness (µs)")
    ax_t.legend(fontsize=8)
    ax_t.grid(alpha=0.3)
    p99 = np.array([r.get("p99", np.nan) for r in rows], dtype=float)
    p99 = p99[np.isfinite(p99) & (p99 > 0)]
    if p99.size:
        ax_h.hist(p99, bins=np.geomspace(max(p99.min(), 0.1), p99.max() * 1.01 + 0.1, 30))
        ax_h.set_xscale("log")
    ax_h.set_xlabel("p99 lateness of a second (µs)")
    ax_h.set_ylabel("seconds")
    ax_h.grid(alpha=0.3)
    return save_png(fig, path)


def write(recording: Recording, out: Path, window_s: tuple[float, float] | None) -> list[Path]:
    """The report's PNGs (those the recording has data for)."""
    paths = []
    if recording.docs("impact"):
        paths.append(_impacts_figure(recording, out / "impacts.png"))
    if recording.docs("samples/current"):
        paths.append(_currents_figure(recording, out / "currents.png", window_s))
    if recording.docs("loop"):
        paths.append(_lateness_figure(recording, out / "lateness.png"))
    return paths
