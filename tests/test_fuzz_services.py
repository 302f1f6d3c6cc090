"""Bad input (issue 8): an outside process fuzzes every key of the rig while the whole loop runs.

Mode: lockstep (20 ms bounded command wait), real processes over a real router on loopback. The fuzzer
is ``python -m benchmarks.fuzz_load publish`` as its own process; CI runs it for ``FUZZ_S`` = 3 s at
``FUZZ_RATE`` = 3000 frames/s (the issue's 10 s at 10,000 frames/s is the benchmark,
``python -m benchmarks.fuzz_load run``). What must hold:

* no service crashes;
* every malformed frame is counted in ``rejected_frames`` by every service subscribed to its key, exactly
  (all streams are BLOCK, so nothing is lost in transit), and the monitor's per-key reasons match too
  (on the keys it subscribes to: record, knot, cycle, health);
* stale / repeated frames (live frames 50 ms or older replayed twice) are not rejected as malformed but
  counted as stale, out of order or repeated, exactly, and not applied;
* the drive never applies a bad command: every demand current the emulator reports is the one the
  controller commanded for that sample, or the one held from before;
* the loop's pace under the fuzz stays within a loose bound of the clean pace (0.2x here; the benchmark
  prints the ratio).
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest

from benchmarks import fuzz_load
from plant_emulator.config import DriveConfig
from protocols.frames import DriveState
from protocols.keys import Axis, KeyKind, RigKeys
from tests.faults_harness import LOOP_SERVICES, HarnessTimeoutError, Observer, RunHarness

pytestmark = [pytest.mark.slow, pytest.mark.multiprocess, pytest.mark.timeout(170)]

FUZZ_S = 3.0
FUZZ_RATE = 3000.0
# Young replays too (0.5 s is the benchmark's): a set-point sent ~300 samples ahead and replayed 50 ms
# later is still ahead of its use, where only the repeat check sees it (CI of stop 27 lost 204 of 468).
STALE_MIN_AGE_S = 0.05
WAIT_S = 30.0
SERVICES = ("emulator", *LOOP_SERVICES, "monitor")
PEAK_MA = DriveConfig().peak_current_ma


def pace(observer: Observer, seconds: float) -> float:
    """Emulator samples per second over ``seconds`` of health frames."""
    first = observer.wait_health("emulator", lambda h: True, WAIT_S, "pace start")
    last = observer.wait_health(
        "emulator", lambda h: h.timestamp_ns >= first.timestamp_ns + seconds * 1e9, WAIT_S, "pace end"
    )
    return (last.counters["samples"] - first.counters["samples"]) / (
        (last.timestamp_ns - first.timestamp_ns) / 1e9
    )


def settled(observer: Observer, service: str, spec: str, base: dict[str, int], want: int) -> int:
    """Growth of counter(s) ``spec`` of ``service`` since ``base`` once it reached ``want`` (or timed out)."""
    start = fuzz_load.counter_value(base, spec)
    try:
        frame = observer.wait_health(
            service, lambda h: fuzz_load.counter_value(h.counters, spec) - start >= want, WAIT_S, spec
        )
    except HarnessTimeoutError:
        frame = observer.health[service]
    return fuzz_load.counter_value(frame.counters, spec) - start


def test_fuzzing_every_key_is_counted_exactly_and_changes_nothing(tmp_path: Path) -> None:
    with RunHarness(tmp_path / "run", lockstep_timeout_s=0.02) as run:
        run.start_router()
        observer = run.observer((KeyKind.FEEDBACK, KeyKind.COMMAND, KeyKind.HEALTH))
        run.start_loop(observer, services=("monitor", *LOOP_SERVICES))
        observer.wait_feedback(lambda r: r.seq > 1500, WAIT_S, "a running loop")
        clean = pace(observer, 2.0)
        base = {name: observer.wait_health(name, lambda h: True, WAIT_S, "baseline") for name in SERVICES}
        counts_file = tmp_path / "fuzz_counts.json"
        fuzzer = fuzz_load.run_publisher(run.endpoint, FUZZ_S, FUZZ_RATE, 7, counts_file, STALE_MIN_AGE_S)
        try:
            fuzzed = pace(observer, FUZZ_S - 1.0)
            assert fuzzer.wait(timeout=WAIT_S) == 0
        finally:
            if fuzzer.poll() is None:
                fuzzer.kill()
                fuzzer.wait()
        counts = json.loads(counts_file.read_text())
        keys = RigKeys(run.config.rig)
        assert counts["frames"] >= 0.3 * FUZZ_S * FUZZ_RATE  # the box is shared: the fuzzer may fall behind
        assert sum(counts["stale"].values()) > 0 and sum(counts["malformed"].values()) > 0

        # Every malformed frame counted once by each subscriber of its key; stale ones as stale.
        trajectory_input = fuzz_load.trajectory_input_of(run.arguments["trajectory"])
        for name, want in fuzz_load.expected_rejections(counts, keys, trajectory_input).items():
            got = settled(observer, name, "rejected_frames", base[name].counters, want)
            assert got == want, (name, "rejected_frames", got, want)
        for name, (spec, want) in fuzz_load.expected_stale(counts, keys, trajectory_input).items():
            got = settled(observer, name, spec, base[name].counters, want)
            assert got == want, (name, spec, got, want)
        run.assert_running(["emulator", *SERVICES[1:]])
        assert fuzzed >= 0.2 * clean, (fuzzed, clean)

        # The drive applied only demands the controller itself published (or held the previous one):
        # no fuzzed frame reached it. Which live command a sample got is timing (late commands, lockstep
        # timeouts, set-point replays the controller answered from), so the check is membership in the
        # controller's own output, not the exact sequence number; the exact stale/rejected counts above
        # prove that every replayed and malformed frame was refused.
        commands = observer.snapshot(lambda o: list(o.commands[Axis.A]))
        live_seqs = {seq for seq, _word, _demand, _t in commands}
        live_demands = {max(-PEAK_MA, min(PEAK_MA, demand)) for _seq, _word, demand, _t in commands}
        rows = observer.snapshot(lambda o: list(o.feedback[Axis.A]))
        checked = 0
        for prev, row in itertools.pairwise(rows):
            if row.state != DriveState.OPERATION_ENABLED or row.seq != prev.seq + 1:
                continue
            if not {row.seq - 1, row.seq - 2} <= live_seqs:
                continue  # this observer missed the controller's commands here (seen under the fuzz flood)
            assert row.demand_current_ma in live_demands | {prev.demand_current_ma}, row
            checked += 1
        assert checked > 1000

        # The monitor's summary splits its refusals by key and reason: they match what was sent.
        run.stop(["emulator", "trajectory", "controller", "disturbance"])
        run.stop(["monitor"], timeout_s=30.0)
        streams = json.loads((run.out_dir / "summary.json").read_text())["streams"]
        monitored = [key for key in counts["malformed"] if fuzz_load.monitored(key)]
        assert any(keys.record(keys.feedback(Axis.A)) == key for key in monitored)
        for key in monitored:
            bad = counts["malformed"][key]
            reasons = streams.get(key, {}).get("rejected", {})
            refused = reasons.get("malformed", 0) + reasons.get("wrong_frame_type", 0)
            stale = reasons.get("stale_sequence", 0) + reasons.get("repeated_sequence", 0)
            assert (refused, stale) == (bad, counts["stale"][key]), (key, reasons)
