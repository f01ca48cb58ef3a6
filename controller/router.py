"""`hammer router`: a Zenoh router for a lab's benches that carries their access control.

On a lab network the daemons need not listen there at all: each connects out to the router
with its own user (or certificate), and every client connects to the router. The router
authenticates both sides and holds the rules the daemon would generate for itself
(controller/network.py), for every bench it is told of, and one more: only a bench's daemon
may put on that bench's keys, declare its token and answer its commands. zenohd is not
installable from the package registries; this is the same router (zenoh's, in router mode)
with its config made from a short TOML (deploy/lab/router.toml).
"""

from __future__ import annotations

import signal
import sys
import threading
from types import FrameType
from typing import Any

from controller.config import RouterConfig
from controller.network import (
    NetworkConfigError,
    Roles,
    Tls,
    access_control,
    check_tls_files,
    check_tls_listeners,
    open_doors,
    read_users,
    refuse_open_doors,
    tls_settings,
)
from controller.sdnotify import Notifier
from controller.service import STOP_SIGNALS, StatusLine, configure_logging
from controller.telemetry import open_session


def router_settings(cfg: RouterConfig) -> tuple[dict[str, Any], list[str]]:
    """The router's Zenoh settings (dictionary, TLS, access control) and the endpoints off
    this machine that lack auth or TLS (refused unless `insecure_network`)."""
    tls = cfg.tls
    mutual = tls is not None and tls.mutual
    users_file = cfg.auth.users_file
    doors = open_doors(
        cfg.listen, [], auth=users_file is not None or mutual, tls=tls is not None, section=""
    )
    refuse_open_doors(doors, cfg.insecure_network, "insecure_network")
    users = tuple(read_users(users_file, "auth.users_file")) if users_file is not None else ()
    if not users and not mutual:
        raise NetworkConfigError("auth: who are the users? (users_file, or tls.mutual = true)")
    for bench_id, name in cfg.benches.items():
        if name not in users and not mutual:
            raise NetworkConfigError(
                f"benches.{bench_id} = {name!r}: not a user in '{users_file}' (the daemon "
                "joins with it)"
            )
    for name in cfg.auth.operators:
        if name not in users and not mutual:
            raise NetworkConfigError(f"auth.operators: {name!r} is not a user in '{users_file}'")
    out: dict[str, Any] = {}
    if users_file is not None:
        out["transport/auth/usrpwd"] = {"dictionary_file": str(users_file)}
    if tls is not None:
        files = Tls(tls.ca, tls.cert, tls.key, tls.mutual)
        check_tls_files(files, "tls")
        check_tls_listeners(cfg.listen, files, "")
        out |= tls_settings(files, listening=True)
    roles = Roles(users, tuple(cfg.auth.operators), mutual)
    out["access_control"] = access_control(list(cfg.benches), roles, daemons=cfg.benches)
    return out, doors


def run_router(cfg: RouterConfig) -> int:
    """Route until SIGTERM, SIGINT or SIGHUP; logs are JSON lines on stderr."""
    log = configure_logging(StatusLine(sys.stderr))
    settings, doors = router_settings(cfg)
    if doors:
        log.warning("insecure network", endpoints=doors)
    stop = threading.Event()
    caught: list[str] = []

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        caught.append(signal.Signals(signum).name)
        stop.set()

    for sig in STOP_SIGNALS:
        signal.signal(sig, on_signal)
    session = open_session(cfg.listen, [], settings, mode="router")
    notifier = Notifier()
    log.info(
        "ready",
        listen=list(cfg.listen),
        benches=dict(cfg.benches),
        operators=list(cfg.auth.operators),
        zid=str(session.zid()),
    )
    notifier.ready(f"routing {len(cfg.benches)} bench(es)")
    stop.wait()
    notifier.stopping()
    session.close()  # type: ignore[no-untyped-call]
    notifier.close()
    log.info("stopped", signal=caught[0] if caught else None)
    return 0
