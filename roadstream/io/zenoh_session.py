"""Open a Zenoh session from the graph's ``zenoh`` settings; share one per run; publish status.

Hermetic by default: multicast and gossip scouting are off unless the graph turns
``scouting_multicast`` on, so a session only talks to the endpoints it is given. Tests use
``tcp/127.0.0.1:<free port>``.

Keys: ``roadstream/@v1/vehicle/<id>/<topic>`` (see :func:`vehicle_key`).

Security (docs/SECURITY.md): :func:`make_config` also applies a Zenoh JSON5 config file
(``config_file``), mutual TLS (``tls``: ``transport/link/tls/*`` with ``enable_mtls``; a node
with TLS settings accepts only ``tls`` links) and an access-control file (``acl_file``:
Zenoh's ``access_control`` section). :func:`security_problems` says what keeps a session
from being authenticated and authorised (the control queryable refuses to start otherwise);
:func:`insecure_endpoints` lists plaintext endpoints off loopback. The CLI options
(``--zenoh-config``, ``--tls-ca/--tls-cert/--tls-key``, ``--acl``) come from
:func:`add_security_arguments` and turn into settings with :func:`settings_from_args`.
:class:`RateLimiter` is the per-peer token bucket of the fleet service and the control path.

>>> cfg = make_config(ZenohSettings(mode="peer", listen=("tcp/127.0.0.1:7447",)))
>>> type(cfg).__name__
'Config'
"""

from __future__ import annotations

import contextlib
import dataclasses
import ipaddress
import json
import logging
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from roadstream.core.errors import ConfigError, RoadstreamError
from roadstream.core.graph import ZenohSettings

__all__ = ["make_config", "open_session", "SharedSession", "StatusPublisher", "vehicle_key", "KEY_PREFIX",
           "free_loopback_port", "security_problems", "insecure_endpoints", "add_security_arguments",
           "security_from_args", "settings_from_args", "with_security", "security_defaults", "RateLimiter",
           "config_endpoints", "fleet_acl", "vehicle_acl", "acl_json5"]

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


MAX_CONFIG_BYTES = 1 << 20
_SECURE_PROTOCOLS = {"tls", "quic"}
_LOCAL_PROTOCOLS = {"unixsock-stream", "unixpipe", "vsock"}


def _read_small(path: str, what: str) -> str:
    p = Path(path).expanduser()
    try:
        if p.stat().st_size > MAX_CONFIG_BYTES:
            raise ConfigError(f"{what} {str(p)!r}: larger than {MAX_CONFIG_BYTES} bytes")
        return p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{what} {str(p)!r}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{what} {str(p)!r}: not UTF-8 text") from None


def _acl_json5(path: str) -> str:
    """The ``access_control`` section of an ACL file: the section itself, or a config holding one."""
    import zenoh

    text = _read_small(path, "ACL file")
    try:  # a whole Zenoh config with an access_control key?
        section = zenoh.Config.from_json5(text).get_json("access_control")
        if json.loads(section).get("enabled"):
            return section
    except Exception:  # noqa: BLE001 - not a whole config: the section alone
        pass
    probe = zenoh.Config()
    try:
        probe.insert_json5("access_control", text)
    except Exception as exc:
        raise ConfigError(f"ACL file {path!r}: not a Zenoh access_control section: {exc}") from None
    section = probe.get_json("access_control")
    if not json.loads(section).get("enabled"):
        raise ConfigError(f"ACL file {path!r}: access_control.enabled is not true")
    return section


def make_config(settings: ZenohSettings) -> Any:
    """A ``zenoh.Config`` for these settings (config file, mode, endpoints, scouting, TLS, ACL)."""
    import zenoh

    try:
        if settings.config_file:
            _read_small(settings.config_file, "Zenoh config file")  # size and readability
            conf = zenoh.Config.from_file(str(Path(settings.config_file).expanduser()))
        else:
            conf = zenoh.Config()
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"Zenoh config file {settings.config_file!r} rejected: {exc}") from None
    try:
        conf.insert_json5("mode", json.dumps(settings.mode))
        if settings.listen or not settings.config_file:
            conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
        if settings.connect or not settings.config_file:
            conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(settings.scouting_multicast)))
        if not settings.scouting_multicast:
            conf.insert_json5("scouting/gossip/enabled", "false")
        for key, value in settings.tls.items():
            if key not in _TLS_KEYS:
                raise ConfigError(f"zenoh.tls: unknown field {key!r}; known: {sorted(_TLS_KEYS)}")
            if key != "enable_mtls" and not Path(str(value)).expanduser().is_file():
                raise ConfigError(f"zenoh.tls.{key} = {str(value)!r}: file does not exist")
            conf.insert_json5(_TLS_KEYS[key], json.dumps(value))
        plain = [ep for ep in (*settings.listen, *settings.connect) if _endpoint_host(ep)[0] not in _SECURE_PROTOCOLS]
        if settings.tls and plain:
            raise ConfigError(f"TLS settings given, but endpoints {plain} are not tls/ (e.g. tls/127.0.0.1:7447)")
        if settings.tls and json.loads(conf.get_json("transport/link/protocols")) is None:
            conf.insert_json5("transport/link/protocols", json.dumps(["tls"]))  # TLS set up: no plaintext links
        if settings.acl_file:
            conf.insert_json5("access_control", _acl_json5(settings.acl_file))
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"zenoh settings rejected: {exc}") from None
    return conf


def config_endpoints(conf: Any, mode: str = "peer") -> tuple[list[str], list[str]]:
    """(listen, connect) endpoints of a ``zenoh.Config`` (a per-mode mapping picks ``mode``'s)."""
    out = []
    for section in ("listen", "connect"):
        value = json.loads(conf.get_json(f"{section}/endpoints"))
        if isinstance(value, dict):
            value = value.get(mode) or []
        out.append([str(e) for e in (value or [])])
    return out[0], out[1]


def _endpoint_host(endpoint: str) -> tuple[str, str]:
    proto, _, rest = endpoint.partition("/")
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    host = rest.rsplit(":", 1)[0] if ":" in rest else rest
    return proto, host.strip("[]")


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def insecure_endpoints(settings: ZenohSettings) -> list[str]:
    """The endpoints that carry plaintext off this machine (not ``tls``/``quic``, host not loopback)."""
    listen, connect = config_endpoints(make_config(settings), settings.mode)
    bad = []
    for ep in listen + connect:
        proto, host = _endpoint_host(ep)
        if proto in _SECURE_PROTOCOLS or proto in _LOCAL_PROTOCOLS or _loopback(host):
            continue
        bad.append(ep)
    if settings.scouting_multicast:
        bad.append("multicast scouting")
    return bad


def security_problems(settings: ZenohSettings | None, *, need_acl: bool = True) -> list[str]:
    """What keeps a session with these settings from admitting only authenticated (mTLS), authorised (ACL) peers.

    Empty when: every endpoint is ``tls``/``quic``, only those link protocols are enabled, a root CA
    is set and mTLS is on (each side presents a certificate the CA signed), and -- with
    ``need_acl`` -- access control is enabled with ``default_permission: deny``.
    """
    if settings is None:
        return ["no zenoh settings"]
    conf = make_config(settings)
    problems = []

    def get(key: str) -> Any:
        return json.loads(conf.get_json(key))

    listen, connect = config_endpoints(conf, settings.mode)
    plain = [ep for ep in listen + connect if _endpoint_host(ep)[0] not in _SECURE_PROTOCOLS]
    if plain:
        problems.append(f"endpoints {plain} are not tls/")
    if not listen and not connect:
        problems.append("no endpoints")
    protocols = get("transport/link/protocols")
    if not protocols or not set(protocols) <= _SECURE_PROTOCOLS:
        problems.append(f"transport/link/protocols = {protocols} (must be ['tls'])")
    if settings.scouting_multicast:
        problems.append("multicast scouting is on")
    tls = get("transport/link/tls") or {}
    if not tls.get("root_ca_certificate"):
        problems.append("no TLS root CA (transport/link/tls/root_ca_certificate, --tls-ca)")
    if not tls.get("enable_mtls"):
        problems.append("mutual TLS is off (transport/link/tls/enable_mtls)")
    if listen and not (tls.get("listen_certificate") and tls.get("listen_private_key")):
        problems.append("no listen certificate/key (--tls-cert/--tls-key)")
    if connect and not (tls.get("connect_certificate") and tls.get("connect_private_key")):
        problems.append("no connect certificate/key (--tls-cert/--tls-key)")
    if need_acl:
        acl = get("access_control") or {}
        if not acl.get("enabled"):
            problems.append("access control is off (access_control.enabled, --acl)")
        elif acl.get("default_permission", "deny") != "deny":
            problems.append("access_control.default_permission is not 'deny'")
    return problems


# ---- CLI options -----------------------------------------------------------------------------
def add_security_arguments(parser: Any) -> None:
    """``--zenoh-config``, ``--tls-ca``, ``--tls-cert``, ``--tls-key``, ``--acl``, ``--allow-insecure``."""
    g = parser.add_argument_group("Zenoh security (docs/SECURITY.md)")
    g.add_argument("--zenoh-config", metavar="FILE.json5", help="a Zenoh config file; the other options apply on top")
    g.add_argument("--tls-ca", metavar="PEM", help="root CA that signs every peer's certificate (mTLS)")
    g.add_argument("--tls-cert", metavar="PEM", help="this node's certificate (its common name is its ACL identity)")
    g.add_argument("--tls-key", metavar="PEM", help="this node's private key")
    g.add_argument("--acl", metavar="FILE.json5", help="Zenoh access_control section (e.g. config/security/acl.json5)")
    g.add_argument("--allow-insecure", action="store_true",
                   help="allow plaintext endpoints off loopback (anyone on the network can then read and write)")


def security_from_args(args: Any) -> dict[str, Any]:
    """The ZenohSettings fields (``tls``, ``config_file``, ``acl_file``) the security options give."""
    ca, cert, key = (getattr(args, n, None) for n in ("tls_ca", "tls_cert", "tls_key"))
    out: dict[str, Any] = {}
    if ca or cert or key:
        if not (ca and cert and key):
            raise ConfigError("--tls-ca, --tls-cert and --tls-key go together (mutual TLS)")
        for opt, v in (("--tls-ca", ca), ("--tls-cert", cert), ("--tls-key", key)):
            if not Path(v).expanduser().is_file():
                raise ConfigError(f"{opt} {v!r}: file does not exist")
        ca, cert, key = (str(Path(v).expanduser().resolve()) for v in (ca, cert, key))
        out["tls"] = {"root_ca_certificate": ca, "listen_certificate": cert, "listen_private_key": key,
                      "connect_certificate": cert, "connect_private_key": key, "enable_mtls": True}
    if getattr(args, "zenoh_config", None):
        out["config_file"] = str(Path(args.zenoh_config).expanduser().resolve())
    if getattr(args, "acl", None):
        out["acl_file"] = str(Path(args.acl).expanduser().resolve())
    return out


def with_security(settings: ZenohSettings, security: dict[str, Any]) -> ZenohSettings:
    """``settings`` with the security fields of :func:`security_from_args` (TLS entries merged)."""
    if not security:
        return settings
    fields = dict(security)
    if "tls" in fields:
        fields["tls"] = {**settings.tls, **fields["tls"]}
    return dataclasses.replace(settings, **fields)


def settings_from_args(args: Any, *, mode: str = "peer", listen: tuple[str, ...] = (),
                       connect: tuple[str, ...] = (), scouting_multicast: bool = False) -> ZenohSettings:
    """ZenohSettings for a command's endpoints plus its security options; refuses plaintext off loopback.

    ``fleet-ingest`` (or any command with :func:`add_security_arguments`) opens its session with
    ``open_session(settings_from_args(args, listen=tuple(args.listen), connect=tuple(args.connect)))``.
    """
    settings = with_security(ZenohSettings(mode=mode, listen=tuple(listen), connect=tuple(connect),
                                           scouting_multicast=scouting_multicast), security_from_args(args))
    check_network_exposure(settings, bool(getattr(args, "allow_insecure", False)))
    return settings


def check_network_exposure(settings: ZenohSettings, allow_insecure: bool = False) -> None:
    """ConfigError when the settings carry plaintext off loopback and ``allow_insecure`` is not given."""
    bad = insecure_endpoints(settings)
    if bad and not allow_insecure:
        raise ConfigError(f"plaintext Zenoh off loopback ({', '.join(bad)}): any host on the network could read "
                          "and write every key; use tls/ endpoints with --tls-ca/--tls-cert/--tls-key and --acl "
                          "(docs/SECURITY.md), or --allow-insecure")
    if bad:
        log.warning("plaintext Zenoh off loopback: %s (--allow-insecure)", ", ".join(bad))


_process_security: dict[str, Any] = {}


@contextlib.contextmanager
def security_defaults(security: dict[str, Any]) -> Iterator[None]:
    """While active, :func:`open_session` applies ``security`` (fields of :func:`security_from_args`) to
    settings that carry no TLS, config file or ACL of their own. For commands whose session opening
    does not take the options yet (the CLI wraps ``fleet`` and ``fleet-ingest`` in it)."""
    global _process_security
    previous = _process_security
    _process_security = dict(security)
    try:
        yield
    finally:
        _process_security = previous


def _effective(settings: ZenohSettings) -> ZenohSettings:
    if _process_security and not (settings.tls or settings.config_file or settings.acl_file):
        return with_security(settings, _process_security)
    return settings


# ---- access control (Zenoh's access_control section) -----------------------------------------------
_V = "roadstream/@v1/vehicle"
_MAP = "roadstream/@v1/map/**"
_REGISTRY = "roadstream/@v1/fleet-ingest"  # fleet-ingest's liveliness registry (roadstream.fleet.ingest.shard)
_DECLARE = ["declare_subscriber", "declare_queryable", "liveliness_token", "declare_liveliness_subscriber"]


def _rule(rid: str, flows: list[str], messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys}


def _check_ids(ids: list[str], what: str) -> None:
    import re

    for i in ids:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}", i):
            raise ConfigError(f"{what} {i!r}: expected letters, digits, '_', '.', '-' (it is a key chunk and a "
                              "certificate common name)")


def fleet_acl(vehicles: list[str], aggregator: str = "aggregator",
              operators: Sequence[str] = ("operator",), ingest: Sequence[str] = ("fleet-ingest",)) -> dict:
    """The ``access_control`` section for the fleet's hub: the aggregator (``roadstream fleet``) or a router.

    Subjects are certificate common names (mutual TLS): vehicle ``<id>`` may publish only under
    ``roadstream/@v1/vehicle/<id>/**``; only ``aggregator`` may serve or write ``roadstream/@v1/map/**``
    and receive every vehicle's segments; every authenticated peer may query the map; ``operators``
    may query vehicles' ``control``/``state`` and receive their output; ``ingest`` (``roadstream
    fleet-ingest``) receives the vehicles' link frames, publishes ``.../<id>/estimate/**`` and holds the
    registry's liveliness tokens (``roadstream/@v1/fleet-ingest/**``). Anything else is denied.

    Declarations are per subject too (a subscriber, queryable or liveliness token routes traffic and is
    itself a claim): a vehicle declares only under its own prefix (its ``control``/``state`` queryables,
    its ``alive`` token); the aggregator its segment subscription and the map; fleet-ingest its link
    subscriptions and registry tokens; operators subscriptions to the vehicles' keys and the registry.
    The hub forwards every allowed declaration to every authenticated peer (egress). Zenoh rules
    cannot name "the subject's own id", so there is one rule per vehicle.
    """
    vehicles, operators, ingest = list(vehicles), list(operators), list(ingest)
    _check_ids(vehicles + [aggregator] + operators + ingest, "ACL id")
    rules = [
        _rule("routes-out", ["egress"], list(_DECLARE), ["roadstream/@v1/**"]),
        _rule("read-map", ["ingress"], ["query"], [_MAP]),
        _rule("read-map-reply", ["egress"], ["reply"], [_MAP]),
        _rule("aggregator-map", ["ingress"], ["put", "delete", "reply"], [_MAP]),
        _rule("aggregator-map-query", ["egress"], ["query"], [_MAP]),
        _rule("aggregator-segments", ["egress"], ["put"], [f"{_V}/*/segments"]),
        _rule("aggregator-declare-segments", ["ingress"], ["declare_subscriber"], [f"{_V}/*/segments"]),
        _rule("aggregator-declare-map", ["ingress"], list(_DECLARE), [_MAP]),
        _rule("operator-query", ["ingress"], ["query", "liveliness_query"], [f"{_V}/*/control", f"{_V}/*/state",
                                                                             f"{_V}/*/alive"]),
        _rule("operator-receive", ["egress"], ["put", "delete", "reply"], [f"{_V}/**"]),
        _rule("operator-declare", ["ingress"], ["declare_subscriber", "declare_liveliness_subscriber"],
              [f"{_V}/**", f"{_REGISTRY}/**"]),
        _rule("ingest-receive", ["egress"], ["put", "delete"], [f"{_V}/*/link/**"]),
        _rule("ingest-publish", ["ingress"], ["put", "delete"], [f"{_V}/*/estimate/**"]),
        _rule("ingest-declare-links", ["ingress"], ["declare_subscriber"], [f"{_V}/*/link/**"]),
        _rule("ingest-registry", ["ingress"], ["liveliness_token", "declare_liveliness_subscriber"],
              [f"{_REGISTRY}/**"]),
    ]
    subjects = [{"id": "authenticated"}, {"id": "aggregator", "cert_common_names": [aggregator]}]
    policies = [{"id": "everyone", "rules": ["routes-out", "read-map", "read-map-reply"],
                 "subjects": ["authenticated"]},
                {"id": "aggregator", "rules": ["aggregator-map", "aggregator-map-query", "aggregator-segments",
                                               "aggregator-declare-segments", "aggregator-declare-map"],
                 "subjects": ["aggregator"]}]
    if operators:
        subjects.append({"id": "operators", "cert_common_names": operators})
        policies.append({"id": "operators", "rules": ["operator-query", "operator-receive", "operator-declare"],
                         "subjects": ["operators"]})
    if ingest:
        subjects.append({"id": "fleet-ingest", "cert_common_names": ingest})
        policies.append({"id": "fleet-ingest", "rules": ["ingest-receive", "ingest-publish", "ingest-declare-links",
                                                         "ingest-registry"], "subjects": ["fleet-ingest"]})
    for v in vehicles:
        rules.append(_rule(f"vehicle-{v}-publish", ["ingress"], ["put", "delete", "reply"], [f"{_V}/{v}/**"]))
        rules.append(_rule(f"vehicle-{v}-declare", ["ingress"], list(_DECLARE), [f"{_V}/{v}/**"]))
        rules.append(_rule(f"vehicle-{v}-queried", ["egress"], ["query", "liveliness_query"],
                           [f"{_V}/{v}/control", f"{_V}/{v}/state", f"{_V}/{v}/alive"]))
        subjects.append({"id": f"vehicle-{v}", "cert_common_names": [v]})
        policies.append({"id": f"vehicle-{v}", "rules": [f"vehicle-{v}-publish", f"vehicle-{v}-declare",
                                                         f"vehicle-{v}-queried"], "subjects": [f"vehicle-{v}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def vehicle_acl(vehicle_id: str, operators: Sequence[str] = ("operator",), aggregator: str = "aggregator") -> dict:
    """The ``access_control`` section for a vehicle's own session (``roadstream run`` with ``zenoh.control``).

    Only ``operators`` (certificate common names) may query ``.../control`` and ``.../state`` and
    receive the vehicle's output; ``aggregator`` receives its segments and answers its map queries.

    Declarations are per subject too, as in :func:`fleet_acl`: the vehicle's own (its queryables, its
    ``alive`` token, its map query) go out to every authenticated peer; in, ``operators`` may declare
    only subscribers (and liveliness subscribers) to the vehicle's own keys, ``aggregator`` only its
    subscription to the vehicle's segments and its map queryable. Another authenticated peer can
    declare nothing in the vehicle's session (no subscriber, queryable or token for it to route to).
    """
    operators = list(operators)
    _check_ids([vehicle_id, aggregator] + operators, "ACL id")
    own = f"{_V}/{vehicle_id}"
    rules = [
        _rule("routes-out", ["egress"], list(_DECLARE), ["roadstream/@v1/**"]),
        _rule("operator-declare", ["ingress"], ["declare_subscriber", "declare_liveliness_subscriber"], [f"{own}/**"]),
        _rule("aggregator-declare-segments", ["ingress"], ["declare_subscriber"], [f"{own}/segments"]),
        _rule("aggregator-declare-map", ["ingress"], ["declare_queryable"], [_MAP]),
        _rule("operator-control", ["ingress"], ["query", "liveliness_query"],
              [f"{own}/control", f"{own}/state", f"{own}/alive"]),
        _rule("operator-receive", ["egress"], ["put", "delete", "reply"], [f"{own}/**"]),
        _rule("aggregator-segments", ["egress"], ["put"], [f"{own}/segments"]),
        _rule("aggregator-map", ["egress"], ["query"], [_MAP]),
        _rule("aggregator-map-reply", ["ingress"], ["reply"], [_MAP]),
    ]
    subjects = [{"id": "authenticated"}, {"id": "aggregator", "cert_common_names": [aggregator]}]
    policies = [{"id": "everyone", "rules": ["routes-out"], "subjects": ["authenticated"]},
                {"id": "aggregator", "rules": ["aggregator-segments", "aggregator-map", "aggregator-map-reply",
                                               "aggregator-declare-segments", "aggregator-declare-map"],
                 "subjects": ["aggregator"]}]
    if operators:
        subjects.append({"id": "operators", "cert_common_names": operators})
        policies.append({"id": "operators", "rules": ["operator-control", "operator-receive", "operator-declare"],
                         "subjects": ["operators"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def acl_json5(acl: dict, comment: str = "") -> str:
    """An ACL section as a JSON5 file's text (``--acl FILE``), with a comment header."""
    head = "".join(f"// {line}\n" for line in comment.splitlines())
    return head + json.dumps(acl, indent=2) + "\n"


class RateLimiter:
    """Token buckets per key (a vehicle id, a peer): ``rate_per_s`` sustained, ``burst`` at once.

    At most ``max_keys`` buckets are kept (least recently used dropped), so spoofed keys cannot
    grow memory. ``rate_per_s <= 0`` turns limiting off.

    >>> t = [0.0]
    >>> rl = RateLimiter(1.0, 2, clock=lambda: t[0])
    >>> [rl.allow("car1") for _ in range(3)], rl.allow("car2")
    ([True, True, False], True)
    >>> t[0] = 1.0; rl.allow("car1")
    True
    """

    def __init__(self, rate_per_s: float, burst: float, max_keys: int = 10_000,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.rate = float(rate_per_s)
        self.burst = max(1.0, float(burst))
        self.max_keys = max(1, int(max_keys))
        self.clock = clock
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()
        self._lock = threading.Lock()

    def allow(self, key: str, cost: float = 1.0) -> bool:
        if self.rate <= 0:
            return True
        now = self.clock()
        with self._lock:
            tokens, t = self._buckets.pop(key, (self.burst, now))
            tokens = min(self.burst, tokens + (now - t) * self.rate)
            ok = tokens >= cost
            if ok:
                tokens -= cost
            self._buckets[key] = (tokens, now)
            while len(self._buckets) > self.max_keys:
                self._buckets.popitem(last=False)
            return ok


def open_session(settings: ZenohSettings) -> Any:
    """Open a session (``zenoh.Session``); raise :class:`RoadstreamError` with the reason on failure."""
    import zenoh

    settings = _effective(settings)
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
        self.settings = _effective(settings)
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
    """A runtime status listener that puts the status JSON at ``roadstream/@v1/vehicle/<id>/status``.

    ``extra``: name -> callable giving a section added to every status (e.g. the control counters).
    """

    def __init__(self, session: Any, vehicle_id: str,
                 extra: dict[str, Callable[[], Any]] | None = None) -> None:
        import zenoh

        self.key = vehicle_key(vehicle_id, "status")
        self.extra = dict(extra or {})
        self._publisher = session.declare_publisher(self.key, encoding=zenoh.Encoding.APPLICATION_JSON)

    def __call__(self, status: dict[str, Any]) -> None:
        if self.extra:
            status = {**status, **{k: fn() for k, fn in self.extra.items()}}
        self._publisher.put(json.dumps(status, default=str))

    def close(self) -> None:
        try:
            self._publisher.undeclare()
        except Exception:
            pass
