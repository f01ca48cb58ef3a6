"""The bench controller: the daemon (`daemon.py`: the loop, the supervisor, the strategies,
config, telemetry and commands over Zenoh), the offline simulation and analysis commands, and
the `hammer` command line (`cli/`)."""
