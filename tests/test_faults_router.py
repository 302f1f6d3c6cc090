"""Faults (issue 8): the Zenoh router dies and comes back on the same port.

Two deployments behave differently, and both are tested with real processes (lockstep, 20 ms bounded
command wait, see ``test_faults_processes.py``):

* peer mode (the default): the services hold direct peer links (gossip), so the control loop does not
  depend on the router at all. Killing it stops nothing; every service notices (``router_losses`` in its
  health, ``router_links`` 0) and links up again by itself when a router returns on the same port.
* client mode (the secure deployment, where all traffic must pass the router's ACL): the loop breaks, so
  the emulated drive's watchdog faults (current zero); when the router returns every client reconnects
  by itself (Zenoh retries its connect endpoint), liveliness and health come back, and the fault stays
  latched until an operator acknowledges it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from protocols.frames import DriveState, ErrorCode
from protocols.keys import KeyKind
from protocols.node import ROUTER_LOSSES, NodeOptions, StopFlag, run_node
from protocols.router import RouterSettings, open_router
from tests.faults_harness import RunHarness
from tests.helpers import free_port

WAIT_S = 60.0
LOOP = ("emulator", "controller", "trajectory", "disturbance")


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)  # polling a counter the node's health thread updates every 50 ms


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_a_node_counts_a_lost_router_and_links_up_again_when_it_returns(mode: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router: zenoh.Session | None = open_router(RouterSettings((endpoint,)))
    options = NodeOptions(connect=(endpoint,), zenoh_mode=mode)
    try:
        with run_node("probe", options, install_signals=False, stop=StopFlag(), health_period_s=0.05) as node:
            links = node.figures.snapshot
            wait_until(lambda: links().get("router_links", 0) >= 1, 20, "the first router link")
            assert node.counters[ROUTER_LOSSES] == 0
            router.close()
            router = None
            wait_until(lambda: node.counters[ROUTER_LOSSES] == 1, 20, "the loss to be counted")
            assert links()["router_links"] == 0
            router = open_router(RouterSettings((endpoint,)))
            wait_until(lambda: links().get("router_links", 0) >= 1, 30, "the link after the return")
            assert node.counters[ROUTER_LOSSES] == 1
    finally:
        if router is not None:
            router.close()


@pytest.mark.slow
@pytest.mark.multiprocess
@pytest.mark.timeout(170)
def test_router_dies_peers_keep_the_loop_running_notice_it_and_rejoin(tmp_path: Path) -> None:
    # 100 ms bounded waits: only a 2 s stall of the loop trips the watchdog, so a fault below means the
    # router's death broke the loop, not that the shared box stalled a process for a moment.
    with RunHarness(tmp_path / "run", lockstep_timeout_s=0.1) as run:
        run.start_router()
        # A peer observer keeps direct links to the services, so it watches through the outage.
        observer = run.observer((KeyKind.FEEDBACK, KeyKind.HEALTH), zenoh_mode="peer")
        run.start_loop(observer)
        running = observer.wait_feedback(lambda r: r.seq > 1000, WAIT_S, "a running loop")
        # Gossip links the peers directly a moment after they meet through the router; until then some
        # frames still take the router. Kill it only once each loop service reaches the other three.
        for name in LOOP:
            observer.wait_health(
                name, lambda h: h.figures.get("peer_links", 0) >= len(LOOP) - 1, WAIT_S, "direct peer links"
            )
        emulator_before = observer.wait_health("emulator", lambda h: True, WAIT_S, "any")
        run.kill("router")
        for name in LOOP:
            observer.wait_health(
                name, lambda h: h.counters.get(ROUTER_LOSSES, 0) >= 1, WAIT_S, "noticed the router is gone"
            )
        during = observer.wait_feedback(lambda r: r.seq > running.seq + 500, WAIT_S, "samples without router")
        assert during.state == DriveState.OPERATION_ENABLED  # no watchdog: the loop never needed the router
        run.start_router()
        for name in LOOP:
            observer.wait_health(
                name, lambda h: h.figures.get("router_links", 0) >= 1, WAIT_S, "linked to the new router"
            )
        # A fresh client (everything through the router) sees every service again.
        fresh = run.observer((KeyKind.HEALTH,))
        run.wait_alive(fresh, LOOP, WAIT_S)
        emulator = fresh.wait_health("emulator", lambda h: True, WAIT_S, "health through the new router")
        assert emulator.counters["faults_a"] == 0 and emulator.counters["faults_b"] == 0
        assert emulator.counters["samples"] > emulator_before.counters["samples"] + 500
        run.assert_running(LOOP)


@pytest.mark.slow
@pytest.mark.multiprocess
@pytest.mark.timeout(170)
def test_router_dies_in_client_mode_the_drive_goes_safe_and_every_client_reconnects(tmp_path: Path) -> None:
    client = ["--zenoh-mode", "client"]
    with RunHarness(tmp_path / "run", lockstep_timeout_s=0.02) as run:
        run.start_router()
        observer = run.observer((KeyKind.FEEDBACK, KeyKind.HEALTH))
        run.start_loop(observer, extra={name: client for name in LOOP})
        running = observer.wait_feedback(
            lambda r: r.seq > 1000 and r.state == DriveState.OPERATION_ENABLED, WAIT_S, "a running loop"
        )
        controller_before = observer.wait_health("controller", lambda h: True, WAIT_S, "any")
        run.kill("router")
        run.start_router()
        # Every client reconnects by itself: liveliness and health come back through the new router.
        run.wait_alive(observer, LOOP, WAIT_S)
        for name in LOOP:
            observer.wait_health(
                name, lambda h: h.counters.get(ROUTER_LOSSES, 0) >= 1, WAIT_S, "reported the lost router"
            )
        # The drive went safe while the commands could not reach it, and stays faulted (latched).
        faulted = observer.wait_feedback(
            lambda r: r.seq > running.seq, WAIT_S, "feedback through the new router"
        )
        assert faulted.state == DriveState.ERROR and faulted.error_code == ErrorCode.COMMAND_WATCHDOG
        assert faulted.current_ma == 0 and faulted.demand_current_ma == 0
        emulator = observer.wait_health(
            "emulator", lambda h: h.counters["faults_a"] >= 1, WAIT_S, "the watchdog fault counted"
        )
        assert emulator.status == "faulted"
        # The loop runs again: feedback reaches the controller, its commands reach the drive.
        observer.wait_health(
            "controller",
            lambda h: h.counters["frames_in"] > controller_before.counters["frames_in"] + 200,
            WAIT_S,
            "feedback reaching the controller again",
        )
        run.assert_running(LOOP)
