"""What an engineer sees in the viewer, read from the recording without a browser (issue 18).

A short run of every kind of frame goes through the real core and sink; the tests then read the .rrd back
with Rerun's reader: the blueprint's panels (names with units, what each shows), the series' names and
colours (sent as static ``SeriesLines`` / ``SeriesPoints``) and the chunks. The web viewer test starts the
monitor node with ``--viewer web`` and reads the page and the sockets it listens on.
"""

from __future__ import annotations

import json
import re
import threading
import time
import urllib.request
from collections import defaultdict
from pathlib import Path

import pytest
import rerun as rr

from protocols import (
    Axis,
    ControlWord,
    CycleFrame,
    DriveCommand,
    DriveFeedback,
    DriveState,
    DriveTiming,
    ErrorCode,
    HealthFrame,
    KnotFrame,
    RigKeys,
    Setpoint,
)
from protocols.bus import InprocBus, InprocNetwork, publisher_for
from protocols.node import StopFlag
from services.monitor.core import MonitorConfig, MonitorCore
from services.monitor.layout import LIVE_NAME
from services.monitor.node import MonitorNodeConfig, ViewerMode, run
from services.monitor.rerun_sink import RerunSink, default_blueprint, free_port

KEYS = RigKeys("bench")
TS_NS = 2_000_000  # Ts = 2 ms
SAMPLES = 3000  # 6 s: 2 periods of n = 20 via-points at T = 0.15 s
N_KNOTS, KNOT_SAMPLES = 20, 75
FAULT_AT = 2500  # drive B reports an error from here on
RC_FROM = 1500  # the set-points' RC flag from here on (period 1)


def frames_of_sample(k: int) -> list[tuple[str, object]]:
    """Every stream the monitor records, for sample ``k`` (the drive's timing as its record copy)."""
    error_b = int(ErrorCode.COMMAND_WATCHDOG) if k >= FAULT_AT else 0
    state_b = DriveState.ERROR if error_b else DriveState.OPERATION_ENABLED
    operate = int(ControlWord.operate())
    out: list[tuple[str, object]] = [
        (
            KEYS.feedback(Axis.A),
            DriveFeedback(k, k * TS_NS, 0x37, DriveState.OPERATION_ENABLED, 0, 0, k, 800, 810),
        ),
        (KEYS.feedback(Axis.B), DriveFeedback(k, k * TS_NS, 0x37, state_b, 0, error_b, k, -90, -95)),
        (KEYS.setpoint(Axis.A), Setpoint(k + 1, (k + 1) * 1e-6, 1e-3, k // 1500, k >= RC_FROM)),
        (KEYS.command(Axis.A), DriveCommand(k, operate, 810, None)),
        (KEYS.command(Axis.B), DriveCommand(k, operate, -95, None)),
        (KEYS.timing(Axis.A), DriveTiming(k, 20_000, k == 100, 0)),
        (KEYS.timing(Axis.B), DriveTiming(k, 21_000, False, 1 if k == 200 else 0)),
    ]
    if k % KNOT_SAMPLES == 0:
        cycle, i = divmod(k // KNOT_SAMPLES, N_KNOTS)
        updated = i if cycle >= 1 else -1
        out.append(
            (KEYS.knot(Axis.A), KnotFrame(cycle, i, k, 0.05, 0.049, 1e-3, updated, 0.05, 0.0501, cycle >= 1))
        )
        if i == N_KNOTS - 1:
            out.append((KEYS.cycle(Axis.A), CycleFrame(cycle, 1e-3, 5e-4, 2e-3, cycle >= 1, True, "")))
    if k % 250 == 0:
        for service in ("emulator", "controller"):
            counters = {"samples": k, "faults": int(k >= FAULT_AT)}
            health = HealthFrame(service, 1, k * TS_NS, "running", counters, {"latency_p99_us": 400.0})
            out.append((KEYS.health(service), health))
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A recording of the stream through the real core and sink, on the stream's own clock."""
    path = tmp_path_factory.mktemp("view") / "recording.rrd"
    core = MonitorCore(MonitorConfig(period_ns=TS_NS, knots_per_cycle=N_KNOTS))
    with (
        InprocBus() as bus,
        RerunSink(path, recording_id="view", period_ns=TS_NS, blueprint=default_blueprint()) as sink,
    ):
        inbox = bus.inbox(list(KEYS.monitored()))
        publishers: dict[str, object] = {}
        for k in range(SAMPLES):
            for key, frame in frames_of_sample(k):
                publisher = publishers.get(key) or publishers.setdefault(key, publisher_for(bus, key))
                if key.endswith("/timing"):
                    publisher.hold(frame)
                else:
                    publisher.put(frame.encode())
            for message in iter(lambda: inbox.recv(0), None):
                sink.write(core.step(message.key, message.payload, k * TS_NS))
        for publisher in publishers.values():
            getattr(publisher, "flush", lambda: None)()
        for message in iter(lambda: inbox.recv(0), None):
            sink.write(core.step(message.key, message.payload, SAMPLES * TS_NS))
        sink.write(core.close())
    return path


def _columns(chunk: rr.chunk.Chunk) -> dict[str, list]:
    batch = chunk.to_record_batch()
    return {
        name: batch.column(name).to_pylist()
        for name in batch.schema.names
        if ":" in name and not str(batch.column(name).type).startswith("timestamp")
    }


def blueprint_views(path: Path) -> dict[str, dict]:
    """The blueprint's views by display name: kind, origin and content queries."""
    reader = rr.chunk.RrdReader(path)
    (entry,) = reader.blueprints()
    parts: dict[str, dict] = defaultdict(dict)
    for chunk in reader.stream(store=entry):
        match = re.fullmatch(r"/view/([0-9a-f-]+)(/\w+)?", chunk.entity_path)
        if match:
            for name, values in _columns(chunk).items():
                parts[match.group(1)][name] = values[-1]
    views = {}
    for part in parts.values():
        views[part["ViewBlueprint:display_name"][0]] = {
            "kind": part["ViewBlueprint:class_identifier"][0],
            "origin": part["ViewBlueprint:space_origin"][0],
            "queries": part.get("ViewContents:query", ["$origin/**"]),
            "legend": part.get("PlotLegend:visible", [True])[0],
        }
    return views


def recorded(path: Path) -> tuple[dict[str, int], dict[str, dict[str, list]]]:
    """Rows per entity, and the static style components (names, colours, markers) per entity."""
    rows: dict[str, int] = defaultdict(int)
    styles: dict[str, dict[str, list]] = defaultdict(dict)
    for chunk in rr.chunk.RrdReader(path).stream():
        if chunk.is_static:
            for name, values in _columns(chunk).items():
                if name.startswith(("SeriesLines:", "SeriesPoints:")):
                    styles[chunk.entity_path][name] = values[-1]
        else:
            rows[chunk.entity_path] += chunk.num_rows
    return rows, styles


def matched(query: str, origin: str, entities: set[str]) -> set[str]:
    """Entities a view query ``+ /path`` or ``+ /path/**`` (or ``$origin/**``) takes."""
    path = query.removeprefix("+ ").replace("$origin", origin.rstrip("/"))
    if path.endswith("/**"):
        prefix = path.removesuffix("/**")
        return {e for e in entities if e == prefix or e.startswith(prefix + "/")}
    return {path} & entities


def test_every_panel_names_its_unit_and_shows_recorded_series(recording: Path) -> None:
    views = blueprint_views(recording)
    rows, _ = recorded(recording)
    entities = set(rows)
    assert len(views) == 12
    for name, view in views.items():
        if view["kind"] == "TimeSeries":
            assert re.search(r"\[[^\]]+\]", name), f"panel {name!r} does not name its unit"
        taken = set().union(*(matched(q, view["origin"], entities) for q in view["queries"]))
        assert taken, f"panel {name!r} shows nothing of the recording"
        for query in view["queries"]:
            if not query.endswith("/**"):  # a single series named in a panel must exist
                assert matched(query, view["origin"], entities), f"{name!r}: {query!r} is not recorded"
    # The paper's views: Fig. 6 (reference, actual, via-points) and Fig. 8 (error at the via-points).
    fig6 = next(v for n, v in views.items() if n.startswith("Fig. 6"))
    assert set(fig6["queries"]) == {
        "+ /axis_A/setpoint/position_mm",
        "+ /axis_A/feedback/position_mm",
        "+ /axis_A/knot/target_mm",
        "+ /axis_A/knot/measured_mm",
    }
    fig8 = next(v for n, v in views.items() if n.startswith("Fig. 8"))
    assert "+ /axis_A/knot/error_um" in fig8["queries"] and "+ /axis_A/markers/**" in fig8["queries"]
    # Twenty control points in one panel: as changes from p*, without a legend cut at five.
    (points,) = (v for n, v in views.items() if n.startswith("Control points"))
    assert points["queries"] == ["+ /axis_A/control_points/change_um"] and points["legend"] is False


def test_series_have_units_distinct_names_and_colours(recording: Path) -> None:
    rows, styles = recorded(recording)
    unit_of = {"_mm": "[mm]", "_um": "[µm]", "_a": "[A]", "_us": "[µs]", "_per_s": "[1/s]", "_mm_s": "[mm/s]"}
    for entity in rows:
        style = styles.get(entity, {})
        names = style.get("SeriesLines:names") or style.get("SeriesPoints:names")
        if entity == "/events":
            continue
        assert names, f"{entity}: no series name"
        suffix = next((s for s in sorted(unit_of, key=len, reverse=True) if entity.endswith(s)), None)
        if suffix is not None:
            assert all(unit_of[suffix] in n for n in names), (entity, names)
    views = blueprint_views(recording)
    for panel in ("Fig. 6", "Fig. 8", "Currents", "Errors per period", "Tracking error"):
        (view,) = (v for n, v in views.items() if n.startswith(panel))
        shown = sorted(set().union(*(matched(q, view["origin"], set(rows)) for q in view["queries"])))
        names = [
            n for e in shown for n in styles[e].get("SeriesLines:names", styles[e].get("SeriesPoints:names"))
        ]
        assert len(set(names)) == len(names) == len(shown), (panel, names)
        colors = [styles[e].get("SeriesLines:colors", styles[e].get("SeriesPoints:colors")) for e in shown]
        assert all(colors) and len({tuple(c) for c in colors}) == len(colors), (panel, colors)
    assert styles["/axis_A/setpoint/position_mm"]["SeriesLines:names"] == ["A set-point q* [mm]"]
    assert styles["/axis_A/feedback/position_mm"]["SeriesLines:names"] == ["A measured q [mm]"]
    assert styles["/axis_A/knot/target_mm"]["SeriesPoints:markers"]  # via-points drawn as markers
    names = styles["/axis_A/control_points/change_um"]["SeriesLines:names"]
    assert names == [f"A p{j} − p*{j} [µm]" for j in range(N_KNOTS)]


def test_counters_are_rates_and_events_are_markers(recording: Path) -> None:
    rows, styles = recorded(recording)
    reader = rr.chunk.RrdReader(recording)
    values: dict[str, list[list[float]]] = defaultdict(list)
    for chunk in reader.stream():
        if not chunk.is_static and chunk.entity_path.startswith(
            ("/rates/", "/axis_A/markers/", "/axis_B/markers/")
        ):
            values[chunk.entity_path] += chunk.to_record_batch().column("Scalars:scalars").to_pylist()
    # A service's rates are one vector entity, a named column per counter (a viewer's cost is per
    # entity and chunk: one entity per counter made it fall behind the loop).
    names = styles["/rates/emulator"]["SeriesLines:names"]
    assert "emulator samples [1/s]" in names and all(n.endswith("[1/s]") for n in names)
    column = {
        name: [row[i] for row in values["/rates/emulator"] if i < len(row)] for i, name in enumerate(names)
    }
    # 250 samples of 2 ms between health frames: 500 samples per second in every row.
    assert column["emulator samples [1/s]"] == [pytest.approx(500.0)] * len(values["/rates/emulator"])
    # A fault counter stepping from 0 to 1 shows as a blip of 2/s, not as a line flat at 0 beside 60,000.
    assert max(column["emulator faults [1/s]"]) == pytest.approx(2.0)
    assert not any(e.startswith("/timing/emulator/") for e in rows)
    figures = styles["/timing/emulator"]["SeriesLines:names"]
    assert figures and all(n.endswith("[µs]") for n in figures if "latency" in n or "jitter" in n)
    assert values["/axis_A/markers/rc_on"] == [[0.0]] and rows["/axis_A/markers/rc_on"] == 1
    assert rows["/axis_B/markers/fault"] == 1
    assert styles["/axis_B/markers/fault"]["SeriesPoints:names"] == ["B drive fault"]


def test_the_closed_recording_has_chunks_of_thousands_of_rows(recording: Path) -> None:
    sizes = {c.entity_path: c.num_rows for c in rr.chunk.RrdReader(recording).stream() if not c.is_static}
    # 3000 samples of each per-sample series: one chunk each (the live stream had 0.75 s blocks).
    assert sizes["/axis_A/feedback/position_mm"] == SAMPLES
    assert sizes["/axis_B/command/demand_current_a"] == SAMPLES
    total = sum(1 for c in rr.chunk.RrdReader(recording).stream() if not c.is_static)
    assert total < 80


def _listening_addresses(port: int) -> set[str]:
    """Local IPv4 addresses with a socket listening on ``port`` (``/proc/net/tcp``, state 0A)."""
    found = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        address, hex_port = local.split(":")
        if state == "0A" and int(hex_port, 16) == port:
            found.add(".".join(str(int(address[i : i + 2], 16)) for i in (6, 4, 2, 0)))
    return found


@pytest.mark.multiprocess
def test_web_viewer_is_served_on_loopback_once_the_stream_is_up(tmp_path: Path) -> None:
    network = InprocNetwork()
    stop = StopFlag()
    grpc_port, web_port = free_port(), free_port()
    config = MonitorNodeConfig(
        out_dir=tmp_path, viewer=ViewerMode.WEB, grpc_port=grpc_port, web_port=web_port
    )
    thread = threading.Thread(
        target=run,
        args=(config,),
        kwargs={"bus": InprocBus("bench", network), "stop": stop, "install_signals": False},
        daemon=True,
    )
    thread.start()
    try:
        bus = InprocBus("bench", network)
        deadline = time.monotonic() + 30
        while "monitor" not in bus.alive_services():
            assert time.monotonic() < deadline and thread.is_alive(), "monitor never became alive"
            time.sleep(0.01)
        # Alive means: the page answers, its address is in live.json, and both servers are on loopback.
        live = json.loads((tmp_path / LIVE_NAME).read_text())
        assert live["live_stream"] == f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        assert live["web_viewer"].startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp")
        assert live["recording"] == str(tmp_path / "recording.rrd")
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
        assert _listening_addresses(web_port) == {"127.0.0.1"}
        assert _listening_addresses(grpc_port) == {"127.0.0.1"}
    finally:
        stop.set("test")
        thread.join(timeout=30)
    assert not thread.is_alive()
    assert _listening_addresses(web_port) == set()  # the page goes with the monitor
