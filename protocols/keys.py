"""Zenoh key-expressions of rc-hil: the only place key strings are built or parsed.

Every key lives under ``hil/{rig}/``; see the package docstring of :mod:`protocols` for the full table.
Names that become one chunk of a key (rig, axis, service) are validated so that a typo cannot turn a key
into a wildcard (``*``, ``**``), a verbatim chunk (``$*``), or add a chunk (``/``).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

__all__ = [
    "DEFAULT_RIG",
    "KEY_ROOT",
    "RECORD_GROUP",
    "Axis",
    "KeyKind",
    "ParsedKey",
    "RigKeys",
    "ServiceName",
    "parse_key",
    "validate_name",
]

KEY_ROOT = "hil"
DEFAULT_RIG = "bench"

# Characters with a meaning in Zenoh key-expressions or selectors: chunk separator, wildcards, verbatim
# chunks ($*), and the characters Zenoh reserves ('#', '?' start fragments and parameters of a selector).
_FORBIDDEN_CHARS = frozenset("/*$#?")
#: Third chunk of a record key: ``hil/{rig}/record/<control key below the rig>`` (see RigKeys.record).
RECORD_GROUP = "record"
_MAX_NAME_LEN = 64


class Axis(StrEnum):
    """The two axes of the bench: ``A`` is position-controlled, ``B`` is the load motor."""

    A = "A"
    B = "B"


class KeyKind(StrEnum):
    """What a key carries; the value is the last chunk of the key."""

    FEEDBACK = "feedback"
    COMMAND = "command"
    SETPOINT = "setpoint"
    KNOT = "knot"
    CYCLE = "cycle"
    HEALTH = "health"
    TIMING = "timing"
    CONTROL = "control"
    EVENT = "event"


class ServiceName(StrEnum):
    """The rig's services and identities; the value is the ``{name}`` of ``hil/{rig}/service/{name}/...``.

    Also the Zenoh user names of the secure deployment's access list (docs/security.md).
    """

    EMULATOR = "emulator"
    BRIDGE_A = "bridge-a"
    BRIDGE_B = "bridge-b"
    CONTROLLER = "controller"
    DISTURBANCE = "disturbance"
    TRAJECTORY = "trajectory"
    MONITOR = "monitor"
    LAUNCHER = "launcher"
    OPERATOR = "operator"


# The chunk between rig and axis for each per-axis kind.
_AXIS_GROUP = {
    KeyKind.FEEDBACK: "drive",
    KeyKind.COMMAND: "drive",
    KeyKind.SETPOINT: "trajectory",
    KeyKind.KNOT: "trajectory",
    KeyKind.CYCLE: "trajectory",
    KeyKind.TIMING: "drive",
}


def validate_name(value: object, parameter: str) -> str:
    """Check that ``value`` can be used as one chunk of a key-expression.

    Parameters
    ----------
    value
        The candidate rig, service or axis name.
    parameter
        The parameter name quoted in the error message (``"rig"``, ``"service"``, ...).

    Returns
    -------
    str
        ``value`` unchanged.

    Raises
    ------
    ValueError
        If ``value`` is not a string, is empty or longer than 64 characters, has surrounding whitespace,
        or contains one of ``/ * $ # ?``.
    """
    if not isinstance(value, str):
        raise ValueError(f"{parameter} must be a string, got {type(value).__name__} {value!r}")
    if not value:
        raise ValueError(f"{parameter} must not be empty")
    if len(value) > _MAX_NAME_LEN:
        raise ValueError(f"{parameter} must be at most {_MAX_NAME_LEN} characters, got {len(value)}")
    if value != value.strip():
        raise ValueError(f"{parameter} must not start or end with whitespace, got {value!r}")
    bad = sorted(set(value) & _FORBIDDEN_CHARS)
    if bad:
        raise ValueError(
            f"{parameter} {value!r} contains {' '.join(repr(c) for c in bad)}; "
            "'/', '*', '$', '#' and '?' are not allowed in a key chunk"
        )
    return value


def _axis(axis: object) -> Axis:
    """Return ``axis`` as an :class:`Axis` or raise a ValueError naming the parameter."""
    if isinstance(axis, Axis):
        return axis
    if isinstance(axis, str):
        try:
            return Axis(axis)
        except ValueError:
            pass
    names = ", ".join(a.value for a in Axis)
    raise ValueError(f"axis must be one of {names}, got {axis!r}")


@dataclass(frozen=True, slots=True)
class RigKeys:
    """Key-expression builder for one rig.

    Parameters
    ----------
    rig
        Rig name, one key chunk (default ``"bench"``).

    Examples
    --------
    >>> RigKeys().feedback(Axis.A)
    'hil/bench/drive/A/feedback'
    """

    rig: str = DEFAULT_RIG

    def __post_init__(self) -> None:
        validate_name(self.rig, "rig")

    @property
    def prefix(self) -> str:
        """``hil/{rig}``."""
        return f"{KEY_ROOT}/{self.rig}"

    def _axis_key(self, kind: KeyKind, axis: Axis | str) -> str:
        return f"{KEY_ROOT}/{self.rig}/{_AXIS_GROUP[kind]}/{_axis(axis).value}/{kind.value}"

    def feedback(self, axis: Axis | str) -> str:
        """``hil/{rig}/drive/{axis}/feedback``: drive -> controllers, every Ts."""
        return self._axis_key(KeyKind.FEEDBACK, axis)

    def command(self, axis: Axis | str) -> str:
        """``hil/{rig}/drive/{axis}/command``: controller -> drive, every Ts."""
        return self._axis_key(KeyKind.COMMAND, axis)

    def setpoint(self, axis: Axis | str) -> str:
        """``hil/{rig}/trajectory/{axis}/setpoint``: trajectory service -> position controller."""
        return self._axis_key(KeyKind.SETPOINT, axis)

    def knot(self, axis: Axis | str) -> str:
        """``hil/{rig}/trajectory/{axis}/knot``: one frame per knot (via-point)."""
        return self._axis_key(KeyKind.KNOT, axis)

    def cycle(self, axis: Axis | str) -> str:
        """``hil/{rig}/trajectory/{axis}/cycle``: one frame per trajectory period."""
        return self._axis_key(KeyKind.CYCLE, axis)

    def timing(self, axis: Axis | str) -> str:
        """``hil/{rig}/drive/{axis}/timing``: the drive's schedule, a :class:`~protocols.frames.DriveTiming`
        per sample. Nothing in the loop reads it: it is published only as its record copy
        (:meth:`record`), for the recording."""
        return self._axis_key(KeyKind.TIMING, axis)

    def health(self, service: str) -> str:
        """``hil/{rig}/service/{service}/health``: liveliness token and periodic status frame."""
        validate_name(service, "service")
        return f"{KEY_ROOT}/{self.rig}/service/{service}/health"

    def control(self, service: str) -> str:
        """``hil/{rig}/service/{service}/control``: the service's queryable for live commands
        (:class:`~protocols.frames.ControlRequest` in, :class:`~protocols.frames.ControlReply` back)."""
        validate_name(service, "service")
        return f"{KEY_ROOT}/{self.rig}/service/{service}/control"

    def event(self, service: str) -> str:
        """``hil/{rig}/service/{service}/event``: the live commands the service took
        (:class:`~protocols.frames.CommandEvent`), for the recording."""
        validate_name(service, "service")
        return f"{KEY_ROOT}/{self.rig}/service/{service}/event"

    def all_control(self) -> str:
        """``hil/{rig}/service/*/control``: every service's live-command queryable."""
        return f"{KEY_ROOT}/{self.rig}/service/*/control"

    def all_events(self) -> str:
        """``hil/{rig}/service/*/event``: every service's command events."""
        return f"{KEY_ROOT}/{self.rig}/service/*/event"

    def all_health(self) -> str:
        """``hil/{rig}/service/*/health``: every service's health key (liveliness queries)."""
        return f"{KEY_ROOT}/{self.rig}/service/*/health"

    def everything(self) -> str:
        """``hil/{rig}/**``: every key of the rig (diagnostic tools; the monitor uses :meth:`monitored`)."""
        return f"{KEY_ROOT}/{self.rig}/**"

    def record(self, key: str) -> str:
        """``hil/{rig}/record/{group}/{axis}/{kind}``: the batched copy of control key ``key``.

        Every publisher of a control stream (feedback, command, set-point) also publishes the frames it
        sent, batched as columns (:class:`~protocols.frames.RecordColumns`), on this key; the monitor
        records those instead of subscribing to the control keys, so a sample's frames are not delivered
        once more each (a Zenoh delivery costs far more CPU than decoding a frame).

        Raises
        ------
        ValueError
            If ``key`` is not a feedback, command or set-point key of this rig.
        """
        parsed = parse_key(key)
        if parsed.rig != self.rig or parsed.record or parsed.kind not in RECORDED_KINDS:
            kinds = ", ".join(k.value for k in sorted(RECORDED_KINDS))
            raise ValueError(f"key {key!r} is not a control key ({kinds}) of rig {self.rig!r}")
        return f"{KEY_ROOT}/{self.rig}/{RECORD_GROUP}/{key[len(self.prefix) + 1 :]}"

    def all_records(self) -> str:
        """``hil/{rig}/record/**``: every record key."""
        return f"{KEY_ROOT}/{self.rig}/{RECORD_GROUP}/**"

    def monitored(self) -> tuple[str, ...]:
        """What the monitor subscribes to: the record keys and the low-rate keys (knot, cycle, health,
        command events)."""
        return (
            self.all_records(),
            f"{KEY_ROOT}/{self.rig}/{_AXIS_GROUP[KeyKind.KNOT]}/*/{KeyKind.KNOT.value}",
            f"{KEY_ROOT}/{self.rig}/{_AXIS_GROUP[KeyKind.CYCLE]}/*/{KeyKind.CYCLE.value}",
            self.all_health(),
            self.all_events(),
        )


@dataclass(frozen=True, slots=True)
class ParsedKey:
    """A concrete key split into its parts; ``axis`` or ``service`` is ``None`` where not applicable."""

    rig: str
    kind: KeyKind
    axis: Axis | None = None
    service: str | None = None
    record: bool = False
    """True for a record key (``hil/{rig}/record/...``): ``kind`` and ``axis`` are those of its source."""

    @property
    def source(self) -> str:
        """The key the frames were published on: the key itself, or a record key's control key."""
        if self.kind in SERVICE_KINDS:
            return f"{KEY_ROOT}/{self.rig}/service/{self.service}/{self.kind.value}"
        assert self.axis is not None
        return f"{KEY_ROOT}/{self.rig}/{_AXIS_GROUP[self.kind]}/{self.axis.value}/{self.kind.value}"


#: Kinds whose keys belong to one service (``hil/{rig}/service/{name}/{kind}``) rather than an axis.
SERVICE_KINDS = frozenset({KeyKind.HEALTH, KeyKind.CONTROL, KeyKind.EVENT})

#: Kinds with a record copy: the control streams (published every Ts, their publishers also publish the
#: copy) and the drive's timing (published as its record copy only).
RECORDED_KINDS = frozenset({KeyKind.FEEDBACK, KeyKind.COMMAND, KeyKind.SETPOINT, KeyKind.TIMING})


def parse_key(key: str) -> ParsedKey:
    """Split a concrete rc-hil key (no wildcards) into rig, kind and axis or service.

    Parameters
    ----------
    key
        A key such as ``"hil/bench/drive/A/feedback"``, or the record key of a control key
        (``"hil/bench/record/drive/A/feedback"``, parsed with ``record=True``).

    Returns
    -------
    ParsedKey

    Raises
    ------
    ValueError
        If ``key`` is not one of the rc-hil keys; the message says which chunk is wrong.
    """
    if not isinstance(key, str):
        raise ValueError(f"key must be a string, got {type(key).__name__} {key!r}")
    chunks = key.split("/")
    if len(chunks) == 6 and chunks[0] == KEY_ROOT and chunks[2] == RECORD_GROUP:
        source = parse_key("/".join(chunks[:2] + chunks[3:]))
        if source.kind not in RECORDED_KINDS:
            kinds = ", ".join(k.value for k in sorted(RECORDED_KINDS))
            raise ValueError(f"key {key!r}: a record key copies a control key ({kinds})")
        return ParsedKey(rig=source.rig, kind=source.kind, axis=source.axis, record=True)
    if len(chunks) != 5 or chunks[0] != KEY_ROOT:
        raise ValueError(f"key {key!r} is not of the form '{KEY_ROOT}/<rig>/<group>/<name>/<kind>'")
    _, rig, group, name, last = chunks
    validate_name(rig, "rig")
    try:
        kind = KeyKind(last)
    except ValueError:
        kinds = ", ".join(k.value for k in KeyKind)
        raise ValueError(f"key {key!r}: last chunk {last!r} is not one of {kinds}") from None
    if kind in SERVICE_KINDS:
        if group != "service":
            raise ValueError(
                f"key {key!r}: a {kind.value} key must be '{KEY_ROOT}/<rig>/service/<name>/{kind.value}'"
            )
        return ParsedKey(rig=rig, kind=kind, service=validate_name(name, "service"))
    expected = _AXIS_GROUP[kind]
    if group != expected:
        raise ValueError(f"key {key!r}: a {kind.value} key must have {expected!r} as third chunk")
    return ParsedKey(rig=rig, kind=kind, axis=_axis(name))
