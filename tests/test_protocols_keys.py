"""Key-expression builders and parser: exact strings, round trips, and clear errors on bad names."""

import pytest

from protocols import Axis, KeyKind, ParsedKey, RigKeys, parse_key, validate_name
from protocols.bus import key_expr_matches


def test_keys_match_the_documented_layout() -> None:
    keys = RigKeys("bench")
    assert keys.feedback(Axis.A) == "hil/bench/drive/A/feedback"
    assert keys.command("B") == "hil/bench/drive/B/command"
    assert keys.setpoint(Axis.A) == "hil/bench/trajectory/A/setpoint"
    assert keys.knot(Axis.A) == "hil/bench/trajectory/A/knot"
    assert keys.cycle(Axis.B) == "hil/bench/trajectory/B/cycle"
    assert keys.health("controller") == "hil/bench/service/controller/health"
    assert keys.all_health() == "hil/bench/service/*/health"
    assert keys.everything() == "hil/bench/**"
    assert RigKeys().rig == "bench"


@pytest.mark.parametrize("axis", list(Axis))
@pytest.mark.parametrize("kind", ["feedback", "command", "setpoint", "knot", "cycle"])
def test_parse_inverts_build_for_axis_keys(axis: Axis, kind: str) -> None:
    key = getattr(RigKeys("rig-2"), kind)(axis)
    assert parse_key(key) == ParsedKey(rig="rig-2", kind=KeyKind(kind), axis=axis)


def test_parse_health_key() -> None:
    assert parse_key(RigKeys("r").health("trajectory")) == ParsedKey(
        rig="r", kind=KeyKind.HEALTH, service="trajectory"
    )


@pytest.mark.parametrize("bad", ["", "a/b", "*", "a**", "$*", "x#", "q?", " pad", 3, None])
def test_bad_rig_raises_naming_rig(bad: object) -> None:
    with pytest.raises(ValueError, match=r"^rig"):
        RigKeys(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", ["", "a/b", "*", "$x", "x#y", "?"])
def test_bad_service_raises_naming_service(bad: str) -> None:
    with pytest.raises(ValueError, match=r"^service"):
        RigKeys().health(bad)


@pytest.mark.parametrize("bad", ["C", "a", "", "A/", "*", 1])
def test_bad_axis_raises_naming_axis(bad: object) -> None:
    with pytest.raises(ValueError, match=r"^axis"):
        RigKeys().feedback(bad)  # type: ignore[arg-type]


def test_validate_name_names_the_parameter() -> None:
    assert validate_name("ok_name-1", "thing") == "ok_name-1"
    with pytest.raises(ValueError, match="thing must not be empty"):
        validate_name("", "thing")


@pytest.mark.parametrize(
    "key",
    [
        "hil/bench/drive/A",
        "hil/bench/drive/A/feedback/extra",
        "foo/bench/drive/A/feedback",
        "hil/bench/drive/C/feedback",
        "hil/bench/trajectory/A/feedback",
        "hil/bench/drive/A/setpoint",
        "hil/bench/drive/A/speed",
        "hil/bench/drive/ctl/health",
        "hil/*/drive/A/feedback",
        "hil/bench/service/*/health",
        "hil/bench/record/trajectory/A/knot",
        "hil/bench/record/service/monitor/health",
        "hil/bench/record/drive/C/feedback",
        "hil/bench/record/record/drive/A/feedback",
        "hil/bench/other/drive/A/feedback",
    ],
)
def test_parse_rejects_malformed_keys(key: str) -> None:
    with pytest.raises(ValueError):
        parse_key(key)


@pytest.mark.parametrize("kind", ["feedback", "command", "setpoint"])
@pytest.mark.parametrize("axis", list(Axis))
def test_record_key_of_each_control_key(axis: Axis, kind: str) -> None:
    keys = RigKeys("bench")
    source = getattr(keys, kind)(axis)
    record = keys.record(source)
    assert record == "hil/bench/record/" + source.removeprefix("hil/bench/")
    parsed = parse_key(record)
    assert (parsed.rig, parsed.kind.value, parsed.axis, parsed.record) == ("bench", kind, axis, True)
    assert parsed.source == source
    assert not parse_key(source).record
    assert key_expr_matches(keys.all_records(), record)
    assert any(key_expr_matches(expr, record) for expr in keys.monitored())
    assert not any(key_expr_matches(expr, source) for expr in keys.monitored())


def test_record_refuses_what_is_not_a_control_key_of_the_rig() -> None:
    keys = RigKeys("bench")
    for bad in (keys.knot(Axis.A), keys.health("monitor"), RigKeys("other").feedback(Axis.A)):
        with pytest.raises(ValueError, match="is not a control key"):
            keys.record(bad)
    with pytest.raises(ValueError, match="is not a control key"):
        keys.record(keys.record(keys.feedback(Axis.A)))


def test_monitored_keys_cover_low_rate_streams() -> None:
    keys = RigKeys("bench")
    low_rate = [keys.knot(Axis.A), keys.cycle(Axis.B), keys.health("controller")]
    for key in low_rate:
        assert any(key_expr_matches(expr, key) for expr in keys.monitored()), key


def test_the_drive_timing_key_is_recorded_only() -> None:
    from protocols.bus import InprocBus, StreamClass, publisher_for, stream_class_of

    keys = RigKeys("bench")
    key = keys.timing(Axis.B)
    assert key == "hil/bench/drive/B/timing"
    assert parse_key(key) == ParsedKey(rig="bench", kind=KeyKind.TIMING, axis=Axis.B)
    record = keys.record(key)
    assert record == "hil/bench/record/drive/B/timing"
    assert parse_key(record).record and parse_key(record).source == key
    assert stream_class_of(key) is StreamClass.RECORD
    with InprocBus() as bus:
        publisher = publisher_for(bus, key)
        with pytest.raises(ValueError, match="record copy only"):
            publisher.put(b"x")  # type: ignore[union-attr]
