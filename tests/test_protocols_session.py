"""Zenoh session settings: CLI > environment > defaults, clear errors, and the config actually built."""

import json

import pytest

from protocols.router import DEFAULT_ROUTER_LISTEN, RouterSettings, router_config
from protocols.session import (
    DEFAULT_CONNECT,
    DEFAULT_PEER_LISTEN,
    SessionSettings,
    ZenohMode,
    resolve_settings,
    zenoh_config,
)


def test_embedded_defaults() -> None:
    settings = resolve_settings(env={})
    assert settings == SessionSettings(ZenohMode.PEER, (DEFAULT_CONNECT,), (DEFAULT_PEER_LISTEN,))
    assert DEFAULT_CONNECT == "tcp/127.0.0.1:7447"


def test_environment_then_cli_precedence() -> None:
    env = {
        "RC_HIL_CONNECT": "tcp/127.0.0.1:8000, tcp/127.0.0.1:8001",
        "RC_HIL_LISTEN": "tcp/127.0.0.1:9000",
        "RC_HIL_ZENOH_MODE": "peer",
    }
    from_env = resolve_settings(env=env)
    assert from_env.connect == ("tcp/127.0.0.1:8000", "tcp/127.0.0.1:8001")
    assert from_env.listen == ("tcp/127.0.0.1:9000",)
    from_cli = resolve_settings(["tcp/router:7447"], None, "client", env={"RC_HIL_ZENOH_MODE": "peer"})
    assert from_cli == SessionSettings(ZenohMode.CLIENT, ("tcp/router:7447",), ())


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "router"}, "^mode"),
        ({"connect": ["127.0.0.1:7447"]}, "^connect"),
        ({"connect": ["tcp/127.0.0.1:99999"]}, "^connect"),
        ({"connect": ["tcp/localhost"]}, "^connect"),
        ({"listen": ["foo/bar"]}, "^listen"),
        ({"listen": ["tcp/127.0.0.1:0"], "mode": "client"}, "^listen"),
    ],
)
def test_bad_values_name_the_option(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        resolve_settings(env={}, **kwargs)  # type: ignore[arg-type]


def test_bad_environment_value_is_an_error_too() -> None:
    with pytest.raises(ValueError, match=r"^mode"):
        resolve_settings(env={"RC_HIL_ZENOH_MODE": "bogus"})


def test_zenoh_config_has_mode_endpoints_and_scouting() -> None:
    config = zenoh_config(resolve_settings(["tcp/127.0.0.1:7500"], None, "peer", env={}))
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7500"]
    assert json.loads(config.get_json("listen/endpoints")) == [DEFAULT_PEER_LISTEN]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("scouting/gossip/enabled")) is True


def test_router_config_listens_on_loopback_by_default() -> None:
    settings = RouterSettings.from_cli(None)
    assert settings.listen == (DEFAULT_ROUTER_LISTEN,) == ("tcp/127.0.0.1:7447",)
    config = router_config(settings)
    assert json.loads(config.get_json("mode")) == "router"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    with pytest.raises(ValueError, match=r"^listen"):
        RouterSettings.from_cli(["nope"])
