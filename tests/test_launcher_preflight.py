"""One rig name, one running loop: ``rc-hil up`` refuses, with a message, instead of joining or hanging
(issue 19). Real launchers on their own rigs and free ports."""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from protocols.session import resolve_settings
from protocols.zenoh_bus import ZenohBus
from services.launcher.preflight import AUTO, prepare_router_endpoint
from services.launcher.up import wait_for_port
from tests.helpers import free_port, rc_hil
from tests.launcher_harness import UP_SERVICES, running, start_up, stop, up_argv, wait_for_children

REFUSED_WITHIN_S = 30.0
"""A refusal is a start-up check (bounded probes of a few seconds), never the 60 s alive wait."""


def _up(argv: list[str]) -> tuple[subprocess.CompletedProcess[str], float]:
    started = time.monotonic()
    result = rc_hil(*argv, timeout_s=120)
    return result, time.monotonic() - started


@pytest.mark.multiprocess
@pytest.mark.slow
def test_second_up_on_a_running_rig_is_refused_naming_its_services(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    first, _ = start_up(tmp_path, "preflight-busy", router_listen=endpoint)
    pids: set[int] = set()
    try:
        pids = wait_for_children(first, UP_SERVICES, 120.0)
        # The same rig on the first run's router port, then through it with --connect: both refused.
        for how in (["--router-listen", endpoint], ["--connect", endpoint]):
            second_out = tmp_path / f"second{how[0]}"
            argv = [*up_argv(second_out, "preflight-busy", endpoint, cycles=3), *how]
            result, took_s = _up(argv)
            message = result.stderr
            assert result.returncode != 0, how
            assert took_s < REFUSED_WITHIN_S, (how, took_s)
            assert "rig 'preflight-busy' is already running" in message, message
            for service in ("controller", "disturbance", "trajectory", "monitor", "emulator"):
                assert service in message, (service, message)
            named = {int(p) for p in re.findall(r"\(pid (\d+)\)", message)}
            assert named and named <= pids, (named, pids)  # the first run's own processes
            assert "--rig" in message
            assert f"kill -TERM {first.pid}, its rc-hil up" in message  # the launcher, found in /proc
            assert not second_out.exists()  # refused before anything started
        # Another rig on that port: a different error, that names the way out.
        result, took_s = _up(up_argv(tmp_path / "other", "preflight-other", endpoint, cycles=3))
        assert result.returncode != 0 and took_s < REFUSED_WITHIN_S
        assert "already served by another Zenoh router" in result.stderr, result.stderr
        assert "--router-listen auto" in result.stderr
        assert all(running(p) for p in pids)  # the first run went on untouched
    finally:
        stop(first, pids)


@pytest.mark.multiprocess
def test_a_port_held_by_something_else_is_a_clear_error_not_a_hang(tmp_path: Path) -> None:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]
        accepted: list[socket.socket] = []
        threading.Thread(target=lambda: accepted.append(server.accept()[0]), daemon=True).start()
        out = tmp_path / "run"
        result, took_s = _up(up_argv(out, "preflight-taken", f"tcp/127.0.0.1:{port}", cycles=3))
        for conn in accepted:
            conn.close()
    assert result.returncode != 0
    assert took_s < REFUSED_WITHIN_S, took_s
    assert f"port {port} is taken by something that is not a Zenoh router" in result.stderr, result.stderr
    assert not out.exists()


def test_auto_picks_a_free_loopback_port() -> None:
    endpoint = prepare_router_endpoint(AUTO, "preflight-auto")
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    assert host == "127.0.0.1"
    with socket.socket() as sock:
        sock.bind((host, int(port)))  # free: the router can bind it


@pytest.mark.multiprocess
def test_no_emulator_over_a_non_loopback_router_needs_credentials_or_a_loud_opt_out(tmp_path: Path) -> None:
    remote = "tcp/192.0.2.1:7447"  # TEST-NET-1: never reached, the refusal comes first
    argv = ["up", "--no-emulator", "--connect", remote, "--rig", "preflight-remote", "--drive-wait", "0.5"]
    argv += ["--out", str(tmp_path / "run")]
    refused, took_s = _up(argv)
    assert refused.returncode != 0 and took_s < REFUSED_WITHIN_S
    assert f"unauthenticated Zenoh on {remote}" in refused.stderr, refused.stderr
    assert "--allow-insecure" in refused.stderr
    # Opted out: the warning is printed and the run goes on to its next check (the router is unreachable).
    opted_out, took_s = _up([*argv, "--allow-insecure"])
    assert opted_out.returncode != 0 and took_s < REFUSED_WITHIN_S
    assert "WARNING: INSECURE" in opted_out.stderr, opted_out.stderr
    assert "no Zenoh router answered" in opted_out.stderr, opted_out.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.multiprocess
def test_a_service_started_by_hand_is_refused_while_its_namesake_runs(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rig = "preflight-hand"
    node = [sys.executable, "-m", "services.cli", "disturbance", "--rig", rig, "--connect", endpoint]
    with (tmp_path / "router.log").open("wb") as log:
        router = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "router", "--listen", endpoint], stdout=log, stderr=log
        )
    first: subprocess.Popen[bytes] | None = None
    try:
        wait_for_port(endpoint, 60.0, lambda: router.poll() is None)
        with (tmp_path / "first.log").open("wb") as log:
            first = subprocess.Popen(node, stdout=log, stderr=log)
        settings = resolve_settings([endpoint], None, "client", env={})
        with ZenohBus.open(settings, rig) as bus:
            deadline = time.monotonic() + 60.0
            while "disturbance" not in bus.alive_services() and time.monotonic() < deadline:
                assert first.poll() is None, (tmp_path / "first.log").read_text()
                time.sleep(0.05)
        second = subprocess.run(node, capture_output=True, text=True, timeout=60)
        assert second.returncode == 2, second.stderr
        assert f"disturbance is already running on rig '{rig}' (pid {first.pid})" in second.stderr
        assert "--rig" in second.stderr
        assert first.poll() is None  # the running one is untouched
    finally:
        for process in (first, router):
            if process is not None and process.poll() is None:
                process.terminate()
                process.wait(timeout=30)
