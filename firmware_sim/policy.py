"""The switching-policy interface the plant drives its force through.

The plant knows no strategy by name: it asks a policy what the force is and tells it what
happened. The applied force is F_mag · (c + a·sin(Ω·(t' − t) + φ)) from the time t of the
`drive(t)` call until the policy's next event. Policies used with the exact (compiled) plant
must be numba jitclasses; the numeric plant accepts any object with these methods.
"""

from __future__ import annotations

from typing import Protocol


class SwitchingPolicy(Protocol):
    def drive(self, t: float) -> tuple[float, float, float, float]:
        """(c, a, Ω rad/s, φ rad): the force level in units of F_mag from time t on."""
        ...

    def next_scheduled(self) -> float:
        """Absolute time of the next scheduled switch, s (inf: none)."""
        ...

    def on_impact(self, t: float, speed_before: float, speed_after: float) -> None:
        """The sphere hit the plate at time t with these speeds (m/s, both ≥ 0)."""
        ...

    def on_reversal(self, t: float, x: float) -> None:
        """The velocity reached zero at position x (m): a reversal or a stop."""
        ...

    def on_scheduled(self, t: float) -> None:
        """The scheduled time t returned by next_scheduled() has come."""
        ...
