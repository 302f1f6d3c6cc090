"""Secure deployment: an authenticated router with an ACL lets only the right service command a drive.

The router is a real Zenoh router (Python, router mode) on a random loopback port, loaded from the very
``router.json5`` that ``write_security_files`` generates. Positive checks retry a put until the
subscriber standing in for the receiver gets it (bounded); negative checks first prove that the route
works, then wait a bounded time for a frame that must not arrive.
"""

from __future__ import annotations

import json
import queue
import stat
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from protocols.access import Service, service_grants
from protocols.credentials import (
    ENV_CREDENTIALS,
    ENV_PASSWORD,
    ENV_USER,
    ClientTls,
    Credentials,
    client_config_entries,
    credentials_from_env,
    credentials_toml,
    dictionary_text,
    generate_credentials,
    load_credentials,
    parse_dictionary,
)
from protocols.keys import Axis, RigKeys, parse_key
from protocols.router_config import router_config
from protocols.security_files import write_security_files
from protocols.session import resolve_settings, zenoh_config
from tests.helpers import free_port, rc_hil

KEYS = RigKeys("bench")
DELIVER_TIMEOUT_S = 5.0  # generous: 2 shared cores; a delivered frame arrives in milliseconds
ABSENT_WAIT_S = 0.5  # bounded wait for a frame that must not arrive, after the route is proven


class Rig:
    """A secured router plus helpers to open client sessions against it; closes everything at the end."""

    def __init__(self, directory: Path, acl: bool = True, tls: bool = False) -> None:
        self.endpoint = f"{'tls' if tls else 'tcp'}/127.0.0.1:{free_port()}"
        self.files = write_security_files(directory, KEYS, listen=[self.endpoint], tls=tls)
        if acl:
            config = zenoh.Config.from_file(str(self.files.router_config))
        else:  # control case: the same authentication, no access control
            data = router_config(KEYS, service_grants(KEYS), self.files.dictionary, [self.endpoint])
            del data["access_control"]
            config = zenoh.Config.from_json5(json.dumps(data))
        self.router = zenoh.open(config)
        self.sessions: list[zenoh.Session] = []

    def credentials(self, user: str) -> Credentials:
        return load_credentials(self.files.credentials[user])

    def open(
        self, credentials: Credentials | None, mode: str = "client", endpoint: str | None = None
    ) -> zenoh.Session:
        settings = resolve_settings(connect=[endpoint or self.endpoint], mode=mode, env={})
        config = zenoh_config(settings)
        if credentials is not None:
            for path, value in client_config_entries(credentials):
                config.insert_json5(path, value)
        session = zenoh.open(config)
        self.sessions.append(session)
        return session

    def client(self, user: str) -> zenoh.Session:
        return self.open(self.credentials(user))

    def close(self) -> None:
        for session in self.sessions:
            session.close()
        self.router.close()


class Inbox:
    """A subscriber whose samples land in a FIFO of ``(key, payload)``."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.samples: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self._subscriber = session.declare_subscriber(
            key_expr, lambda s: self.samples.put((str(s.key_expr), s.payload.to_bytes()))
        )

    def wait_for(self, payload: bytes, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                if self.samples.get(timeout=left)[1] == payload:
                    return True
            except queue.Empty:
                return False
        return False


def _deliver(send: Callable[[], None], inbox: Inbox, payload: bytes) -> bool:
    """Put until ``inbox`` receives ``payload`` (subscriptions take a moment to propagate), bounded."""
    deadline = time.monotonic() + DELIVER_TIMEOUT_S
    while time.monotonic() < deadline:
        send()
        if inbox.wait_for(payload, 0.05):
            return True
    return False


def _refused(session: zenoh.Session, key: str, inbox: Inbox, payload: bytes) -> bool:
    """Put ``payload`` a few times; True if it did not reach ``inbox`` within the bounded wait."""
    for _ in range(5):
        session.put(key, payload)
    return not inbox.wait_for(payload, ABSENT_WAIT_S)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    secured = Rig(tmp_path_factory.mktemp("security"))
    try:
        yield secured
    finally:
        secured.close()


# --- the grant table: the requirements, checked as facts about who may put which key ----------


def test_only_the_controller_may_put_drive_a_commands_and_only_the_disturbance_drive_b() -> None:
    grants = service_grants(KEYS)
    assert [u for u, g in grants.items() if KEYS.command(Axis.A) in g.publishes] == ["controller"]
    assert [u for u, g in grants.items() if KEYS.command(Axis.B) in g.publishes] == ["disturbance"]
    for axis in Axis:
        writers = {u for u, g in grants.items() if KEYS.feedback(axis) in g.publishes}
        assert writers == {"emulator", f"bridge-{axis.value.lower()}"}
        readers = {u for u, g in grants.items() if KEYS.command(axis) in g.subscribes}
        assert readers == {"emulator", f"bridge-{axis.value.lower()}"}
    assert [u for u, g in grants.items() if KEYS.setpoint(Axis.A) in g.publishes] == ["trajectory"]
    assert grants["monitor"].subscribes == KEYS.monitored()
    assert grants["monitor"].publishes == (KEYS.event("monitor"),)  # its own command events only
    # Live commands: only the operator may query; each service serves its own control key only.
    assert [u for u, g in grants.items() if g.queries] == ["operator"]
    assert grants["operator"].queries == (KEYS.all_control(),) and grants["operator"].publishes == ()
    for user, grant in grants.items():
        assert grant.serves == (() if user in ("launcher", "operator") else (KEYS.control(user),)), user
    # A control key's record copy (what the monitor records) has the same single writer as the key.
    for key in (KEYS.command(Axis.A), KEYS.command(Axis.B), KEYS.feedback(Axis.A), KEYS.setpoint(Axis.A)):
        owners = {u for u, g in grants.items() if key in g.publishes}
        assert {u for u, g in grants.items() if KEYS.record(key) in g.publishes} == owners, key


def test_unknown_service_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="services: 'hacker'"):
        service_grants(KEYS, ["controller", "hacker"])


# --- credentials: generation, files, environment -------------------------------------------------------


def test_generated_credentials_are_distinct_random_and_round_trip_through_the_dictionary() -> None:
    first = generate_credentials(["controller", "monitor"])
    second = generate_credentials(["controller", "monitor"])
    passwords = {c.password for c in (*first.values(), *second.values())}
    assert len(passwords) == 4
    assert all(len(p) >= 40 for p in passwords)
    assert parse_dictionary(dictionary_text(first.values())) == first
    assert first["controller"].password not in repr(first["controller"])


def test_bad_credentials_raise_naming_the_problem(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="line 2"):
        parse_dictionary("controller:abc\nmonitor-without-password\n")
    with pytest.raises(ValueError, match="appears twice"):
        parse_dictionary("a:1\na:2\n")
    with pytest.raises(ValueError, match="password"):
        Credentials("controller", "has space")
    with pytest.raises(ValueError, match="user"):
        Credentials("a:b", "pw")
    bad_toml = tmp_path / "x.toml"
    bad_toml.write_text('user = "controller"\n')
    with pytest.raises(ValueError, match="password missing"):
        load_credentials(bad_toml)
    many = tmp_path / "dict.txt"
    many.write_text("a:1\nb:2\n")
    with pytest.raises(ValueError, match="2 entries"):
        load_credentials(many)
    assert load_credentials(many, "b") == Credentials("b", "2")
    with pytest.raises(ValueError, match="cannot be read"):
        load_credentials(tmp_path / "missing.toml")


def test_credentials_from_environment(tmp_path: Path) -> None:
    assert credentials_from_env({}) is None
    assert credentials_from_env({ENV_USER: "monitor", ENV_PASSWORD: "pw"}) == Credentials("monitor", "pw")
    with pytest.raises(ValueError, match=ENV_USER):
        credentials_from_env({ENV_PASSWORD: "pw"})
    with pytest.raises(ValueError, match=ENV_PASSWORD):
        credentials_from_env({ENV_USER: "monitor"})
    creds = Credentials("controller", "s3cret")
    file = tmp_path / "controller.credentials.toml"
    file.write_text(credentials_toml(creds))
    env = {ENV_CREDENTIALS: str(file), ENV_PASSWORD: "ignored"}
    assert credentials_from_env(env) == creds


def test_security_files_are_private_and_not_silently_replaced(tmp_path: Path) -> None:
    files = write_security_files(tmp_path, KEYS, services=["controller", "emulator"])
    for secret in (files.dictionary, *files.credentials.values()):
        assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    dictionary = parse_dictionary(files.dictionary.read_text())
    assert {u: load_credentials(p) for u, p in files.credentials.items()} == dictionary
    with pytest.raises(FileExistsError):
        write_security_files(tmp_path, KEYS, services=["controller", "emulator"])
    inside = write_security_files(tmp_path, KEYS, mount_dir="/etc/rc-hil/security", overwrite=True)
    text = inside.router_config.read_text()
    assert '"dictionary_file": "/etc/rc-hil/security/credentials.txt"' in text


def test_cli_security_init_writes_a_config_zenoh_accepts(tmp_path: Path) -> None:
    out = tmp_path / "sec"
    command = [sys.executable, "-m", "services.cli", "security", "init", "--out", str(out)]
    listen = ["--listen", "tcp/0.0.0.0:7447", "--mount-dir", "/etc/rc-hil/security"]
    result = subprocess.run([*command, *listen], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert f"{ENV_CREDENTIALS}={out / 'controller.credentials.toml'}" in result.stdout
    config = zenoh.Config.from_file(str(out / "router.json5"))
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(config.get_json("access_control/default_permission")) == "deny"
    again = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert again.returncode != 0 and "--force" in again.stderr


# --- the real router on loopback ------------------------------------------------------------------------


def test_unauthenticated_or_wrong_password_client_cannot_connect(rig: Rig) -> None:
    with pytest.raises(zenoh.ZError):
        rig.open(None)
    with pytest.raises(zenoh.ZError):
        rig.open(Credentials("controller", "wrong-password"))
    with pytest.raises(zenoh.ZError):
        rig.open(Credentials("nobody", "whatever"))


def test_unauthenticated_peer_command_never_reaches_the_drive(rig: Rig) -> None:
    drive = Inbox(rig.client("emulator"), KEYS.command(Axis.A))
    controller = rig.client("controller")
    assert _deliver(lambda: controller.put(KEYS.command(Axis.A), b"legit"), drive, b"legit")
    intruder = rig.open(None, mode="peer")  # a peer opens regardless, retrying the refused router link
    assert _refused(intruder, KEYS.command(Axis.A), drive, b"intruder")


def test_acl_refuses_the_monitor_identity_on_drive_a_command(rig: Rig) -> None:
    drive = Inbox(rig.client("emulator"), KEYS.command(Axis.A))
    controller, monitor = rig.client("controller"), rig.client("monitor")
    health = Inbox(rig.client("launcher"), KEYS.all_health())
    # The monitor's session is routed (its own health arrives) and the drive's subscription is live ...
    assert _deliver(lambda: monitor.put(KEYS.health("monitor"), b"mon-alive"), health, b"mon-alive")
    assert _deliver(lambda: controller.put(KEYS.command(Axis.A), b"ctrl-1"), drive, b"ctrl-1")
    # ... yet its drive-A command is dropped by the router, while the controller's still gets through.
    assert _refused(monitor, KEYS.command(Axis.A), drive, b"from-monitor")
    assert _deliver(lambda: controller.put(KEYS.command(Axis.A), b"ctrl-2"), drive, b"ctrl-2")


def test_without_the_acl_the_same_monitor_command_would_reach_the_drive(tmp_path: Path) -> None:
    # Control experiment: proves the refusal above is the ACL's doing, not the test's.
    open_rig = Rig(tmp_path, acl=False)
    try:
        drive = Inbox(open_rig.client("emulator"), KEYS.command(Axis.A))
        monitor = open_rig.client("monitor")
        assert _deliver(lambda: monitor.put(KEYS.command(Axis.A), b"from-monitor"), drive, b"from-monitor")
    finally:
        open_rig.close()


def test_drive_b_commands_only_from_the_disturbance_service(rig: Rig) -> None:
    drive = Inbox(rig.client("emulator"), KEYS.command(Axis.B))
    disturbance, controller = rig.client("disturbance"), rig.client("controller")
    assert _deliver(lambda: disturbance.put(KEYS.command(Axis.B), b"load"), drive, b"load")
    assert _refused(controller, KEYS.command(Axis.B), drive, b"ctrl-on-b")
    drive_a = Inbox(rig.client("emulator"), KEYS.command(Axis.A))
    assert _deliver(lambda: controller.put(KEYS.command(Axis.A), b"ctrl-on-a"), drive_a, b"ctrl-on-a")
    assert _refused(disturbance, KEYS.command(Axis.A), drive_a, b"dist-on-a")


def test_feedback_only_from_the_emulator_or_bridge(rig: Rig) -> None:
    controller_in = Inbox(rig.client("controller"), KEYS.feedback(Axis.A))
    emulator, bridge = rig.client("emulator"), rig.client("bridge-a")
    assert _deliver(lambda: emulator.put(KEYS.feedback(Axis.A), b"emu-fb"), controller_in, b"emu-fb")
    assert _deliver(lambda: bridge.put(KEYS.feedback(Axis.A), b"bridge-fb"), controller_in, b"bridge-fb")
    for user in (Service.MONITOR, Service.TRAJECTORY, Service.DISTURBANCE, Service.BRIDGE_B):
        assert _refused(rig.client(user), KEYS.feedback(Axis.A), controller_in, f"fb-{user}".encode())


def _bridge_service(axis: Axis) -> str:
    """The service name ``rc-hil bridge linudp --axis`` publishes health as (its ``--check-config``)."""
    argv = ["bridge", "linudp", "--axis", axis.value, "--drive-address", "127.0.0.1", "--check-config"]
    result = rc_hil(*argv)
    assert result.returncode == 0, result.stderr
    return str(json.loads(result.stdout)["service"])


@pytest.mark.parametrize("axis", list(Axis))
def test_each_bridge_with_its_own_credentials_serves_its_drive_and_reports_health(
    rig: Rig, axis: Axis
) -> None:
    other = Axis.B if axis is Axis.A else Axis.A
    service = _bridge_service(axis)
    bridge = rig.client(service)  # the identity `security init` wrote is the name the bridge runs as
    launcher = rig.client("launcher")
    health = Inbox(launcher, KEYS.all_health())
    payload = f"{service}-health".encode()
    assert _deliver(lambda: bridge.put(KEYS.health(service), payload), health, payload)
    token = bridge.liveliness().declare_token(KEYS.health(service))
    alive: set[str | None] = set()
    deadline = time.monotonic() + DELIVER_TIMEOUT_S
    while service not in alive and time.monotonic() < deadline:
        replies = launcher.liveliness().get(KEYS.all_health(), timeout=1.0)
        alive = {parse_key(str(r.ok.key_expr)).service for r in replies if r.ok is not None}
    assert service in alive
    token.undeclare()
    # Its own drive's feedback out and commands in; the other drive's feedback is refused.
    reader = rig.client("controller" if axis is Axis.A else "disturbance")
    feedback = Inbox(reader, KEYS.feedback(axis))
    assert _deliver(lambda: bridge.put(KEYS.feedback(axis), b"bridge-fb"), feedback, b"bridge-fb")
    commands = Inbox(bridge, KEYS.command(axis))
    assert _deliver(lambda: reader.put(KEYS.command(axis), b"bridge-cmd"), commands, b"bridge-cmd")
    trajectory_in = Inbox(rig.client("trajectory"), KEYS.feedback(other))
    assert _deliver(lambda: rig.client("emulator").put(KEYS.feedback(other), b"emu"), trajectory_in, b"emu")
    assert _refused(bridge, KEYS.feedback(other), trajectory_in, b"wrong-drive")


def test_legitimate_streams_reach_controller_and_monitor(rig: Rig) -> None:
    trajectory, controller = rig.client("trajectory"), rig.client("controller")
    setpoints = Inbox(controller, KEYS.setpoint(Axis.A))
    assert _deliver(lambda: trajectory.put(KEYS.setpoint(Axis.A), b"sp"), setpoints, b"sp")
    monitor = rig.client("monitor")
    monitor_in = {expr: Inbox(monitor, expr) for expr in KEYS.monitored()}
    emulator = rig.client("emulator")
    for session, key, payload, expr in [
        (controller, KEYS.record(KEYS.command(Axis.A)), b"m-cmd", KEYS.all_records()),
        (emulator, KEYS.record(KEYS.feedback(Axis.B)), b"m-fb", KEYS.all_records()),
        (trajectory, KEYS.cycle(Axis.A), b"m-cycle", KEYS.monitored()[2]),
        (controller, KEYS.health("controller"), b"m-health", KEYS.all_health()),
    ]:
        inbox = monitor_in[expr]
        assert _deliver(lambda s=session, k=key, p=payload: s.put(k, p), inbox, payload), key
    # Someone else's record copy is refused like the control key itself.
    assert _refused(
        rig.client("trajectory"), KEYS.record(KEYS.command(Axis.A)), monitor_in[KEYS.all_records()], b"fake"
    )


def _answer_queries(session: zenoh.Session, key: str) -> Any:
    """A queryable on ``key`` answering every query with b"ok" (kept alive by the returned object)."""
    return session.declare_queryable(key, lambda query: query.reply(key, b"ok"))


def _replies(session: zenoh.Session, key: str, timeout_s: float = 1.0) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=timeout_s) if r.ok is not None]


def test_only_the_operator_may_send_live_commands(rig: Rig) -> None:
    trajectory = rig.client("trajectory")
    queryable = _answer_queries(trajectory, KEYS.control("trajectory"))
    operator = rig.client("operator")
    deadline = time.monotonic() + DELIVER_TIMEOUT_S
    while not _replies(operator, KEYS.control("trajectory")):  # the queryable's declaration propagates
        assert time.monotonic() < deadline, "the operator's query never got the trajectory's reply"
    for other in ("monitor", "launcher", "controller"):  # every other identity: no reply, nothing reaches it
        assert _replies(rig.client(other), KEYS.control("trajectory")) == [], other
    queryable.undeclare()


def test_a_service_cannot_answer_for_another(rig: Rig) -> None:
    controller = rig.client("controller")
    spoofed = _answer_queries(controller, KEYS.control("trajectory"))  # refused at the router
    own = _answer_queries(controller, KEYS.control("controller"))
    operator = rig.client("operator")
    deadline = time.monotonic() + DELIVER_TIMEOUT_S
    while not _replies(operator, KEYS.control("controller")):
        assert time.monotonic() < deadline
    assert _replies(operator, KEYS.control("trajectory")) == []
    spoofed.undeclare()
    own.undeclare()


def test_liveliness_tokens_only_on_the_own_health_key(rig: Rig) -> None:
    controller, monitor = rig.client("controller"), rig.client("monitor")
    # Kept in variables: a token is undeclared when its Python object goes away.
    own = monitor.liveliness().declare_token(KEYS.health("monitor"))
    spoofed = monitor.liveliness().declare_token(KEYS.health("controller"))  # must be dropped
    launcher = rig.client("launcher")
    alive: set[str] = set()
    deadline = time.monotonic() + DELIVER_TIMEOUT_S
    while "monitor" not in alive and time.monotonic() < deadline:
        replies = launcher.liveliness().get(KEYS.all_health(), timeout=1.0)
        alive = {parse_key(str(r.ok.key_expr)).service for r in replies if r.ok is not None}
    assert "monitor" in alive
    assert "controller" not in alive
    token = controller.liveliness().declare_token(KEYS.health("controller"))
    deadline = time.monotonic() + DELIVER_TIMEOUT_S
    while "controller" not in alive and time.monotonic() < deadline:
        replies = launcher.liveliness().get(KEYS.all_health(), timeout=1.0)
        alive = {parse_key(str(r.ok.key_expr)).service for r in replies if r.ok is not None}
    assert "controller" in alive
    for declared in (own, spoofed, token):
        declared.undeclare()


# --- mutual TLS on top: encrypted links, certificates from the private CA, CN must match the user -------


@pytest.fixture(scope="module")
def tls_rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    secured = Rig(tmp_path_factory.mktemp("security-tls"), tls=True)
    try:
        yield secured
    finally:
        secured.close()


def test_tls_legitimate_controller_commands_drive_a(tls_rig: Rig) -> None:
    drive = Inbox(tls_rig.client("emulator"), KEYS.command(Axis.A))
    controller = tls_rig.client("controller")
    assert _deliver(lambda: controller.put(KEYS.command(Axis.A), b"tls-ctrl"), drive, b"tls-ctrl")
    monitor = tls_rig.client("monitor")
    assert _refused(monitor, KEYS.command(Axis.A), drive, b"tls-monitor")


def test_tls_refuses_missing_foreign_or_plain_links(tls_rig: Rig, tmp_path: Path) -> None:
    controller = tls_rig.credentials("controller")
    with pytest.raises(zenoh.ZError):  # right password, but no client certificate
        tls_rig.open(Credentials(controller.user, controller.password))
    with pytest.raises(zenoh.ZError):  # plain TCP to the TLS port
        tls_rig.open(controller, endpoint=tls_rig.endpoint.replace("tls/", "tcp/"))
    foreign = write_security_files(tmp_path, KEYS, services=["controller"], tls=True)
    foreign_tls = load_credentials(foreign.credentials["controller"]).tls
    assert foreign_tls is not None and controller.tls is not None
    with pytest.raises(zenoh.ZError):  # a certificate from another CA, common name "controller"
        tls_rig.open(
            Credentials(
                controller.user,
                controller.password,
                ClientTls(
                    controller.tls.root_ca_certificate,
                    foreign_tls.connect_certificate,
                    foreign_tls.connect_private_key,
                ),
            )
        )
    with pytest.raises(zenoh.ZError):  # the client does not trust a router certificate of another CA
        tls_rig.open(
            Credentials(
                controller.user,
                controller.password,
                ClientTls(
                    foreign_tls.root_ca_certificate,
                    controller.tls.connect_certificate,
                    controller.tls.connect_private_key,
                ),
            )
        )


def test_tls_acl_needs_user_and_certificate_of_the_same_identity(tls_rig: Rig) -> None:
    drive = Inbox(tls_rig.client("emulator"), KEYS.command(Axis.A))
    controller = tls_rig.client("controller")
    assert _deliver(lambda: controller.put(KEYS.command(Axis.A), b"tls-ok"), drive, b"tls-ok")
    password = tls_rig.credentials("controller")
    monitor_tls = tls_rig.credentials("monitor").tls
    # The controller's password with the monitor's certificate: the link opens, the ACL matches nobody.
    mixed = tls_rig.open(Credentials(password.user, password.password, monitor_tls))
    assert _refused(mixed, KEYS.command(Axis.A), drive, b"tls-mixed")


def test_tls_files_private_keys_and_relative_paths_in_credentials(tmp_path: Path) -> None:
    files = write_security_files(tmp_path / "a", KEYS, services=["controller"], tls=True)
    assert files.tls is not None
    cert, key = files.tls.certificates["controller"]
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    assert stat.S_IMODE(files.tls.router_private_key.stat().st_mode) == 0o600
    assert load_credentials(files.credentials["controller"]).tls == ClientTls(
        str(files.tls.root_ca_certificate), str(cert), str(key)
    )
    relative = tmp_path / "a" / "rel.toml"
    relative.write_text(
        'user = "controller"\npassword = "pw"\n[tls]\nroot_ca_certificate = "tls/ca.pem"\n'
        'connect_certificate = "tls/controller.pem"\nconnect_private_key = "tls/controller-key.pem"\n'
    )
    assert load_credentials(relative).tls == ClientTls(
        str(files.tls.root_ca_certificate), str(cert), str(key)
    )
    with pytest.raises(ValueError, match="listen"):
        write_security_files(tmp_path / "b", KEYS, listen=["tcp/127.0.0.1:7447"], tls=True)


# --- the committed deployment examples stay in sync with the generator ---------------------------------

DEPLOY = Path(__file__).resolve().parent.parent / "deploy" / "security"


def test_example_router_config_is_what_init_writes_for_compose(tmp_path: Path) -> None:
    files = write_security_files(tmp_path, KEYS, listen=["tcp/[::]:7447"], mount_dir="/etc/rc-hil/security")
    assert (DEPLOY / "router.example.json5").read_text() == files.router_config.read_text()


def test_compose_override_gives_each_service_only_its_own_credentials() -> None:
    text = (DEPLOY / "docker-compose.security.yml").read_text()
    assert 'command: ["-c", "/etc/rc-hil/security/router.json5"]' in text
    services = ("emulator", "bridge-a", "bridge-b", "controller", "disturbance", "trajectory", "monitor")
    for service in services:
        assert Service(service)  # a compose service name is the identity it runs as
        mounted = f"/etc/rc-hil/security/{service}.credentials.toml"
        assert f"{ENV_CREDENTIALS}: {mounted}" in text
        assert f"./deploy/security/local/{service}.credentials.toml:{mounted}:ro" in text
