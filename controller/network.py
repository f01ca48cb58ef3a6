"""Who may reach a daemon over Zenoh: the users file and its roles, the access-control config
the daemon makes from them (default deny), TLS, the clients' credentials, and the rule that a
network endpoint needs authentication and TLS both.

Roles: a *viewer* subscribes to `hammer/<id>/**` (telemetry, liveliness, the late joiners'
history) and queries `cmd/status` and `cmd/config`; an *operator* may query every `cmd/*`
besides. Nobody but the daemon puts on its keys or declares its liveliness token: there is no
rule that lets a put or a token in (ingress), only rules that let the daemon's own out
(egress), so a viewer's put on `hammer/<id>/impact` stops at the daemon.
"""

from __future__ import annotations

import ipaddress
import os
import stat
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DEFAULT_LISTEN = "tcp/127.0.0.1:7448"  # 7447 is left to a router
DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"  # (zenohd's port)
ENDPOINT_PATTERN = r"^(tcp|udp|tls|quic|unixsock-stream|ws)/.+$"
BENCH_ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
READ_COMMANDS = ("status", "config")  # what a viewer may ask
# a Zenoh dictionary line is `user:password`; names as the ACL's subjects take them
PASSWORD_ENV = "HAMMER_ZENOH_PASSWORD"
USER_ENV = "HAMMER_ZENOH_USER"


class NetworkConfigError(ValueError):
    """A bad auth, TLS or endpoint setting: one line naming the field and the value."""


# --- files that hold secrets ------------------------------------------------------------------


def private_file(field: str, path: Path) -> Path:
    """`path`, a regular file that only its owner may read (else an error naming `field`)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise NetworkConfigError(f"{field} = '{path}': no such file") from None
    except OSError as exc:
        raise NetworkConfigError(f"{field} = '{path}': cannot read it ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise NetworkConfigError(f"{field} = '{path}': not a regular file")
    if st.st_mode & 0o077:
        raise NetworkConfigError(
            f"{field} = '{path}': readable by group or others (mode "
            f"{stat.S_IMODE(st.st_mode):04o}): chmod 600 it"
        )
    return path


def read_users(path: Path, field: str = "telemetry.auth.users_file") -> list[str]:
    """The user names in a Zenoh `user:password` dictionary (one per line), in file order."""
    private_file(field, path)
    names: list[str] = []
    for k, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password or user != user.strip():
            raise NetworkConfigError(f"{field} = '{path}', line {k}: not `user:password`")
        if user in names:
            raise NetworkConfigError(f"{field} = '{path}', line {k}: user {user!r} again")
        names.append(user)
    if not names:
        raise NetworkConfigError(f"{field} = '{path}': no users")
    return names


def read_password(field: str, path: Path) -> str:
    """The first line of a private password file."""
    private_file(field, path)
    lines = path.read_text().splitlines()
    if not lines or not lines[0]:
        raise NetworkConfigError(f"{field} = '{path}': empty (the password is its first line)")
    return lines[0]


# --- endpoints ---------------------------------------------------------------------------------


def is_loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (`proto/host:port[#config]`) stays on this machine."""
    proto, _, rest = endpoint.partition("/")
    if proto in ("unixsock-stream", "unixpipe"):
        return True
    address = rest.split("#", 1)[0].split("?", 1)[0]
    return is_loopback_host(address.rsplit(":", 1)[0] if ":" in address else address)


def is_loopback_host(host: str) -> bool:
    """Whether a host (an address, `[::1]`, `localhost`) is this machine's loopback."""
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: whatever it resolves to, it is the network


def open_doors(
    listen: Sequence[str],
    connect: Sequence[str],
    *,
    auth: bool,
    tls: bool,
    connect_auth: bool | None = None,
    section: str = "telemetry",
) -> list[str]:
    """What each endpoint off this machine lacks: `tcp/0.0.0.0:7448 (listen): no
    authentication ([telemetry.auth]), no TLS ([telemetry.tls])`; none for loopback ones.
    `auth`: who connects is checked (a users file, mutual TLS); `connect_auth`: this side
    proves who it is where it connects (its own user, a certificate; default `auth`)."""
    prefix = f"{section}." if section else ""
    doors = []
    for role, endpoints, proven in (
        ("listen", listen, auth),
        ("connect", connect, auth if connect_auth is None else connect_auth),
    ):
        for ep in endpoints:
            if is_loopback(ep):
                continue
            lacks = [] if proven else [f"authentication ([{prefix}auth])"]
            if not tls:
                lacks.append(f"TLS ([{prefix}tls])")
            elif not ep.startswith(("tls/", "quic/")):
                lacks.append("TLS on it (a tls/ endpoint)")
            if lacks:
                doors.append(f"{ep} ({role}): no {', no '.join(lacks)}")
    return doors


def refuse_open_doors(doors: Sequence[str], insecure: bool, setting: str) -> None:
    """Refuse the endpoints `open_doors` found, unless `setting` (insecure_network) says so."""
    if doors and not insecure:
        raise NetworkConfigError(
            f"refused: an endpoint off this machine needs auth and TLS (or {setting} = true): "
            + "; ".join(doors)
        )


def check_tls_listeners(listen: Sequence[str], tls: Tls | None, section: str) -> None:
    """A `tls/` (or `quic/`) listener needs this side's certificate and key."""
    if tls is None or tls.cert is not None:
        return
    for ep in listen:
        if ep.startswith(("tls/", "quic/")):
            raise NetworkConfigError(
                f"{section}listen: {ep} needs this side's certificate ({section}tls cert and key)"
            )


# --- the daemon's side -------------------------------------------------------------------------


@dataclass(frozen=True)
class Roles:
    """Who is who: the users of the dictionary (all of them viewers), the operators among
    them, and with mutual TLS the certificates' common names that are operators."""

    users: tuple[str, ...]
    operators: tuple[str, ...]
    mutual_tls: bool = False


ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
]


def _rule(rule_id: str, messages: list[str], flows: list[str], keys: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "messages": messages,
        "flows": flows,
        "permission": "allow",
        "key_exprs": keys,
    }


def _bench_rules(bench_id: str) -> tuple[list[dict[str, Any]], ...]:
    """One bench's rules: the viewers', the operators' (on top) and its daemon's (where a
    router stands between the daemon and its clients)."""
    own = f"hammer/{bench_id}"
    reads = [f"{own}/cmd/{name}" for name in READ_COMMANDS]
    history = f"{own}/*/@adv/**"  # zenoh-ext's caches and miss recovery (impact, fault, …)
    ingress, egress = ["ingress"], ["egress"]
    viewer = [
        # what a viewer declares: subscriptions and queries for liveliness (hammer/**: the
        # dashboard's wildcards over benches, hammer/*/impact, must be let in whole)
        _rule(
            f"{bench_id}_viewer_subscribe",
            ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            ingress,
            ["hammer/**"],
        ),
        _rule(f"{bench_id}_viewer_read", ["query"], ingress, [*reads, history]),
        # what the daemon sends a viewer: its records, tokens, queryables and replies
        _rule(
            f"{bench_id}_daemon_publishes",
            ["put", "delete", "liveliness_token"],
            egress,
            [f"{own}/**"],
        ),
        _rule(
            f"{bench_id}_daemon_answers", ["declare_queryable"], egress, [f"{own}/cmd/*", history]
        ),
        # (a cache's replies carry the records' own keys, hammer/<id>/impact, …: one chunk,
        # so never a command's)
        _rule(f"{bench_id}_daemon_replies_read", ["reply"], egress, [*reads, history, f"{own}/*"]),
    ]
    operator = [
        _rule(f"{bench_id}_operator_command", ["query"], ingress, [f"{own}/cmd/*"]),
        _rule(f"{bench_id}_daemon_replies_command", ["reply"], egress, [f"{own}/cmd/*"]),
    ]
    # the daemon itself does everything on its own keys, and nothing on another bench's; it
    # hears of every subscription (hammer/*/impact too: without it, it would send no record)
    daemon = [
        # (`**` stops at a verbatim chunk: `@adv`, the caches', is named apart)
        _rule(f"{bench_id}_daemon", ALL_MESSAGES, ["ingress", "egress"], [f"{own}/**", history]),
        _rule(
            f"{bench_id}_daemon_interest",
            ["declare_subscriber", "declare_liveliness_subscriber"],
            egress,
            ["hammer/**"],
        ),
    ]
    return viewer, operator, daemon


def _subjects(subject_id: str, names: Sequence[str], roles: Roles) -> list[dict[str, Any]]:
    """Who `names` are on the link: dictionary users, and with mutual TLS the certificates'
    common names."""
    out: list[dict[str, Any]] = []
    users = [n for n in names if n in roles.users]
    if users:
        out.append({"id": f"{subject_id}_users", "usernames": users})
    if roles.mutual_tls and names:
        out.append({"id": f"{subject_id}_certificates", "cert_common_names": list(names)})
    return out


def access_control(
    bench_ids: Sequence[str], roles: Roles, daemons: Mapping[str, str] | None = None
) -> dict[str, Any]:
    """Zenoh's `access_control` section: default deny, the viewers' and the operators' rules
    for every bench, ingress and egress apart. A daemon's own has no `daemons`; a router's
    names each bench's daemon (bench id → its user, or its certificate's common name), the
    only one that may put on that bench's keys."""
    daemons = dict(daemons or {})
    viewer_rules: list[dict[str, Any]] = []
    operator_rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    rules: list[dict[str, Any]] = []
    for bench_id in bench_ids:
        viewer, operator, daemon = _bench_rules(bench_id)
        viewer_rules += viewer
        operator_rules += operator
        if bench_id in daemons:
            own = _subjects(f"{bench_id}_daemon", [daemons[bench_id]], roles)
            subjects += own
            rules += daemon
            policies.append(
                {
                    "id": f"{bench_id}_daemon",
                    "rules": [r["id"] for r in daemon],
                    "subjects": [s["id"] for s in own],
                }
            )
    people = [u for u in roles.users if u not in daemons.values()]
    viewers = []
    if people:
        subjects.append({"id": "users", "usernames": people})
        viewers.append("users")
    if roles.mutual_tls:  # a certificate of the CA is a viewer's, its common name says more
        subjects.append({"id": "certificates", "link_protocols": ["tls"]})
        viewers.append("certificates")
    operators = _subjects("operator", roles.operators, roles)
    subjects += operators
    if viewers:
        policies.append(
            {"id": "viewers", "rules": [r["id"] for r in viewer_rules], "subjects": viewers}
        )
    if operators:
        policies.append(
            {
                "id": "operators",
                "rules": [r["id"] for r in viewer_rules + operator_rules],
                "subjects": [s["id"] for s in operators],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": viewer_rules + operator_rules + rules,
        "subjects": subjects,
        "policies": policies,
    }


# --- settings for a session --------------------------------------------------------------------


@dataclass(frozen=True)
class Tls:
    """The CA that signs the other side, and this side's certificate and key (a listener's
    always; a client's for mutual TLS)."""

    ca: Path | None = None
    cert: Path | None = None
    key: Path | None = None
    mutual: bool = False


def tls_settings(tls: Tls, *, listening: bool) -> dict[str, Any]:
    """Zenoh's `transport/link/tls/*` entries for one side."""
    side = "listen" if listening else "connect"
    out: dict[str, Any] = {}
    if tls.ca is not None:
        out["transport/link/tls/root_ca_certificate"] = str(tls.ca)
    if tls.cert is not None and tls.key is not None:
        out[f"transport/link/tls/{side}_certificate"] = str(tls.cert)
        out[f"transport/link/tls/{side}_private_key"] = str(tls.key)
    if tls.mutual:
        out["transport/link/tls/enable_mtls"] = True
    return out


@dataclass(frozen=True)
class Credentials:
    """A client's proof of who it is: a user and password (the dictionary's), TLS files."""

    user: str | None = None
    password: str | None = None
    tls: Tls | None = None

    def settings(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.user is not None and self.password is not None:
            out["transport/auth/usrpwd"] = {"user": self.user, "password": self.password}
        if self.tls is not None:
            out |= tls_settings(self.tls, listening=False)
        return out


def client_credentials(
    user: str | None,
    password_file: Path | None,
    ca: Path | None,
    cert: Path | None,
    key: Path | None,
    environ: Mapping[str, str] = os.environ,
) -> Credentials:
    """A client's credentials from its flags, the password from a private file or from
    $HAMMER_ZENOH_PASSWORD (never the command line); errors name the flag."""
    user = user if user is not None else environ.get(USER_ENV) or None
    password = None
    if password_file is not None:
        password = read_password("--password-file", password_file)
    elif user is not None:
        password = environ.get(PASSWORD_ENV) or None
        if password is None:
            raise NetworkConfigError(
                f"--user {user}: no password (--password-file FILE, or ${PASSWORD_ENV})"
            )
    if password is not None and user is None:
        raise NetworkConfigError(f"--password-file: whose? (--user NAME, or ${USER_ENV})")
    if (cert is None) != (key is None):
        raise NetworkConfigError("--cert and --key: both or neither (mutual TLS)")
    for flag, path in (("--ca", ca), ("--cert", cert)):
        if path is not None and not path.is_file():
            raise NetworkConfigError(f"{flag} {path}: no such file")
    if key is not None:
        private_file("--key", key)
    tls = Tls(ca, cert, key, mutual=cert is not None) if ca or cert else None
    return Credentials(user, password, tls)


def check_tls_files(tls: Tls, section: str) -> None:
    """The CA and certificate exist, the key is private (errors name `section.field`)."""
    for field, path in (("ca", tls.ca), ("cert", tls.cert)):
        if path is not None and not path.is_file():
            raise NetworkConfigError(f"{section}.{field} = '{path}': no such file")
    if tls.key is not None:
        private_file(f"{section}.key", tls.key)


def daemon_settings(
    bench_id: str,
    users_file: Path | None,
    operators: Sequence[str],
    tls: Tls | None,
    own: Credentials | None = None,
) -> dict[str, Any]:
    """Zenoh settings for a daemon with auth (`users_file` and/or mutual TLS) and TLS: the
    dictionary, the generated access control, the listener's certificate; `own` is the
    daemon's name and password where it joins a router. With `own` alone (no users, no
    mutual TLS) the daemon is behind a router, which holds the access control: no ACL here.
    Files are checked here."""
    mutual = tls is not None and tls.mutual
    users = tuple(read_users(users_file)) if users_file is not None else ()
    behind_router = not users and not mutual and own is not None and own.user is not None
    if not users and not mutual and not behind_router:
        raise NetworkConfigError(
            "telemetry.auth: who are the users? (users_file, or tls.mutual = true; or the "
            "daemon's own user and password_file to join a router)"
        )
    if behind_router and operators:
        raise NetworkConfigError(
            "telemetry.auth.operators: no users_file here (behind a router, the router's "
            "config names the operators)"
        )
    for name in operators:
        if name not in users and not mutual:
            raise NetworkConfigError(
                f"telemetry.auth.operators: {name!r} is not a user in '{users_file}'"
            )
    out: dict[str, Any] = {}
    usrpwd: dict[str, str] = {}
    if users_file is not None:
        usrpwd["dictionary_file"] = str(users_file)
    if own is not None and own.user is not None and own.password is not None:
        usrpwd |= {"user": own.user, "password": own.password}
    if usrpwd:
        out["transport/auth/usrpwd"] = usrpwd
    if tls is not None:
        check_tls_files(tls, "telemetry.tls")
        out |= tls_settings(tls, listening=True)
        if tls.cert is not None and tls.key is not None:  # the same pair when it connects
            out["transport/link/tls/connect_certificate"] = str(tls.cert)
            out["transport/link/tls/connect_private_key"] = str(tls.key)
    if not behind_router:
        out["access_control"] = access_control([bench_id], Roles(users, tuple(operators), mutual))
    return out
