"""The bench controller: strategies, offline simulation commands, and (later) the daemon."""
