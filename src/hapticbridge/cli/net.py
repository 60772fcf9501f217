"""``hapticbridge serve``: a device on the network (Zenoh), visible to ROS 2.

Opens the device (any URL ``hb.open`` takes), serves it with ``dev.serve(...)``
(the CRTK topics as ROS 2 messages on rmw_zenoh's keys, the bridge-native state
stream and command key), prints where it listens and what a Python or ROS 2
user runs to reach it, then runs the servo loop with a status line until
Ctrl-C, SIGTERM or ``--seconds``; the summary (or ``--json``) says what was
published, dropped and commanded. Zenoh loads only when this command runs.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import socket
import sys
from typing import Any, Optional

from .device import DEMO_URL, _fault, _num, _open, _replay_end, _replay_room, _status
from .session import StatusLine, Stopped, graceful, run_for, seconds

#: an endpoint as Zenoh takes it: PROTOCOL/ADDRESS (tcp/127.0.0.1:7447, tls/host:7447, udp/…)
_ENDPOINT = re.compile(r"^[a-z][a-z0-9+-]*/\S+$")
#: where ``serve`` listens when given no endpoint: loopback only, Zenoh's usual port
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
_LOOPBACK = ("127.", "localhost", "[::1]", "::1")


def register(sub) -> None:
    p = sub.add_parser(
        "serve", help="serve a device on the network (Zenoh): CRTK topics ROS 2 sees, remote commands",
        description="Open a device and serve it on Zenoh: measured_js/cp/cv/cf, buttons and "
                    "operating_state as ROS 2 messages (CDR, rmw_zenoh keys, base frame, SI units) at "
                    "the servo rate; servo_cf/cp/jp and state_command taken; hb.open(\"zenoh:/omni?"
                    "connect=...\") opens it remotely. A remote commander silent for longer than "
                    "--command-timeout is ramped to zero force. Ctrl-C or SIGTERM stops cleanly.")
    p.add_argument("url", nargs="?", default=DEMO_URL, help="device URL (default: the simulated OMNI, mock://)")
    p.add_argument("--listen", action="append", type=_endpoint, default=[], metavar="ENDPOINT",
                   help=f"Zenoh endpoint to listen on (repeatable; default {DEFAULT_LISTEN} unless "
                        "--connect or --zenoh-config is given); off this machine use tls/HOST:PORT")
    p.add_argument("--connect", action="append", type=_endpoint, default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable), e.g. a ROS 2 router: "
                        "tcp/127.0.0.1:7447 for `ros2 run rmw_zenoh_cpp rmw_zenohd`")
    p.add_argument("--namespace", type=_namespace, default="/omni", metavar="NS",
                   help="topic namespace (default /omni: /omni/measured_cp ...)")
    p.add_argument("--domain", type=_domain, default=None, metavar="N",
                   help="ROS 2 domain id 0..232 (default: ROS_DOMAIN_ID, else 0)")
    p.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="a Zenoh JSON5 config file, applied first (the flags override it)")
    p.add_argument("--tls-ca", metavar="PEM", default=None, help="mutual TLS: the CA that signs the peers")
    p.add_argument("--tls-cert", metavar="PEM", default=None, help="mutual TLS: this side's certificate")
    p.add_argument("--tls-key", metavar="PEM", default=None, help="mutual TLS: this side's private key")
    p.add_argument("--insecure", action="store_true",
                   help="allow links off this machine that are not mutually authenticated TLS (refused "
                        "otherwise): anyone who reaches the port reads the device and commands its force")
    p.add_argument("--command-subject", action="append", default=[], metavar="CN",
                   help="with TLS: only peers whose certificate has this common name may command the "
                        "device (repeatable; Zenoh access control; anyone authenticated still reads)")
    p.add_argument("--ros2dds", action="store_true",
                   help="also publish and take the CRTK topics on the keys zenoh-bridge-ros2dds routes "
                        "(omni/measured_cp ...), for a DDS-based ROS 2 behind that bridge")
    p.add_argument("--rate", type=_hz, default=None, metavar="HZ",
                   help="publish rate of the measured topics (Hz; default every servo tick; the servo "
                        "rate itself is the URL's)")
    p.add_argument("--command-timeout", type=seconds, default=0.05, metavar="S",
                   help="a remote commander silent this long has its force ramped to zero (s, default 0.05)")
    p.add_argument("--seconds", type=seconds, default=None, metavar="S",
                   help="stop after this much device time (default: Ctrl-C, SIGTERM or the end of a replay)")
    p.add_argument("--process", action="store_true", help="run the servo loop (and serve) in its own process")
    p.add_argument("--rt", action="store_true", help="SCHED_FIFO priority for the servo thread when permitted")
    p.add_argument("--cpu", type=int, default=None, help="pin the servo thread to this CPU")
    p.add_argument("--json", action="store_true", help="print the summary as JSON (the banner goes to stderr)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.set_defaults(func=cmd_serve)


# -- argument types (a bad value: exit 2 with the reason) -------------------------------------
def _endpoint(text: str) -> str:
    text = text.strip()
    if not _ENDPOINT.match(text):
        raise argparse.ArgumentTypeError(f"a Zenoh endpoint looks like tcp/127.0.0.1:7447, got {text!r}")
    return text


def _namespace(text: str) -> str:
    if not re.fullmatch(r"/[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*", text):
        raise argparse.ArgumentTypeError(
            f"a ROS 2 namespace looks like /omni (a leading slash, names of letters, digits and _ "
            f"starting with a letter, no trailing slash), got {text!r}")
    return text


def _domain(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a ROS 2 domain id is an integer 0..232, got {text!r}") from None
    if not 0 <= value <= 232:
        raise argparse.ArgumentTypeError(f"a ROS 2 domain id is an integer 0..232, got {text!r}")
    return value


def _hz(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a rate in Hz, got {text!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"must be a positive, finite rate in Hz, got {text!r}")
    return value


# -- what the banner says ---------------------------------------------------------------------
def _env_domain() -> int:
    env = os.environ.get("ROS_DOMAIN_ID", "").strip()
    return int(env) if env.isdigit() and int(env) <= 232 else 0


def _loopback(endpoint: str) -> bool:
    addr = endpoint.split("/", 1)[1]
    return addr.startswith(_LOOPBACK)


def _reachable(endpoint: str) -> str:
    """An endpoint as another machine connects to it (a wildcard address: this host's name)."""
    proto, addr = endpoint.split("/", 1)
    host, _, port = addr.rpartition(":")
    if host in ("0.0.0.0", "[::]", "::", ""):
        host = socket.gethostname()
    return f"{proto}/{host}:{port}"


def remote_url(namespace: str, endpoint: str, domain: int, tls: bool) -> str:
    """The ``hb.open`` URL of a device served under ``namespace`` and listening on ``endpoint``."""
    url = f"zenoh:{namespace}?connect={_reachable(endpoint)}"
    if domain:
        url += f"&domain={domain}"
    if tls:
        url += "&tls-ca=CA.pem&tls-cert=YOURS.pem&tls-key=YOURS.key"
    return url


def _banner(args, server: Any, domain: int) -> list[str]:
    endpoints = list(getattr(server, "endpoints", None) or args.listen)
    tls = args.tls_ca is not None
    ns = args.namespace
    lines = [f"serve: {args.url} on Zenoh as {ns} (ROS 2 domain {domain}), node {ns}/hapticbridge"]
    for ep in endpoints:
        lines.append(f"  listening on {ep}")
    for ep in args.connect:
        lines.append(f"  connecting to {ep}")
    if endpoints:
        lines.append(f"  Python:  hb.open(\"{remote_url(ns, endpoints[0], domain, tls)}\")")
    echo = f"  ROS 2:   RMW_IMPLEMENTATION=rmw_zenoh_cpp ros2 topic echo {ns}/measured_cp" + (
        f"   (ROS_DOMAIN_ID={domain})" if domain else "")
    if args.connect:
        lines.append(f"{echo}, through the Zenoh router at {args.connect[0]}")
    elif endpoints:
        lines.append(f"{echo}, once the ROS side's router connects here:")
        lines.append(f"           ZENOH_CONFIG_OVERRIDE='connect/endpoints=[\"{_reachable(endpoints[0])}\"]' "
                     "ros2 run rmw_zenoh_cpp rmw_zenohd")
        lines.append("           (a router already runs on this machine: serve --connect tcp/127.0.0.1:7447 "
                     "instead; TLS and more: docs/network.md)")
    else:
        lines.append(f"{echo} (the endpoints of {args.zenoh_config}; docs/network.md)")
    where = endpoints[0] if endpoints else (args.connect[0] if args.connect else "")
    if args.ros2dds:
        lines.append(f"  DDS ROS 2: zenoh-bridge-ros2dds -e {_reachable(where) if where else 'ENDPOINT'}, then "
                     f"ros2 topic echo {ns}/measured_cp geometry_msgs/msg/PoseStamped")
    return lines


def _warnings(args) -> list[str]:
    """What --insecure let through (the session refuses it otherwise)."""
    plain = [ep for ep in args.listen + args.connect if not ep.startswith(("tls/", "quic/")) and not _loopback(ep)]
    if plain and args.insecure:
        return [f"serve: warning: --insecure: {', '.join(plain)} reaches beyond this machine without mutual TLS: "
                "anyone who reaches it can read the device and command its force (docs/network.md, Security)"]
    return []


def _serve_extra(server: Any) -> str:
    """The serving part of the status line (reads ``server.status()``)."""
    s = server.status()
    text = (f"  zenoh: published={s.get('published', 0)} dropped={s.get('dropped', 0)} "
            f"commander={s.get('commander', 'none')}")
    if s.get("command_errors"):
        text += f" refused={s['command_errors']}"
    if s.get("io_error"):
        text += f"  I/O ERROR: {s['io_error']}"
    return text


def _status_of(server: Any, fallback: Optional[dict]) -> dict:
    try:
        return dict(server.status())
    except Exception:  # noqa: BLE001 - a closed server may keep no status: the last one read
        return dict(fallback or {})


def cmd_serve(args) -> int:
    from ..net.session import NetError, NetOptions, build_config
    tls = (args.tls_ca, args.tls_cert, args.tls_key)
    if any(tls) and not all(tls):
        print("hapticbridge serve: error: --tls-ca, --tls-cert and --tls-key go together "
              "(mutual TLS needs all three)", file=sys.stderr)
        return 2
    defaulted = not (args.listen or args.connect or args.zenoh_config)
    listen = list(args.listen) or ([DEFAULT_LISTEN] if defaulted else [])
    args.listen = listen
    domain = _env_domain() if args.domain is None else args.domain
    for flag, path in (("--zenoh-config", args.zenoh_config), ("--tls-ca", args.tls_ca),
                       ("--tls-cert", args.tls_cert), ("--tls-key", args.tls_key)):
        if path is not None and not os.path.isfile(path):
            raise NetError(f"{flag}: no such file: {path}")
    # the options checked before the device opens (a missing file, plaintext off this machine
    # without --insecure, a bad config file: an error, nothing opened)
    build_config(NetOptions(listen=tuple(listen), connect=tuple(args.connect), domain=domain,
                            namespace=args.namespace, tls_ca=args.tls_ca, tls_cert=args.tls_cert,
                            tls_key=args.tls_key, config_file=args.zenoh_config,
                            command_subjects=tuple(args.command_subject), insecure=args.insecure))
    for w in _warnings(args):
        print(w, file=sys.stderr)
    out = sys.stderr if args.json else sys.stdout
    live = StatusLine(args.quiet)
    with graceful(), _open(args.url, args) as dev:
        try:
            server = dev.serve(listen=tuple(listen), connect=tuple(args.connect), namespace=args.namespace,
                               domain=domain, zenoh_config=args.zenoh_config, tls_ca=args.tls_ca,
                               tls_cert=args.tls_cert, tls_key=args.tls_key, rate=args.rate,
                               command_timeout=args.command_timeout, insecure=args.insecure,
                               command_subjects=tuple(args.command_subject), ros2dds=args.ros2dds)
        except NetError as exc:
            if defaulted and "in use" in str(exc):
                raise NetError(f"{exc} (serve listens on {DEFAULT_LISTEN} when given no endpoint; a Zenoh "
                               f"router such as rmw_zenohd may hold it: --connect {DEFAULT_LISTEN} joins "
                               "it, --listen tcp/127.0.0.1:PORT takes another port)") from exc
            raise
        stalled = None
        last: Optional[dict] = None
        try:
            endpoints = list(getattr(server, "endpoints", None) or listen)
            print("\n".join(_banner(args, server, domain)), file=out, flush=True)
            t0, tick0 = dev.state().t, dev.state().tick

            def line() -> str:
                return _status(dev, _serve_extra(server))
            try:
                run_for(dev, args.seconds, lambda: live.show(line), room=_replay_room(dev))
            except Stopped as exc:
                stalled = None if dev.fault else str(exc)
            last = _status_of(server, None)
            live.show(line, force=True)
            live.done()
            dev.stop()           # no tick after this one: the summary's counts are final
        finally:
            server.close()
        serve = _status_of(server, last)
        stats, st = dev.stats(), dev.state()
        ended, fault = _replay_end(dev), _fault(st.fault)
    io_error = serve.get("io_error")
    summary = {
        "url": args.url, "namespace": args.namespace, "domain": domain, "endpoints": endpoints,
        "connect": list(args.connect), "tls": args.tls_ca is not None,
        "device_time_s": round(st.t - t0, 6), "ticks": st.tick - tick0,
        "rate_hz": stats.get("rate_hz"), "period_p99_us": stats.get("period_p99_us"),
        "missed": stats.get("missed"),
        "published": serve.get("published"), "rows": serve.get("rows"), "dropped": serve.get("dropped"),
        "commands": serve.get("commands"), "command_errors": serve.get("command_errors"),
        "last_command_error": serve.get("last_command_error"), "commander": serve.get("commander"),
        "io_error": io_error, "fault": fault, "ended": ended or stalled,
        "serve": serve, "stats": stats,
    }
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(f"serve: {summary['ticks']} ticks at {_num(stats.get('rate_hz'), '.1f')} Hz "
              f"({_num(stats.get('period_p99_us'), '.1f')} µs period p99, {stats.get('missed')} missed); "
              f"published {summary['published']} samples"
              + (f" of {summary['rows']} ticks" if summary["rows"] is not None else "")
              + f", {summary['dropped']} dropped; "
              f"{summary['commands'] or 0} remote commands, {summary['command_errors'] or 0} refused"
              + (f" (last: {summary['last_command_error']})" if summary["last_command_error"] else "")
              + (f"; FAULT: {fault}" if fault else "") + (f"; I/O ERROR: {io_error}" if io_error else "")
              + (f"; {ended}" if ended else "") + (f"; stopped at t = {st.t:.3f} s: {stalled}" if stalled else ""))
    return 1 if fault or stalled or io_error else 0
