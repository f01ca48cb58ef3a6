"""Hardware abstraction layer (the contract and its backends arrive with the daemon issues)."""
