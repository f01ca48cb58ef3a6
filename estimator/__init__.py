"""Pure physics of the magnetic hammer: parameters, closed forms, estimators (no I/O)."""
