"""The simulated bench: the exact and numeric plant, the coils, the device firmware with its
wire protocols, and the board as a process on a pty or a CAN bus (`python -m firmware_sim`)."""
