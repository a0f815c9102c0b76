"""Open a Zenoh session from the graph's ``zenoh`` settings; share one per run; publish status.

Hermetic by default: multicast and gossip scouting are off unless the graph turns
``scouting_multicast`` on, so a session only talks to the endpoints it is given. Tests use
``tcp/127.0.0.1:<free port>``.

Keys: ``roadstream/@v1/vehicle/<id>/<topic>`` (see :func:`vehicle_key`).

>>> cfg = make_config(ZenohSettings(mode="peer", listen=("tcp/127.0.0.1:7447",)))
>>> type(cfg).__name__
'Config'
"""

from __future__ import annotations

import json
import logging
import threading
from typing import Any

from roadstream.core.errors import ConfigError, RoadstreamError
from roadstream.core.graph import ZenohSettings

__all__ = ["make_config", "open_session", "SharedSession", "StatusPublisher", "vehicle_key", "KEY_PREFIX",
           "free_loopback_port"]

log = logging.getLogger("roadstream.zenoh")

KEY_PREFIX = "roadstream/@v1/vehicle"

_TLS_KEYS = {
    "root_ca_certificate": "transport/link/tls/root_ca_certificate",
    "listen_certificate": "transport/link/tls/listen_certificate",
    "listen_private_key": "transport/link/tls/listen_private_key",
    "connect_certificate": "transport/link/tls/connect_certificate",
    "connect_private_key": "transport/link/tls/connect_private_key",
    "enable_mtls": "transport/link/tls/enable_mtls",
}


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for a loopback endpoint in a test, a demo or a benchmark)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def vehicle_key(vehicle_id: str, topic: str) -> str:
    """``roadstream/@v1/vehicle/<id>/<topic>`` (a leading ``/`` on the topic is dropped)."""
    return f"{KEY_PREFIX}/{vehicle_id}/{topic.lstrip('/')}"


def make_config(settings: ZenohSettings) -> Any:
    """A ``zenoh.Config`` for these settings (mode, endpoints, scouting, TLS)."""
    import zenoh

    conf = zenoh.Config()
    try:
        conf.insert_json5("mode", json.dumps(settings.mode))
        conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(settings.scouting_multicast)))
        if not settings.scouting_multicast:
            conf.insert_json5("scouting/gossip/enabled", "false")
        for key, value in settings.tls.items():
            if key not in _TLS_KEYS:
                raise ConfigError(f"zenoh.tls: unknown field {key!r}; known: {sorted(_TLS_KEYS)}")
            conf.insert_json5(_TLS_KEYS[key], json.dumps(value))
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"zenoh settings rejected: {exc}") from None
    return conf


def open_session(settings: ZenohSettings) -> Any:
    """Open a session (``zenoh.Session``); raise :class:`RoadstreamError` with the reason on failure."""
    import zenoh

    try:
        return zenoh.open(make_config(settings))
    except ConfigError:
        raise
    except Exception as exc:
        raise RoadstreamError(f"cannot open the Zenoh session (mode {settings.mode}, listen "
                              f"{list(settings.listen)}, connect {list(settings.connect)}): {exc}") from None


class SharedSession:
    """One lazily opened session per run, handed to stages as ``context.zenoh_session()``.

    Calling the object opens the session on first use; ``close()`` is safe to call twice.
    """

    def __init__(self, settings: ZenohSettings) -> None:
        self.settings = settings
        self._session: Any = None
        self._lock = threading.Lock()
        self._closed = False

    def __call__(self) -> Any:
        with self._lock:
            if self._closed:
                raise RoadstreamError("the Zenoh session was closed")
            if self._session is None:
                self._session = open_session(self.settings)
            return self._session

    @property
    def opened(self) -> bool:
        return self._session is not None

    def close(self) -> None:
        with self._lock:
            self._closed = True
            if self._session is not None:
                try:
                    self._session.close()
                except Exception as exc:
                    log.warning("closing the Zenoh session: %s", exc)
                self._session = None


class StatusPublisher:
    """A runtime status listener that puts the status JSON at ``roadstream/@v1/vehicle/<id>/status``."""

    def __init__(self, session: Any, vehicle_id: str) -> None:
        import zenoh

        self.key = vehicle_key(vehicle_id, "status")
        self._publisher = session.declare_publisher(self.key, encoding=zenoh.Encoding.APPLICATION_JSON)

    def __call__(self, status: dict[str, Any]) -> None:
        self._publisher.put(json.dumps(status, default=str))

    def close(self) -> None:
        try:
            self._publisher.undeclare()
        except Exception:
            pass
