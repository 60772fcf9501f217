"""The one place a Zenoh session is configured: endpoints, mode, scouting, TLS, a config file.

``NetOptions`` holds what the CLI flags, URL options and ``serve(...)`` keywords
say; ``open_session(options)`` opens a ``zenoh.Session`` from it. Defaults are
those of a lab's single machine: peer mode, multicast scouting OFF (a session
finds its peers through the endpoints it is given, never by multicast), and no
listening endpoint unless one is given. Off the machine the documented way is
TLS with mutual authentication (``tls/HOST:PORT`` endpoints, ``tls_ca``,
``tls_cert``, ``tls_key``): Zenoh's own TLS, never a scheme of ours.
"""
from __future__ import annotations

import json
import os
import socket
from dataclasses import dataclass, field, replace
from typing import Any, Optional, Sequence

from ..errors import HapticBridgeError

__all__ = ["NetOptions", "NetError", "open_session", "build_config", "free_port", "MODES"]

MODES = ("peer", "client", "router")


class NetError(HapticBridgeError, OSError):
    """A Zenoh session could not be opened or configured (bad endpoint, TLS files, config file)."""


@dataclass(frozen=True)
class NetOptions:
    """How to reach the network. ``listen``/``connect``: Zenoh endpoints
    (``tcp/127.0.0.1:7447``, ``tls/host:port``, ``udp/…``); ``mode``: peer, client or
    router; ``domain``: the ROS 2 domain id (``ROS_DOMAIN_ID``, default 0);
    ``namespace``: the device's topic namespace (``/omni``); ``tls_ca``,
    ``tls_cert``, ``tls_key``: PEM files (mutual TLS when all three are given);
    ``config_file``: a Zenoh JSON5 config file, applied first (the other options
    override it); ``multicast``: multicast scouting (off by default)."""

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    mode: str = "peer"
    domain: int = 0
    namespace: str = "/omni"
    tls_ca: Optional[str] = None
    tls_cert: Optional[str] = None
    tls_key: Optional[str] = None
    config_file: Optional[str] = None
    multicast: bool = False
    extra: tuple[tuple[str, Any], ...] = field(default=())   # (config key, JSON value) pairs

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise NetError(f"zenoh mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not isinstance(self.domain, int) or not 0 <= self.domain <= 232:
            raise NetError(f"ROS 2 domain id must be an int in 0..232, got {self.domain!r}")
        ns = self.namespace
        if not ns.startswith("/") or ns.endswith("/") and ns != "/" or "//" in ns:
            raise NetError(f"namespace must look like /omni (a leading slash, no trailing one), got {ns!r}")
        for ep in self.listen + self.connect:
            if "/" not in ep:
                raise NetError(f"a zenoh endpoint looks like tcp/127.0.0.1:7447, got {ep!r}")
        tls = (self.tls_ca, self.tls_cert, self.tls_key)
        if any(tls) and not all(tls):
            raise NetError("mutual TLS needs all three of tls_ca, tls_cert and tls_key")
        for path in tls + (self.config_file,):
            if path is not None and not os.path.isfile(path):
                raise NetError(f"no such file: {path}")

    @property
    def tls(self) -> bool:
        return self.tls_ca is not None

    def with_(self, **changes: Any) -> "NetOptions":
        return replace(self, **changes)

    @classmethod
    def from_env(cls, **kw: Any) -> "NetOptions":
        """Options with ``domain`` from ``ROS_DOMAIN_ID`` unless given."""
        if "domain" not in kw or kw["domain"] is None:
            env = os.environ.get("ROS_DOMAIN_ID", "").strip()
            kw["domain"] = int(env) if env.isdigit() else 0
        return cls(**{k: v for k, v in kw.items() if v is not None})


def build_config(options: NetOptions) -> Any:
    """A ``zenoh.Config`` from ``options`` (the config file first, then the options)."""
    import zenoh
    try:
        cfg = zenoh.Config.from_file(options.config_file) if options.config_file else zenoh.Config()
    except Exception as exc:   # noqa: BLE001 - zenoh raises its own ZError
        raise NetError(f"zenoh config file {options.config_file}: {exc}") from exc

    def put(key: str, value: Any) -> None:
        try:
            cfg.insert_json5(key, json.dumps(value))
        except Exception as exc:   # noqa: BLE001
            raise NetError(f"zenoh config {key} = {value!r}: {exc}") from exc

    put("mode", options.mode)
    put("scouting/multicast/enabled", bool(options.multicast))
    if options.listen or not options.config_file:
        put("listen/endpoints", list(options.listen))
    if options.connect or not options.config_file:
        put("connect/endpoints", list(options.connect))
    if options.tls:
        put("transport/link/tls/root_ca_certificate", options.tls_ca)
        put("transport/link/tls/enable_mtls", True)
        put("transport/link/tls/listen_certificate", options.tls_cert)
        put("transport/link/tls/listen_private_key", options.tls_key)
        put("transport/link/tls/connect_certificate", options.tls_cert)
        put("transport/link/tls/connect_private_key", options.tls_key)
    for key, value in options.extra:
        put(key, value)
    return cfg


def open_session(options: NetOptions) -> Any:
    """Open a ``zenoh.Session`` (NetError naming the cause when it cannot)."""
    import zenoh
    cfg = build_config(options)
    try:
        return zenoh.open(cfg)
    except Exception as exc:   # noqa: BLE001
        where = ", ".join(options.listen + options.connect) or "no endpoint"
        raise NetError(f"cannot open a zenoh session ({where}): {exc}") from exc


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` now (tests and examples: never a fixed port)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def endpoints(values: Optional[Sequence[str]]) -> tuple[str, ...]:
    """Endpoints from a CLI/URL value: repeated flags or a comma-separated list."""
    out: list[str] = []
    for v in values or ():
        out.extend(e.strip() for e in str(v).split(",") if e.strip())
    return tuple(out)
