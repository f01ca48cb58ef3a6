"""Hardware abstraction layer: the contract the daemon's loop drives (`base.py`, `types.py`),
its clocks (`clock.py`), and the backends picked by name: `sim` (firmware_sim's device in
this process), `serial` and `can` (a board over a link, `link.py`)."""
