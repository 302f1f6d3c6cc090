"""Controller and disturbance nodes: over the in-memory bus in a thread, and as real processes over Zenoh.

A fake peer stands in for the emulator and the trajectory service: it publishes drive feedback and
set-points and reads the commands, checking sequence pairing, the lockstep wait, health counters and the
quick stop on shutdown.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence

import pytest

from protocols.bus import Inbox, InprocBus, InprocNetwork, Message, StreamClass
from protocols.frames import ControlWord, DriveCommand, DriveState, HealthFrame
from protocols.keys import Axis, RigKeys
from protocols.node import NodeOptions, StopFlag
from services.controller.core import ControllerConfig, PositionController
from services.controller.node import SETPOINT_POLL_AHEAD_SAMPLES, ControllerNodeConfig
from services.controller.node import run as run_controller
from services.disturbance.core import DisturbanceService
from services.disturbance.node import DisturbanceNodeConfig
from services.disturbance.node import run as run_disturbance
from tests.helpers import feedback, free_port, rc_hil, setpoint

KEYS = RigKeys("bench")
WAIT_S = 5.0  # generous bound for one frame on 2 shared cores; frames arrive in well under 10 ms


class Peer:
    """Fake emulator + trajectory on a bus: publish frames, receive the node's commands and health."""

    def __init__(self, bus: InprocBus, axis: Axis) -> None:
        self.feedback = bus.publisher(KEYS.feedback(axis), StreamClass.CONTROL)
        self.setpoint = bus.publisher(KEYS.setpoint(axis), StreamClass.CONTROL)
        self.commands = bus.inbox([KEYS.command(axis)])
        self.health = bus.inbox([KEYS.all_health()])

    def command(self, seq: int) -> DriveCommand:
        """The command answering feedback ``seq`` (extra answers to re-sent earlier samples skipped)."""
        deadline = time.monotonic() + WAIT_S
        while True:
            message = self.commands.recv(max(deadline - time.monotonic(), 0.0))
            assert message is not None, f"no command for seq {seq} within the bound"
            command = DriveCommand.decode(message.payload)
            if command.seq >= seq:
                assert command.seq == seq
                return command

    def wait_health(self, service: str, predicate: Callable[[HealthFrame], bool]) -> HealthFrame:
        """The first health frame of ``service`` that satisfies ``predicate`` (bounded wait)."""
        deadline = time.monotonic() + WAIT_S
        seen = None
        while time.monotonic() < deadline:
            message = self.health.recv(0.1)
            if message is None:
                continue
            frame = HealthFrame.decode(message.payload)
            if frame.service == service:
                seen = frame
                if predicate(frame):
                    return frame
        raise AssertionError(f"no matching health frame of {service}; last seen: {seen}")


@pytest.fixture
def network() -> Iterator[InprocNetwork]:
    yield InprocNetwork()


def start(target, config, network: InprocNetwork) -> tuple[threading.Thread, StopFlag]:
    bus = InprocBus("bench", network)
    stop = StopFlag()
    thread = threading.Thread(
        target=target,
        args=(config,),
        kwargs={"bus": bus, "stop": stop, "install_signals": False, "health_period_s": 0.05},
        daemon=True,
    )
    thread.start()
    return thread, stop


def handshake(peer: Peer, with_setpoint: bool) -> DriveCommand:
    """Feedback 0 (and set-point 0) until the node answers: it subscribes just after going alive."""
    deadline = time.monotonic() + WAIT_S
    while True:
        if with_setpoint:
            peer.setpoint.put(setpoint(0, 0.0).encode())
        peer.feedback.put(feedback(0, 0).encode())
        message = peer.commands.recv(0.02)
        if message is not None:
            return DriveCommand.decode(message.payload)
        assert time.monotonic() < deadline, "the node never answered"


def test_lockstep_controller_pairs_each_feedback_with_its_setpoint(network: InprocNetwork) -> None:
    config = ControllerNodeConfig(node=NodeOptions(), lockstep=True, lockstep_timeout_s=WAIT_S)
    thread, stop = start(run_controller, config, network)
    peer = Peer(InprocBus("bench", network), Axis.A)
    reference = PositionController(ControllerConfig())
    try:
        reference.offer_setpoint(setpoint(0, 0.0))
        assert handshake(peer, with_setpoint=True) == reference.step(feedback(0, 0))
        for k in range(1, 30):
            fb = feedback(k, 1000 + k)
            sp = setpoint(k, 0.002 + 1e-5 * k)
            reference.offer_setpoint(sp)
            expected = reference.step(fb)
            peer.feedback.put(fb.encode())
            # The set-point comes after the feedback: lockstep must wait for it, not use the old one.
            time.sleep(0.002 if k % 5 == 0 else 0.0)
            peer.setpoint.put(sp.encode())
            assert peer.command(k) == expected
        health = peer.wait_health("controller", lambda h: h.counters["steps"] == 30)
        assert health.counters["setpoints_exact"] == 30
        assert health.counters["late_inputs"] == 0 and health.counters["lockstep_timeouts"] == 0
        stop.set("test")
        peer.wait_health("controller", lambda h: h.status == "stopping")
        # Shutdown: the next feedback is answered with a quick stop, until the drive reports it.
        peer.feedback.put(feedback(30, 1030).encode())
        command = peer.command(30)
        assert command.seq == 30 and command.demand_current_ma == 0
        assert not command.control_word & ControlWord.QUICK_STOP_N
        peer.feedback.put(feedback(31, 1030, DriveState.QUICK_STOP).encode())
        peer.command(31)
        thread.join(WAIT_S)
        assert not thread.is_alive()
    finally:
        stop.set("cleanup")
        thread.join(WAIT_S)


def test_realtime_controller_counts_stale_setpoints_and_rejects_garbage(network: InprocNetwork) -> None:
    thread, stop = start(run_controller, ControllerNodeConfig(), network)
    peer = Peer(InprocBus("bench", network), Axis.A)
    try:
        assert handshake(peer, with_setpoint=True).seq == 0
        peer.feedback.put(b"\x93not a frame")
        for k in range(1, 6):  # no further set-points: set-point 0 is held and counted stale
            peer.feedback.put(feedback(k, 0).encode())
            assert peer.command(k).seq == k
        # A re-sent sample is answered again with the same command, the core is not stepped twice.
        peer.feedback.put(feedback(5, 0).encode())
        again = DriveCommand.decode(peer.commands.recv(WAIT_S).payload)
        assert again.seq == 5
        health = peer.wait_health("controller", lambda h: h.counters["steps"] == 6)
        assert health.counters["feedback_duplicates"] >= 1
        assert health.counters["rejected_frames"] == 1
        assert health.counters["setpoints_exact"] == 1 and health.counters["late_inputs"] == 5
    finally:
        stop.set("test")
        thread.join(WAIT_S)
    assert not thread.is_alive()


def test_disturbance_node_answers_drive_b_with_the_spring_force(network: InprocNetwork) -> None:
    thread, stop = start(run_disturbance, DisturbanceNodeConfig(), network)
    peer = Peer(InprocBus("bench", network), Axis.B)
    reference = DisturbanceService()
    try:
        assert handshake(peer, with_setpoint=False) == reference.step(feedback(0, 0))
        for k in range(1, 20):
            fb = feedback(k, 10_000 + 20 * k)
            peer.feedback.put(fb.encode())
            assert peer.command(k) == reference.step(fb)
        assert reference.last_force_n < 0.0  # displaced to +q and moving to +q: pushed back
        peer.wait_health("disturbance", lambda h: h.counters["steps"] == 20)
        stop.set("test")
        peer.wait_health("disturbance", lambda h: h.status == "stopping")
        peer.feedback.put(feedback(20, 10_400).encode())
        assert not peer.command(20).control_word & ControlWord.QUICK_STOP_N
        peer.feedback.put(feedback(21, 10_400, DriveState.QUICK_STOP).encode())
        peer.command(21)
        thread.join(WAIT_S)
        assert not thread.is_alive()
    finally:
        stop.set("cleanup")
        thread.join(WAIT_S)


# -- real processes over Zenoh ------------------------------------------------------------------------


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


def test_check_config_prints_effective_configuration() -> None:
    out = rc_hil("controller", "--check-config", "--position-gain", "70", "--mode", "lockstep", check=True)
    config = json.loads(out.stdout)
    assert config["controller"]["position_gain_1_s"] == 70.0 and config["mode"] == "lockstep"
    assert config["controller"]["integral_enabled"] is False
    # The launcher's spelling: --ts in seconds and a --lockstep flag.
    out = rc_hil("controller", "--check-config", "--ts", "0.001", "--lockstep", check=True)
    config = json.loads(out.stdout)
    assert config["controller"]["period_ns"] == 1_000_000 and config["mode"] == "lockstep"
    out = rc_hil("disturbance", "--check-config", "--load", "constant", "--force", "-3", check=True)
    assert json.loads(out.stdout)["disturbance"]["load"] == {"model": "ConstantForce", "value_n": -3.0}
    bad = rc_hil("controller", "--check-config", "--velocity-gain", "-1")
    assert bad.returncode != 0 and "velocity_gain_a_s_per_m" in bad.stderr


@pytest.mark.multiprocess
def test_nodes_as_processes_over_zenoh_answer_a_fake_emulator_and_exit_on_sigterm() -> None:
    import zenoh  # only this test needs a real session

    from protocols import router as zenoh_router
    from protocols.session import resolve_settings, zenoh_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh_router.open_router(zenoh_router.RouterSettings.from_cli([endpoint]))
    procs: list[subprocess.Popen] = []
    session = None
    try:
        env = {**os.environ, "RC_HIL_CONNECT": endpoint}
        for service in ("controller", "disturbance"):
            procs.append(
                subprocess.Popen(
                    _cli(service, "--zenoh-mode", "client"),
                    env=env,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                )
            )
        session = zenoh.open(zenoh_config(resolve_settings(connect=[endpoint], mode="client", env={})))
        got: dict[str, list[DriveCommand]] = {"A": [], "B": []}
        arrived = threading.Condition()

        def on_command(sample: zenoh.Sample) -> None:
            axis = "A" if str(sample.key_expr) == KEYS.command(Axis.A) else "B"
            with arrived:
                got[axis].append(DriveCommand.decode(bytes(sample.payload)))
                arrived.notify_all()

        subs = [session.declare_subscriber(KEYS.command(axis), on_command) for axis in (Axis.A, Axis.B)]
        # Wait until both services hold their liveliness tokens (they are subscribed by then).
        deadline = time.monotonic() + 30.0
        while True:
            alive = {
                str(r.ok.key_expr) for r in session.liveliness().get(KEYS.all_health(), timeout=1.0) if r.ok
            }
            if {KEYS.health("controller"), KEYS.health("disturbance")} <= alive:
                break
            assert time.monotonic() < deadline, f"services not alive: {alive}"
            assert all(p.poll() is None for p in procs), "a service exited before going alive"
        pub_fb = {axis: session.declare_publisher(KEYS.feedback(axis)) for axis in (Axis.A, Axis.B)}
        pub_sp = session.declare_publisher(KEYS.setpoint(Axis.A))
        # The services subscribe just after going alive: repeat sample 0 until both answered it.
        deadline = time.monotonic() + 30.0
        while True:
            pub_sp.put(setpoint(0, 0.001).encode())
            for axis in (Axis.A, Axis.B):
                pub_fb[axis].put(feedback(0, 0).encode())
            with arrived:
                if arrived.wait_for(lambda: got["A"] and got["B"], timeout=0.05):
                    break
            assert time.monotonic() < deadline, "the services never answered"
        for k in range(1, 10):
            pub_sp.put(setpoint(k, 0.001).encode())
            for axis in (Axis.A, Axis.B):
                pub_fb[axis].put(feedback(k, 0).encode())
            with arrived:
                assert arrived.wait_for(
                    lambda k=k: all(got[a] and got[a][-1].seq >= k for a in "AB"), timeout=WAIT_S
                )
        for axis in ("A", "B"):  # sample 0 may have been answered more than once (handshake)
            seqs = [c.seq for c in got[axis]]
            assert seqs == sorted(seqs) and sorted(set(seqs)) == list(range(10))
        # Toward the 1 mm set-point. Not the handshake's sample 0: its first copy may reach the controller
        # before the router knows the controller's set-point subscription, and without a set-point the
        # controller holds the axis (no current).
        answers = [c for c in got["A"] if c.seq > 0]
        assert all(c.demand_current_ma > 0 for c in answers), answers
        signalled = time.time()
        for proc in procs:
            proc.send_signal(signal.SIGTERM)
        for proc in procs:
            _, stderr = proc.communicate(timeout=10.0)
            assert proc.returncode == 0, stderr
            # Contract: the node has quick-stopped and closed its session within 2 s of the signal (the
            # log line's time stamp); the interpreter's own exit after that is not the node's to bound.
            closed = [line for line in stderr.splitlines() if "session closed" in line]
            assert closed, stderr
            assert float(closed[-1].split()[0]) - signalled < 2.0, stderr
        for sub in subs:
            sub.undeclare()
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
            proc.communicate(timeout=5.0)
        if session is not None:
            session.close()
        router.close()


class _CountingInbox:
    """An inbox that counts the calls to ``recv`` that found nothing (the set-point inbox's empty polls)."""

    def __init__(self, inbox: Inbox) -> None:
        self._inbox = inbox
        self.empty_polls = 0

    def recv(self, timeout_s: float | None) -> Message | None:
        message = self._inbox.recv(timeout_s)
        if message is None:
            self.empty_polls += 1
        return message

    def drain(self) -> list[Message]:
        return self._inbox.drain()

    def close(self) -> None:
        self._inbox.close()


class _SetpointCountingBus(InprocBus):
    """An in-memory bus whose set-point inbox counts its polls."""

    setpoints: _CountingInbox | None = None

    def inbox(self, keys: Sequence[str]) -> Inbox:
        inbox = super().inbox(keys)
        if list(keys) == [KEYS.setpoint(Axis.A)]:
            self.setpoints = _CountingInbox(inbox)
            return self.setpoints
        return inbox


def test_set_points_held_far_ahead_are_not_polled_after_every_answer(network: InprocNetwork) -> None:
    """The inbox is polled again once the set-points held reach less than
    ``SETPOINT_POLL_AHEAD_SAMPLES`` past the answered sample, and every sample still gets its own."""
    bus = _SetpointCountingBus("bench", network)
    stop = StopFlag()
    config = ControllerNodeConfig(node=NodeOptions())
    thread = threading.Thread(
        target=run_controller,
        args=(config,),
        kwargs={"bus": bus, "stop": stop, "install_signals": False, "health_period_s": 0.05},
        daemon=True,
    )
    thread.start()
    peer = Peer(InprocBus("bench", network), Axis.A)
    try:
        handshake(peer, with_setpoint=True)
        ahead = SETPOINT_POLL_AHEAD_SAMPLES
        for k in range(1, 2 * ahead + 1):
            peer.setpoint.put(setpoint(k, 0.001).encode())
        assert bus.setpoints is not None
        time.sleep(0.05)  # all of them queued before the first answer takes them
        empty_before = bus.setpoints.empty_polls
        for k in range(1, ahead):
            peer.feedback.put(feedback(k, 0).encode())
            peer.command(k)
        empty_while_far_ahead = bus.setpoints.empty_polls - empty_before
        # Held up to 2 * ahead: from sample `ahead` on, the lead is short and every answer polls again.
        for k in range(2 * ahead + 1, 3 * ahead + 1):
            peer.setpoint.put(setpoint(k, 0.001).encode())
        for k in range(ahead, 3 * ahead):
            peer.feedback.put(feedback(k, 0).encode())
            peer.command(k)
        health = peer.wait_health("controller", lambda h: h.counters["steps"] == 3 * ahead)
    finally:
        stop.set("test")
        thread.join(timeout=10.0)
    # The first answer takes the whole queue; after that an empty poll per answer would be ~100 (an
    # idle wait of the controller, 50 ms without feedback on a slow box, polls once too).
    assert empty_while_far_ahead <= 10
    assert health.counters["setpoints_exact"] == 3 * ahead, health.counters
    assert health.counters["late_inputs"] == 0 and health.counters["missing_inputs"] == 0
