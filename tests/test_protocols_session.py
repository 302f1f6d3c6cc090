"""Zenoh session settings: CLI > environment > defaults, clear errors, and the config actually built."""

import json
from pathlib import Path

import pytest

from protocols.router import DEFAULT_ROUTER_LISTEN, RouterSettings, listen_endpoints, router_config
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


CREDENTIALS_ENV = {"RC_HIL_ZENOH_USER": "controller", "RC_HIL_ZENOH_PASSWORD": "s3cret-Pa55word-long-enough"}


def test_credentials_make_an_authenticated_client_session() -> None:
    try:
        settings = resolve_settings(["tcp/127.0.0.1:7447"], env=CREDENTIALS_ENV)
    except ValueError as exc:  # the password rules live in protocols.credentials; show them if they bite
        pytest.fail(f"credentials rejected: {exc}")
    assert settings.mode is ZenohMode.CLIENT and settings.listen == ()
    view = settings.to_dict()
    assert view["user"] == "controller" and "s3cret" not in json.dumps(view)
    config = zenoh_config(settings)
    assert json.loads(config.get_json("transport/auth/usrpwd/user")) == "controller"
    with pytest.raises(ValueError, match=r"^mode 'peer' with Zenoh credentials"):
        resolve_settings(mode="peer", env=CREDENTIALS_ENV)


def test_router_config_file_is_the_base_and_listen_overrides(tmp_path: Path) -> None:
    path = tmp_path / "router.json5"
    path.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:7601"] }, adminspace: { enabled: false } }\n')
    from_file = RouterSettings.from_cli(None, path)
    assert listen_endpoints(router_config(from_file)) == ["tcp/127.0.0.1:7601"]
    assert from_file.to_dict() == {"mode": "router", "listen": [], "config_file": str(path)}
    overridden = RouterSettings.from_cli(["tcp/127.0.0.1:7602"], path)
    assert listen_endpoints(router_config(overridden)) == ["tcp/127.0.0.1:7602"]
    assert json.loads(router_config(overridden).get_json("mode")) == "router"
    with pytest.raises(ValueError, match=r"^config_file"):
        RouterSettings.from_cli(None, tmp_path / "missing.json5")
    (tmp_path / "bad.json5").write_text("{ this is not json5")
    with pytest.raises(ValueError, match=r"^config_file"):
        router_config(RouterSettings.from_cli(None, tmp_path / "bad.json5"))
