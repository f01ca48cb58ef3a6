"""Who may command the coils: the daemon with Zenoh user/password authentication, the access
control it generates (viewers and operators), TLS and mutual TLS, and no open door on a
network; every attack on loopback, against a real daemon process, certificates made here."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import trustme
import zenoh

from controller.hil import Process, free_port
from controller.network import (
    Credentials,
    NetworkConfigError,
    Tls,
    client_credentials,
    is_loopback,
    open_doors,
    read_users,
)
from controller.telemetry import open_client, open_session, query, recent_records

USERS = {"olga": "op-secret-1", "viktor": "view-secret-2"}  # an operator, a viewer
NO_REPLY_S = 1.5  # a denied query is dropped: the client hears nothing
REPLY_S = 10.0  # how long an allowed one may take on a loaded machine


def _users_file(directory: Path, mode: int = 0o600) -> Path:
    path = directory / "users.txt"
    path.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    path.chmod(mode)
    return path


def _toml(path: Path, listen: str, auth: str, tls: str = "", extra: str = "") -> Path:
    path.write_text(
        f'[telemetry]\nlisten = ["{listen}"]\nhistory = 100\n{extra}\n'
        f"[telemetry.auth]\n{auth}\n" + (f"[telemetry.tls]\n{tls}\n" if tls else "")
    )
    return path


def _daemon(config: Path, bench_id: str, *extra: str) -> Process:
    argv = [sys.executable, "-m", "controller.cli", "run", "--config", str(config)]
    argv += ["--hal", "sim", "--clock", "real", "--strategy", "partial", "--duration", "60"]
    argv += ["--bench-id", bench_id, "--summary-json", "-", *extra]
    daemon = Process(f"daemon {bench_id}", argv, json_from="stderr")
    daemon.wait_for(lambda d: d.get("event") == "ready", 120.0, "the 'ready' record")
    return daemon


@pytest.fixture
def stop_after() -> Iterator[list[Any]]:
    """Processes and sessions closed at teardown, whatever happened."""
    things: list[Any] = []
    yield things
    for thing in reversed(things):
        if isinstance(thing, Process):
            thing.stop()
        else:
            thing.close()


def _session(endpoint: str, stop_after: list[Any], **creds: Any) -> zenoh.Session:
    session = open_client(endpoint, Credentials(**creds).settings())
    stop_after.append(session)
    return session


def _ask(session: zenoh.Session, bench: str, name: str, value: Any = None) -> Any:
    """The reply to a query that should get one, asked again until it comes (up to REPLY_S:
    a session just opened may not know the daemon's queryables yet, and then a query ends at
    once); only idempotent commands are asked this way."""
    deadline = time.monotonic() + REPLY_S
    while True:
        reply = query(session, bench, name, value, timeout_s=NO_REPLY_S)
        if reply is not None or time.monotonic() >= deadline:
            return reply
        time.sleep(0.1)


def _unanswered(session: zenoh.Session, bench: str, name: str, value: Any = None) -> bool:
    """A query that must get nothing: no reply within NO_REPLY_S."""
    return query(session, bench, name, value, timeout_s=NO_REPLY_S) is None


# --- the roles, over user/password authentication ------------------------------------------


def _user_password_daemon(tmp_path: Path, bench: str, stop_after: list[Any]) -> tuple[str, Process]:
    """A daemon on plain loopback TCP with the users file and olga its operator."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    users = _users_file(tmp_path)
    config = _toml(tmp_path / "d.toml", endpoint, f'users_file = "{users}"\noperators = ["olga"]')
    daemon = _daemon(config, bench)
    stop_after.append(daemon)
    return endpoint, daemon


def test_a_viewer_watches_an_operator_commands_and_strangers_get_nothing(
    tmp_path: Path, stop_after: list[Any]
) -> None:
    bench = "secured1"
    endpoint, daemon = _user_password_daemon(tmp_path, bench, stop_after)
    viewer = _session(endpoint, stop_after, user="viktor", password=USERS["viktor"])
    operator = _session(endpoint, stop_after, user="olga", password=USERS["olga"])

    # the viewer reads status and config and sees the telemetry
    status = _ask(viewer, bench, "status")
    assert status is not None and status["ok"] and status["mode"] == "partial", status
    assert _ask(viewer, bench, "config")["config"]["telemetry"]["bench_id"] == bench
    seen: list[dict[str, Any]] = []
    viewer.declare_subscriber(f"hammer/{bench}/impact", lambda s: seen.append(_doc(s)))
    # … but its commands never reach the daemon: no reply, nothing changes
    t_s_before = status["t_s"]
    for name, value in (("start", None), ("estop", None), ("t_s", 0.02), ("mode", "ideal")):
        assert _unanswered(viewer, bench, name, value), name
    after = _ask(operator, bench, "status")
    assert after["mode"] == "partial" and after["t_s"] == t_s_before
    assert after["driving"] and after["stopped_reason"] is None, after
    assert _wait(lambda: len(seen) >= 3, 10.0), "the viewer saw no impact records"
    history = recent_records(viewer, bench, "impact", 1000)  # zenoh-ext's cache, from seq 1
    assert history and history[0]["seq"] == 1, history[:1]

    # a viewer's put on the daemon's keys reaches no one; a token of its own neither
    heard: list[dict[str, Any]] = []
    operator.declare_subscriber(f"hammer/{bench}/impact", lambda s: heard.append(_doc(s)))
    alive: list[str] = []
    operator.liveliness().declare_subscriber(
        f"hammer/{bench}/**", lambda s: alive.append(str(s.key_expr)), history=True
    )
    time.sleep(0.5)
    viewer.put(f"hammer/{bench}/impact", json.dumps({"schema": 1, "seq": -1, "fake": True}))
    token = viewer.liveliness().declare_token(f"hammer/{bench}/fake/alive")
    assert _wait(lambda: len(heard) >= 3, 10.0)
    time.sleep(0.5)
    assert not [d for d in heard if d.get("fake")], "a viewer's put reached a subscriber"
    assert f"hammer/{bench}/alive" in alive and f"hammer/{bench}/fake/alive" not in alive
    token.undeclare()  # type: ignore[no-untyped-call]

    # the operator's commands work, and each is audited
    audits: list[dict[str, Any]] = []
    operator.declare_subscriber(f"hammer/{bench}/audit", lambda s: audits.append(_doc(s)))
    time.sleep(0.3)
    assert _ask(operator, bench, "t_s", 0.029)["ok"]
    assert _ask(operator, bench, "t_s", 7.0)["ok"] is False
    assert _ask(operator, bench, "status")["t_s"] == 0.029
    assert _wait(lambda: len(audits) >= 3, 5.0), audits
    assert [(a["command"], a["value"], a["ok"]) for a in audits[:2]] == [
        ("t_s", "0.029", True),
        ("t_s", "7.0", False),
    ]
    assert "must be in" in audits[1]["error"] and audits[1]["t"] > 0

    # a wrong password, no password, an unknown user: no session to the daemon at all
    for creds in ({"user": "olga", "password": "guess"}, {}, {"user": "eve", "password": "x"}):
        stranger = _session(endpoint, stop_after, **creds)
        assert _unanswered(stranger, bench, "status"), creds
        assert _unanswered(stranger, bench, "estop"), creds
    assert _ask(operator, bench, "status")["driving"]
    log = "\n".join(daemon.lines("stderr"))
    assert "olga" not in log and USERS["olga"] not in log  # no secrets in the log


def _doc(sample: zenoh.Sample) -> dict[str, Any]:
    try:
        doc = json.loads(sample.payload.to_bytes())
    except ValueError:
        return {}
    return doc if isinstance(doc, dict) else {}


def _wait(condition: Any, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if condition():
            return True
        time.sleep(0.05)
    return bool(condition())


def test_the_hammer_clients_take_a_user_and_a_password_file(
    tmp_path: Path, stop_after: list[Any]
) -> None:
    bench = "secured2"
    endpoint, _ = _user_password_daemon(tmp_path, bench, stop_after)
    secret = tmp_path / "olga.pw"
    secret.write_text(USERS["olga"] + "\n")
    secret.chmod(0o600)
    base = [sys.executable, "-m", "controller.cli", "cmd", "--connect", endpoint]
    base += ["--bench-id", bench, "--timeout", str(NO_REPLY_S)]

    def hammer(*argv: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
        environ = {k: v for k, v in os.environ.items() if not k.startswith("HAMMER_ZENOH")}
        return subprocess.run(
            [*base, *argv],
            capture_output=True,
            text=True,
            timeout=60,
            env={**environ, **(env or {})},
        )

    ok = hammer("t_s", "0.0291", "--user", "olga", "--password-file", str(secret))
    assert ok.returncode == 0, ok.stderr
    by_env = hammer(
        "status", env={"HAMMER_ZENOH_USER": "viktor", "HAMMER_ZENOH_PASSWORD": USERS["viktor"]}
    )
    assert by_env.returncode == 0 and "0.0291" in by_env.stdout, by_env.stderr
    denied = hammer("estop", env={"HAMMER_ZENOH_USER": "viktor", "HAMMER_ZENOH_PASSWORD": "x"})
    assert denied.returncode == 3 and "access control dropped" in denied.stderr, denied.stderr
    secret.chmod(0o644)
    loose = hammer("status", "--user", "olga", "--password-file", str(secret))
    assert loose.returncode == 2, loose.stderr
    assert f"--password-file = '{secret}': readable by group or others" in loose.stderr
    assert "Traceback" not in loose.stderr
    nopw = hammer("status", "--user", "olga")
    assert nopw.returncode == 2 and "no password" in nopw.stderr, nopw.stderr


# --- TLS and mutual TLS ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A CA, the daemon's certificate for 127.0.0.1, two clients' (CN olga and viktor), and a
    stranger CA."""
    d = tmp_path_factory.mktemp("pki")
    ca, stranger = trustme.CA(), trustme.CA()
    files: dict[str, Path] = {"ca": d / "ca.pem", "stranger_ca": d / "stranger.pem"}
    ca.cert_pem.write_to_path(str(files["ca"]))
    stranger.cert_pem.write_to_path(str(files["stranger_ca"]))
    for name, cert in (
        ("daemon", ca.issue_cert("127.0.0.1", "localhost", common_name="hammerd")),
        ("olga", ca.issue_cert("olga.lab.example", common_name="olga")),
        ("viktor", ca.issue_cert("viktor.lab.example", common_name="viktor")),
    ):
        files[f"{name}_cert"], files[f"{name}_key"] = d / f"{name}.pem", d / f"{name}.key"
        cert.cert_chain_pems[0].write_to_path(str(files[f"{name}_cert"]))
        cert.private_key_pem.write_to_path(str(files[f"{name}_key"]))
        files[f"{name}_key"].chmod(0o600)
    return files


def _tls_section(pki: dict[str, Path], mutual: bool) -> str:
    return (
        f'ca = "{pki["ca"]}"\ncert = "{pki["daemon_cert"]}"\nkey = "{pki["daemon_key"]}"\n'
        f"mutual = {'true' if mutual else 'false'}"
    )


def test_tls_lets_in_the_clients_of_its_ca_only(
    tmp_path: Path, pki: dict[str, Path], stop_after: list[Any]
) -> None:
    port, bench = free_port(), "secured3"
    users = _users_file(tmp_path)
    auth = f'users_file = "{users}"\noperators = ["olga"]'
    config = _toml(tmp_path / "d.toml", f"tls/127.0.0.1:{port}", auth, _tls_section(pki, False))
    stop_after.append(_daemon(config, bench))
    tls_ep, olga = f"tls/127.0.0.1:{port}", {"user": "olga", "password": USERS["olga"]}
    good = _session(tls_ep, stop_after, tls=Tls(ca=pki["ca"]), **olga)
    assert _ask(good, bench, "status")["ok"]
    plain = _session(f"tcp/127.0.0.1:{port}", stop_after, **olga)
    assert _unanswered(plain, bench, "status")
    unknown_ca = _session(tls_ep, stop_after, tls=Tls(ca=pki["stranger_ca"]), **olga)
    assert _unanswered(unknown_ca, bench, "status")
    assert _ask(good, bench, "t_s", 0.0292)["ok"]  # and still the operator


def test_mutual_tls_takes_the_role_from_the_certificates_common_name(
    tmp_path: Path, pki: dict[str, Path], stop_after: list[Any]
) -> None:
    port, bench = free_port(), "secured4"
    config = _toml(
        tmp_path / "d.toml",
        f"tls/127.0.0.1:{port}",
        'operators = ["olga"]',
        _tls_section(pki, True),
    )
    stop_after.append(_daemon(config, bench))
    tls_ep = f"tls/127.0.0.1:{port}"

    def as_(name: str) -> zenoh.Session:
        cert, key = pki[f"{name}_cert"], pki[f"{name}_key"]
        return _session(tls_ep, stop_after, tls=Tls(pki["ca"], cert, key, mutual=True))

    olga, viktor = as_("olga"), as_("viktor")
    assert _ask(viktor, bench, "status")["ok"]
    assert _unanswered(viktor, bench, "estop")
    assert _ask(olga, bench, "t_s", 0.0293)["ok"]
    assert _ask(viktor, bench, "status")["t_s"] == 0.0293
    no_cert = _session(tls_ep, stop_after, tls=Tls(ca=pki["ca"]))
    assert _unanswered(no_cert, bench, "status")


# --- a router in front: the lab set-up ------------------------------------------------------

DAEMONS = {"hammerd-ra": "daemon-secret-3", "hammerd-rb": "daemon-secret-4"}


def _router(tmp_path: Path, pki: dict[str, Path], port: int) -> Process:
    """`hammer router` on tls/127.0.0.1:port for benches ra and rb (their daemons' users
    hammerd-ra and hammerd-rb), olga the operator, viktor a viewer."""
    users = tmp_path / "router-users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in {**USERS, **DAEMONS}.items()))
    users.chmod(0o600)
    config = tmp_path / "router.toml"
    config.write_text(
        f'listen = ["tls/127.0.0.1:{port}"]\n'
        '[benches]\nra = "hammerd-ra"\nrb = "hammerd-rb"\n'
        f'[auth]\nusers_file = "{users}"\noperators = ["olga"]\n'
        f'[tls]\nca = "{pki["ca"]}"\ncert = "{pki["daemon_cert"]}"\nkey = "{pki["daemon_key"]}"\n'
    )
    argv = [sys.executable, "-m", "controller.cli", "router", "--config", str(config)]
    router = Process("router", argv, json_from="stderr")
    router.wait_for(lambda d: d.get("event") == "ready", 60.0, "the router's 'ready' record")
    return router


def test_a_router_carries_the_access_control_of_its_benches(
    tmp_path: Path, pki: dict[str, Path], stop_after: list[Any]
) -> None:
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    stop_after.append(_router(tmp_path, pki, port))
    # the daemon of bench ra listens nowhere: it joins the router as a client, with its user
    secret = tmp_path / "ra.pw"
    secret.write_text(DAEMONS["hammerd-ra"] + "\n")
    secret.chmod(0o600)
    config = tmp_path / "ra.toml"
    config.write_text(
        f'[telemetry]\nmode = "client"\nlisten = []\nconnect = ["{endpoint}"]\nhistory = 100\n'
        f'[telemetry.auth]\nuser = "hammerd-ra"\npassword_file = "{secret}"\n'
        f'[telemetry.tls]\nca = "{pki["ca"]}"\n'
    )
    stop_after.append(_daemon(config, "ra"))
    tls = Tls(ca=pki["ca"])
    viewer = _session(endpoint, stop_after, tls=tls, user="viktor", password=USERS["viktor"])
    operator = _session(endpoint, stop_after, tls=tls, user="olga", password=USERS["olga"])
    # bench rb's daemon as it joins: a client with its user
    b_creds = Credentials(user="hammerd-rb", password=DAEMONS["hammerd-rb"], tls=tls)
    daemon_b = open_session([], [endpoint], b_creds.settings(), mode="client")
    stop_after.append(daemon_b)

    # a viewer watches (the dashboard's wildcard too) and reads; its commands go nowhere
    status = _ask(viewer, "ra", "status")
    assert status is not None and status["mode"] == "partial", status
    seen: list[dict[str, Any]] = []
    viewer.declare_subscriber("hammer/*/impact", lambda s: seen.append(_doc(s)))
    for name, value in (("start", None), ("estop", None), ("t_s", 0.02)):
        assert _unanswered(viewer, "ra", name, value), name
    after = _ask(operator, "ra", "status")
    assert after["driving"] and after["t_s"] == status["t_s"], after
    assert _wait(lambda: len(seen) >= 3, 10.0), "the viewer saw no impact records"
    assert recent_records(viewer, "ra", "impact", 1000)[0]["seq"] == 1

    # the operator commands, and its command is audited
    audits: list[dict[str, Any]] = []
    operator.declare_subscriber("hammer/ra/audit", lambda s: audits.append(_doc(s)))
    time.sleep(0.3)
    assert _ask(operator, "ra", "t_s", 0.0294)["ok"]
    assert _ask(viewer, "ra", "status")["t_s"] == 0.0294
    assert _wait(lambda: any(a.get("command") == "t_s" for a in audits), 5.0), audits

    # fakes: a viewer's put and answers, and bench rb's daemon on bench ra's keys
    heard: list[dict[str, Any]] = []
    operator.declare_subscriber("hammer/*/impact", lambda s: heard.append(_doc(s)))
    fake = json.dumps({"schema": 1, "ok": True, "seq": -1, "fake": True})
    viewer.declare_queryable("hammer/ra/cmd/status", lambda q: q.reply(q.key_expr, fake))
    viewer.declare_queryable("hammer/rb/cmd/status", lambda q: q.reply(q.key_expr, fake))
    daemon_b.declare_queryable("hammer/ra/cmd/config", lambda q: q.reply(q.key_expr, fake))
    time.sleep(0.5)
    viewer.put("hammer/ra/impact", fake)
    daemon_b.put("hammer/ra/impact", fake)
    daemon_b.put("hammer/rb/impact", json.dumps({"schema": 1, "seq": 1, "rb": True}))
    assert _wait(lambda: len([d for d in heard if "v_post" in d]) >= 3, 10.0)
    time.sleep(0.5)
    assert not [d for d in heard if d.get("fake")], "a fake put reached the operator"
    assert [d for d in heard if d.get("rb")], "bench rb's daemon could not put on its own keys"
    for name in ("status", "config"):  # the daemon's answer only
        replies = [r for r in operator.get(f"hammer/ra/cmd/{name}", timeout=NO_REPLY_S) if r.ok]
        assert [_doc(r.ok).get("fake") for r in replies] == [None], (name, replies)
    assert not [r for r in operator.get("hammer/rb/cmd/status", timeout=NO_REPLY_S) if r.ok]

    # strangers: a wrong password, no password, plain TCP to the TLS port, another CA
    olga = {"user": "olga"}
    for creds in (
        {"tls": tls, "password": "wrong", **olga},
        {"tls": tls},
        {"tls": Tls(ca=pki["stranger_ca"]), "password": USERS["olga"], **olga},
    ):
        assert _unanswered(_session(endpoint, stop_after, **creds), "ra", "status"), creds
    plain = _session(f"tcp/127.0.0.1:{port}", stop_after, password=USERS["olga"], **olga)
    assert _unanswered(plain, "ra", "status")


def test_the_routers_config_is_checked_before_it_routes(
    tmp_path: Path, pki: dict[str, Path]
) -> None:
    users = _users_file(tmp_path)

    def router(toml: str) -> subprocess.CompletedProcess[str]:
        config = tmp_path / "router.toml"
        config.write_text(toml)
        argv = [sys.executable, "-m", "controller.cli", "router", "--config", str(config)]
        return subprocess.run(argv, capture_output=True, text=True, timeout=60)

    auth = f'[auth]\nusers_file = "{users}"\noperators = ["olga"]\n'
    for toml, message in (
        (
            f'listen = ["tcp/0.0.0.0:{free_port()}"]\n[benches]\nb = "viktor"\n{auth}',
            "(listen): no TLS ([tls])",
        ),
        ('[benches]\nb = "hammerd"\n' + auth, "benches.b = 'hammerd': not a user in"),
        ('[benches]\nb = "olga"\n' + auth, "auth.operators: 'olga' is a bench's daemon"),
        (auth, "router.toml: benches: missing (a required key)"),
        ('[benches]\nb = "viktor"\n', "router.toml: auth: missing (a required key)"),
        (
            '[benches]\nb = "viktor"\n' + auth + "[acl]\n",
            "router.toml: acl: unknown key (known: listen, benches",
        ),
    ):
        proc = router(toml)
        assert proc.returncode == 2 and message in proc.stderr, (message, proc.stderr)
        assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    # a daemon behind a router is a client: it listens nowhere
    proc = _run(tmp_path, '[telemetry]\nmode = "client"\nconnect = ["tcp/127.0.0.1:7447"]\n')
    assert proc.returncode == 2, proc.stderr
    assert "a client listens nowhere (listen = [])" in proc.stderr, proc.stderr


# --- no open door, and config errors -------------------------------------------------------


def _run(tmp_path: Path, toml: str, *extra: str) -> subprocess.CompletedProcess[str]:
    config = tmp_path / "d.toml"
    config.write_text(toml)
    argv = [sys.executable, "-m", "controller.cli", "run", "--config", str(config)]
    argv += ["--clock", "virtual", "--impacts", "20", "--bench-id", "door", *extra]
    return subprocess.run(argv, capture_output=True, text=True, timeout=180)


def test_a_network_endpoint_needs_auth_and_tls_unless_insecure_is_said(tmp_path: Path) -> None:
    port = free_port()
    refused = _run(tmp_path, "", "--zenoh-listen", f"tcp/0.0.0.0:{port}")
    assert refused.returncode == 2, refused.stderr
    assert "Traceback" not in refused.stderr
    assert f"tcp/0.0.0.0:{port} (listen): no authentication ([telemetry.auth]), no TLS" in (
        refused.stderr
    )
    said = _run(
        tmp_path, "[telemetry]\ninsecure_network = true\n", "--zenoh-listen", f"tcp/0.0.0.0:{port}"
    )
    assert said.returncode == 0, said.stderr
    warnings = [json.loads(x) for x in said.stderr.splitlines() if '"insecure network"' in x]
    assert warnings and warnings[0]["level"] == "warning", said.stderr[-2000:]
    assert warnings[0]["endpoints"] == [
        f"tcp/0.0.0.0:{port} (listen): no authentication "
        "([telemetry.auth]), no TLS ([telemetry.tls])"
    ]


@pytest.mark.parametrize(
    ("auth", "mode", "message"),
    [
        (
            'users_file = "{users}"\noperators = ["olga"]',
            0o644,
            "readable by group or others (mode 0644): chmod 600",
        ),
        ('users_file = "{missing}"\noperators = ["olga"]', 0o600, "no such file"),
        ('users_file = "{users}"\noperators = ["carol"]', 0o600, "'carol' is not a user in"),
        ('operators = ["olga"]', 0o600, "who are the users?"),
        ('users_file = "{users}"\nroles = ["admin"]', 0o600, "roles"),
    ],
)
def test_bad_auth_config_is_one_clear_error(
    tmp_path: Path, auth: str, mode: int, message: str
) -> None:
    users = _users_file(tmp_path, mode)
    section = auth.format(users=users, missing=tmp_path / "nope.txt")
    proc = _run(tmp_path, f"[telemetry.auth]\n{section}\n")
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


# --- the pieces --------------------------------------------------------------------------------


def test_loopback_is_told_from_the_network() -> None:
    local = ["tcp/127.0.0.1:7448", "tls/localhost:7448", "tcp/[::1]:7448", "udp/127.2.3.4:1"]
    network = ["tcp/0.0.0.0:7448", "tcp/192.168.1.20:7447", "tls/bench.lab:7448", "tcp/[::]:1"]
    assert all(is_loopback(ep) for ep in local)
    assert not any(is_loopback(ep) for ep in network)
    assert open_doors(["tls/10.0.0.2:7448"], [], auth=True, tls=True) == []
    assert open_doors([], ["tcp/10.0.0.2:7447"], auth=True, tls=True) == [
        "tcp/10.0.0.2:7447 (connect): no TLS on it (a tls/ endpoint)"
    ]


def test_a_users_file_is_read_strictly(tmp_path: Path) -> None:
    path = _users_file(tmp_path)
    assert read_users(path) == ["olga", "viktor"]
    path.write_text("olga:a\nbroken line\n")
    with pytest.raises(NetworkConfigError, match="line 2: not `user:password`"):
        read_users(path)
    path.write_text("olga:a\nolga:b\n")
    with pytest.raises(NetworkConfigError, match="user 'olga' again"):
        read_users(path)


def test_client_credentials_never_come_from_the_command_line(tmp_path: Path) -> None:
    with pytest.raises(NetworkConfigError, match="no password"):
        client_credentials("olga", None, None, None, None, environ={})
    creds = client_credentials(
        None,
        None,
        None,
        None,
        None,
        environ={"HAMMER_ZENOH_USER": "olga", "HAMMER_ZENOH_PASSWORD": "pw"},
    )
    assert creds.settings() == {"transport/auth/usrpwd": {"user": "olga", "password": "pw"}}
    with pytest.raises(NetworkConfigError, match="--cert and --key: both or neither"):
        client_credentials(None, None, None, tmp_path / "c.pem", None, environ={})


def test_the_lab_example_in_deploy_is_a_valid_secured_config(
    tmp_path: Path, pki: dict[str, Path]
) -> None:
    from controller.config import load_config
    from controller.daemon import network_settings

    text = (Path(__file__).resolve().parents[1] / "deploy" / "lab" / "hammerd.toml").read_text()
    for name, path in (
        ("/etc/hammer/users.txt", _users_file(tmp_path)),
        ("/etc/hammer/tls/ca.pem", pki["ca"]),
        ("/etc/hammer/tls/bench0.pem", pki["daemon_cert"]),
        ("/etc/hammer/tls/bench0.key", pki["daemon_key"]),
    ):
        text = text.replace(name, str(path))
    (tmp_path / "lab.toml").write_text(text)
    cfg = load_config(tmp_path / "lab.toml", {})
    settings, doors = network_settings(cfg.telemetry)
    assert doors == [] and cfg.telemetry.listen[0] == "tls/0.0.0.0:7448"
    acl = settings["access_control"]
    assert acl["default_permission"] == "deny"
    assert {"id": "operator_users", "usernames": ["olga"]} in acl["subjects"]
    assert settings["transport/auth/usrpwd"] == {"dictionary_file": str(tmp_path / "users.txt")}


def test_the_lab_router_example_and_its_daemon_are_valid(
    tmp_path: Path, pki: dict[str, Path]
) -> None:
    from controller.config import load_config, load_router_config
    from controller.daemon import network_settings
    from controller.router import router_settings

    users = tmp_path / "router-users.txt"
    users.write_text("olga:a\nviktor:b\nhammerd-bench0:c\nhammerd-bench1:d\n")
    users.chmod(0o600)
    password = tmp_path / "bench0.pw"
    password.write_text("c\n")
    password.chmod(0o600)
    lab = Path(__file__).resolve().parents[1] / "deploy" / "lab"
    files = {
        "/etc/hammer/router-users.txt": users,
        "/etc/hammer/bench0.pw": password,
        "/etc/hammer/tls/ca.pem": pki["ca"],
        "/etc/hammer/tls/router.pem": pki["daemon_cert"],
        "/etc/hammer/tls/router.key": pki["daemon_key"],
    }
    for name in ("router.toml", "hammerd-behind-router.toml"):
        text = (lab / name).read_text()
        for old, path in files.items():
            text = text.replace(old, str(path))
        (tmp_path / name).write_text(text)
    settings, doors = router_settings(load_router_config(tmp_path / "router.toml"))
    assert doors == [] and settings["transport/link/tls/listen_certificate"]
    acl = settings["access_control"]
    assert acl["default_permission"] == "deny"
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["users"]["usernames"] == ["olga", "viktor"]  # the daemons are not viewers
    assert subjects["bench1_daemon_users"]["usernames"] == ["hammerd-bench1"]
    policies = {p["id"]: p for p in acl["policies"]}
    assert "bench0_operator_command" in policies["operators"]["rules"]
    assert "bench0_operator_command" not in policies["viewers"]["rules"]
    assert policies["bench0_daemon"]["subjects"] == ["bench0_daemon_users"]

    daemon = load_config(tmp_path / "hammerd-behind-router.toml", {}).telemetry
    settings, doors = network_settings(daemon)
    assert doors == [] and daemon.mode == "client" and "access_control" not in settings
    assert settings["transport/auth/usrpwd"] == {"user": "hammerd-bench0", "password": "c"}
    assert settings["transport/link/tls/root_ca_certificate"] == str(pki["ca"])


def test_a_replay_stays_on_this_machine_unless_told(tmp_path: Path) -> None:
    recording = tmp_path / "none.mcap"  # (refused before the file is read)
    recording.write_bytes(b"")
    argv = [sys.executable, "-m", "controller.cli", "replay", str(recording)]
    proc = subprocess.run(
        [*argv, "--listen", "tcp/0.0.0.0:7448"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2, proc.stderr
    assert "tcp/0.0.0.0:7448: off this machine, and a replay has no auth" in proc.stderr
    told = subprocess.run(
        [*argv, "--listen", "tcp/0.0.0.0:7448", "--insecure-network"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert told.returncode == 2 and "not an MCAP file" in told.stderr, told.stderr


def test_the_foxglove_bridge_serves_loopback_only() -> None:
    argv = [sys.executable, "-m", "controller.cli", "foxglove", "--host", "0.0.0.0"]
    proc = subprocess.run([*argv, "--duration", "1"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "--host 0.0.0.0: the Foxglove bridge serves this machine only" in proc.stderr
    assert "Traceback" not in proc.stderr


TOKEN = "dash-token-0123456789abcdef"


def test_the_dashboard_off_this_machine_needs_tls_and_a_token(
    tmp_path: Path, pki: dict[str, Path], stop_after: list[Any]
) -> None:
    import asyncio
    import ssl

    import aiohttp

    token_file = tmp_path / "dash.token"
    token_file.write_text(TOKEN + "\n")
    token_file.chmod(0o600)
    tls = ["--tls-cert", str(pki["daemon_cert"]), "--tls-key", str(pki["daemon_key"])]
    token = ["--token-file", str(token_file)]
    base = [sys.executable, "-m", "controller.cli", "dash", "--host", "0.0.0.0"]
    base += ["--connect", f"tcp/127.0.0.1:{free_port()}"]
    for extra, lacks in (
        ([], "needs TLS (--tls-cert FILE --tls-key FILE) and a token (--token-file FILE)"),
        (tls, "needs a token (--token-file FILE)"),
        (token, "needs TLS (--tls-cert FILE --tls-key FILE);"),
    ):
        proc = subprocess.run(
            [*base, *extra, "--duration", "1"], capture_output=True, text=True, timeout=60
        )
        assert proc.returncode == 2 and lacks in proc.stderr, (extra, proc.stderr)
        assert "Traceback" not in proc.stderr
    token_file.chmod(0o644)
    proc = subprocess.run([*base, *tls, *token], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "readable by group or others" in proc.stderr, proc.stderr
    token_file.chmod(0o600)

    port = free_port()
    argv = [*base, *tls, *token, "--port", str(port), "--allow-commands", "--duration", "120"]
    dash = Process("dash", argv, json_from="none")
    stop_after.append(dash)
    assert _wait(lambda: any("hammer dash: https://" in x for x in dash.lines()), 60.0), dash.tail()
    assert not [x for x in dash.lines() if TOKEN in x], "the token was printed"
    url = f"https://127.0.0.1:{port}"
    trusted = ssl.create_default_context(cafile=str(pki["ca"]))
    estop = {"bench": "nobench", "value": None}

    async def probe() -> dict[str, Any]:
        out: dict[str, Any] = {}
        async with aiohttp.ClientSession() as http:
            out["plain_http"] = await _status(http, f"http://127.0.0.1:{port}/", None)
            out["no_token"] = await _status(http, f"{url}/", trusted)
            out["wrong_token"] = await _status(http, f"{url}/?token=wrong", trusted)
            out["no_token_cmd"] = await _status(http, f"{url}/api/cmd/estop", trusted, estop)
        # a browser: ?token= once, then the cookie (kept for an address, as browsers do)
        async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as http:
            async with http.get(f"{url}/?token={TOKEN}", ssl=trusted) as r:
                out["with_token"] = (r.status, str(r.url), "hammer" in (await r.text()).lower())
                out["cookie"] = [c for c in http.cookie_jar if c.key == "hammer_dash_token"]
            out["cmd"] = await _status(http, f"{url}/api/cmd/estop", trusted, estop)
            out["cross_site"] = await _status(
                http, f"{url}/api/cmd/estop", trusted, estop, {"Origin": "https://evil.example"}
            )
            async with http.post(
                f"{url}/api/cmd/estop", data=json.dumps(estop), ssl=trusted
            ) as r:  # a form's text/plain: no preflight, so refused here
                out["not_json"] = r.status
            try:
                async with http.ws_connect(
                    f"wss://127.0.0.1:{port}/ws", ssl=trusted, origin="https://evil.example"
                ):
                    out["cross_site_ws"] = "opened"
            except aiohttp.WSServerHandshakeError as err:
                out["cross_site_ws"] = err.status
            async with http.ws_connect(f"wss://127.0.0.1:{port}/ws", ssl=trusted) as ws:
                out["ws_hello"] = json.loads((await ws.receive(timeout=10)).data)["type"]
        async with aiohttp.ClientSession(headers={"Authorization": f"Bearer {TOKEN}"}) as http:
            out["bearer_cmd"] = await _status(http, f"{url}/api/cmd/estop", trusted, estop)
        return out

    got = asyncio.run(probe())
    assert got["plain_http"] == "failed", got
    assert got["no_token"] == 401 and got["wrong_token"] == 401, got
    assert got["no_token_cmd"] == 401, got
    assert got["with_token"] == (200, f"{url}/", True), got  # redirected off the token
    cookie = got["cookie"][0]
    assert cookie["httponly"] and cookie["secure"] and cookie["samesite"] == "Strict", cookie
    assert got["cmd"] == 400 and got["bearer_cmd"] == 400, got  # past the guard: no such bench
    assert got["cross_site"] == 403 and got["not_json"] == 415, got
    assert got["cross_site_ws"] == 403 and got["ws_hello"] == "hello", got


async def _status(
    http: Any, url: str, ssl: Any, body: Any = None, headers: dict[str, str] | None = None
) -> int | str:
    """The HTTP status of a GET (or a JSON POST with `body`), "failed" if no answer."""
    import aiohttp

    try:
        if body is None:
            async with http.get(url, ssl=ssl, allow_redirects=False, headers=headers) as r:
                return int(r.status)
        async with http.post(url, json=body, ssl=ssl, headers=headers) as r:
            return int(r.status)
    except (aiohttp.ClientError, ConnectionError):
        return "failed"
