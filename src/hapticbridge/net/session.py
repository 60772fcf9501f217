"""The one place a Zenoh session is configured: endpoints, mode, scouting, TLS, access control.

``NetOptions`` holds what the CLI flags, URL options and ``serve(...)`` keywords
say; ``open_session(options)`` opens a ``zenoh.Session`` from it. Defaults are
those of a lab's single machine: peer mode, multicast scouting OFF (a session
finds its peers through the endpoints it is given, never by multicast), and no
listening endpoint unless one is given.

Off the machine the rule is Zenoh's own mutual TLS (``tls/HOST:PORT``
endpoints, ``tls_ca``, ``tls_cert``, ``tls_key``), never a scheme of ours: a
session that reaches beyond loopback (a non-loopback endpoint, or multicast
scouting) is refused unless every link it can open is mutually authenticated
TLS, or the caller says ``insecure=True`` (then a warning is logged). A remote
force command is a safety matter: plaintext on a LAN lets anyone who reaches the
port command the motors. ``command_subjects`` adds Zenoh's access control so
that only those certificate common names may publish into the session (the
command keys among them); the others still read.
"""
from __future__ import annotations

import ipaddress
import json
import logging
import os
import re
import socket
from dataclasses import dataclass, field, replace
from typing import Any, Optional, Sequence

from ..errors import HapticBridgeError

__all__ = ["NetOptions", "NetError", "open_session", "build_config", "free_port", "endpoints",
           "parse_endpoint", "is_loopback", "command_keys", "MODES", "PROTOCOLS"]

log = logging.getLogger("hapticbridge.net")

MODES = ("peer", "client", "router")
#: the link protocols of Zenoh 1.x (``transport/link/protocols``)
PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "vsock", "serial")
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_TLS_PROTOCOLS = ("tls", "quic")            # links authenticated by certificates
_LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe")   # never leave the machine
#: ROS 2 topics (relative to the namespace) that command the device: net/ros2.TOPICS' "in" rows
COMMAND_TOPICS = ("servo_cf", "servo_cp", "servo_jp", "state_command")
_RUST_WHERE = re.compile(r"\s+at /\S+\.rs:\d+\.?")


class NetError(HapticBridgeError, OSError):
    """A Zenoh session could not be opened or configured (bad endpoint, TLS files, config file,
    a plaintext link off this machine)."""


def parse_endpoint(ep: str) -> tuple[str, str, Optional[int]]:
    """``"tcp/127.0.0.1:7447"`` -> ``("tcp", "127.0.0.1", 7447)``; NetError if malformed.

    The form is Zenoh's ``<protocol>/<address>[?<metadata>][#<config>]``; for the IP
    protocols (tcp, udp, tls, quic, ws) the address is ``host:port`` (IPv6 in brackets,
    port 0..65535); the other protocols' address is returned whole with port None."""
    if not isinstance(ep, str):
        raise NetError(f"a zenoh endpoint is a string like tcp/127.0.0.1:7447, got {ep!r}")
    proto, sep, rest = ep.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if not sep or not proto or not address:
        raise NetError(f"a zenoh endpoint looks like tcp/127.0.0.1:7447 (PROTOCOL/ADDRESS), got {ep!r}")
    if proto not in PROTOCOLS:
        raise NetError(f"zenoh endpoint {ep!r}: unknown protocol {proto!r} (one of {', '.join(PROTOCOLS)})")
    if proto not in _IP_PROTOCOLS:
        return proto, address, None
    host, colon, port_text = address.rpartition(":")
    if not colon or not host or not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise NetError(f"zenoh endpoint {ep!r}: the address must be HOST:PORT with a port in 0..65535 "
                       f"(e.g. {proto}/127.0.0.1:7447)")
    if host.startswith("[") != host.endswith("]"):
        raise NetError(f"zenoh endpoint {ep!r}: an IPv6 host goes in brackets, e.g. {proto}/[::1]:7447")
    return proto, host.strip("[]"), int(port_text)


def is_loopback(host: str) -> bool:
    """True for a host that names this machine only: ``localhost``, 127.0.0.0/8, ``::1``.

    ``0.0.0.0`` and ``[::]`` listen on every interface: not loopback."""
    if host.lower() == "localhost":
        return True
    try:
        addr = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return False   # a host name: may resolve anywhere
    mapped = getattr(addr, "ipv4_mapped", None)
    return bool(addr.is_loopback or (mapped is not None and mapped.is_loopback))


def _local(ep: str) -> bool:
    proto, host, _ = parse_endpoint(ep)
    return proto in _LOCAL_PROTOCOLS or (proto in _IP_PROTOCOLS and is_loopback(host))


def command_keys(domain: int, namespace: str) -> tuple[str, ...]:
    """The key expressions that command a device under ``namespace`` in ``domain``: the ROS 2
    command topics (``servo_cf``, ``servo_cp``, ``servo_jp``, ``state_command``) on rmw_zenoh's
    keys (any type and hash) and on zenoh-bridge-ros2dds' plain ``<ns>/<topic>`` keys (what
    ``serve(ros2dds=True)`` takes), the bridge-native command key, and the teleop keys (a
    leader's state moves a follower, a follower's force pushes a leader). What
    ``command_subjects`` protects."""
    ns = namespace.strip("/")
    part = f"{ns}/" if ns else ""
    return (tuple(f"{domain}/{part}{t}/**" for t in COMMAND_TOPICS)
            + tuple(f"{part}{t}/**" for t in COMMAND_TOPICS)
            + (f"hapticbridge/{domain}/{part}command", f"hapticbridge/{domain}/teleop/{part}**"))


def _domain_from_env() -> int:
    env = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not env:
        return 0
    if not env.isdigit() or not 0 <= int(env) <= 232:
        raise NetError(f"ROS_DOMAIN_ID must be an integer in 0..232, got {env!r}")
    return int(env)


@dataclass(frozen=True)
class NetOptions:
    """How to reach the network.

    ``listen``/``connect``: Zenoh endpoints (``tcp/127.0.0.1:7447``, ``tls/host:port``,
    ``udp/…``); ``mode``: peer, client or router; ``domain``: the ROS 2 domain id (not
    given or None: ``ROS_DOMAIN_ID``, else 0); ``namespace``: the device's topic namespace (``/omni``);
    ``tls_ca``, ``tls_cert``, ``tls_key``: PEM files, all three or none: mutual TLS on
    ``tls/`` links (each side proves a certificate signed by ``tls_ca``); ``tls_verify_name``:
    a connecting side checks that the other's certificate names the host it connects to
    (subjectAltName; default on); ``config_file``: a Zenoh JSON5 config file, applied first,
    the options given override it (``mode`` "peer" and ``multicast`` False, the defaults, leave
    the file's own values; the bridge never keeps Zenoh's built-in listen-everywhere default);
    ``multicast``: multicast scouting (off by default);
    ``command_subjects``: certificate common names allowed to publish (put/delete) into this
    session, the command keys (``command_keys``) among them, enforced by Zenoh's access control
    on this session (on every key: a rule on the command keys alone misses a wildcard put
    overlapping them); everyone else may still subscribe and query; ``insecure``: allow
    links off this machine that are not mutually authenticated TLS (a logged warning); ``extra``: (config key, JSON value) pairs applied
    last."""

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    mode: str = "peer"
    domain: int = field(default_factory=lambda: _domain_from_env())
    namespace: str = "/omni"
    tls_ca: Optional[str] = None
    tls_cert: Optional[str] = None
    tls_key: Optional[str] = None
    config_file: Optional[str] = None
    multicast: bool = False
    extra: tuple[tuple[str, Any], ...] = field(default=())
    command_subjects: tuple[str, ...] = ()
    insecure: bool = False
    tls_verify_name: bool = True

    def __post_init__(self) -> None:
        for name in ("listen", "connect", "command_subjects"):
            value = getattr(self, name)
            if isinstance(value, str):
                object.__setattr__(self, name, (value,))
            elif not isinstance(value, tuple):
                object.__setattr__(self, name, tuple(value))
        if self.mode not in MODES:
            raise NetError(f"zenoh mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.domain is None:   # callers pass None for "from the environment"
            object.__setattr__(self, "domain", _domain_from_env())
        if isinstance(self.domain, bool) or not isinstance(self.domain, int) or not 0 <= self.domain <= 232:
            raise NetError(f"ROS 2 domain id must be an int in 0..232, got {self.domain!r}")
        ns = self.namespace
        if (not isinstance(ns, str) or not ns.startswith("/") or (ns.endswith("/") and ns != "/") or "//" in ns
                or any(c in ns for c in "*$#?")):
            raise NetError(f"namespace must look like /omni (a leading slash, no trailing one, no Zenoh "
                           f"wildcards * $ # ?), got {ns!r}")
        for ep in self.listen + self.connect:
            parse_endpoint(ep)
        tls = (self.tls_ca, self.tls_cert, self.tls_key)
        if any(p is not None for p in tls) and not all(p is not None for p in tls):
            missing = [n for n, p in zip(("tls_ca", "tls_cert", "tls_key"), tls) if p is None]
            raise NetError(f"mutual TLS needs all three of tls_ca, tls_cert and tls_key ({', '.join(missing)} "
                           "missing)")
        for name, path in (("tls_ca", self.tls_ca), ("tls_cert", self.tls_cert), ("tls_key", self.tls_key),
                           ("config_file", self.config_file)):
            if path is not None and not os.path.isfile(path):
                raise NetError(f"{name}: no such file: {path}")
        for cn in self.command_subjects:
            if not isinstance(cn, str) or not cn.strip():
                raise NetError(f"command_subjects are certificate common names (non-empty strings), got {cn!r}")
        if self.command_subjects and not self.tls:
            raise NetError("command_subjects names certificate common names: it needs mutual TLS "
                           "(tls_ca, tls_cert, tls_key)")
        if self.tls:
            _check_tls_files(str(self.tls_ca), str(self.tls_cert), str(self.tls_key))

    @property
    def tls(self) -> bool:
        """True when mutual TLS is configured (the three files given)."""
        return self.tls_ca is not None

    def with_(self, **changes: Any) -> "NetOptions":
        return replace(self, **changes)

    @classmethod
    def from_env(cls, **kw: Any) -> "NetOptions":
        """Options with ``domain`` from ``ROS_DOMAIN_ID`` unless given (None values are dropped)."""
        return cls(**{k: v for k, v in kw.items() if v is not None})


def _check_tls_files(ca: str, cert: str, key: str) -> None:
    """NetError naming the file when a PEM file is not what its option says, the key does not
    belong to the certificate, or the certificate is outside its validity window; a warning
    when the certificate has no subjectAltName (connecting peers that check names refuse it)."""
    import datetime as dt

    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    def read(path: str) -> bytes:
        with open(path, "rb") as f:
            return f.read()

    try:
        cas = x509.load_pem_x509_certificates(read(ca))
    except ValueError as exc:
        raise NetError(f"tls_ca {ca}: not a PEM certificate ({exc})") from exc
    if not cas:
        raise NetError(f"tls_ca {ca}: no PEM certificate in it")
    try:
        leaf = x509.load_pem_x509_certificates(read(cert))[0]
    except (ValueError, IndexError) as exc:
        raise NetError(f"tls_cert {cert}: not a PEM certificate ({exc})") from exc
    try:
        pkey = serialization.load_pem_private_key(read(key), password=None)
    except TypeError as exc:
        raise NetError(f"tls_key {key}: the key is encrypted; Zenoh's TLS reads unencrypted PEM keys "
                       "(openssl pkey -in KEY -out PLAIN.key)") from exc
    except ValueError as exc:
        raise NetError(f"tls_key {key}: not a PEM private key ({exc})") from exc
    raw = serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    if pkey.public_key().public_bytes(*raw) != leaf.public_key().public_bytes(*raw):
        raise NetError(f"tls_key {key} is not the key of tls_cert {cert}")
    now = dt.datetime.now(dt.timezone.utc)
    if leaf.not_valid_after_utc < now:
        raise NetError(f"tls_cert {cert} expired on {leaf.not_valid_after_utc:%Y-%m-%d %H:%M} UTC")
    if leaf.not_valid_before_utc > now:
        raise NetError(f"tls_cert {cert} is not valid before {leaf.not_valid_before_utc:%Y-%m-%d %H:%M} UTC")
    try:
        leaf.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    except x509.ExtensionNotFound:
        log.warning("tls_cert %s has no subjectAltName: a peer connecting to this side by address or "
                    "name refuses it (put the host's IP and/or DNS name in the SAN)", cert)


def _endpoint_list(value: Any, mode: str) -> list[str]:
    """Zenoh's listen/connect endpoints: a list, or per mode ``{router: [...], peer: [...]}``."""
    if isinstance(value, dict):
        value = value.get(mode) or []
    return [str(v) for v in value or ()]


def _get(cfg: Any, key: str) -> Any:
    return json.loads(cfg.get_json(key))


def _clean(exc: BaseException) -> str:
    """A zenoh error message without its Rust source locations."""
    return _RUST_WHERE.sub("", str(exc)).strip()


def _acl(options: NetOptions) -> dict:
    """Zenoh access control: ingress put/delete denied to every transport but those whose
    certificate common name is one of ``options.command_subjects``, on every key (``**``):
    Zenoh applies a rule only to a message whose key the rule's keys include, so a rule on the
    command keys alone misses a wildcard put that overlaps them (``hapticbridge/**``), which a
    command subscriber still receives. The commanders may put anywhere; everyone reads
    (subscriptions, queries, replies, liveliness stay allowed)."""
    keys = ["**"]
    msgs = ["put", "delete"]
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": [
            {"id": "hb-commands-deny", "messages": msgs, "flows": ["ingress"], "permission": "deny",
             "key_exprs": keys},
            {"id": "hb-commands-allow", "messages": msgs, "flows": ["ingress"], "permission": "allow",
             "key_exprs": keys},
        ],
        "subjects": [{"id": "hb-anyone"},
                     {"id": "hb-commanders", "cert_common_names": list(options.command_subjects)}],
        "policies": [{"rules": ["hb-commands-deny"], "subjects": ["hb-anyone"]},
                     {"rules": ["hb-commands-allow"], "subjects": ["hb-commanders"]}],
    }


def build_config(options: NetOptions) -> Any:
    """A ``zenoh.Config`` from ``options`` (the config file first, then the options).

    NetError when the result would reach off this machine (a non-loopback endpoint or
    multicast scouting) over anything but mutually authenticated TLS, unless
    ``options.insecure``."""
    import zenoh
    try:
        cfg = zenoh.Config.from_file(options.config_file) if options.config_file else zenoh.Config()
    except Exception as exc:   # noqa: BLE001 - zenoh raises its own ZError
        raise NetError(f"zenoh config file {options.config_file}: {_clean(exc)}") from exc
    default_listen = _get(zenoh.Config(), "listen/endpoints")

    def put(key: str, value: Any) -> None:
        try:
            cfg.insert_json5(key, json.dumps(value))
        except Exception as exc:   # noqa: BLE001
            raise NetError(f"zenoh config {key} = {value!r}: {_clean(exc)}") from exc

    # a config file's own mode and multicast setting stand unless the options say otherwise
    if not options.config_file or options.mode != "peer" or _get(cfg, "mode") is None:
        put("mode", options.mode)
    if not options.config_file or options.multicast or _get(cfg, "scouting/multicast/enabled") is None:
        put("scouting/multicast/enabled", bool(options.multicast))
    # no shared-memory transport (the bridge's messages are small: it would not be used), so a
    # session that dies unclosed (a killed process) leaves no segment behind in /dev/shm
    if not options.config_file:
        put("transport/shared_memory/enabled", False)
    # Zenoh's built-in default listens on every interface ([::]); the bridge listens only where told
    if options.listen or not options.config_file or _get(cfg, "listen/endpoints") == default_listen:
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
        put("transport/link/tls/verify_name_on_connect", bool(options.tls_verify_name))
        put("transport/link/tls/close_link_on_expiration", True)
    if options.command_subjects:
        if _get(cfg, "access_control/enabled"):
            raise NetError(f"zenoh config file {options.config_file} has its own access_control: give "
                           "command_subjects or an access_control section, not both")
        put("access_control", _acl(options))
    for key, value in options.extra:
        put(key, value)
    _check_exposure(cfg, options, put)
    return cfg


def _check_exposure(cfg: Any, options: NetOptions, put: Any) -> None:
    """Refuse (NetError) a session that reaches off this machine over anything but mutual TLS."""
    mode = str(_get(cfg, "mode") or "peer")
    listen = _endpoint_list(_get(cfg, "listen/endpoints"), mode)
    connect = _endpoint_list(_get(cfg, "connect/endpoints"), mode)
    for ep in listen + connect:
        parse_endpoint(ep)
    multicast = _get(cfg, "scouting/multicast/enabled") is not False   # Zenoh's default is on
    outside = [ep for ep in listen + connect if not _local(ep)] + (["multicast scouting"] if multicast else [])
    if not outside:
        return
    tls = _get(cfg, "transport/link/tls")
    protocols = _get(cfg, "transport/link/protocols")
    problems = [f"{ep} is not TLS" for ep in listen + connect if parse_endpoint(ep)[0] not in _TLS_PROTOCOLS]
    if not tls.get("root_ca_certificate"):
        problems.append("no CA to authenticate peers (tls_ca)")
    if any(parse_endpoint(ep)[0] in _TLS_PROTOCOLS for ep in listen):
        if not tls.get("enable_mtls"):
            problems.append("a TLS listener without mutual authentication (enable_mtls) takes anyone")
        if not (tls.get("listen_certificate") and tls.get("listen_private_key")):
            problems.append("no listening certificate and key (tls_cert, tls_key)")
    if connect and not (tls.get("connect_certificate") and tls.get("connect_private_key")):
        problems.append("no connecting certificate and key (tls_cert, tls_key)")
    if protocols and not set(protocols) <= set(_TLS_PROTOCOLS):
        problems.append(f"transport/link/protocols allows {', '.join(p for p in protocols if p not in _TLS_PROTOCOLS)}")
    what = ", ".join(outside)
    if problems:
        if not options.insecure:
            raise NetError(
                f"refusing a zenoh session that reaches off this machine ({what}) without mutual TLS: "
                f"{'; '.join(problems)}. Anyone who reaches such a link can read the device and command "
                "its force. Use tls/HOST:PORT endpoints with tls_ca, tls_cert and tls_key (CLI --tls-ca "
                "--tls-cert --tls-key; docs/network.md, Security), keep to loopback (127.0.0.1), or "
                "accept the risk explicitly with insecure=True (CLI --insecure)")
        log.warning("zenoh session reaches off this machine (%s) without mutual TLS (%s): insecure=True, "
                    "anyone who reaches it can command the device", what, "; ".join(problems))
        return
    if not protocols:
        # gossip or multicast discovery must not open a plaintext link to a peer learned of later
        put("transport/link/protocols",
            sorted({parse_endpoint(ep)[0] for ep in listen + connect} or {"tls"}))


def open_session(options: NetOptions) -> Any:
    """Open a ``zenoh.Session`` (NetError naming the cause when it cannot)."""
    import zenoh
    cfg = build_config(options)
    try:
        return zenoh.open(cfg)
    except Exception as exc:   # noqa: BLE001
        where = ", ".join(options.listen + options.connect) or "no endpoint"
        raise NetError(f"cannot open a zenoh session ({where}): {_clean(exc)}") from exc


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
