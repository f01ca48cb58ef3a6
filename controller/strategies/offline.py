"""Offline: the control strategies of thesis ch. 4 as policies the plant runs (`hammer sim`,
sweeps, figures). The policies themselves live with the plant (firmware_sim/policies.py)
because the simulated device runs them as its reflexes."""

from __future__ import annotations

import math

from firmware_sim.policies import (
    ANTERIOR,
    POSTERIOR,
    ConstantLevel,
    IdealClosedLoop,
    OpenLoopSine,
    OpenLoopSquare,
    PartiallyClosedLoop,
)
from firmware_sim.policy import SwitchingPolicy

__all__ = [
    "ANTERIOR",
    "POSTERIOR",
    "STRATEGIES",
    "ConstantLevel",
    "IdealClosedLoop",
    "OpenLoopSine",
    "OpenLoopSquare",
    "PartiallyClosedLoop",
    "plant_policy",
]

STRATEGIES = ("ideal", "partial", "open-square", "open-sine")


def plant_policy(name: str, *, t_s: float, freq: float) -> SwitchingPolicy:
    """A fresh policy for the plant by its command-line name (each run needs its own:
    policies hold state)."""
    if name == "ideal":
        return IdealClosedLoop()
    if name == "partial":
        if not (t_s > 0 and math.isfinite(t_s)):
            raise ValueError(f"t_s = {t_s!r}: must be > 0 s")
        return PartiallyClosedLoop(t_s)
    if not (freq > 0 and math.isfinite(freq)):
        raise ValueError(f"freq = {freq!r}: must be > 0 Hz")
    if name == "open-square":
        return OpenLoopSquare(freq)
    if name == "open-sine":
        return OpenLoopSine(freq)
    raise ValueError(f"strategy = {name!r}: choose one of {', '.join(STRATEGIES)}")
