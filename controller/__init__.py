"""The bench controller: the daemon (`daemon.py`: the loop, the supervisor, the strategies,
config, telemetry and commands over Zenoh), the offline simulation and analysis commands, and
the `hammer` command line (`cli/`)."""


def package_version() -> str:
    """The installed package's version ("unknown" from a tree never installed)."""
    from importlib import metadata  # (here, not at the top: importing this package is free)

    try:
        return metadata.version("magnetic-hammer")
    except metadata.PackageNotFoundError:
        return "unknown"
