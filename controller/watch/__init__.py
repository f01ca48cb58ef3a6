"""The telemetry's consumers, each its own process that only subscribes (the daemon's loop
never notices them): the live dashboard (`dashboard.py`), the recorder (`record.py`), replay
and report of a recording (`replay.py`, `report.py`) and the Foxglove bridge (`foxglove.py`)."""
