"""docker-compose.yml is honest: valid Compose, pinned router, and every command a real entry point.

No Docker engine runs here, so the file is validated against the Compose specification and every
service's command is run through ``rc-hil ... --check-config`` with the environment compose would give it.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from importlib.metadata import version
from pathlib import Path
from typing import Any

import compose_spec
import pytest
import yaml

from tests.helpers import rc_hil
from tests.lockfile import locked_versions

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
SECURITY_OVERRIDE = ROOT / "deploy" / "security" / "docker-compose.security.yml"
_VARIABLE = re.compile(r"\$\{(?P<name>[A-Z_][A-Z0-9_]*)(?::-(?P<default>[^}]*))?\}")


def _load(path: Path) -> dict[str, Any]:
    return yaml.safe_load(path.read_text())


def _interpolate(value: str) -> str:
    """Compose's ``${VAR:-default}`` with the defaults (no variable is set in CI)."""
    return _VARIABLE.sub(lambda m: m.group("default") or "", value)


def _interpolated(node: Any) -> Any:
    """The file as compose reads it: every ``${VAR:-default}`` replaced, before the spec is checked."""
    if isinstance(node, str):
        return _interpolate(node)
    if isinstance(node, dict):
        return {key: _interpolated(value) for key, value in node.items()}
    if isinstance(node, list):
        return [_interpolated(value) for value in node]
    return node


def _rc_hil_services(spec: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {name: svc for name, svc in spec["services"].items() if "build" in svc}


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def test_compose_file_is_valid_compose_spec() -> None:
    spec = _interpolated(_load(COMPOSE))
    compose_spec.PyCompose.from_json(json.dumps(spec)).validate()


def test_security_override_merges_into_a_valid_file() -> None:
    merged = _interpolated(_merge(_load(COMPOSE), _load(SECURITY_OVERRIDE)))
    compose_spec.PyCompose.from_json(json.dumps(merged)).validate()
    assert set(_load(SECURITY_OVERRIDE)["services"]) <= set(_load(COMPOSE)["services"])


def test_router_is_the_pinned_eclipse_zenoh_image_matching_the_python_binding() -> None:
    locked = locked_versions()["eclipse-zenoh"]
    assert version("eclipse-zenoh") == locked
    secured = _merge(_load(COMPOSE), _load(SECURITY_OVERRIDE))
    for spec in (_load(COMPOSE), secured):
        router = spec["services"]["router"]
        image, _, tag = router["image"].partition(":")
        assert image == "eclipse/zenoh"
        assert re.fullmatch(r"\d+\.\d+\.\d+", tag), f"router image must pin a release: {router['image']!r}"
        assert tag == locked, f"router image {router['image']!r}, locked eclipse-zenoh {locked}"
    # The README names the same image for routers across machines.
    named = set(re.findall(r"eclipse/zenoh:([\w.]+)", (ROOT / "README.md").read_text()))
    assert named <= {locked}, named


def test_every_service_is_built_from_the_one_dockerfile_and_talks_to_the_router() -> None:
    services = _rc_hil_services(_load(COMPOSE))
    assert {"emulator", "controller", "disturbance", "trajectory", "monitor", "bridge-a", "bridge-b"} <= set(
        services
    )
    assert (ROOT / "Dockerfile").exists()
    for name, svc in services.items():
        assert svc["build"] == ".", name
        assert svc["environment"]["RC_HIL_CONNECT"] == "tcp/router:7447", name
        assert "router" in svc["depends_on"], name


def test_the_loop_runs_real_time_where_the_container_may() -> None:
    spec = _load(COMPOSE)
    for name, service in _rc_hil_services(spec).items():
        assert "SYS_NICE" in service.get("cap_add", []), f"{name}: SCHED_FIFO needs CAP_SYS_NICE"
        command = service["command"]
        i = command.index("--rt-priority")
        assert command[i + 1] == "auto", f"{name}: --rt-priority auto, as rc-hil up runs the loop"


def test_monitor_publishes_the_web_viewer_and_keeps_runs_in_a_volume() -> None:
    spec = _load(COMPOSE)
    monitor = spec["services"]["monitor"]
    command = monitor["command"]
    web_port = command[command.index("--web-port") + 1]
    assert f"127.0.0.1:{web_port}:{web_port}" in [_interpolate(p) for p in monitor["ports"]]
    assert any(v.split(":")[1] == "/runs" for v in monitor["volumes"])
    assert "runs" in spec["volumes"]


def test_emulator_and_real_drive_bridge_are_exclusive_profiles() -> None:
    services = _load(COMPOSE)["services"]
    assert services["emulator"]["profiles"] == ["emulated"]
    assert services["bridge-a"]["profiles"] == services["bridge-b"]["profiles"] == ["real-drive"]
    assert "COMPOSE_PROFILES=emulated" in (ROOT / ".env").read_text().splitlines()


def test_every_published_port_is_loopback_unless_the_user_asks_otherwise() -> None:
    published = {name: svc["ports"] for name, svc in _load(COMPOSE)["services"].items() if svc.get("ports")}
    assert {"router", "monitor"} <= set(published)
    for name, ports in published.items():
        for port in ports:
            assert str(port).startswith("${RC_HIL_PUBLISH_ADDRESS:-127.0.0.1}:"), (name, port)
            host, _, _ = _interpolate(str(port)).partition(":")
            assert host == "127.0.0.1", (name, port)


def test_every_service_ends_when_the_router_goes() -> None:
    for name, svc in _rc_hil_services(_load(COMPOSE)).items():
        stop_after_s = float(_interpolate(str(svc["environment"]["RC_HIL_ROUTER_LOSS_STOP_S"])))
        assert 0 < stop_after_s <= 5, (name, stop_after_s)
        result = _check_config(svc, {"RC_HIL_ALLOW_INSECURE": "1"})
        assert result.returncode == 0, result.stderr
        assert _find(json.loads(result.stdout), "router_loss_stop_s") == stop_after_s, name


def _find(node: Any, key: str) -> Any:
    """The value of ``key`` anywhere in a nested configuration (each service nests its node options)."""
    if isinstance(node, dict):
        if key in node:
            return node[key]
        for value in node.values():
            if (found := _find(value, key)) is not None:
                return found
    return None


def _check_config(svc: dict[str, Any], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    argv = [_interpolate(str(arg)) for arg in svc["command"]]
    service_env = {k: _interpolate(str(v)) for k, v in svc["environment"].items()}
    return rc_hil(*argv, "--check-config", env={**os.environ, **service_env, **env})


@pytest.mark.parametrize("name", sorted(_rc_hil_services(_load(COMPOSE))))
def test_service_command_is_a_real_entry_point_accepting_its_arguments(name: str) -> None:
    svc = _rc_hil_services(_load(COMPOSE))[name]
    # The drive bridges need the security override or the explicit opt-out (next tests).
    opt_out = {"RC_HIL_ALLOW_INSECURE": "1"} if "real-drive" in svc.get("profiles", ()) else {}
    result = _check_config(svc, opt_out)
    assert result.returncode == 0, f"{name}: {svc['command']}\n{result.stdout}\n{result.stderr}"
    json.loads(result.stdout)  # --check-config prints the effective configuration as JSON


REAL_DRIVE = sorted(
    n for n, s in _rc_hil_services(_load(COMPOSE)).items() if "real-drive" in s.get("profiles", ())
)


@pytest.mark.parametrize("name", REAL_DRIVE)
def test_real_drive_refuses_the_unauthenticated_router_unless_opted_out_loudly(name: str) -> None:
    svc = _rc_hil_services(_load(COMPOSE))[name]
    refused = _check_config(svc, {})
    assert refused.returncode != 0
    assert "unauthenticated Zenoh on tcp/router:7447" in refused.stderr, refused.stderr
    assert "docker-compose.security.yml" in refused.stderr and "RC_HIL_ALLOW_INSECURE=1" in refused.stderr
    opted_out = _check_config(svc, {"RC_HIL_ALLOW_INSECURE": "1"})
    assert opted_out.returncode == 0, opted_out.stderr
    assert "WARNING: INSECURE" in opted_out.stderr


@pytest.mark.parametrize("name", REAL_DRIVE)
def test_real_drive_starts_with_the_security_override(name: str, tmp_path: Path) -> None:
    mount = "/etc/rc-hil/security"
    init = rc_hil("security", "init", "--out", str(tmp_path))
    assert init.returncode == 0, init.stderr
    svc = _merge(_load(COMPOSE), _load(SECURITY_OVERRIDE))["services"][name]
    # The override's mounts, seen from here: the container path maps to the files init just wrote.
    env = {k: str(v).replace(mount, str(tmp_path)) for k, v in svc["environment"].items()}
    result = _check_config({**svc, "environment": env}, {})
    assert result.returncode == 0, result.stderr
    assert "INSECURE" not in result.stderr
