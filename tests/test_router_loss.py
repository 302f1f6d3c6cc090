"""A node told to (``RC_HIL_ROUTER_LOSS_STOP_S``, as docker compose does) stops once its router is gone:
a compose service must not outlive the router of its deployment (issue 19)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from protocols.bus import InprocBus
from protocols.node import ENV_ROUTER_LOSS_STOP, NodeOptions, StopFlag, run_node
from protocols.session import resolve_settings
from protocols.zenoh_bus import ZenohBus
from services.launcher.up import wait_for_port
from tests.helpers import free_port


class _RoutedBus(InprocBus):
    """The in-process bus with a router link count the test sets."""

    def __init__(self) -> None:
        super().__init__()
        self.links = 1

    def router_count(self) -> int:
        return self.links


@pytest.mark.parametrize("stop_after_s", [0.1, None])
def test_node_stops_only_once_its_router_has_been_gone_for_the_set_time(stop_after_s: float | None) -> None:
    bus, stop = _RoutedBus(), StopFlag()
    options = NodeOptions(router_loss_stop_s=stop_after_s)
    with bus, run_node("demo", options, bus=bus, stop=stop, health_period_s=0.01, install_signals=False):
        assert not stop.wait(0.2)  # linked: runs on
        bus.links = 0
        stopped = stop.wait(2.0)
    assert stopped is (stop_after_s is not None)
    if stopped:
        assert stop.reason == "router lost"


def test_router_loss_stop_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ENV_ROUTER_LOSS_STOP, raising=False)
    assert NodeOptions.from_cli().router_loss_stop_s is None
    monkeypatch.setenv(ENV_ROUTER_LOSS_STOP, "2.5")
    assert NodeOptions.from_cli().router_loss_stop_s == 2.5
    monkeypatch.setenv(ENV_ROUTER_LOSS_STOP, "soon")
    with pytest.raises(ValueError, match=ENV_ROUTER_LOSS_STOP):
        NodeOptions.from_cli()
    with pytest.raises(ValueError, match="router_loss_stop_s"):
        NodeOptions(router_loss_stop_s=0.0)


@pytest.mark.multiprocess
def test_a_client_service_ends_when_its_router_goes(tmp_path: Path) -> None:
    endpoint, rig = f"tcp/127.0.0.1:{free_port()}", "router-loss"
    cli = [sys.executable, "-m", "services.cli"]
    env = {ENV_ROUTER_LOSS_STOP: "1", "RC_HIL_ZENOH_MODE": "client"}
    with (tmp_path / "router.log").open("wb") as log:
        router = subprocess.Popen([*cli, "router", "--listen", endpoint], stdout=log, stderr=log)
    service: subprocess.Popen[bytes] | None = None
    try:
        wait_for_port(endpoint, 60.0, lambda: router.poll() is None)
        with (tmp_path / "disturbance.log").open("wb") as log:
            service = subprocess.Popen(
                [*cli, "disturbance", "--rig", rig, "--connect", endpoint],
                stdout=log,
                stderr=log,
                env={**os.environ, **env},
            )
        alive = threading.Event()
        with ZenohBus.open(resolve_settings([endpoint], None, "client", env={}), rig) as bus:
            deadline = time.monotonic() + 60.0
            while not alive.is_set() and time.monotonic() < deadline:
                assert service.poll() is None, (tmp_path / "disturbance.log").read_text()
                if "disturbance" in bus.alive_services():
                    alive.set()
        assert alive.is_set()
        router.kill()
        router.wait(timeout=10)
        assert service.wait(timeout=10) == 0  # 1 s without a router, then its orderly stop
        assert "no router for" in (tmp_path / "disturbance.log").read_text()
    finally:
        for process in (service, router):
            if process is not None and process.poll() is None:
                process.kill()
                process.wait()
