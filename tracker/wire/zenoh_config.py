"""Zenoh session configuration shared by the tracker's sink, `any6d subscribe`, the client API and the
bench: safe loopback defaults, the usual `-m/-e/-l/-c` flags, and config files with errors that name
the offending key.

Default (no flags, no file): peer mode, multicast scouting off, everything on 127.0.0.1. Every process
listens on the rendezvous port (7447) if it is free, and on a random loopback port otherwise, and
connects to the rendezvous port; so the first process to start owns the port, the others connect to it
and gossip finds the rest. No packet leaves the machine. A `zenohd` (or rmw_zenohd) already on 7447 is
simply the process that owns the port. For several machines use client mode to routers
(config/router.yaml, `-c config/router.yaml`).
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tracker.core.config import data_path

DEFAULT_PORT = 7447
MODES = ("peer", "client", "router")
ROUTER_YAML = data_path("config", "router.yaml")

# Ceiling on how long a DROP put may wait for room in a full transmit queue before dropping
# (zenoh's default is 1000 us); the tracker's publish call must stay under 1 ms.
DROP_WAIT_US = 200
# Transmit queue depth (batches) for data priority; zenoh's default of 2 overflows when one frame's
# 5+ express samples (one batch each) arrive faster than the tx thread gets CPU, and DROP then drops.
DATA_QUEUE_BATCHES = 16


CLOSE_TIMEOUT_S = 10.0  # zenoh's own bound on Session.close() with an unresponsive peer


class ZenohConfigError(ValueError):
    """Invalid Zenoh configuration; the message names the file and key."""


class ZenohSessionError(RuntimeError):
    """The Zenoh session could not be opened (e.g. no router reachable in client mode)."""


@dataclass(frozen=True)
class ZenohSettings:
    """What the user asked for. Empty `connect`/`listen` mean "the loopback defaults" unless a config
    file gives its own; flags given explicitly override the file."""

    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    port: int = DEFAULT_PORT
    overrides: tuple[tuple[str, Any], ...] = field(default=())  # extra (key path, value) pairs

    @staticmethod
    def loopback(port: int, mode: str = "peer") -> "ZenohSettings":
        """Peer (or client/router) session on 127.0.0.1:`port` only; what tests use with a free port."""
        return ZenohSettings(mode=mode, port=port)

    def build(self) -> "zenoh.Config":  # noqa: F821
        return build_config(self)

    def describe(self) -> str:
        """One line: mode and endpoints as they will be used."""
        cfg = build_config(self)
        parts = [f"mode={_get(cfg, 'mode')}"]
        if self.config_file:
            parts.append(f"config={self.config_file}")
        parts.append("connect=" + ",".join(_get(cfg, "connect/endpoints") or []))
        listen = _get(cfg, "listen/endpoints")
        parts.append("listen=" + ",".join(listen if isinstance(listen, list) else []))
        return " ".join(parts)


def _default_connect(s: ZenohSettings) -> tuple[str, ...]:
    return () if s.mode == "router" else (f"tcp/127.0.0.1:{s.port}",)


def _default_listen(s: ZenohSettings) -> tuple[str, ...]:
    if s.mode == "client":
        return ()
    if s.mode == "router":
        return (f"tcp/127.0.0.1:{s.port}",)
    return (f"tcp/127.0.0.1:{s.port}", "tcp/127.0.0.1:0")


_MSG = re.compile(r'msg: "((?:[^"\\]|\\.)*)"')


def _zenoh_message(exc: Exception) -> str:
    text = str(exc)
    m = _MSG.search(text)
    if m:
        text = m.group(1).encode().decode("unicode_escape")
    text = re.sub(r"\s+at /\S+:\d+\.?", "", text)
    text = re.sub(r'^Str\("(.*)"\)$', r"\1", text.strip())
    return " ".join(text.split())


def _flatten(tree: Any, prefix: str = "") -> list[tuple[str, Any]]:
    if isinstance(tree, dict) and tree:
        out = []
        for k, v in tree.items():
            if not isinstance(k, str) or not k or "/" in k:
                raise ZenohConfigError(f"invalid key {prefix + str(k)!r}")
            out += _flatten(v, f"{prefix}{k}/")
        return out
    return [(prefix.rstrip("/"), tree)]


def _load_file(path: str | Path):
    """Read a Zenoh config file (.yaml/.yml, .json or .json5) into a zenoh.Config, key by key for
    YAML/JSON so that an error names the key."""
    import zenoh

    p = Path(path)
    if not p.is_file():
        raise ZenohConfigError(f"zenoh config file not found: {p}")
    text = p.read_text()
    if p.suffix == ".json5":
        try:
            return zenoh.Config.from_json5(text)
        except Exception as e:
            raise ZenohConfigError(f"{p}: {_zenoh_message(e)}") from None
    try:
        if p.suffix in (".yaml", ".yml"):
            import yaml
            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as e:  # yaml.YAMLError, json.JSONDecodeError
        raise ZenohConfigError(f"{p}: cannot parse: {' '.join(str(e).split())}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ZenohConfigError(f"{p}: top level must be a mapping, got {type(data).__name__}")
    cfg = zenoh.Config()
    for key, value in _flatten(data):
        _insert(cfg, key, value, str(p))
    return cfg


def _insert(cfg, key: str, value: Any, origin: str) -> None:
    if key == "mode" and value not in MODES:
        raise ZenohConfigError(f"{origin}: key 'mode': {value!r} is not one of {', '.join(MODES)}")
    try:
        cfg.insert_json5(key, json.dumps(value))
    except Exception as e:
        raise ZenohConfigError(f"{origin}: key {key!r}: {_zenoh_message(e)}") from None


def _get(cfg, key: str) -> Any:
    return json.loads(cfg.get_json(key))


def build_config(settings: ZenohSettings | None = None):
    """A zenoh.Config from settings: the file first (if any), then the flags on top, then safe
    defaults for whatever both left unsaid (mode, endpoints, multicast scouting off)."""
    import zenoh

    s = settings or ZenohSettings()
    cfg = _load_file(s.config_file) if s.config_file else zenoh.Config()
    if s.mode is not None:
        _insert(cfg, "mode", s.mode, "flag -m/--mode")
    mode = _get(cfg, "mode") or "peer"
    _insert(cfg, "mode", mode, "defaults")
    eff = ZenohSettings(mode=mode, port=s.port)
    if s.connect:
        _insert(cfg, "connect/endpoints", list(s.connect), "flag -e/--connect")
    elif not _get(cfg, "connect/endpoints"):
        _insert(cfg, "connect/endpoints", list(_default_connect(eff)), "defaults")
    if s.listen:
        _insert(cfg, "listen/endpoints", list(s.listen), "flag -l/--listen")
    elif not isinstance(_get(cfg, "listen/endpoints"), list):
        _insert(cfg, "listen/endpoints", list(_default_listen(eff)), "defaults")
        if mode == "peer" and _get(cfg, "listen/exit_on_failure") is None:
            # The rendezvous port is usually owned by whoever started first; not an error.
            _insert(cfg, "listen/exit_on_failure", False, "defaults")
    if _get(cfg, "scouting/multicast/enabled") is None:
        _insert(cfg, "scouting/multicast/enabled", False, "defaults")
    drop_wait = "transport/link/tx/queue/congestion_control/drop/wait_before_drop"
    if _get(cfg, drop_wait) == 1000:  # zenoh's default: left unsaid
        _insert(cfg, drop_wait, DROP_WAIT_US, "defaults")
    queue_key = "transport/link/tx/queue/size/data"
    if _get(cfg, queue_key) == 2:  # zenoh's default: left unsaid
        _insert(cfg, queue_key, DATA_QUEUE_BATCHES, "defaults")
    for key, value in s.overrides:
        _insert(cfg, key, value, "override")
    return cfg


def open_session(settings: ZenohSettings | None = None):
    """Open a Zenoh session; failures become ZenohSessionError with the settings in the message."""
    import zenoh

    s = settings or ZenohSettings()
    cfg = build_config(s)
    try:
        session = zenoh.open(cfg)
    except Exception as e:
        hint = ""
        if _get(cfg, "mode") == "client":
            hint = " (client mode needs a reachable zenohd router: is it running, is the endpoint right?)"
        raise ZenohSessionError(f"cannot open zenoh session [{s.describe()}]: {_zenoh_message(e)}{hint}") from None
    _track(session)
    return session


_open_sessions: list = []


def _track(session) -> None:
    # A session still open when the interpreter finalizes can hang the exit for ever (seen with a
    # client whose router had gone), so whatever the caller forgot is closed at exit.
    import atexit

    if not _open_sessions:
        atexit.register(_close_forgotten)
    _open_sessions[:] = [x for x in _open_sessions if not x.is_closed()]
    _open_sessions.append(session)


def _close_forgotten() -> None:
    for session in _open_sessions:
        if not session.is_closed():
            close_session(session)
    _join_pending_closes()


_pending_closes: list = []


def _join_pending_closes() -> None:
    # A close thread that returns to Python after interpreter finalization has begun aborts the
    # process (Rust frames cannot be unwound by the thread exit), so wait for them at exit.
    for t in _pending_closes:
        t.join(CLOSE_TIMEOUT_S + 1.0)


def undeclare(*entities) -> None:
    """Undeclare publishers, subscribers, queryables and tokens, best effort: a closed session or an
    entity already gone must not stop the rest from being released."""
    for e in entities:
        try:
            e.undeclare()
        except Exception:
            pass


def close_session(session, timeout: float = 1.0) -> bool:
    """Close a session without letting an unresponsive peer hold the caller: zenoh waits up to 10 s
    for a frozen peer before giving up, so the close runs on its own thread and we wait at most
    `timeout`. Returns False (and logs) when the close is left to finish in the background; process
    exit then waits for it."""
    import atexit
    import logging
    import threading

    errors: list[Exception] = []

    def _close() -> None:
        try:
            session.close()
        except Exception as e:  # e.g. "close operation timed out"
            errors.append(e)

    t = threading.Thread(target=_close, name="zenoh-close", daemon=True)
    t.start()
    t.join(timeout)
    log = logging.getLogger(__name__)
    if t.is_alive():
        if not _pending_closes:
            atexit.register(_join_pending_closes)
        _pending_closes.append(t)
        log.warning("zenoh: session close still waiting on an unresponsive peer after %.1f s; "
                    "finishing in the background (exit may wait up to %.0f s)", timeout, CLOSE_TIMEOUT_S)
        return False
    if errors:
        log.warning("zenoh: session close: %s", _zenoh_message(errors[0]))
        return False
    return True
