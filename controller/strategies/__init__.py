"""The control strategies of thesis ch. 4, in the two forms they run in:

- offline (`offline.py`): policies the plant runs (`plant_policy`), for `hammer sim`, the
  sweeps and the figures;
- online (`online.py`): the daemon's strategies (`DaemonStrategies`), which drive a device
  through the HAL, tick by tick.
"""

from controller.strategies.offline import (
    ANTERIOR,
    POSTERIOR,
    STRATEGIES,
    ConstantLevel,
    IdealClosedLoop,
    OpenLoopSine,
    OpenLoopSquare,
    PartiallyClosedLoop,
    plant_policy,
)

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
