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
from controller.telemetry import open_client, query, recent_records

USERS = {"olga": "op-secret-1", "viktor": "view-secret-2"}  # an operator, a viewer
NO_REPLY_S = 1.5  # a denied query is dropped: the client hears nothing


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
    return query(session, bench, name, value, timeout_s=NO_REPLY_S)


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
        assert _ask(viewer, bench, name, value) is None, name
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
        assert _ask(stranger, bench, "status") is None, creds
        assert _ask(stranger, bench, "estop") is None, creds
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
    assert _ask(plain, bench, "status") is None
    unknown_ca = _session(tls_ep, stop_after, tls=Tls(ca=pki["stranger_ca"]), **olga)
    assert _ask(unknown_ca, bench, "status") is None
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
    assert _ask(viktor, bench, "estop") is None
    assert _ask(olga, bench, "t_s", 0.0293)["ok"]
    assert _ask(viktor, bench, "status")["t_s"] == 0.0293
    no_cert = _session(tls_ep, stop_after, tls=Tls(ca=pki["ca"]))
    assert _ask(no_cert, bench, "status") is None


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


@pytest.mark.parametrize(
    ("tool", "what"), [("dash", "the dashboard"), ("foxglove", "the Foxglove bridge")]
)
def test_the_dashboard_and_the_bridge_serve_loopback_only(tool: str, what: str) -> None:
    argv = [sys.executable, "-m", "controller.cli", tool, "--host", "0.0.0.0", "--duration", "1"]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert f"--host 0.0.0.0: {what} serves this machine only" in proc.stderr
    assert "Traceback" not in proc.stderr
