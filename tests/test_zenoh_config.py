"""Zenoh session configuration: loopback-only defaults, flags, config/router.yaml, errors naming keys."""
import argparse
import json
from pathlib import Path

import pytest

from tracker.bench.zenoh import free_port
from tracker.cli.options import add_zenoh_arguments, zenoh_settings as settings_from_args
from tracker.wire.zenoh_config import (ROUTER_YAML, ZenohConfigError, ZenohSessionError, ZenohSettings, build_config,
                                       close_session, open_session)


def _get(cfg, key):
    return json.loads(cfg.get_json(key))


def test_default_is_loopback_peer_without_multicast():
    cfg = build_config(ZenohSettings())
    assert _get(cfg, "mode") == "peer"
    assert _get(cfg, "scouting/multicast/enabled") is False
    eps = _get(cfg, "connect/endpoints") + _get(cfg, "listen/endpoints")
    assert eps and all(e.startswith("tcp/127.0.0.1:") for e in eps)
    assert "tcp/127.0.0.1:7447" in _get(cfg, "connect/endpoints")
    # The rendezvous port being taken by another process must not stop us.
    assert _get(cfg, "listen/exit_on_failure") is False


def test_router_yaml_is_client_mode_to_a_router():
    assert ROUTER_YAML.is_file()
    cfg = build_config(ZenohSettings(config_file=str(ROUTER_YAML)))
    assert _get(cfg, "mode") == "client"
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(cfg, "scouting/multicast/enabled") is False


def test_flags_override_file():
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    args = p.parse_args(["-c", str(ROUTER_YAML), "-e", "tcp/127.0.0.1:9999", "-m", "peer", "-l", "tcp/127.0.0.1:0"])
    cfg = build_config(settings_from_args(args))
    assert _get(cfg, "mode") == "peer"
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:9999"]
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:0"]


def test_long_only_flags_for_commands_with_their_own_short_flags():
    p = argparse.ArgumentParser()
    p.add_argument("-c", dest="pipeline_config")
    add_zenoh_arguments(p, short=False)
    args = p.parse_args(["-c", "x.yaml", "--zenoh-config", str(ROUTER_YAML), "--mode", "client"])
    assert args.pipeline_config == "x.yaml" and settings_from_args(args).config_file == str(ROUTER_YAML)
    p = argparse.ArgumentParser()
    p.add_argument("-c", "--config", dest="pipeline_config")
    add_zenoh_arguments(p, short="mel")
    args = p.parse_args(["-c", "x.yaml", "--zenoh-config", str(ROUTER_YAML), "-e", "tcp/127.0.0.1:1", "-m", "client"])
    s = settings_from_args(args)
    assert (s.config_file, s.connect, s.mode) == (str(ROUTER_YAML), ("tcp/127.0.0.1:1",), "client")


@pytest.mark.parametrize("text,key", [
    ("mode: banana\n", "mode"),
    ("connect:\n  endpoints: [nonsense]\n", "connect/endpoints"),
    ("scouting:\n  multicast:\n    enabled: maybe\n", "scouting/multicast/enabled"),
    ("bogus_section:\n  x: 1\n", "bogus_section/x"),
])
def test_invalid_config_names_the_key(tmp_path: Path, text, key):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ZenohConfigError) as e:
        build_config(ZenohSettings(config_file=str(f)))
    assert f"'{key}'" in str(e.value) and str(f) in str(e.value)


def test_unreadable_config_files(tmp_path: Path):
    with pytest.raises(ZenohConfigError, match="not found"):
        build_config(ZenohSettings(config_file=str(tmp_path / "missing.yaml")))
    f = tmp_path / "list.yaml"
    f.write_text("- 1\n")
    with pytest.raises(ZenohConfigError, match="mapping"):
        build_config(ZenohSettings(config_file=str(f)))
    f = tmp_path / "broken.json5"
    f.write_text("{mode: 'peer', ")
    with pytest.raises(ZenohConfigError, match="broken.json5"):
        build_config(ZenohSettings(config_file=str(f)))


def test_invalid_flag_value_names_the_flag():
    with pytest.raises(ZenohConfigError, match="-e/--connect"):
        build_config(ZenohSettings(connect=("not-an-endpoint",)))


def test_client_without_router_fails_fast_and_says_why():
    port = free_port()  # nothing listens there
    with pytest.raises(ZenohSessionError) as e:
        open_session(ZenohSettings(mode="client", port=port, overrides=(("connect/timeout_ms", 0),)))
    msg = str(e.value)
    assert f"tcp/127.0.0.1:{port}" in msg and "router" in msg


def test_open_and_close_loopback_session():
    s = open_session(ZenohSettings.loopback(free_port()))
    assert str(s.zid())
    assert close_session(s)
    assert s.is_closed()
