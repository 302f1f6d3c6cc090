"""Secure deployment, the access-control list: which identity may put, subscribe, serve and query what.

Who may put what is derived from :class:`~protocols.keys.RigKeys`, never from hand-written key strings:

=============  ==============================================  ==============================================
service        may put (ingress ``put``)                       may subscribe to (``declare_subscriber``)
=============  ==============================================  ==============================================
emulator       ``drive/A/feedback``, ``drive/B/feedback``      ``drive/A/command``, ``drive/B/command``
bridge-a       ``drive/A/feedback``                            ``drive/A/command``
bridge-b       ``drive/B/feedback``                            ``drive/B/command``
controller     ``drive/A/command``                             ``drive/A/feedback``, ``trajectory/A/setpoint``
disturbance    ``drive/B/command``                             ``drive/B/feedback``
trajectory     ``trajectory/{A,B}/{setpoint,knot,cycle}``      ``drive/{A,B}/feedback`` and their record keys
monitor        (nothing)                                       ``record/**``, ``trajectory/*/{knot,cycle}``
launcher       (nothing)                                       ``hil/{rig}/**``
=============  ==============================================  ==============================================

A service that may put a control key (feedback, command, set-point) may also put that key's record copy
``record/<key>`` (:meth:`~protocols.keys.RigKeys.record`), which the monitor records, and nobody else may.

The drive bridges (``rc-hil bridge linudp --axis A|B``, one real drive each) are one identity per axis,
named as they publish health (``bridge-a``, ``bridge-b``). Every service may also put its own health key
``service/{name}/health``, declare its liveliness token there, subscribe to and query every service's
health key. The router's ``default_permission`` is ``deny``: anything not granted above is dropped by
the router, in both directions (ingress: what a service sends to the router; egress: what the router
forwards to a service). The Zenoh user name of a service is its service name, so the router knows which
grant applies; unauthenticated sessions are refused at connection time.

The secure deployment is split by concept: this access list; the identities' secrets
(:mod:`protocols.credentials`); the router's configuration (:mod:`protocols.router_config`); the files of
a deployment, certificates included (:mod:`protocols.security_files`, the only one that imports
``cryptography``, used by ``rc-hil security`` alone). All are pure (no ``zenoh`` import): they return
plain dicts / JSON5 text and ``(path, value)`` pairs that :mod:`protocols.session` and
:mod:`protocols.router` insert into a ``zenoh.Config``. The settings were verified with zenoh-python
1.10.2 (``tests/test_security.py``); see ``docs/security.md``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

from protocols.credentials import check_user
from protocols.keys import RECORDED_KINDS, Axis, RigKeys, ServiceName, parse_key, validate_name

__all__ = ["Grant", "Service", "access_control_config", "service_grants"]


#: The identities the access-control list knows: the services' own names (the Zenoh user names).
Service = ServiceName


@dataclass(frozen=True, slots=True)
class Grant:
    """What one authenticated identity may do on the bus.

    Parameters
    ----------
    user
        Zenoh user name (also the service name on its health key).
    publishes
        Key-expressions the identity may put, besides its own health key.
    subscribes
        Key-expressions the identity may subscribe to (and the router may forward to it), besides every
        service's health key.
    serves
        Keys it may declare a queryable on and answer queries of (a service's own control key).
    queries
        Key-expressions it may send queries to (the operator's: every service's control key).
    """

    user: str
    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()
    speaks_for: tuple[str, ...] = ()
    """Services whose health key and liveliness token this identity may also put and declare: the
    services behind a router-to-router link (:mod:`protocols.security_link`)."""
    zid: str | None = None
    """Match the identity by Zenoh id instead of user name: a linked router that this router connects
    to does not authenticate to it (user/password goes from the connecting side to the listening one)."""

    def __post_init__(self) -> None:
        check_user(self.user, "user")
        for name in self.speaks_for:
            validate_name(name, "speaks_for")
        object.__setattr__(self, "speaks_for", tuple(self.speaks_for))
        if self.zid is not None and not re.fullmatch(r"[1-9a-f][0-9a-f]{0,31}", self.zid):
            raise ValueError(
                f"zid must be 1 to 32 lower-case hex digits, not starting with 0, got {self.zid!r}"
            )
        for name in ("publishes", "subscribes", "serves", "queries"):
            value = getattr(self, name)
            if isinstance(value, str) or not all(isinstance(k, str) and k for k in value):
                raise ValueError(f"{name} must be a sequence of non-empty key-expressions, got {value!r}")
            object.__setattr__(self, name, tuple(value))


def service_grants(keys: RigKeys, services: Iterable[str | Service] = tuple(Service)) -> dict[str, Grant]:
    """Least-privilege grants of the rc-hil services (the table in the module docstring).

    Parameters
    ----------
    keys
        The rig's key builder; every granted key comes from it.
    services
        Which identities to include (default: all of :class:`Service`).

    Returns
    -------
    dict
        Service name -> :class:`Grant`.

    Raises
    ------
    ValueError
        If a name in ``services`` is not a :class:`Service`.
    """
    drive_feedback = tuple(keys.feedback(axis) for axis in Axis)
    drive_commands = tuple(keys.command(axis) for axis in Axis)
    trajectory_out = tuple(
        key for axis in Axis for key in (keys.setpoint(axis), keys.knot(axis), keys.cycle(axis))
    )
    table = {
        Service.EMULATOR: (drive_feedback, drive_commands),
        # One real drive per bridge: its axis only, as `rc-hil bridge linudp --axis` serves.
        Service.BRIDGE_A: ((keys.feedback(Axis.A),), (keys.command(Axis.A),)),
        Service.BRIDGE_B: ((keys.feedback(Axis.B),), (keys.command(Axis.B),)),
        Service.CONTROLLER: ((keys.command(Axis.A),), (keys.feedback(Axis.A), keys.setpoint(Axis.A))),
        Service.DISTURBANCE: ((keys.command(Axis.B),), (keys.feedback(Axis.B),)),
        # Drive feedback directly, or batched from its record key (with a set-point lookahead).
        Service.TRAJECTORY: (trajectory_out, drive_feedback + tuple(keys.record(k) for k in drive_feedback)),
        Service.MONITOR: ((), keys.monitored()),
        Service.LAUNCHER: ((), (keys.everything(),)),
        # Live commands (protocols.control): only the operator asks; it reads what `rc-hil status` shows.
        Service.OPERATOR: ((), tuple(keys.record(k) for k in drive_feedback)),
    }
    # Every service but the two tools answers live commands on its own control key and records the
    # ones it took on its own event key.
    tools = (Service.LAUNCHER, Service.OPERATOR)
    grants: dict[str, Grant] = {}
    for name in services:
        try:
            service = Service(name)
        except ValueError:
            known = ", ".join(s.value for s in Service)
            raise ValueError(f"services: {name!r} is not one of {known}") from None
        publishes, subscribes = table[service]
        # Whoever may publish a control key may publish its record copy (and nobody else).
        records = tuple(keys.record(key) for key in publishes if parse_key(key).kind in RECORDED_KINDS)
        serves: tuple[str, ...] = ()
        events: tuple[str, ...] = ()
        if service not in tools:
            serves, events = (keys.control(service.value),), (keys.event(service.value),)
        queries = (keys.all_control(),) if service is Service.OPERATOR else ()
        grants[service.value] = Grant(
            service.value, publishes + records + events, subscribes, serves, queries
        )
    return grants


def _rule(rule_id: str, flow: str, messages: Sequence[str], key_exprs: Sequence[str]) -> dict[str, object]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(dict.fromkeys(key_exprs)),  # de-duplicated, order kept
    }


def access_control_config(
    keys: RigKeys, grants: Mapping[str, Grant], require_certificate: bool = False
) -> dict[str, object]:
    """The router's ``access_control`` block: default deny, one subject and one policy per identity.

    Per identity ``u`` (subject ``usernames: [u]``) the rules allow:

    * ingress ``put`` on ``u``'s publishes and its own health key;
    * ingress ``declare_subscriber`` on ``u``'s subscribes and every health key;
    * ingress ``liveliness_token`` on its own health key, ``liveliness_query`` and
      ``declare_liveliness_subscriber`` on every health key;
    * egress ``put`` (delivery to ``u``) on ``u``'s subscribes and every health key;
    * egress ``liveliness_token`` on every health key (liveliness queries and subscribers see tokens);
    * egress ``declare_subscriber`` on ``hil/{rig}/**``, so a publisher learns of every subscriber that
      wants its key (a declaration carries no data).

    * for a service that ``serves`` its control key: ingress ``declare_queryable`` and ``reply`` there,
      egress ``query`` (queries delivered to it) there;
    * for the identity that ``queries`` (the operator): ingress ``query``, egress ``reply`` on those keys.

    Everything else (other queries and queryables, deletes, other keys) falls to
    ``default_permission: deny``: only the operator may send a live command.

    Parameters
    ----------
    keys
        The rig's key builder.
    grants
        Identity -> :class:`Grant`, e.g. from :func:`service_grants`.
    require_certificate
        With mutual TLS: a subject matches only if the user name *and* the client certificate's common
        name are both ``u`` (zenoh ANDs the properties of one subject).

    Returns
    -------
    dict
        JSON-ready value of the ``access_control`` config key.
    """
    if not grants:
        raise ValueError("grants must name at least one identity")
    rules: list[dict[str, object]] = []
    policies: list[dict[str, object]] = []
    subjects: list[dict[str, object]] = []
    all_health = keys.all_health()
    for name, grant in grants.items():
        if name != grant.user:
            raise ValueError(f"grants: key {name!r} differs from its grant's user {grant.user!r}")
        own_health = [keys.health(user) for user in (grant.user, *grant.speaks_for)]
        user_rules = [
            _rule(f"{name}/ingress/put", "ingress", ["put"], [*grant.publishes, *own_health]),
            _rule(
                f"{name}/ingress/declare_subscriber",
                "ingress",
                ["declare_subscriber"],
                [*grant.subscribes, all_health],
            ),
            _rule(f"{name}/ingress/liveliness_token", "ingress", ["liveliness_token"], own_health),
            _rule(
                f"{name}/ingress/liveliness",
                "ingress",
                ["liveliness_query", "declare_liveliness_subscriber"],
                [all_health],
            ),
            _rule(f"{name}/egress/put", "egress", ["put"], [*grant.subscribes, all_health]),
            _rule(f"{name}/egress/liveliness_token", "egress", ["liveliness_token"], [all_health]),
            _rule(f"{name}/egress/declare_subscriber", "egress", ["declare_subscriber"], [keys.everything()]),
        ]
        if grant.serves:  # a service's queryable: declared by it, queries delivered to it, its replies out
            user_rules += [
                _rule(f"{name}/ingress/queryable", "ingress", ["declare_queryable", "reply"], grant.serves),
                _rule(f"{name}/egress/query", "egress", ["query"], grant.serves),
            ]
        if grant.queries:  # the operator: its queries in, the replies delivered to it
            user_rules += [
                _rule(f"{name}/ingress/query", "ingress", ["query"], grant.queries),
                _rule(f"{name}/egress/reply", "egress", ["reply", "declare_queryable"], grant.queries),
            ]
        rules.extend(user_rules)
        subject: dict[str, object] = {"id": name, "usernames": [grant.user]}
        if grant.zid is not None:
            subject = {"id": name, "zids": [grant.zid]}
        elif require_certificate:
            subject["cert_common_names"] = [grant.user]
        subjects.append(subject)
        policies.append({"id": name, "rules": [r["id"] for r in user_rules], "subjects": [name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
