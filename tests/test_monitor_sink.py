"""Monitor Rerun sink: the .rrd read back holds the expected entities and rows, mid-run and after SIGKILL."""

from __future__ import annotations

import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from protocols import (
    Axis,
    ControlWord,
    CycleFrame,
    DriveCommand,
    DriveFeedback,
    HealthFrame,
    KnotFrame,
    RigKeys,
)
from protocols import Setpoint as SetpointFrame
from services.monitor.columns import BlockKind, ColumnBlock
from services.monitor.core import MonitorConfig, MonitorCore
from services.monitor.rerun_sink import (
    APPLICATION_ID,
    RerunSink,
    default_blueprint,
    existing_recording_id,
    next_recording_path,
    port_is_free,
    recording_paths,
    series_style,
)
from services.monitor.thinning import bucket_samples, thin_block

KEYS = RigKeys("bench")
TS_NS = 500_000


def free_port_() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture
def free_port() -> int:
    return free_port_()


def frames_of_sample(k: int) -> list[tuple[str, object]]:
    """Every CONTROL frame of sample k, plus a knot every 100 samples and health every 1000."""
    out: list[tuple[str, object]] = [
        (KEYS.feedback(Axis.A), DriveFeedback(k, k * TS_NS, 0, 8, 0, 0, 1000 + k, 10, 12)),
        (KEYS.feedback(Axis.B), DriveFeedback(k, k * TS_NS, 0, 8, 0, 0, 1000 + k, -10, -12)),
        (KEYS.setpoint(Axis.A), SetpointFrame(k + 1, (1000 + k + 1) * 1e-6, 0.0, k // 2000, False)),
        (KEYS.command(Axis.A), DriveCommand(k, int(ControlWord.operate()), 12, None)),
        (KEYS.command(Axis.B), DriveCommand(k, int(ControlWord.operate()), -12, None)),
    ]
    if k % 100 == 0:
        i = (k // 100) % 20
        out.append((KEYS.knot(Axis.A), KnotFrame(k // 2000, i, k, 0.1, 0.1, 0.0, i, 0.1, 0.1, False)))
    if k % 1000 == 0:
        out.append((KEYS.health("emulator"), HealthFrame("emulator", 1, k, "running", {"samples": k}, {})))
    if k % 2000 == 1999:
        out.append((KEYS.cycle(Axis.A), CycleFrame(k // 2000, 1e-3, 1e-4, 2e-3, False, True, "")))
    return out


def read_rows(path: Path) -> tuple[Counter[str], set[str]]:
    """Non-static rows per entity path and the timelines seen, from an .rrd with or without footer."""
    rows: Counter[str] = Counter()
    timelines: set[str] = set()
    with warnings.catch_warnings():
        # A file whose writer was killed has no footer; Rerun warns that it falls back to a scan.
        warnings.filterwarnings("ignore", message=".*no footer.*")
        for chunk in rr.chunk.RrdReader(path).stream():
            if chunk.is_static:
                continue
            rows[chunk.entity_path.lstrip("/")] += chunk.num_rows
            timelines.update(chunk.timeline_names)
    return rows, timelines


def expected_rows(blocks: list[ColumnBlock]) -> Counter[str]:
    """Rows per entity path of the recording (the core's path in its display unit)."""
    rows: Counter[str] = Counter()
    for block in blocks:
        width = 1 if block.values.ndim == 1 else block.values.shape[1]
        rows[series_style(block.entity, width, block.names).path] += block.rows
    return rows


def test_rrd_holds_every_entity_and_row(tmp_path: Path, free_port: int) -> None:
    core = MonitorCore(MonitorConfig(block_rows=200))
    path = next_recording_path(tmp_path)
    assert path.name == "recording.rrd"
    blocks: list[ColumnBlock] = []
    with RerunSink(
        path, recording_id="run-1", period_ns=TS_NS, grpc_port=free_port, blueprint=default_blueprint()
    ) as sink:
        assert sink.url == f"rerun+http://127.0.0.1:{free_port}/proxy"
        for k in range(4000):
            for key, frame in frames_of_sample(k):
                new = core.step(key, frame.encode(), k * TS_NS)
                blocks.extend(new)
                sink.write(new)
        final = core.close()
        blocks.extend(final)
        sink.write(final)
    rows, timelines = read_rows(path)
    assert rows == expected_rows(blocks)
    for entity in (
        "axis_A/setpoint/position_mm",
        "axis_A/feedback/position_mm",
        "axis_B/feedback/current_a",
        "axis_A/command/demand_current_a",
    ):
        assert rows[entity] == 4000
    assert rows["axis_A/tracking_error_um"] == 3999
    assert rows["axis_A/knot/error_um"] == 40
    assert rows["axis_A/control_points/change_um"] == 40
    assert rows["axis_A/cycle/via_error_max_um"] == 2
    assert rows["axis_A/drive/state"] == 1
    assert rows["rates/emulator"] == 3  # a row of the service's rates per health frame after the first
    assert rows["events"] >= 1
    assert {"sample", "time", "cycle"} <= timelines
    # The live stream had blocks of 200 rows; the closed file is compacted: 4000 rows, one chunk.
    assert sink.compacted
    chunks = [c for c in rr.chunk.RrdReader(path).stream() if c.entity_path == "/axis_A/feedback/position_mm"]
    assert [c.num_rows for c in chunks if not c.is_static] == [4000]
    reader = rr.chunk.RrdReader(path)
    (entry,) = reader.recordings()
    assert (entry.application_id, entry.recording_id) == (APPLICATION_ID, "run-1")
    assert reader.blueprints()  # the default layout travels with the file


def test_time_timeline_is_sample_times_period(tmp_path: Path) -> None:
    path = tmp_path / "recording.rrd"
    samples = np.arange(10, 20, dtype=np.int64)
    block = ColumnBlock("x", BlockKind.SCALARS, samples, np.ones(10))
    with RerunSink(path, recording_id="r", period_ns=TS_NS) as sink:
        sink.write([block])
    chunks = [c for c in rr.chunk.RrdReader(path).stream() if c.entity_path == "/x" and not c.is_static]
    batch = chunks[0].to_record_batch()
    assert batch.column("sample").to_pylist() == samples.tolist()
    durations = batch.column("time").cast("int64").to_pylist()
    assert durations == (samples * TS_NS).tolist()


def test_file_is_readable_while_the_sink_is_open(tmp_path: Path) -> None:
    path = tmp_path / "recording.rrd"
    sink = RerunSink(path, recording_id="r", period_ns=TS_NS)
    try:
        core = MonitorCore(MonitorConfig(block_rows=200))
        sent: list[ColumnBlock] = []
        for k in range(900):  # 0.45 s of samples: no time flush yet
            for key, frame in frames_of_sample(k):
                new = core.step(key, frame.encode(), k * TS_NS)
                sent.extend(new)
                sink.write(new)
        sink.flush(blocking=True)
        rows, _ = read_rows(path)
        assert rows == expected_rows(sent)
        assert rows["axis_A/feedback/position_mm"] == 800  # four full blocks of 200; 100 rows still pending
    finally:
        sink.close()


def _writer_child(out_dir: str, queue: multiprocessing.Queue) -> None:
    """Feeds the core and sink like the node does and reports how many rows it has handed to the sink."""
    core = MonitorCore(MonitorConfig(flush_interval_ns=200_000_000))
    sink = RerunSink(Path(out_dir) / "recording.rrd", recording_id="killed-run", period_ns=TS_NS)
    k = 0
    while True:
        for key, frame in frames_of_sample(k):
            blocks = core.step(key, frame.encode(), time.monotonic_ns())
            if blocks:
                sink.write(blocks)  # no explicit flush: Rerun's writer must get it to disk by itself
                queue.put(sink.rows_written)
        k += 1
        if k % 50 == 0:
            time.sleep(0.001)


def _rows_on_disk(path: Path) -> int:
    """Rows readable right now; a message the writer is in the middle of appending is not counted."""
    try:
        rows, _ = read_rows(path)
    except Exception:  # the tail of a file being written may be a partial message
        return -1
    return sum(rows.values())


def test_rrd_is_on_disk_within_a_second_and_survives_sigkill(tmp_path: Path) -> None:
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    child = ctx.Process(target=_writer_child, args=(str(tmp_path), queue), daemon=True)
    child.start()
    path = tmp_path / "recording.rrd"
    try:
        written = 0
        while written < 5_000:
            written = queue.get(timeout=60)
        # Rows handed to the sink are readable from the file within a second, while the writer runs.
        deadline = time.monotonic() + 1.0
        on_disk = _rows_on_disk(path)
        while on_disk < written and time.monotonic() < deadline:
            time.sleep(0.02)
            on_disk = _rows_on_disk(path)
        assert on_disk >= written
        os.kill(child.pid, signal.SIGKILL)
        child.join(timeout=10)
        assert child.exitcode == -signal.SIGKILL
        assert _rows_on_disk(path) >= written
        assert existing_recording_id(tmp_path) == "killed-run"
        assert next_recording_path(tmp_path).name == "recording-2.rrd"
    finally:
        if child.is_alive():
            child.kill()
            child.join(timeout=10)


def test_a_killed_monitors_recording_reads_up_to_its_last_complete_message(tmp_path: Path) -> None:
    """A monitor killed while appending leaves a file without footer ending in a partial message. Every
    complete message is still read (Rerun's reader skips the torn one, with a warning on stderr), and the
    restarted monitor finds the run's recording id in it; the file itself is not changed."""
    path = tmp_path / "recording.rrd"
    sink = RerunSink(path, recording_id="torn-run", period_ns=TS_NS)
    core = MonitorCore(MonitorConfig(block_rows=200))
    sent: list[ColumnBlock] = []
    for k in range(2000):
        for key, frame in frames_of_sample(k):
            blocks = core.step(key, frame.encode(), k * TS_NS)
            sent.extend(blocks)
            sink.write(blocks)
    sink.flush(blocking=True)
    complete = path.stat().st_size  # no footer yet: the sink is still open, as when a monitor is killed
    # One more block, of an entity already written (a new one would add its style message): one message.
    entities = {block.entity for block in sent}
    last = next(block for block in core.close() if block.entity in entities)
    sink.write([last])
    sink.flush(blocking=True)
    appended = path.read_bytes()
    sink.close()
    whole, _ = read_rows(path)
    assert whole == expected_rows([*sent, last])

    for cut in (complete + 1, (complete + len(appended)) // 2, len(appended) - 1):  # inside that message
        torn = tmp_path / f"killed-at-{cut}" / "recording.rrd"
        torn.parent.mkdir()
        torn.write_bytes(appended[:cut])
        rows, _ = read_rows(torn)
        assert rows == expected_rows(sent), cut
        assert existing_recording_id(torn.parent) == "torn-run"
        assert torn.stat().st_size == cut  # reading changed nothing


def test_recording_paths_order_and_restart_naming(tmp_path: Path) -> None:
    assert existing_recording_id(tmp_path) is None
    for name in ("recording.rrd", "recording-10.rrd", "recording-2.rrd", "other.rrd"):
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in recording_paths(tmp_path)] == [
        "recording.rrd",
        "recording-2.rrd",
        "recording-10.rrd",
    ]
    assert next_recording_path(tmp_path).name == "recording-11.rrd"
    assert existing_recording_id(tmp_path) is None  # empty files are not recordings


def test_sink_rejects_bad_parameters(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="period_ns"):
        RerunSink(tmp_path / "r.rrd", recording_id="r", period_ns=0)
    with pytest.raises(ValueError, match="grpc_port"):
        RerunSink(tmp_path / "r.rrd", recording_id="r", period_ns=TS_NS, grpc_port=70000)


def test_sink_refuses_a_busy_grpc_port_instead_of_losing_the_file(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert not port_is_free("127.0.0.1", port)
        with pytest.raises(ValueError, match=f"grpc_port {port} .* in use"):
            RerunSink(tmp_path / "r.rrd", recording_id="r", period_ns=TS_NS, grpc_port=port)


def start_saving_viewer(url: str, path: Path) -> subprocess.Popen[bytes]:
    """The Rerun CLI as a viewer of ``url`` that saves what it pulls to ``path``."""
    argv = [sys.executable, "-m", "rerun_cli", "--save", str(path), "--bind", "127.0.0.1"]
    return subprocess.Popen(
        [*argv, "--port", str(free_port_()), url], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )


def stop_viewer(viewer: subprocess.Popen[bytes]) -> None:
    """End a viewer from :func:`start_saving_viewer`, also one stopped with SIGSTOP."""
    if viewer.poll() is not None:
        return
    os.kill(viewer.pid, signal.SIGCONT)
    viewer.send_signal(signal.SIGINT)
    try:
        viewer.wait(timeout=10)
    except subprocess.TimeoutExpired:
        viewer.kill()
        viewer.wait(timeout=10)


@pytest.mark.multiprocess
def test_live_viewer_gets_the_stream_and_a_frozen_one_does_not_stall_the_file(tmp_path: Path) -> None:
    """The Rerun CLI stands in for a viewer: it pulls from the hosted gRPC stream and saves what it gets.

    While it is frozen, far more is written than loopback socket buffers hold (~10 MB on the wire).
    """
    total = 400_000
    sink = RerunSink(tmp_path / "recording.rrd", recording_id="live", period_ns=TS_NS, grpc_port=free_port_())
    live_path = tmp_path / "viewer.rrd"
    viewer = start_saving_viewer(sink.url, live_path)

    def live_rows(at_least: int) -> int:
        deadline = time.monotonic() + 30
        rows = _rows_on_disk(live_path) if live_path.exists() else -1
        while rows < at_least and time.monotonic() < deadline:
            time.sleep(0.05)
            rows = _rows_on_disk(live_path) if live_path.exists() else -1
        return rows

    try:
        blocks = [
            ColumnBlock("x", BlockKind.SCALARS, np.arange(k, k + 200), np.ones(200))
            for k in range(0, total, 200)
        ]
        for block in blocks[:50]:
            sink.write([block])
        assert live_rows(1) >= 1  # the viewer is connected and receiving
        os.kill(viewer.pid, signal.SIGSTOP)  # a viewer that stops reading
        started = time.monotonic()
        for block in blocks[50:]:
            sink.write([block])
        sink.flush(blocking=True)
        assert time.monotonic() - started < 5.0
        rows, _ = read_rows(tmp_path / "recording.rrd")
        assert rows["x"] == total
        os.kill(viewer.pid, signal.SIGCONT)
        assert live_rows(total) == total  # it catches up from the server's buffer
    finally:
        sink.close()
        stop_viewer(viewer)


def test_the_live_stream_carries_the_envelope_and_the_file_every_sample(tmp_path: Path) -> None:
    """With ``live_rate_hz`` a viewer (the Rerun CLI saving what it pulls) gets per bucket the rows of
    the minimum and maximum, the same rows :func:`thin_block` picks; the file keeps every row, and the
    series that are not per sample reach the viewer whole."""
    sink = RerunSink(
        tmp_path / "recording.rrd",
        recording_id="thin",
        period_ns=TS_NS,
        grpc_port=free_port_(),
        live_rate_hz=50.0,
    )
    live_path = tmp_path / "viewer.rrd"
    viewer = start_saving_viewer(sink.url, live_path)
    rng = np.random.default_rng(7)
    dense = [
        ColumnBlock("x", BlockKind.SCALARS, np.arange(k, k + 1500), rng.normal(size=1500))
        for k in range(0, 15_000, 1500)
    ]
    knots = ColumnBlock("axis_A/knot/error_m", BlockKind.SCALARS, np.arange(0, 15_000, 250), np.ones(60))
    expected = sum(thin_block(b, bucket_samples(TS_NS, 50.0)).rows for b in dense)
    try:
        deadline = time.monotonic() + 30
        while not live_path.exists() and time.monotonic() < deadline:
            sink.write([ColumnBlock("warmup", BlockKind.SCALARS, np.array([0]), np.array([0.0]))])
            time.sleep(0.1)
        sink.write([*dense, knots])
        sink.flush(blocking=True)
        deadline = time.monotonic() + 30
        rows = Counter()
        while rows["x"] < expected and time.monotonic() < deadline:
            time.sleep(0.1)
            got = _rows_on_disk(live_path)
            if got >= 0:
                rows, _ = read_rows(live_path)
    finally:
        sink.close()
        stop_viewer(viewer)
    # 2 kHz as 50 buckets a second: at most two rows per bucket, a bucket split by a block end counted twice
    assert rows["x"] == expected and expected <= 2 * 10 * 39
    assert rows["axis_A/knot/error_um"] == 60
    on_file, _ = read_rows(tmp_path / "recording.rrd")
    assert on_file["x"] == 15_000 and on_file["axis_A/knot/error_um"] == 60
