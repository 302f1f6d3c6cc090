"""Bad input at high rate (issue 8): an outside process fuzzes every key of the rig while the loop runs.

Two sub-commands:

``publish``
    The fuzzer itself (the CI test ``tests/test_fuzz_services.py`` starts it as its outside process).
    Connects to the router, publishes ``--rate`` frames/s for ``--seconds`` over every key of the rig
    (feedback, command, set-point, knot, cycle of both axes, the record key of every control key, and
    every service's health key), and writes
    what it sent, per key and category, as JSON to ``--counts``. Categories:

    * malformed (each must be counted in ``rejected_frames`` by every subscriber of the key): random bytes,
      truncated frames, wrong schema version, wrong type tag (unknown tag, or a valid frame of another
      type), NaN / inf in a field, out-of-range integers, a wrong field count, huge frames (over
      ``protocols.frames.MAX_FRAME_BYTES``). Every payload is checked here to fail the key's decoder;
    * stale: a live frame of the key seen at least 0.5 s (``--stale-min-age``) and 5 frames earlier (live
      frames are collected during the first ``LIVE_WINDOW_S``), replayed twice (byte-identical, so also a
      repeated sequence number). Not malformed: receivers must count it as stale / out of order /
      duplicate / repeated and not apply it.

    Frames are built by mutating the msgpack arrays of valid frames (``encode()`` output): the fuzzer must
    write what no encoder would. Publishers use each key's own QoS (BLOCK), so nothing is lost in transit
    and the counts can match exactly.

``run`` (the benchmark, default)
    A lockstep run of the whole loop with the monitor (``tests/faults_harness.RunHarness``): a clean
    window, then the fuzzer for ``--seconds`` at ``--rate`` (the issue: 10 s at 10,000 frames/s), then a
    second clean window; prints every service's counted rejections against what was sent, and the loop's
    timing figures fuzzed vs clean: samples/s, and the emulator's feedback -> command latency p50/p99 per
    health period (median over the window, and the worst period's p99)::

        .venv/bin/python -m benchmarks.fuzz_load run --seconds 10 --rate 10000

    ``--realtime-ts 0.001 --rt-priority 10`` runs the loop in real time with the services SCHED_FIFO, as
    ``rc-hil up --rt-priority`` deploys it (router and fuzzer at normal priority), and adds the late +
    missing commands and the wake-up jitter to the figures. On two cores the fuzzer then gets only what
    the loop leaves: check the rate it reached (the ``fuzzer:`` line). ``--fuzzer-rt-priority P`` puts the
    fuzzer at SCHED_FIFO P and the router at P + 1 (keep both below ``--rt-priority``).

    Which key the trajectory reads drive A's feedback from (the record key, or the feedback key itself
    when the lookahead is under 60 samples, e.g. at Ts = 2 ms) is asked from the service
    (``--check-config``), and its expected counts follow it.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import time
from collections import Counter, deque
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from benchmarks.bench_loop import process_cpu_s
from protocols.bus import StreamClass, stream_class_of
from protocols.frames import (
    MAX_FRAME_BYTES,
    CycleFrame,
    DriveCommand,
    DriveFeedback,
    Frame,
    FrameBatch,
    FrameType,
    HealthFrame,
    KnotFrame,
    ProtocolError,
    RecordColumns,
    Setpoint,
    decode_any,
)
from protocols.keys import Axis, KeyKind, RigKeys, parse_key
from protocols.session import resolve_settings
from protocols.zenoh_bus import ZenohBus

ROOT = Path(__file__).resolve().parents[1]

SERVICES = ("emulator", "controller", "trajectory", "disturbance", "monitor")
MALFORMED = (
    "random_bytes",
    "truncated",
    "wrong_version",
    "unknown_type_tag",
    "other_frame_type",
    "nan_inf",
    "out_of_range",
    "field_count",
    "huge",
)
STALE = "stale_replay"
# Relative weights of the categories among the malformed frames; huge frames (~70 kB) are kept rare so the
# fuzzer measures the services, not loopback bandwidth.
WEIGHTS = {name: 1.0 for name in MALFORMED} | {"huge": 0.02}
STALE_SHARE = 0.1  # of the frames on a key that has live frames to replay
STALE_MIN_AGE_S = 0.5
STALE_MIN_NEWER = 5
FRAME_OF_KIND: dict[KeyKind, type[Frame]] = {
    KeyKind.FEEDBACK: DriveFeedback,
    KeyKind.COMMAND: DriveCommand,
    KeyKind.SETPOINT: Setpoint,
    KeyKind.KNOT: KnotFrame,
    KeyKind.CYCLE: CycleFrame,
    KeyKind.HEALTH: HealthFrame,
}
ALL_FRAME_TYPES: tuple[type[Frame], ...] = (*FRAME_OF_KIND.values(), FrameBatch, RecordColumns)
# What a key's readers take besides its own type: a record key also takes a FrameBatch (the bytes its
# publisher could not put in columns), which is then accounted frame by frame, not refused.
ALSO_ACCEPTED: dict[type[Frame], tuple[type[Frame], ...]] = {RecordColumns: (FrameBatch,)}


def frame_type_of(key: str) -> type[Frame]:
    """The frame type a key carries (a record key carries RecordColumns)."""
    parsed = parse_key(key)
    return RecordColumns if parsed.record else FRAME_OF_KIND[parsed.kind]


POOL_PER_CATEGORY = 24
LINGER_S = 2.0
LIVE_WINDOW_S = 1.5  # live frames for the stale replays are collected this long at the start


def rig_keys(keys: RigKeys) -> list[str]:
    """Every key of the rig a frame is published on."""
    out: list[str] = []
    for axis in Axis:
        out += [
            keys.feedback(axis),
            keys.command(axis),
            keys.setpoint(axis),
            keys.knot(axis),
            keys.cycle(axis),
        ]
        out += [keys.record(key) for key in (keys.feedback(axis), keys.command(axis), keys.setpoint(axis))]
    out += [keys.health(service) for service in SERVICES]
    return out


def sample_frame(cls: type[Frame], rng: np.random.Generator) -> Frame:
    """A valid frame of type ``cls`` with plausible random contents."""
    k = int(rng.integers(0, 1_000_000))
    x = float(rng.uniform(-0.01, 0.11))
    if cls is DriveFeedback:
        return DriveFeedback(k, k * 500_000, 0x0031, 8, 0, 0, int(x * 1e6), 120, 130)
    if cls is DriveCommand:
        return DriveCommand(k, 0x003F, int(rng.integers(-8000, 8000)))
    if cls is Setpoint:
        return Setpoint(k, x, 0.1, k // 2000, True)
    if cls is KnotFrame:
        return KnotFrame(k // 2000, k % 20, k, x, x, 0.0, k % 20, x, x, True)
    if cls is CycleFrame:
        return CycleFrame(k, 1e-4, 5e-5, 2e-4, True, True, "")
    if cls is FrameBatch:
        return FrameBatch((sample_frame(DriveFeedback, rng).encode(),))
    if cls is RecordColumns:
        rows = sample_frame(Setpoint if rng.random() < 0.5 else DriveFeedback, rng)
        return RecordColumns.from_frames([rows, rows])
    return HealthFrame("fuzz", 1, k, "running", {"frames_in": k}, {"latency_p50_us": 100.0})


def _values(frame: Frame) -> list[Any]:
    return list(msgpack.unpackb(frame.encode()))


def _pack(values: list[Any]) -> bytes:
    return msgpack.packb(values, use_bin_type=True)


_OUT_OF_RANGE = (-(2**63), -(2**31) - 1, -1, 2**16, 2**31, 2**32, 2**64 - 1)


def _candidate(category: str, cls: type[Frame], rng: np.random.Generator) -> bytes:
    frame = sample_frame(cls, rng)
    values = _values(frame)
    fields = list(range(2, len(values)))
    if category == "random_bytes":
        return rng.bytes(int(rng.integers(0, 200)))
    if category == "truncated":
        encoded = frame.encode()
        return encoded[: int(rng.integers(0, len(encoded)))]
    if category == "wrong_version":
        values[0] = int(rng.choice([0, 2, 3, 255, -1]))
        return _pack(values)
    if category == "unknown_type_tag":
        values[1] = int(rng.choice([0, 7, 99, 255, -3]))
        return _pack(values)
    if category == "other_frame_type":
        others = [c for c in ALL_FRAME_TYPES if c is not cls and c not in ALSO_ACCEPTED.get(cls, ())]
        return sample_frame(others[int(rng.integers(0, len(others)))], rng).encode()
    if cls is RecordColumns and category in ("nan_inf", "out_of_range") and rng.random() < 0.5:
        return _bad_column(category, rng)  # a well-formed record with one bad value in a column
    if category == "nan_inf":
        values[int(rng.choice(fields))] = float(rng.choice([math.nan, math.inf, -math.inf]))
        return _pack(values)
    if category == "out_of_range":
        ints = [i for i in fields if type(values[i]) is int] or fields
        values[int(rng.choice(ints))] = _OUT_OF_RANGE[int(rng.integers(0, len(_OUT_OF_RANGE)))]
        return _pack(values)
    if category == "field_count":
        return _pack(values[:-1] if rng.random() < 0.5 else [*values, 0])
    if category == "huge":
        return frame.encode() + rng.bytes(MAX_FRAME_BYTES + int(rng.integers(1, 8000)))
    raise ValueError(f"category {category!r} is not one of {MALFORMED}")


def _bad_column(category: str, rng: np.random.Generator) -> bytes:
    """A well-formed record of two rows with one bad value in a column: NaN / inf in ``position_m`` of
    set-point rows (``nan_inf``), or a drive state that is no ``DriveState`` (``out_of_range``)."""
    cls = Setpoint if category == "nan_inf" else DriveFeedback
    frame = RecordColumns.from_frames([sample_frame(cls, rng), sample_frame(cls, rng)])
    columns = list(frame.columns)
    row = int(rng.integers(0, frame.rows))
    if cls is Setpoint:  # position_m, the second column
        values = np.frombuffer(columns[1], dtype="<f8").copy()
        values[row] = float(rng.choice([math.nan, math.inf, -math.inf]))
        columns[1] = values.tobytes()
    else:  # state, the fourth column
        values = np.frombuffer(columns[3], dtype="<u2").copy()
        values[row] = int(rng.choice([7, 22, 0xFFFF]))
        columns[3] = values.tobytes()
    return _pack([1, int(FrameType.RECORD_COLUMNS), frame.row_type, frame.rows, columns])


def is_refused(payload: bytes, cls: type[Frame]) -> bool:
    """Whether the key's decoders refuse ``payload`` and ``decode_any`` yields no frame the key takes."""
    accepted = (cls, *ALSO_ACCEPTED.get(cls, ()))
    for kind in accepted:
        try:
            kind.decode(payload)
        except ProtocolError:
            continue
        return False
    try:
        other = decode_any(payload)
    except ProtocolError:
        return True
    return not isinstance(other, accepted)


def malformed_pool(cls: type[Frame], rng: np.random.Generator) -> dict[str, list[bytes]]:
    """``POOL_PER_CATEGORY`` checked payloads per malformed category for keys carrying ``cls``."""
    pool: dict[str, list[bytes]] = {}
    for category in MALFORMED:
        found: list[bytes] = []
        for _ in range(50 * POOL_PER_CATEGORY):
            payload = _candidate(category, cls, rng)
            if is_refused(payload, cls):
                found.append(payload)
                if len(found) == POOL_PER_CATEGORY:
                    break
        if not found:
            raise RuntimeError(f"no refused {category} payload for {cls.__name__}")
        pool[category] = found
    return pool


class LiveFrames:
    """Recent live frames per key (arrival time, payload), for stale replays; ignores the fuzzer's own."""

    def __init__(
        self, own: dict[str, set[bytes]], depth: int = 256, min_age_s: float = STALE_MIN_AGE_S
    ) -> None:
        self._own = own
        self._min_age_s = min_age_s
        self._frames: dict[str, deque[tuple[float, bytes]]] = {}
        self._known: dict[str, set[bytes]] = {}
        self._depth = depth

    def take(self, key: str, payload: bytes, now_s: float) -> None:
        # Our own malformed frames and our replays (a second arrival of a known frame) come back here too;
        # counting a replay as a newer frame would let a frame still in a receiver's duplicate window
        # (the monitor's last 4 accepted) be replayed.
        if payload in self._own.get(key, ()):
            return
        frames = self._frames.setdefault(key, deque())
        known = self._known.setdefault(key, set())
        if payload in known:
            return
        frames.append((now_s, payload))
        known.add(payload)
        if len(frames) > self._depth:
            known.discard(frames.popleft()[1])

    def stale(self, key: str, now_s: float, rng: np.random.Generator) -> bytes | None:
        """A frame at least ``min_age_s`` old with ``STALE_MIN_NEWER`` newer ones, or None."""
        frames = self._frames.get(key)
        if not frames or len(frames) <= STALE_MIN_NEWER:
            return None
        candidates = len(frames) - STALE_MIN_NEWER
        index = int(rng.integers(0, candidates))
        arrived, payload = frames[index]
        return payload if now_s - arrived >= self._min_age_s else None


def publish(
    endpoint: str,
    seconds: float,
    rate: float,
    seed: int,
    rig: str = "bench",
    stale_min_age_s: float = STALE_MIN_AGE_S,
) -> dict[str, Any]:
    """Fuzz every key of ``rig`` via the router at ``endpoint``; returns what was sent (see module doc)."""
    rng = np.random.default_rng(seed)
    bus = ZenohBus.open(resolve_settings([endpoint], None, "client"), rig)
    try:
        keys = rig_keys(bus.keys)
        pools = {key: malformed_pool(frame_type_of(key), rng) for key in keys}
        own = {key: {p for payloads in pool.values() for p in payloads} for key, pool in pools.items()}
        live = LiveFrames(own, min_age_s=stale_min_age_s)
        # Replays of frames with a sequence number; a record batch replayed would be many stale frames.
        replayable = [k for k in keys if parse_key(k).kind is not KeyKind.HEALTH and not parse_key(k).record]
        # Live frames are collected only during the first LIVE_WINDOW_S: replays of them stay stale for the
        # whole run, and receiving the loop's ~8,000 frames/s for the whole run took a third of the fuzzer's
        # CPU (and a fan-out in the router) away from the loop it measures.
        inbox: Any = bus.inbox(replayable)
        # Every frame counted as sent must leave: the record keys' own class drops under a flood (so that
        # a slow monitor never holds back the loop), so the fuzzer sends those with the monitor's BLOCK.
        publishers = {key: bus.publisher(key, _blocking_class(key)) for key in keys}
        names = list(MALFORMED)
        weights = np.array([WEIGHTS[n] for n in names])
        weights /= weights.sum()
        sent: dict[str, Counter[str]] = {key: Counter() for key in keys}
        stale_frames: Counter[str] = Counter()
        total = 0
        start = time.monotonic()
        end = start + seconds
        collect_until = start + LIVE_WINDOW_S
        while (now := time.monotonic()) < end:
            if inbox is not None:
                while (message := inbox.recv(0)) is not None:
                    live.take(message.key, message.payload, now)
                if now >= collect_until:
                    inbox.close()
                    inbox = None
            due = int((now - start) * rate) - total
            if due <= 0:
                time.sleep(0.0005)  # pacing, not a wait for an event
                continue
            block = min(due, 1000)
            # The random draws of a block at once: one numpy call per frame cost more than its put.
            replay_draws = rng.random(block) < STALE_SHARE
            categories = rng.choice(len(names), size=block, p=weights)
            picks = rng.random(block)
            for i in range(block):
                key = keys[total % len(keys)]
                total += 1
                if replay_draws[i]:
                    replay = live.stale(key, now, rng)
                    if replay is not None:
                        publishers[key].put(replay)
                        publishers[key].put(replay)  # repeated: the same sequence number twice
                        sent[key][STALE] += 2
                        stale_frames[key] += 2 * frames_in(replay)
                        continue
                category = names[categories[i]]
                choices = pools[key][category]
                publishers[key].put(choices[int(picks[i] * len(choices))])
                sent[key][category] += 1
        elapsed = time.monotonic() - start
        time.sleep(LINGER_S)
    finally:
        bus.close()
    frames = sum(sum(c.values()) for c in sent.values())
    return {
        "seconds": elapsed,
        "frames": frames,
        "frames_per_s": frames / elapsed,
        "sent": {key: dict(counts) for key, counts in sent.items()},
        "malformed": {key: sum(n for c, n in counts.items() if c != STALE) for key, counts in sent.items()},
        "stale": {key: counts[STALE] for key, counts in sent.items()},
        # Frames inside the stale replays: a live set-point message is a FrameBatch of several.
        "stale_frames": {key: stale_frames[key] for key in sent},
    }


def frames_in(payload: bytes) -> int:
    """1 for a frame, the count of inner frames for a FrameBatch."""
    frame = decode_any(payload)
    return len(frame.frames) if isinstance(frame, FrameBatch) else 1


# -- expectations: who must count what ---------------------------------------------------------------------
def trajectory_feedback_key(keys: RigKeys, trajectory_input: str) -> str:
    """The key the trajectory reads drive A's feedback from: its ``feedback_input`` is ``record`` (the
    batched record key, with a lookahead of at least 60 samples) or ``direct`` (the feedback key)."""
    if trajectory_input not in ("record", "direct"):
        raise ValueError(f"trajectory_input: expected 'record' or 'direct', got {trajectory_input!r}")
    feedback = keys.feedback(Axis.A)
    return keys.record(feedback) if trajectory_input == "record" else feedback


def expected_rejections(
    counts: dict[str, Any], keys: RigKeys, trajectory_input: str = "record"
) -> dict[str, int]:
    """``rejected_frames`` each service must report for the frames in ``counts``."""
    bad = counts["malformed"]
    return {
        "emulator": bad[keys.command(Axis.A)] + bad[keys.command(Axis.B)],
        "controller": bad[keys.feedback(Axis.A)] + bad[keys.setpoint(Axis.A)],
        "trajectory": bad[trajectory_feedback_key(keys, trajectory_input)],
        "disturbance": bad[keys.feedback(Axis.B)],
        # The monitor sees the record, knot, cycle and health keys (not the control keys themselves)
        # and refuses the stale replays there too (stale sequence numbers, per key).
        "monitor": sum(n for key, n in bad.items() if monitored(key))
        + sum(n for key, n in counts["stale"].items() if monitored(key)),
    }


def monitored(key: str) -> bool:
    """Whether the monitor subscribes to ``key`` (RigKeys.monitored)."""
    parsed = parse_key(key)
    return parsed.record or parsed.kind in (KeyKind.KNOT, KeyKind.CYCLE, KeyKind.HEALTH)


def expected_stale(
    counts: dict[str, Any], keys: RigKeys, trajectory_input: str = "record"
) -> dict[str, tuple[str, int]]:
    """Per service, the counter that must grow by the stale replays it was sent, and by how much."""
    stale = counts["stale"]
    frames = counts["stale_frames"]
    return {
        "emulator": ("stale_a+stale_b", stale[keys.command(Axis.A)] + stale[keys.command(Axis.B)]),
        "controller": (
            "feedback_out_of_order+setpoints_out_of_order+setpoints_repeated",
            stale[keys.feedback(Axis.A)] + frames[keys.setpoint(Axis.A)],
        ),
        # Record keys get no replays (module docstring): none reach a trajectory reading one.
        "trajectory": ("duplicate_feedback", stale[trajectory_feedback_key(keys, trajectory_input)]),
        "disturbance": ("feedback_out_of_order", stale[keys.feedback(Axis.B)]),
    }


def counter_value(counters: dict[str, int], spec: str) -> int:
    return sum(counters.get(name, 0) for name in spec.split("+"))


def _blocking_class(key: str) -> StreamClass:
    stream = stream_class_of(key)
    return StreamClass.MONITOR if stream is StreamClass.RECORD else stream


def run_publisher(
    endpoint: str, seconds: float, rate: float, seed: int, out: Path, stale_min_age_s: float = STALE_MIN_AGE_S
) -> subprocess.Popen[bytes]:
    """Start ``fuzz_load.py publish`` as a separate process (the outside fuzzer)."""
    argv = [sys.executable, "-m", "benchmarks.fuzz_load", "publish", "--connect", endpoint]
    argv += ["--seconds", repr(seconds), "--rate", repr(rate), "--seed", str(seed), "--counts", str(out)]
    argv += ["--stale-min-age", repr(stale_min_age_s)]
    return subprocess.Popen(argv, cwd=ROOT)  # -m finds the benchmarks package from the root


# -- the benchmark -----------------------------------------------------------------------------------------
def _window(observer: Any, seconds: float) -> dict[str, Any]:
    """Emulator samples/s and latency figures over a window of ``seconds`` (from its health frames).

    The latency figures are those of each health period in the window (``latency_recent_*``, ~0.5 s
    each): the median of their p50 and p99, and the worst p99. The whole-run percentiles would mix the
    clean start into the fuzzed window.
    """
    first = observer.wait_health("emulator", lambda h: True, 30, "window start")
    last = observer.wait_health(
        "emulator", lambda h: h.timestamp_ns >= first.timestamp_ns + seconds * 1e9, seconds + 30, "window end"
    )
    dt_s = (last.timestamp_ns - first.timestamp_ns) / 1e9
    periods = observer.snapshot(
        lambda o: [
            h.figures
            for h in o.health_history["emulator"]
            if first.timestamp_ns < h.timestamp_ns <= last.timestamp_ns
        ]
    )

    def recent(name: str) -> list[float]:
        return [f[name] for f in periods if name in f]

    p50s = recent("latency_recent_p50_us")
    p99s = recent("latency_recent_p99_us")
    jitter = recent("jitter_recent_p99_us")
    samples = last.counters["samples"] - first.counters["samples"]
    late_missing = sum(
        last.counters[name] - first.counters[name] for name in ("late_inputs", "missing_inputs")
    )
    return {
        "samples_per_s": samples / dt_s,
        # Real time: commands (of drive A or B) late or missing, in % of samples (as run_all reports it).
        "late_missing_percent": 100.0 * late_missing / samples if samples else math.nan,
        "jitter_p99_us": float(np.median(jitter)) if jitter else math.nan,
        "latency_p50_us": float(np.median(p50s)) if p50s else math.nan,
        "latency_p99_us": float(np.median(p99s)) if p99s else math.nan,
        "worst_period_p99_us": max(p99s, default=math.nan),
        "period_p99_us": p99s,
    }


def benchmark(
    seconds: float,
    rate: float,
    seed: int,
    clean_s: float,
    out_dir: Path,
    realtime_ts_s: float | None = None,
    rt_priority: int = 0,
    fuzzer_rt_priority: int = 0,
) -> int:
    # Here, not at the top: the ``publish`` child process needs neither the launcher nor rerun.
    from protocols.realtime import RtPriority, make_realtime
    from services.launcher.run_config import TimingMode
    from tests.faults_harness import RunHarness

    counts_file = out_dir / "fuzz_counts.json"
    if realtime_ts_s is None:
        harness = RunHarness(out_dir / "run", lockstep_timeout_s=0.02)
    else:
        harness = RunHarness(out_dir / "run", mode=TimingMode.REALTIME, ts_s=realtime_ts_s)
    with harness as run:
        run.start_router()
        observer = run.observer((KeyKind.HEALTH,))
        run.start_loop(observer, services=("monitor", "disturbance", "controller", "trajectory"))
        if rt_priority:
            # As rc-hil up --rt-priority runs them; the router and the fuzzer stay at normal priority.
            setting = RtPriority(rt_priority)
            for name in ("emulator", "controller", "disturbance", "trajectory", "monitor"):
                if not make_realtime(run.group.processes[name].pid, setting.for_service(name)):
                    raise SystemExit(f"--rt-priority {rt_priority}: not permitted for {name}")
        mode = "lockstep" if realtime_ts_s is None else f"real time, Ts = {realtime_ts_s * 1e6:.0f} us"
        priority = f"SCHED_FIFO {rt_priority}" if rt_priority else "normal"
        flood = (
            f"SCHED_FIFO {fuzzer_rt_priority} / {fuzzer_rt_priority + 1}" if fuzzer_rt_priority else "normal"
        )
        print(f"loop: {mode}, services at {priority} priority, fuzzer / router at {flood}")
        observer.wait_health("emulator", lambda h: h.counters["samples"] > 1000, 120, "a running loop")
        clean = _window(observer, clean_s)
        base = {name: observer.wait_health(name, lambda h: True, 30, "baseline") for name in SERVICES}
        children_before = resource.getrusage(resource.RUSAGE_CHILDREN)
        pids = {name: proc.pid for name, proc in run.group.processes.items()}
        cpu_before = {name: process_cpu_s(pid) for name, pid in pids.items()}
        fuzzer = run_publisher(run.endpoint, seconds, rate, seed, counts_file)
        if fuzzer_rt_priority:
            # The flood's path SCHED_FIFO too, the router above its fuzzer (its puts drain) and both below
            # the loop: on two cores a normal-priority fuzzer gets only ~5,000 frames/s past a real-time loop.
            for pid, level in (
                (run.group.processes["router"].pid, fuzzer_rt_priority + 1),
                (fuzzer.pid, fuzzer_rt_priority),
            ):
                if not make_realtime(pid, level):
                    raise SystemExit(f"--fuzzer-rt-priority {fuzzer_rt_priority}: not permitted")
        window_start = time.monotonic()
        fuzzed = _window(observer, max(1.0, seconds - 1.0))
        window_s = time.monotonic() - window_start
        cpu_fuzzed = {name: process_cpu_s(pid) for name, pid in pids.items()}
        if fuzzer.wait(timeout=seconds + 120) != 0:
            raise SystemExit("the fuzzer failed")
        # The fuzzer is the only child reaped in between: its own CPU, taken from the loop's two cores.
        children_after = resource.getrusage(resource.RUSAGE_CHILDREN)
        fuzzer_cpu_s = (children_after.ru_utime + children_after.ru_stime) - (
            children_before.ru_utime + children_before.ru_stime
        )
        counts = json.loads(counts_file.read_text())
        cpu_before_after = {name: process_cpu_s(pid) for name, pid in pids.items()}
        after_start = time.monotonic()
        after = _window(observer, clean_s)
        after_s = time.monotonic() - after_start
        cpu_after = {name: process_cpu_s(pid) for name, pid in pids.items()}
        keys = RigKeys(run.config.rig)
        trajectory_input = trajectory_input_of(run.arguments["trajectory"])
        print(f"trajectory reads drive A's feedback from: {trajectory_input} key")
        want = expected_rejections(counts, keys, trajectory_input)
        print(
            f"fuzzer: {counts['frames']} frames in {counts['seconds']:.2f} s = {counts['frames_per_s']:.0f}/s"
        )
        print(
            f"  malformed {sum(counts['malformed'].values())}, stale replays {sum(counts['stale'].values())}"
        )
        print("rejected_frames counted (delta) vs malformed sent to the service's keys:")
        for name in SERVICES:
            got = _settle(observer, name, "rejected_frames", base[name], want[name])
            print(f"  {name:12s} {got:8d} / {want[name]:8d}  {'OK' if got == want[name] else 'MISMATCH'}")
        print("stale replays counted (delta) vs sent:")
        for name, (spec, n) in expected_stale(counts, keys, trajectory_input).items():
            got = _settle(observer, name, spec, base[name], n)
            print(f"  {name:12s} {spec:22s} {got:8d} / {n:8d}  {'OK' if got == n else 'MISMATCH'}")
        for name, spec in (("emulator", "lockstep_timeouts"), ("controller", "lockstep_timeouts")):
            latest = observer.wait_health(name, lambda h: True, 30, "latest")
            grown = counter_value(latest.counters, spec) - counter_value(base[name].counters, spec)
            print(f"  {name} {spec} during and after the fuzz: {grown}")
        emulator = observer.wait_health("emulator", lambda h: True, 30, "end")
        print(f"  emulator core rejections (decoded but refused): {emulator.counters['rejected_a']} A,")
        print(f"  {emulator.counters['rejected_b']} B; drive faults {emulator.counters['faults_a']} A, ")
        print(f"  {emulator.counters['faults_b']} B")
        for label, figures in (("clean", clean), ("fuzzed", fuzzed), ("after", after)):
            text = ", ".join(f"{k} {v:.1f}" for k, v in figures.items() if k != "period_p99_us")
            print(f"timing {label:7s}: {text}")
            print(f"  p99 of each period, us: {' '.join(f'{v:.0f}' for v in figures['period_p99_us'])}")
        ratios = ["samples_per_s", "latency_p50_us", "latency_p99_us", "worst_period_p99_us"]
        if realtime_ts_s is not None:
            ratios += ["jitter_p99_us"]
        for name in ratios:
            print(f"ratio fuzzed/clean {name}: {fuzzed[name] / clean[name]:.2f}")
        print(
            f"fuzzer process CPU: {fuzzer_cpu_s:.1f} s over {counts['seconds'] + LINGER_S:.1f} s "
            f"({100 * fuzzer_cpu_s / (counts['seconds'] + LINGER_S):.0f} % of one core, of the box's 2)"
        )
        print("CPU of each process in % of one core, fuzzed window vs the clean window after it:")
        for name in pids:
            fuzzed_pct = _cpu_percent(cpu_before[name], cpu_fuzzed[name], window_s)
            after_pct = _cpu_percent(cpu_before_after[name], cpu_after[name], after_s)
            print(f"  {name:12s} {fuzzed_pct:6.1f} {after_pct:6.1f}")
        alive = [
            n for n in ("emulator", "controller", "trajectory", "disturbance", "monitor") if run.alive(n)
        ]
        print(f"alive after the fuzz: {alive}")
    return 0


def trajectory_input_of(arguments: list[str]) -> str:
    """Ask the trajectory service itself (``--check-config``) which key it reads drive A's feedback from:
    at Ts = 2 ms the default lookahead is 50 samples and it reads the feedback key, not the record key."""
    argv = [sys.executable, "-m", "services.cli", *arguments, "--check-config"]
    shown = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=60, check=True)
    return str(json.loads(shown.stdout)["feedback_input"])


def _cpu_percent(start_s: float | None, end_s: float | None, wall_s: float) -> float:
    if start_s is None or end_s is None or wall_s <= 0:
        return math.nan
    return 100.0 * (end_s - start_s) / wall_s


def _settle(observer: Any, service: str, spec: str, base: Any, want: int, timeout_s: float = 30.0) -> int:
    """Counter delta of ``service`` once it reached ``want`` (or stopped changing within ``timeout_s``)."""
    start = counter_value(base.counters, spec)

    def reached(h: Any) -> bool:
        return counter_value(h.counters, spec) - start >= want

    try:
        frame = observer.wait_health(service, reached, timeout_s, f"{spec} to reach {want}")
    except AssertionError:
        frame = observer.wait_health(service, lambda h: True, 5.0, "latest")
    return counter_value(frame.counters, spec) - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command")
    pub = sub.add_parser("publish", help="run the fuzzer against a router")
    pub.add_argument("--connect", required=True)
    pub.add_argument("--seconds", type=float, default=10.0)
    pub.add_argument("--rate", type=float, default=10_000.0)
    pub.add_argument("--seed", type=int, default=1)
    pub.add_argument("--counts", type=Path, required=True)
    pub.add_argument("--rig", default="bench")
    pub.add_argument(
        "--stale-min-age",
        type=float,
        default=STALE_MIN_AGE_S,
        help="youngest live frame replayed (s); young replays of set-points are still ahead of their use",
    )
    bench = sub.add_parser("run", help="the benchmark: clean vs fuzzed lockstep loop")
    bench.add_argument("--seconds", type=float, default=10.0)
    bench.add_argument("--rate", type=float, default=10_000.0)
    bench.add_argument("--seed", type=int, default=1)
    bench.add_argument("--clean-seconds", type=float, default=5.0)
    bench.add_argument(
        "--realtime-ts",
        type=float,
        default=None,
        help="run the loop in real time at this Ts (s), not lockstep",
    )
    bench.add_argument(
        "--rt-priority", type=int, default=0, help="the services SCHED_FIFO at this priority, as rc-hil up"
    )
    bench.add_argument(
        "--fuzzer-rt-priority",
        type=int,
        default=0,
        help="the fuzzer SCHED_FIFO at this priority and the router one above (keep below --rt-priority)",
    )
    bench.add_argument("--out", type=Path, default=Path("runs") / time.strftime("fuzz-%Y%m%d-%H%M%S"))
    args = parser.parse_args(argv)
    if args.command == "publish":
        counts = publish(args.connect, args.seconds, args.rate, args.seed, args.rig, args.stale_min_age)
        args.counts.write_text(json.dumps(counts, indent=2, sort_keys=True))
        return 0
    if args.command in (None, "run"):
        if args.command is None:
            args = bench.parse_args([])
        args.out.mkdir(parents=True, exist_ok=True)
        return benchmark(
            args.seconds,
            args.rate,
            args.seed,
            args.clean_seconds,
            args.out,
            realtime_ts_s=args.realtime_ts,
            rt_priority=args.rt_priority,
            fuzzer_rt_priority=args.fuzzer_rt_priority,
        )
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
