"""Node run-loop helpers over the in-memory bus: health, liveliness, counters, signals, closing."""

import os
import signal
import time

import pytest

from protocols import HealthFrame, HealthStatus, RigKeys
from protocols.bus import InprocBus, InprocNetwork
from protocols.node import Counters, Figures, NodeOptions, StopFlag, TotalsMirror, run_node


def health_frames(inbox: object, until: float) -> list[HealthFrame]:
    frames = []
    while time.monotonic() < until:
        message = inbox.recv(0.01)  # type: ignore[attr-defined]
        if message is not None:
            frames.append(HealthFrame.decode(message.payload))
    return frames


def test_run_node_publishes_health_declares_liveliness_and_says_stopping() -> None:
    network = InprocNetwork()
    observer = InprocBus(network=network)
    health = observer.inbox([RigKeys().health("demo")])
    bus = InprocBus(network=network)
    with run_node("demo", NodeOptions(), bus=bus, health_period_s=0.02, install_signals=False) as node:
        assert observer.alive_services() == {"demo"}
        node.counters.add("frames_in", 3)
        node.figures.set("latency_p50_us", 12.5)
        first = HealthFrame.decode(health.recv(1.0).payload)  # type: ignore[union-attr]
        assert first.status == HealthStatus.RUNNING and first.service == "demo" and first.pid == os.getpid()
        periodic = health_frames(health, time.monotonic() + 0.2)
        assert len(periodic) >= 3
        assert periodic[-1].counters["frames_in"] == 3
        assert periodic[-1].figures == {"latency_p50_us": 12.5}
    last = health_frames(health, time.monotonic() + 0.05)[-1]
    assert last.status == HealthStatus.STOPPING
    assert observer.alive_services() == set()
    assert not bus.closed  # a bus passed in belongs to the caller


def test_owned_bus_is_closed_when_the_body_raises() -> None:
    opened: list[InprocBus] = []

    def open_bus(options: NodeOptions) -> InprocBus:
        opened.append(InprocBus(options.rig))
        return opened[-1]

    with pytest.raises(RuntimeError, match="boom"), run_node("demo", NodeOptions(), open_bus=open_bus):
        raise RuntimeError("boom")
    assert opened[0].closed


def test_sigterm_sets_the_stop_flag_and_handlers_are_restored() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with run_node("demo", NodeOptions(), open_bus=lambda o: InprocBus()) as node:
        assert not node.stop
        os.kill(os.getpid(), signal.SIGTERM)
        assert node.stop.wait(2.0)
        assert node.stop.reason == "SIGTERM"
    assert signal.getsignal(signal.SIGTERM) is before


def test_external_stop_flag_ends_a_node_loop() -> None:
    stop = StopFlag()
    options = NodeOptions()
    with InprocBus() as bus, run_node("demo", options, bus=bus, stop=stop, install_signals=False) as node:
        inbox = bus.inbox([node.keys.feedback("A")])
        stop.set("test")
        loops = 0
        while not node.stop:
            inbox.recv(0.1)
            loops += 1
        assert loops == 0


def test_counters_refuse_undeclared_names_and_negative_steps() -> None:
    counters = Counters("stale_setpoints")
    counters.add("frames_in")
    counters.add("stale_setpoints", 2)
    assert counters.snapshot() == {
        "frames_in": 1,
        "frames_out": 0,
        "rejected_frames": 0,
        "late_inputs": 0,
        "missing_inputs": 0,
        "stale_setpoints": 2,
    }
    with pytest.raises(ValueError, match="frames_inn"):
        counters.add("frames_inn")
    with pytest.raises(ValueError, match="n must be"):
        counters.add("frames_in", -1)
    with pytest.raises(ValueError, match="finite"):
        Figures().set("x_us", float("nan"))


def test_node_options_validate_and_print_effective_config() -> None:
    options = NodeOptions.from_cli("rig1", ["tcp/127.0.0.1:7500"], None, "peer")
    assert options.to_dict(env={}) == {
        "rig": "rig1",
        "zenoh": {"mode": "peer", "connect": ["tcp/127.0.0.1:7500"], "listen": ["tcp/127.0.0.1:0"]},
        "rt_priority": "off",
        "router_loss_stop_s": None,
    }
    with pytest.raises(ValueError, match=r"^rt_priority"):
        NodeOptions.from_cli("rig1", rt_priority="realtime")
    with pytest.raises(ValueError, match=r"^rig"):
        NodeOptions.from_cli("bad/rig")
    with pytest.raises(ValueError, match=r"^connect"):
        NodeOptions.from_cli("rig1", ["nonsense"])
    with pytest.raises(ValueError, match=r"^service"):
        run_node("a*b", NodeOptions()).__enter__()


def test_totals_mirror_adds_only_the_growth_of_each_total() -> None:
    counters = Counters("late_a", "stale_a")
    mirror = TotalsMirror(counters)
    assert mirror.update({"late_a": 3, "stale_a": 0}) == {"late_a": 3}
    assert mirror.update({"late_a": 5, "stale_a": 2}) == {"late_a": 2, "stale_a": 2}
    assert mirror.update({"late_a": 1, "stale_a": 2}) == {}  # went down (a restored state): new base
    assert mirror.update({"late_a": 4, "stale_a": 2}) == {"late_a": 3}
    assert (counters["late_a"], counters["stale_a"]) == (8, 2)
