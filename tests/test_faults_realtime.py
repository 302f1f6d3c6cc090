"""Real time (issue 17): a slow subscriber can never stall the control path.

The record copies of the control streams travel with ``CongestionControl.DROP``
(:mod:`protocols.zenoh_bus`): a monitor that stops reading loses record batches, counted as gaps, and
never holds back a put of the loop. Real processes over Zenoh on loopback, SCHED_FIFO where permitted
(``--rt-priority auto``, as ``rc-hil up`` deploys the loop), Ts = 2 ms so a loaded CI box keeps time.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest
import zenoh

from benchmarks.run_all import StealMeter
from protocols.frames import DriveState
from protocols.keys import Axis, KeyKind, RigKeys
from protocols.session import resolve_settings, zenoh_config
from services.launcher.run_config import TimingMode
from tests.faults_harness import LOOP_SERVICES, FeedbackRow, Observer, RunHarness
from tests.helpers import host_noise

pytestmark = [pytest.mark.slow, pytest.mark.multiprocess, pytest.mark.timeout(170)]

WAIT_S = 60.0
TS_S = 0.002
STOPPED_S = 2.0


def stopped_for(pid: int, seconds: float, observer: Observer) -> FeedbackRow | None:
    """Stop process ``pid`` (SIGSTOP) for ``seconds``, then resume it; the newest feedback seen by then.

    The stop itself is the fault and lasts this long; nothing is waited for meanwhile.
    """
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
        return observer.latest_feedback()
    finally:
        os.kill(pid, signal.SIGCONT)


def test_a_monitor_stopped_for_two_seconds_faults_no_drive_and_the_recording_accounts_every_sample(
    tmp_path: Path,
) -> None:
    host = StealMeter()
    with RunHarness(
        tmp_path / "run", mode=TimingMode.REALTIME, ts_s=TS_S, knot_span_s=0.1, rt_priority="auto"
    ) as run:
        run.start_router()
        observer = run.observer((KeyKind.FEEDBACK, KeyKind.HEALTH))
        run.start_loop(observer, services=("monitor", *LOOP_SERVICES))
        operating = observer.wait_feedback(
            lambda r: r.seq > 500 and r.state == DriveState.OPERATION_ENABLED, WAIT_S, "a running loop"
        )
        before = observer.wait_health(
            "emulator", lambda h: h.counters["samples"] > operating.seq, WAIT_S, "health before the stop"
        )
        during = stopped_for(run.group.processes["monitor"].pid, STOPPED_S, observer)
        assert during is not None and during.seq >= operating.seq + 0.8 * STOPPED_S / TS_S, (
            "the loop ran on while the monitor was stopped"
        )
        after = observer.wait_feedback(lambda r: r.seq > during.seq + 500, WAIT_S, "samples after it resumed")
        health = observer.wait_health(
            "emulator", lambda h: h.counters["samples"] > after.seq, WAIT_S, "health"
        )
        missed = sum(health.counters[f"missed_{a}"] - before.counters[f"missed_{a}"] for a in "ab")
        slots = 2 * (health.counters["samples"] - before.counters["samples"])
        print("missed slots", missed, "of", slots, "before the stop", before.counters)
        noise = host_noise(host)
        if noise is None:
            for axis in Axis:
                rows = observer.snapshot(
                    lambda o, axis=axis: [r for r in o.feedback[axis] if r.seq >= operating.seq]
                )
                assert rows and all(r.state == DriveState.OPERATION_ENABLED for r in rows), (
                    f"drive {axis} faulted"
                )
            assert health.counters["faults_a"] == health.counters["faults_b"] == 0
            assert missed <= 0.02 * slots, health.counters

        run.stop(["emulator", "trajectory", "controller", "disturbance"])
        run.stop(["monitor"], timeout_s=30.0)
        summary = json.loads((run.out_dir / "summary.json").read_text())
    samples = summary["services"]["emulator"]["samples"]
    for axis in Axis:
        stream = summary["streams"][f"hil/bench/drive/{axis.value}/feedback"]
        # Every sample is either in the recording or counted as a gap (the stop may have cost some).
        assert stream["received"] + stream["gaps"] >= samples - 1, stream
        assert stream["received"] > 0.5 * samples, stream
    if noise is not None:  # the recording's account holds above; the drives' bounds were not measured
        pytest.skip(noise)


def test_a_subscriber_that_never_reads_the_records_cannot_hold_back_the_loop(tmp_path: Path) -> None:
    """A stuck consumer of the record keys, subscribed once the loop runs: its one-slot FIFO is full
    after the first batch, so its session stops reading its links. The loop must keep its schedule and
    fault no drive. (On loopback the links' buffers and the routing through the router absorbed this
    run's ~1 MB of records even with BLOCK on them: this test guards the loop, the DROP choice itself is
    argued in :mod:`protocols.zenoh_bus`.)

    The loop's own account (the emulator's final counters) is the evidence: an observer session stalls
    with the stuck reader (the router forwards to it too), the loop does not. A peer that stops reading
    *before* the others declare themselves stalls Zenoh's declarations to it, whatever the data's QoS,
    so the reader subscribes mid-run, like a monitor stopped mid-run.
    """
    run_s = 12.0
    host = StealMeter()
    with RunHarness(
        tmp_path / "run",
        mode=TimingMode.REALTIME,
        ts_s=TS_S,
        knot_span_s=0.1,
        duration_s=run_s,
        rt_priority="auto",
    ) as run:
        run.start_router()
        observer = run.observer((KeyKind.FEEDBACK,))
        settings = resolve_settings([run.endpoint], None, "peer")
        config = zenoh_config(settings)
        # A small receive buffer, so that the links to the reader fill within the run (loopback TCP
        # buffers are megabytes; the records of 10 s at Ts = 2 ms are ~1 MB).
        config.insert_json5("transport/link/tcp/so_rcvbuf", "4096")
        with zenoh.open(config) as stuck:
            run.start_loop(observer, services=LOOP_SERVICES)
            operating = observer.wait_feedback(
                lambda r: r.seq > 500 and r.state == DriveState.OPERATION_ENABLED, WAIT_S, "a running loop"
            )
            never_read = stuck.declare_subscriber(
                RigKeys(run.config.rig).all_records(), zenoh.handlers.FifoChannel(1)
            )
            # ~10 s of records against a reader that took one message: beyond its buffers.
            code = run.group.wait("emulator", timeout_s=run_s + 30.0)
            assert code == 0, f"the emulator did not finish its {run_s} s on time:\n{run.log('emulator')}"
            assert never_read.try_recv() is not None, "the stuck reader did subscribe to the records"
            final = json.loads(run.log("emulator").strip().splitlines()[-1])
            run.stop(["trajectory", "controller", "disturbance"])
            # Unblock the reader's session so that it can close: drain what the loop left queued.
            while never_read.try_recv() is not None:
                pass
            never_read.undeclare()
    counters = final["counters"]
    assert counters["samples"] == round(run_s / TS_S)
    # A put held back by the stuck reader blocks the drive's cycle for as long as the link stays full
    # (seconds): that shows whatever the host does.
    assert final["figures"]["jitter_max_us"] < 500_000, f"the schedule stalled: {final['figures']}"
    noise = host_noise(host)
    if noise is not None:
        pytest.skip(noise)
    assert counters["faults_a"] == counters["faults_b"] == 0, counters
    after_subscribe = counters["samples"] - operating.seq
    assert counters["missed_a"] + counters["missed_b"] <= 0.01 * 2 * after_subscribe, counters
    assert final["figures"]["jitter_max_us"] < 20_000, "no stall of the schedule"


def test_an_emulator_that_stalls_moves_its_schedule_back_instead_of_bursting(tmp_path: Path) -> None:
    """The emulator stopped for 100 periods resumes at the sample after its last: no burst of samples no
    peer can answer (each a missed command, then the drives' watchdog), its stall summed in
    ``slipped_us``."""
    host = StealMeter()
    stalled_s = 0.2
    with RunHarness(
        tmp_path / "run", mode=TimingMode.REALTIME, ts_s=TS_S, knot_span_s=0.1, rt_priority="auto"
    ) as run:
        run.start_router()
        observer = run.observer((KeyKind.FEEDBACK, KeyKind.HEALTH))
        run.start_loop(observer, services=LOOP_SERVICES)
        operating = observer.wait_feedback(
            lambda r: r.seq > 500 and r.state == DriveState.OPERATION_ENABLED, WAIT_S, "a running loop"
        )
        last = stopped_for(run.group.processes["emulator"].pid, stalled_s, observer)
        resumed_s = time.monotonic()
        assert last is not None and last.seq >= operating.seq
        after = observer.wait_feedback(lambda r: r.seq > last.seq + 250, WAIT_S, "samples after it resumed")
        took_s = time.monotonic() - resumed_s
        # A burst would have published the ~100 stalled samples at once, ahead of the schedule.
        assert took_s > 0.8 * 250 * TS_S, f"250 samples in {took_s:.3f} s: a burst"
        health = observer.wait_health(
            "emulator", lambda h: h.counters["samples"] > after.seq, WAIT_S, "health after the stall"
        )
        assert health.figures["slipped_us"] >= 0.8 * stalled_s * 1e6, health.figures
        noise = host_noise(host)
        if noise is None:
            assert health.counters["faults_a"] == health.counters["faults_b"] == 0, health.counters
            rows = observer.snapshot(lambda o: [r for r in o.feedback[Axis.A] if r.seq >= operating.seq])
            assert rows and all(r.state == DriveState.OPERATION_ENABLED for r in rows), "drive A faulted"
        run.stop(["emulator", "trajectory", "controller", "disturbance"])
    if noise is not None:
        pytest.skip(noise)
