"""The emulator node: lockstep and real-time pacing, in process (InprocBus) and over real Zenoh."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from plant_emulator import realtime_loop
from plant_emulator.cli import build_config
from plant_emulator.config import ConfigError, EmulatorConfig, TimingConfig
from plant_emulator.emulator import PlantEmulator
from plant_emulator.loop import DriveLoop
from plant_emulator.node import EmulatorNodeConfig, TimingMode, main
from protocols.bus import Bus, Inbox, InprocBus, InprocNetwork, StreamClass
from protocols.frames import DriveCommand, DriveFeedback, DriveState, ErrorCode, HealthFrame, decode_any
from protocols.keys import Axis, RigKeys
from protocols.node import StopFlag
from protocols.realtime import EMULATOR_COMPUTE_STEP_DOWN, REALTIME_OFFSETS
from protocols.router import RouterSettings, open_router
from protocols.session import resolve_settings
from protocols.zenoh_bus import ZenohBus
from services.drive.sequencer import DriveSequencer
from tests.helpers import free_port, rc_hil

KEYS = RigKeys("bench")
ROOT = Path(__file__).resolve().parents[1]


class BenchPeer:
    """Deterministic stand-in for controller (A: PD to 50 mm) and load (B: the paper's spring-damper)."""

    def __init__(self, period_s: float = 500e-6, silent_after: int | None = None) -> None:
        self.period_s = period_s
        self.silent_after = silent_after
        self.sequencers = {Axis.A: DriveSequencer(), Axis.B: DriveSequencer()}
        self.previous_m = 0.0
        self.answers: dict[int, tuple[DriveCommand, DriveCommand]] = {}

    def answer(self, fa: DriveFeedback, fb: DriveFeedback) -> tuple[DriveCommand, DriveCommand] | None:
        if self.silent_after is not None and fa.seq >= self.silent_after:
            return None
        if fa.seq in self.answers:  # a repeated feedback gets the same answer
            return self.answers[fa.seq]
        q_m = fa.position_counts * 1e-6
        v_m_s = (q_m - self.previous_m) / self.period_s
        self.previous_m = q_m
        force_a = 400.0 * (0.05 - q_m) - 20.0 * v_m_s
        force_b = -500.0 * q_m - 100.0 * v_m_s
        commands = []
        for axis, frame, force in ((Axis.A, fa, force_a), (Axis.B, fb, force_b)):
            word = self.sequencers[axis].control_word(frame.state)
            current = round(force / 17.0 * 1000) if DriveSequencer.current_allowed(frame.state) else 0
            commands.append(DriveCommand(frame.seq, word, current, None))
        pair = (commands[0], commands[1])
        self.answers[fa.seq] = pair
        return pair


def serve(bus: Bus, peer: BenchPeer, last_seq: int, timeout_s: float) -> dict[int, tuple[bytes, bytes]]:
    """Answer feedback pairs until feedback ``last_seq`` arrived; return the raw stream by seq."""
    inbox = bus.inbox([KEYS.feedback(Axis.A), KEYS.feedback(Axis.B)])
    pub = {axis: bus.publisher(KEYS.command(axis), StreamClass.CONTROL) for axis in (Axis.A, Axis.B)}
    raw: dict[int, dict[Axis, bytes]] = {}
    stream: dict[int, tuple[bytes, bytes]] = {}
    end = time.monotonic() + timeout_s
    try:
        while last_seq not in stream and time.monotonic() < end:
            message = inbox.recv(0.5)
            if message is None:
                continue
            axis = Axis.A if message.key == KEYS.feedback(Axis.A) else Axis.B
            frame = DriveFeedback.decode(message.payload)
            seen = raw.setdefault(frame.seq, {})
            if axis in seen:
                assert seen[axis] == message.payload, "a re-published sample must be identical"
            seen[axis] = message.payload
            # Either frame of a pair may come first: a poll of the two FIFOs can find A's empty and B's
            # filled when both arrive during it (answering on B only left pairs unanswered for good).
            if len(seen) == 2:
                stream[frame.seq] = (seen[Axis.A], seen[Axis.B])
                pair = peer.answer(DriveFeedback.decode(seen[Axis.A]), DriveFeedback.decode(seen[Axis.B]))
                if pair is not None:
                    pub[Axis.A].put(pair[0].encode())
                    pub[Axis.B].put(pair[1].encode())
    finally:
        inbox.close()
    return stream


def run_in_thread(config: EmulatorNodeConfig, bus: Bus, stop: StopFlag) -> threading.Thread:
    thread = threading.Thread(
        target=main, args=(config,), kwargs={"bus": bus, "stop": stop, "print_summary": False}, daemon=True
    )
    thread.start()
    return thread


def last_health(inbox: Inbox) -> HealthFrame | None:
    frame = None
    while (message := inbox.recv(0.0)) is not None:
        decoded = decode_any(message.payload)
        if isinstance(decoded, HealthFrame):
            frame = decoded
    return frame


def test_lockstep_in_process_runs_the_closed_loop_and_counts_timeouts_without_hanging() -> None:
    network = InprocNetwork()
    emulator_bus, peer_bus = InprocBus(network=network), InprocBus(network=network)
    health = peer_bus.inbox([KEYS.health("emulator")])
    # 50 ms: long enough that a busy CI box answers every sample before 300 in time, short enough that
    # the 99 silent samples take ~5 s.
    timing = TimingConfig(lockstep_timeout_s=0.05)
    config = EmulatorNodeConfig(
        emulator=EmulatorConfig(timing=timing), mode=TimingMode.LOCKSTEP, samples=400, health_period_s=0.05
    )
    stop = StopFlag()
    peer = BenchPeer(silent_after=300)
    thread = run_in_thread(config, emulator_bus, stop)
    try:
        stream = serve(peer_bus, peer, last_seq=399, timeout_s=30.0)
        thread.join(timeout=10.0)
        assert not thread.is_alive(), "lockstep must end after its samples even with a silent peer"
    finally:
        stop.set()
        thread.join(timeout=5.0)
    frames = {seq: DriveFeedback.decode(a) for seq, (a, _) in stream.items()}
    assert sorted(frames) == list(range(400))
    assert frames[250].state == DriveState.OPERATION_ENABLED
    assert frames[250].position_counts > 10_000, "the PD peer moves the axis towards 50 mm"
    # Silent from 300 on: every later sample times out, and the watchdog (20 samples) faults drive A.
    assert frames[330].state == DriveState.ERROR and frames[330].error_code == ErrorCode.COMMAND_WATCHDOG
    final = last_health(health)
    assert final is not None and final.status == "stopping"
    # Samples 300..398 wait and time out (399 is the last: nothing waits after it). A peer answer that a
    # starved box delays past the limit is a timeout too, so a handful more are possible, never fewer.
    timeouts = final.counters["lockstep_timeouts"]
    assert 399 - 300 <= timeouts <= 399 - 300 + 3
    assert final.counters["samples"] == 400
    assert 2 * (399 - 300) <= final.counters["missing_inputs"] <= 2 * timeouts
    assert final.figures["latency_p50_us"] > 0


def test_realtime_in_process_stops_on_request_and_reports_timing() -> None:
    network = InprocNetwork()
    emulator_bus, observer = InprocBus(network=network), InprocBus(network=network)
    health = observer.inbox([KEYS.health("emulator")])
    feedback = observer.inbox([KEYS.feedback(Axis.A)])
    stop = StopFlag()
    thread = run_in_thread(EmulatorNodeConfig(health_period_s=0.1), emulator_bus, stop)
    try:
        assert feedback.recv(10.0) is not None
        time.sleep(0.3)  # let it run a few hundred samples (no event marks "enough samples")
        stopped_at = time.monotonic()
        stop.set()
        thread.join(timeout=2.0)
        assert not thread.is_alive() and time.monotonic() - stopped_at < 2.0
    finally:
        stop.set()
        thread.join(timeout=5.0)
    final = last_health(health)
    assert final is not None
    assert final.counters["samples"] > 100
    for name in ("jitter_p50_us", "jitter_p99_us", "jitter_max_us", "period_mean_us"):
        assert name in final.figures
    assert final.figures["jitter_p50_us"] <= final.figures["jitter_p99_us"] <= final.figures["jitter_max_us"]


def test_under_sched_fifo_the_emulator_publishes_at_its_priority_and_computes_below_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The feedback leaves at the emulator's own priority; decoding and the next sample's step run at the
    trajectory's level, under the controller and the disturbance answering that feedback."""
    own = REALTIME_OFFSETS["emulator"] + 10
    priority = [own]  # this thread's SCHED_FIFO priority, as the loop sets it
    events: list[tuple[str, int]] = []
    monkeypatch.setattr(realtime_loop.os, "sched_getscheduler", lambda pid: os.SCHED_FIFO)
    monkeypatch.setattr(realtime_loop.os, "sched_getparam", lambda pid: os.sched_param(own))
    monkeypatch.setattr(
        realtime_loop.os, "sched_setparam", lambda pid, param: priority.__setitem__(0, param.sched_priority)
    )
    publish, advance = DriveLoop.publish, DriveLoop.advance

    def logged_publish(self: DriveLoop, t_ns: int) -> Any:
        events.append(("publish", priority[0]))
        return publish(self, t_ns)

    def logged_advance(self: DriveLoop, feedback: Any) -> None:
        events.append(("advance", priority[0]))
        advance(self, feedback)

    monkeypatch.setattr(DriveLoop, "publish", logged_publish)
    monkeypatch.setattr(DriveLoop, "advance", logged_advance)
    stop = StopFlag()
    thread = run_in_thread(EmulatorNodeConfig(samples=200), InprocBus(network=InprocNetwork()), stop)
    thread.join(timeout=10.0)
    stop.set()
    assert not thread.is_alive()
    assert [name for name, _ in events] == ["publish", "advance"] * 200
    computing = own - EMULATOR_COMPUTE_STEP_DOWN
    assert computing == REALTIME_OFFSETS["trajectory"] + 10 < REALTIME_OFFSETS["controller"] + 10
    assert {p for name, p in events if name == "publish"} == {own}
    assert {p for name, p in events if name == "advance"} == {computing}
    assert priority == [own], "back up before it sleeps, so it wakes on time"


def test_cli_options_are_validated_naming_the_parameter(tmp_path: Path) -> None:
    config = build_config(mode="lockstep", ts_s=0.001, duration_s=1.0)
    assert config.samples == 1000 and config.emulator.period_ns == 1_000_000
    with pytest.raises(ConfigError, match="mode"):
        build_config(mode="fast")
    with pytest.raises(ConfigError, match="samples/duration"):
        build_config(samples=10, duration_s=1.0)
    with pytest.raises(ConfigError, match="ts"):
        build_config(ts_s=-1.0)
    toml = tmp_path / "emu.toml"
    toml.write_text("[drive_a]\nwatchdog_samples = 3\n[bogus]\n")
    with pytest.raises(ConfigError, match="bogus"):
        build_config(config_file=toml)


def test_check_config_prints_the_effective_configuration(tmp_path: Path) -> None:
    toml = tmp_path / "emu.toml"
    toml.write_text("period_ns = 250000\n[axis]\nmoving_mass_kg = 1.5\n")
    result = rc_hil("emulator", "--check-config", "--config", str(toml), cwd=ROOT)
    assert result.returncode == 0, result.stderr
    printed = json.loads(result.stdout)
    assert printed["emulator"]["period_ns"] == 250_000
    assert printed["emulator"]["axis"]["moving_mass_kg"] == 1.5
    assert printed["mode"] == "realtime" and printed["samples"] is None
    bad = rc_hil("emulator", "--check-config", "--mode", "warp", cwd=ROOT)
    assert bad.returncode != 0 and "mode" in bad.stderr


# ---------------------------------------------------------------------------------------------------------
# Over real Zenoh: an embedded router on a random port, the emulator as a separate process.


@pytest.fixture
def router_endpoint() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(RouterSettings((endpoint,)))
    try:
        yield endpoint
    finally:
        router.close()


def start_emulator(endpoint: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", "emulator", "--connect", endpoint, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )


def finish(process: subprocess.Popen[str], timeout_s: float) -> tuple[int, str, str]:
    try:
        out, err = process.communicate(timeout=timeout_s)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    return process.returncode, out, err


@pytest.mark.multiprocess
def test_two_lockstep_runs_over_zenoh_give_identical_feedback_streams(router_endpoint: str) -> None:
    samples = 600
    streams = []
    with ZenohBus.open(resolve_settings([router_endpoint]), "bench") as bus:
        for _ in range(2):
            process = start_emulator(router_endpoint, "--mode", "lockstep", "--samples", str(samples))
            try:
                stream = serve(bus, BenchPeer(), last_seq=samples - 1, timeout_s=60.0)
            finally:
                code, out, err = finish(process, 30.0)
            assert code == 0, err
            summary = json.loads(out.strip().splitlines()[-1])
            assert summary["counters"]["lockstep_timeouts"] == 0
            assert summary["counters"]["samples"] == samples
            streams.append([stream[seq] for seq in range(samples)])
    assert streams[0] == streams[1]
    last = DriveFeedback.decode(streams[0][-1][0])
    assert last.state == DriveState.OPERATION_ENABLED and last.position_counts > 10_000


@pytest.mark.multiprocess
def test_realtime_schedule_does_not_drift_over_10000_samples(router_endpoint: str) -> None:
    samples = 10_000
    period_s = 500e-6
    arrivals: list[tuple[int, int, int]] = []  # seq, time stamp, arrival
    with ZenohBus.open(resolve_settings([router_endpoint]), "bench") as bus:
        inbox = bus.inbox([KEYS.feedback(Axis.A)])
        process = start_emulator(router_endpoint, "--mode", "realtime", "--samples", str(samples))
        try:
            end = time.monotonic() + 60.0
            while time.monotonic() < end:
                message = inbox.recv(0.5)
                if message is None:
                    if process.poll() is not None:
                        break
                    continue
                frame = DriveFeedback.decode(message.payload)
                arrivals.append((frame.seq, frame.timestamp_ns, time.monotonic_ns()))
                if arrivals[-1][0] == samples - 1:
                    break
        finally:
            code, out, err = finish(process, 30.0)
    assert code == 0, err
    seqs = np.array([s for s, _, _ in arrivals], dtype=float)
    stamps_ns = np.array([t for _, t, _ in arrivals], dtype=np.int64)
    times_s = np.array([t for _, _, t in arrivals], dtype=float) / 1e9
    assert len(seqs) > 0.99 * samples and seqs[-1] == samples - 1
    # The time stamps are the grid k·Ts, moved back by whole periods where the emulator itself stalled
    # (its schedule slips instead of bursting: plant_emulator.realtime_loop), summed in ``slipped_us``.
    summary = json.loads(out.strip().splitlines()[-1])
    period_ns = round(period_s * 1e9)
    slips_ns = (stamps_ns - stamps_ns[0]) - (seqs.astype(np.int64) - seqs[0].astype(np.int64)) * period_ns
    assert np.all(slips_ns % period_ns == 0) and np.all(np.diff(slips_ns) >= 0)
    assert slips_ns[-1] / 1e3 <= summary["figures"].get("slipped_us", 0.0)
    # Drift = how far the arrivals moved against the time stamps between the first and the last 1000
    # samples. Lateness is one-sided (a stall of this busy 2-core box only ever delays frames), so the
    # frames that left on time are the low percentile of each window's offsets. A loop timed from its
    # previous wake-up would add its wake-up latency every sample: tens of percent.
    offsets_s = times_s - stamps_ns / 1e9
    head, tail = slice(0, 1000), slice(-1000, None)
    drift_s = np.percentile(offsets_s[tail], 10) - np.percentile(offsets_s[head], 10)
    span = np.median(seqs[tail]) - np.median(seqs[head])
    mean_period_s = period_s + drift_s / span
    assert abs(mean_period_s - period_s) / period_s < 1e-3, f"mean period {mean_period_s * 1e6:.3f} us"
    assert summary["counters"]["samples"] == samples
    assert summary["figures"]["period_mean_us"] > 0
    print(f"realtime: mean period {mean_period_s * 1e6:.3f} us, figures {summary['figures']}")


@pytest.mark.multiprocess
def test_sigterm_ends_the_emulator_with_status_0_within_2_s(router_endpoint: str) -> None:
    with ZenohBus.open(resolve_settings([router_endpoint]), "bench") as bus:
        inbox = bus.inbox([KEYS.feedback(Axis.A)])
        process = start_emulator(router_endpoint)  # real time, no --samples: runs until stopped
        try:
            assert inbox.recv(30.0) is not None, "the emulator publishes feedback"
            signalled = time.monotonic()
            os.kill(process.pid, signal.SIGTERM)
            code, _, err = finish(process, 10.0)
            assert time.monotonic() - signalled < 2.0
        finally:
            if process.poll() is None:
                process.kill()
                process.communicate()
    assert code == 0, err


def test_recent_timing_figures_cover_only_the_last_health_period() -> None:
    from plant_emulator.loop import DriveLoop
    from plant_emulator.node import EXTRA_COUNTERS, SERVICE
    from protocols.node import Counters, NodeOptions, run_node

    bus = InprocBus(network=InprocNetwork())
    counters = Counters(*EXTRA_COUNTERS)
    with run_node(SERVICE, NodeOptions(), bus=bus, counters=counters, install_signals=False) as node:
        loop = DriveLoop(EmulatorNodeConfig(), node)
        try:
            for k, lateness_ns in enumerate((5_000,) * 99 + (900_000,)):
                loop.note_wake(1_000_000 + lateness_ns, 1_000_000, k)
            loop.publish_figures()
            first = node.figures.snapshot()
            assert first["jitter_recent_p50_us"] == first["jitter_p50_us"] == 6.0  # upper edge of a 1 us bin
            assert first["jitter_recent_max_us"] == 900.0
            assert first["jitter_max_sample"] == 99, "the longest stall names its sample"

            for k in range(100, 200):  # a calm window after the spike
                loop.note_wake(1_002_000, 1_000_000, k)
            loop.publish_figures()
            second = node.figures.snapshot()
            assert second["jitter_recent_p99_us"] == second["jitter_recent_max_us"] == 2.0  # max-capped
            assert second["jitter_max_us"] == 900.0  # the whole run still holds the spike
            assert second["jitter_max_sample"] == 99

            loop.publish_figures()  # a window with no samples: no recent figure of an older window
            third = node.figures.snapshot()
            assert not any("recent" in name for name in third) and third["jitter_max_us"] == 900.0
        finally:
            loop.close()


class AnsweringNetwork(InprocNetwork):
    """An in-memory network whose peer answers each feedback pair inside the emulator's put of B.

    So the answers to feedback k are always queued before the emulator waits for those to k-1.
    """

    def __init__(self, peer: BenchPeer) -> None:
        super().__init__()
        self.peer = peer
        self.stream: dict[int, tuple[bytes, bytes]] = {}
        self._feedback_a = b""

    def _deliver(self, key: str, payload: bytes) -> None:
        super()._deliver(key, payload)
        if key == KEYS.feedback(Axis.A):
            self._feedback_a = payload
        elif key == KEYS.feedback(Axis.B):
            feedback_a, feedback_b = DriveFeedback.decode(self._feedback_a), DriveFeedback.decode(payload)
            self.stream.setdefault(feedback_b.seq, (self._feedback_a, payload))
            pair = self.peer.answer(feedback_a, feedback_b)
            if pair is not None:
                super()._deliver(KEYS.command(Axis.A), pair[0].encode())
                super()._deliver(KEYS.command(Axis.B), pair[1].encode())


def test_lockstep_with_two_samples_in_flight_gives_the_strict_round_trip_stream() -> None:
    """The emulator publishes feedback k+1 before it waits for the answers to k (they show in k+2).

    Here the answers to the newest feedback are already queued while the emulator waits for the older
    ones: they must wait for their own boundary, neither refused nor applied a sample early. The stream
    must equal the pure emulator stepped one strict round trip at a time with the same peer.
    """
    samples = 300
    network = AnsweringNetwork(BenchPeer())
    emulator_bus, observer = InprocBus(network=network), InprocBus(network=network)
    health = observer.inbox([KEYS.health("emulator")])
    config = EmulatorNodeConfig(mode=TimingMode.LOCKSTEP, samples=samples, health_period_s=0.05)
    stop = StopFlag()
    thread = run_in_thread(config, emulator_bus, stop)
    try:
        thread.join(timeout=30.0)
        assert not thread.is_alive()
    finally:
        stop.set()
        thread.join(timeout=5.0)

    reference = PlantEmulator(config.emulator)
    peer = BenchPeer()
    answers: dict[Axis, list[DriveCommand]] = {Axis.A: [], Axis.B: []}
    period_ns = config.emulator.period_ns
    assert sorted(network.stream) == list(range(samples))
    for seq in range(samples):
        expected = reference.step(answers, seq * period_ns)
        got = network.stream[seq]
        assert (DriveFeedback.decode(got[0]), DriveFeedback.decode(got[1])) == (
            expected[Axis.A],
            expected[Axis.B],
        ), f"sample {seq}"
        pair = peer.answer(expected[Axis.A], expected[Axis.B])
        assert pair is not None
        answers = {Axis.A: [pair[0]], Axis.B: [pair[1]]}
    assert DriveFeedback.decode(network.stream[samples - 1][0]).state == DriveState.OPERATION_ENABLED
    final = last_health(health)
    assert final is not None
    counts = final.counters
    assert counts["lockstep_timeouts"] == 0
    assert counts["missing_inputs"] == 0 and counts["late_inputs"] == 0
    assert counts["rejected_a"] == 0 and counts["rejected_b"] == 0
