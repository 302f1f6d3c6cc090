"""A rig split across hosts (issue 21), without processes: what each side is told, what is refused.

The processes themselves run in ``tests/test_two_hosts.py`` (two network namespaces).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import zenoh

from protocols.access import Service, access_control_config, service_grants
from protocols.keys import Axis, RigKeys
from protocols.router import RouterSettings, router_config
from protocols.security_link import (
    CONTROL_LINK_USER,
    DRIVE_LINK_USER,
    link_grant,
    write_split_security_files,
)
from services.launcher.run_config import RunConfig
from services.launcher.up import service_arguments
from tests.helpers import rc_hil

CONTROL = ("monitor", "disturbance", "controller", "trajectory")


def test_each_side_starts_only_its_services_and_they_are_clients_of_its_router(tmp_path: Path) -> None:
    drive = RunConfig(out_dir=tmp_path, only=("emulator",), router_listen="tcp/10.0.0.1:7447")
    control = RunConfig(out_dir=tmp_path, only=CONTROL, router_connect=("tcp/10.0.0.1:7447",))
    assert drive.services == ("emulator",) and drive.drive_side and not drive.control_side
    assert control.services == CONTROL and control.control_side and not control.drive_side
    for config in (drive, control):
        for argv in service_arguments(config).values():
            assert argv[argv.index("--zenoh-mode") + 1] == "client"
    emulator = service_arguments(drive)["emulator"]
    assert emulator[emulator.index("--connect") + 1] == "tcp/10.0.0.1:7447"  # its own host's router
    whole = RunConfig(out_dir=tmp_path)
    assert not whole.split and whole.service_zenoh_mode is None  # one host: unchanged (peers)
    assert all("--zenoh-mode" not in argv for argv in service_arguments(whole).values())


@pytest.mark.parametrize(
    ("only", "message"),
    [
        (("emulator", "controller"), "drive side of a split rig runs the emulator alone"),
        (("controller", "monitor"), "needs disturbance, trajectory"),
        (("router",), "not among"),
    ],
)
def test_a_split_that_cannot_run_is_refused_naming_the_fix(
    tmp_path: Path, only: tuple[str, ...], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        RunConfig(out_dir=tmp_path, only=only)


def test_only_emulator_with_no_emulator_and_a_bad_link_endpoint_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="contradict"):
        RunConfig(out_dir=tmp_path, only=("emulator",), no_emulator=True)
    with pytest.raises(ValueError, match="router_connect"):
        RunConfig(out_dir=tmp_path, only=CONTROL, router_connect=("10.0.0.1:7447",))


def test_up_cli_refuses_router_connect_with_connect(tmp_path: Path) -> None:
    argv = ["up", "--only", ",".join(CONTROL), "--router-connect", "tcp/10.0.0.1:7447"]
    argv += ["--connect", "tcp/127.0.0.1:7447", "--out", str(tmp_path), "--check-config"]
    result = rc_hil(*argv)
    assert result.returncode != 0 and "--router-connect" in result.stderr


def test_router_links_to_the_other_host_and_keeps_a_config_file_s_security(tmp_path: Path) -> None:
    settings = RouterSettings.from_cli(["tcp/127.0.0.1:7447"], None, ["tcp/10.0.0.1:7447"])
    config = router_config(settings)
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]
    files = write_split_security_files(tmp_path, RigKeys("bench"), "tcp/10.0.0.1:7447")
    from_file = router_config(RouterSettings.from_cli(None, files.control_router_config))
    assert json.loads(from_file.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]
    assert json.loads(from_file.get_json("transport/auth/usrpwd/user")) == CONTROL_LINK_USER
    assert json.loads(from_file.get_json("access_control/default_permission")) == "deny"
    with pytest.raises(ValueError, match="connect"):
        RouterSettings(connect=("10.0.0.1",))


def test_a_link_may_do_what_the_far_side_s_services_may_do_together_and_nothing_else() -> None:
    keys = RigKeys("bench")
    control = (Service.CONTROLLER, Service.DISTURBANCE, Service.TRAJECTORY, Service.MONITOR)
    grant = link_grant(keys, CONTROL_LINK_USER, control)
    assert keys.command(Axis.A) in grant.publishes and keys.command(Axis.B) in grant.publishes
    assert keys.feedback(Axis.A) not in grant.publishes  # the control host never puts feedback
    singles = service_grants(keys, control)
    assert set(grant.subscribes) == {k for g in singles.values() for k in g.subscribes}
    acl = access_control_config(keys, {grant.user: grant})
    rules = {r["id"]: r for r in acl["rules"]}
    tokens = rules[f"{CONTROL_LINK_USER}/ingress/liveliness_token"]["key_exprs"]
    assert set(tokens) == {keys.health(CONTROL_LINK_USER), *(keys.health(s.value) for s in control)}
    by_zid = access_control_config(
        keys, {DRIVE_LINK_USER: link_grant(keys, DRIVE_LINK_USER, (Service.EMULATOR,), "ab12")}
    )
    assert by_zid["subjects"] == [{"id": DRIVE_LINK_USER, "zids": ["ab12"]}]


def test_a_zid_zenoh_would_refuse_is_refused_here() -> None:
    with pytest.raises(ValueError, match="not starting with 0"):
        link_grant(RigKeys("bench"), DRIVE_LINK_USER, (Service.EMULATOR,), "0abc")


@pytest.mark.parametrize("attempt", range(8))  # the drive router's id is random: zenoh refuses some ids
def test_split_security_files_are_private_and_each_router_config_opens(tmp_path: Path, attempt: int) -> None:
    files = write_split_security_files(tmp_path, RigKeys("bench"), "tcp/10.0.0.1:7447")
    drive = json.loads(files.drive_router_config.read_text().split("\n", 2)[2])
    control = json.loads(files.control_router_config.read_text().split("\n", 2)[2])
    subjects = {s["id"]: s for s in control["access_control"]["subjects"]}
    assert subjects[DRIVE_LINK_USER] == {"id": DRIVE_LINK_USER, "zids": [drive["id"]]}
    drive_users = (tmp_path / "drive" / "credentials.txt").read_text().split()
    assert [u.split(":")[0] for u in drive_users][-1] == CONTROL_LINK_USER
    assert f"{CONTROL_LINK_USER}:{control['transport']['auth']['usrpwd']['password']}" in drive_users
    for path in [*tmp_path.glob("*/*")]:
        assert path.stat().st_mode & 0o077 == 0, path
    for path in (files.drive_router_config, files.control_router_config):
        zenoh.Config.from_file(str(path))  # zenoh accepts it
    with pytest.raises(FileExistsError):
        write_split_security_files(tmp_path, RigKeys("bench"), "tcp/10.0.0.1:7447")


def test_a_real_drive_behind_an_unauthenticated_router_link_is_refused(tmp_path: Path) -> None:
    """``--no-emulator --router-connect`` sends a real drive's commands over the link: no open door."""
    argv = ["up", "--no-emulator", "--router-connect", "tcp/10.0.0.1:7447", "--out", str(tmp_path / "run")]
    env = {k: v for k, v in os.environ.items() if not k.startswith("RC_HIL_")}
    result = rc_hil(*argv, env=env)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "tcp/10.0.0.1:7447" in result.stderr and "--allow-insecure" in result.stderr
    assert not (tmp_path / "run").exists()  # refused before anything started


def test_tls_split_every_link_tls_and_the_acls_also_require_the_certificate(tmp_path: Path) -> None:
    files = write_split_security_files(tmp_path, RigKeys("bench"), "tls/10.0.0.1:7447", tls=True)
    drive = json.loads(files.drive_router_config.read_text().split("\n", 2)[2])
    control = json.loads(files.control_router_config.read_text().split("\n", 2)[2])
    for config in (drive, control):
        assert config["transport"]["link"]["protocols"] == ["tls"]
        assert all(e.startswith("tls/") for e in config["listen"]["endpoints"])
    link = control["transport"]["link"]["tls"]
    assert Path(link["connect_certificate"]).name == f"{CONTROL_LINK_USER}.pem"
    assert Path(link["connect_certificate"]).parent == tmp_path / "control" / "tls"
    subjects = {s["id"]: s for s in drive["access_control"]["subjects"]}
    assert subjects[CONTROL_LINK_USER]["cert_common_names"] == [CONTROL_LINK_USER]
    assert not (tmp_path / "drive" / "tls" / f"{CONTROL_LINK_USER}-key.pem").exists()  # only where used
    assert not (tmp_path / ".tls-all").exists()
    for path in (files.drive_router_config, files.control_router_config):
        zenoh.Config.from_file(str(path))
    with pytest.raises(ValueError, match="tls"):
        write_split_security_files(tmp_path / "plain", RigKeys("bench"), "tcp/10.0.0.1:7447", tls=True)


def test_live_commands_cross_the_link_the_operator_s_queries_and_the_far_side_s_queryables() -> None:
    keys = RigKeys("bench")
    to_control = link_grant(keys, CONTROL_LINK_USER, (Service.CONTROLLER, Service.OPERATOR))
    assert to_control.queries == (keys.all_control(),)  # the operator sits on the control host
    assert to_control.serves == (keys.control("controller"),)
    to_drive = link_grant(keys, DRIVE_LINK_USER, (Service.EMULATOR,), "ab12")
    assert to_drive.serves == (keys.control("emulator"),) and to_drive.queries == ()
