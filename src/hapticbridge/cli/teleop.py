"""``hapticbridge teleop leader | follower | demo``: bilateral teleoperation from the shell."""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any, Optional, Union

from .session import StatusLine, graceful, seconds, stop_requested

LINKS = ("udp", "zenoh")
#: the options that belong to one link only: (dest, flag)
_ZENOH_ONLY = (("connect", "--connect"), ("namespace", "--namespace"), ("domain", "--domain"),
               ("tls_ca", "--tls-ca"), ("tls_cert", "--tls-cert"), ("tls_key", "--tls-key"),
               ("zenoh_config", "--zenoh-config"), ("command_subject", "--command-subject"),
               ("insecure", "--insecure"))
_UDP_ONLY = (("peer", "--peer"), ("key_file", "--key-file"), ("delay", "--delay"), ("jitter", "--jitter"),
             ("loss", "--loss"))
KEY_HELP = ("pre-shared key file (hex or text, >= 16 bytes); default $HAPTICBRIDGE_TELEOP_KEY; "
            "required for any non-loopback address")


def register(sub) -> None:
    p = sub.add_parser("teleop", help="bilateral teleoperation: leader, follower, or a two-OMNI demo",
                       description="A leader stylus drives a follower device over UDP (or Eclipse Zenoh: "
                                   "--link zenoh); the follower's contact force comes back, kept stable "
                                   "under delay by time-domain passivity. UDP packets are HMAC-authenticated "
                                   "and replay-checked; over Zenoh, security is Zenoh's mutual TLS "
                                   "(--tls-ca/--tls-cert/--tls-key).")
    tsub = p.add_subparsers(dest="teleop_command", metavar="ROLE")
    p.set_defaults(func=cmd_teleop, teleop_parser=p)

    lp = tsub.add_parser("leader", help="send this device's stylus to a follower, render its force")
    lp.add_argument("url", help="device URL, e.g. mock://?hand=circle or openhaptics:Default Device")
    lp.add_argument("--peer", default=None, metavar="HOST:PORT",
                    help="the follower's address (UDP: required)")
    lp.add_argument("--listen", default=None, metavar="HOST:PORT|ENDPOINT",
                    help="local address (UDP; default 127.0.0.1, any port); with --link zenoh: a Zenoh "
                         "endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    lp.add_argument("--max-force", type=float, default=None, help="clamp on the rendered force (N)")
    _side_options(lp)
    lp.set_defaults(func=cmd_teleop_leader)

    fp = tsub.add_parser("follower", help="track a leader with this device, send the force back")
    fp.add_argument("url", help="device URL")
    fp.add_argument("--listen", default=None, metavar="HOST:PORT|ENDPOINT",
                    help="address to listen on (UDP; default 127.0.0.1:47000); with --link zenoh: a Zenoh "
                         "endpoint, e.g. tcp/127.0.0.1:7447")
    fp.add_argument("--peer", default=None, metavar="HOST:PORT",
                    help="accept only this leader (UDP; default: lock onto the first authenticated one)")
    fp.add_argument("--scale", type=float, default=1.0, help="position scale, follower m per leader m")
    fp.add_argument("--force-scale", type=float, default=1.0, help="force scale, leader N per follower N")
    fp.add_argument("--rotate", default="0,0,0", metavar="R,P,Y",
                    help="rotation leader → follower frame, roll,pitch,yaw in degrees")
    fp.add_argument("--clutch-button", type=int, default=1,
                    help="leader button mask that engages (hold to track; 0 = always engaged)")
    fp.add_argument("--stiffness", type=float, default=None, help="tracking stiffness (N/m)")
    fp.add_argument("--damping", type=float, default=None, help="tracking damping (N·s/m)")
    _side_options(fp)
    fp.set_defaults(func=cmd_teleop_follower)

    dp = tsub.add_parser("demo", help="two simulated OMNIs: the leader's hand presses the follower "
                                      "into a wall (lock-step, prints tracking, force error, latency)")
    dp.add_argument("--seconds", type=seconds, default=6.0, help="device time (default 6 s)")
    dp.add_argument("--delay", type=float, default=0.0, metavar="MS", help="round-trip delay (ms), half each way")
    dp.add_argument("--jitter", type=float, default=0.0, metavar="MS", help="extra random delay per packet (ms)")
    dp.add_argument("--loss", type=float, default=0.0, help="packet loss probability (0..1)")
    dp.add_argument("--no-passivity", action="store_true", help="turn the passivity controllers off")
    dp.add_argument("--path", choices=("press", "circle"), default="press",
                    help="press: into a wall and slide along it; circle: 30 mm, 1 Hz in free space")
    dp.add_argument("--udp", action="store_true", help="over real UDP sockets on 127.0.0.1 (keyed)")
    dp.add_argument("--seed", type=int, default=0)
    dp.add_argument("--json", action="store_true", help="print the summary as JSON")
    dp.set_defaults(func=cmd_teleop_demo)


def _side_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--link", choices=LINKS, default="udp",
                   help="udp: the hand-made authenticated UDP link (direct LAN use, default); zenoh: over "
                        "Eclipse Zenoh (keys hapticbridge/<domain>/teleop/<namespace>/leader|follower)")
    z = p.add_argument_group("--link zenoh")
    z.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    z.add_argument("--namespace", default=None, help="the pair's namespace (default /omni)")
    z.add_argument("--domain", type=int, default=None, help="domain id in the keys (default $ROS_DOMAIN_ID or 0)")
    z.add_argument("--tls-ca", default=None, metavar="PEM", help="CA certificate: mutual TLS with --tls-cert/--tls-key "
                                                               "(tls/HOST:PORT endpoints; required off the loopback)")
    z.add_argument("--tls-cert", default=None, metavar="PEM", help="this side's certificate (signed by the CA)")
    z.add_argument("--tls-key", default=None, metavar="PEM", help="this side's private key")
    z.add_argument("--zenoh-config", default=None, metavar="FILE", help="a Zenoh JSON5 config file, applied first")
    z.add_argument("--command-subject", action="append", default=None, metavar="CN",
                   help="take the other side's states only from a peer whose certificate has this common name "
                        "(Zenoh access control; needs the TLS flags; repeatable)")
    z.add_argument("--insecure", action="store_true", default=None,
                   help="allow plaintext links off this machine (anyone who reaches them can move the follower)")
    p.add_argument("--key-file", default=None, help=KEY_HELP)
    p.add_argument("--no-passivity", action="store_true", help="turn the passivity controller off")
    p.add_argument("--timeout", type=float, default=50.0, metavar="MS",
                   help="silence after which the link counts as lost (default 50 ms)")
    p.add_argument("--delay", type=float, default=0.0, metavar="MS", help="impair what this side sends: delay (ms)")
    p.add_argument("--jitter", type=float, default=0.0, metavar="MS", help="... jitter (ms)")
    p.add_argument("--loss", type=float, default=0.0, help="... loss probability (0..1)")
    p.add_argument("--seconds", type=seconds, default=None,
                   help="stop after this long (wall-clock s; default: Ctrl-C or SIGTERM)")
    p.add_argument("--rt", action="store_true", help="SCHED_FIFO for the servo thread when permitted")
    p.add_argument("--json", action="store_true", help="print the final status as JSON")
    p.add_argument("--quiet", action="store_true", help="no live status line")


def _impairment(args):
    from ..teleop import Impairment
    if not (args.delay or args.jitter or args.loss):
        return None
    return Impairment(delay=args.delay / 1e3, jitter=args.jitter / 1e3, loss=args.loss)


def _open_link(args, role: str):
    """The side's link from the command line: UDP (``open_link``) or Zenoh (``ZenohLink``)."""
    from ..teleop import open_link
    link_kind = getattr(args, "link", "udp")
    wrong = _UDP_ONLY if link_kind == "zenoh" else _ZENOH_ONLY
    given = [flag for dest, flag in wrong if getattr(args, dest, None) not in (None, 0.0)]
    if given:
        raise ValueError(f"{', '.join(given)} {'is' if len(given) == 1 else 'are'} not an option of "
                         f"--link {link_kind}")
    if link_kind == "udp":
        listen = args.listen or ("127.0.0.1:0" if role == "leader" else "127.0.0.1:47000")
        return open_link(role, listen=listen, peer=args.peer, key_file=args.key_file,
                         impairment=_impairment(args))
    from ..net.session import NetOptions, endpoints
    from ..teleop.zenoh_link import ZenohLink
    opts = NetOptions.from_env(listen=endpoints([args.listen] if args.listen else []),
                               connect=endpoints(args.connect), namespace=args.namespace, domain=args.domain,
                               tls_ca=args.tls_ca, tls_cert=args.tls_cert, tls_key=args.tls_key,
                               config_file=args.zenoh_config, insecure=args.insecure,
                               command_subjects=tuple(args.command_subject or ()))
    if not (opts.listen or opts.connect or opts.config_file):
        raise ValueError("--link zenoh needs --listen or --connect ENDPOINT (e.g. tcp/127.0.0.1:7447)")
    return ZenohLink(role, options=opts)


def _run_side(args, role: str) -> int:
    import hapticbridge as hb
    from ..teleop import Follower, Leader, TeleopSecurityError, WorkspaceMapping
    zenoh = getattr(args, "link", "udp") == "zenoh"
    try:
        link = _open_link(args, role)
    except (TeleopSecurityError, ValueError, OSError) as exc:
        print(f"hapticbridge teleop {role}: {exc}", file=sys.stderr)
        return 2
    if not link.authenticated and not (zenoh and args.zenoh_config):   # a config file may set up TLS itself
        print("note: no TLS" + (" (--insecure)" if args.insecure else
                                "; loopback only (off the machine: tls/ endpoints with --tls-ca/--tls-cert/--tls-key)")
              if zenoh else
              "note: no key given; loopback only, packets are checked for integrity, not authenticity",
              file=sys.stderr)
    live = StatusLine(args.quiet)
    side: Optional[Union[Leader, Follower]] = None
    st: Optional[dict[str, Any]] = None
    try:
        with graceful(), hb.open(args.url, rt=args.rt) as dev:
            try:
                dev.run(0.01)
                if role == "leader":
                    side = Leader(dev, link, passivity=not args.no_passivity, timeout=args.timeout / 1e3,
                                  max_force=args.max_force)
                else:
                    rpy = [math.radians(float(v)) for v in args.rotate.split(",")]
                    mapping = WorkspaceMapping(scale=args.scale, rotation=rpy, force_scale=args.force_scale)
                    side = Follower(dev, link, mapping=mapping, clutch=args.clutch_button,
                                    stiffness=args.stiffness, damping=args.damping,
                                    passivity=not args.no_passivity, timeout=args.timeout / 1e3)
                side.attach()
                if zenoh:
                    print(f"teleop {role} over zenoh: {link.describe()}", file=sys.stderr, flush=True)
                else:
                    print(f"teleop {role} on {link.address[0]}:{link.address[1]}"
                          + (f" → {link.peer[0]}:{link.peer[1]}" if link.peer else " (waiting for a leader)"),
                          file=sys.stderr, flush=True)
                t_end = None if args.seconds is None else time.monotonic() + args.seconds
                while (t_end is None or time.monotonic() < t_end) and not stop_requested():
                    dev.run(0.25)
                    live.show(lambda: _status_line(side))
            except KeyboardInterrupt:      # Ctrl-C (or SIGTERM): stop, and still say how it went
                pass
            finally:
                if side is not None:
                    side.detach()
                    st = side.status()
                    sv = dev.stats()
                    st.update(fault=dev.fault, servo={k: sv.get(k) for k in (
                        "ticks", "rate_hz", "period_p99_us", "compute_p99_us", "missed", "user_overruns")})
    finally:
        link.close()
    live.done()
    if st is None:       # interrupted before the side was set up: nothing to report
        return 130
    if args.json:
        print(json.dumps(st))
        if st["fault"]:
            print(f"hapticbridge teleop {role}: FAULT: {st['fault']}", file=sys.stderr)
    else:
        drops = {k: st[k] for k in ("malformed", "bad_version", "unauthenticated", "foreign_peer",
                                     "wrong_kind", "foreign_session", "replayed", "stale") if st[k]}
        print(f"sent {st['sent']}, accepted {st['accepted']}, dropped {drops or 'none'}, "
              f"link losses {st['link_losses']}, passivity dissipated {st['dissipated_J']:.4f} J"
              + (f", FAULT: {st['fault']}" if st["fault"] else ""))
    return 1 if st["fault"] else 0


def _status_line(side) -> str:
    st = side.status()
    fault = side.dev.fault
    if fault:
        return f"FAULT: {fault}  (accepted {st['accepted']}, sent {st['sent']})"
    rtt = st.get("rtt_s")
    rtt_s = f"{rtt * 1e3:6.1f} ms" if rtt is not None else "   -   "
    f = st.get("rendered_N") or st.get("feedback_N")
    return (f"link {'up  ' if st['link_up'] else 'DOWN'}  {'engaged' if st['engaged'] else 'holding'}  "
            f"rtt {rtt_s}  |F| {math.sqrt(sum(x * x for x in f)):4.2f} N  accepted {st['accepted']}"
            f"  E_in {st['energy_in_J']:.3f} J  E_out {st['energy_out_J']:.3f} J")


def cmd_teleop(args) -> int:
    """``hapticbridge teleop`` without a role: its help, exit 2."""
    args.teleop_parser.print_help()
    return 2


def cmd_teleop_leader(args) -> int:
    return _run_side(args, "leader")


def cmd_teleop_follower(args) -> int:
    return _run_side(args, "follower")


def _finite(x):
    """``x`` with every non-finite float as None (JSON has no NaN)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _n(x, spec: str, none: str = "-") -> str:
    """``x`` formatted with ``spec``, or ``none`` when there was nothing to measure (None, nan)."""
    return format(x, spec) if x is not None and math.isfinite(x) else none


def cmd_teleop_demo(args) -> int:
    from ..teleop.demo import run_demo
    if args.delay < 0 or args.jitter < 0 or not (0.0 <= args.loss <= 1.0):
        print("--delay and --jitter must be >= 0 ms, --loss in 0..1", file=sys.stderr)
        return 2
    with graceful():         # Ctrl-C / SIGTERM end the run at its next 50 ticks, with the summary
        print(f"teleop demo: {args.seconds:g} s of device time in lock-step (Ctrl-C or SIGTERM stops early)",
              file=sys.stderr, flush=True)
        r = run_demo(seconds=args.seconds, delay=args.delay / 1e3, jitter=args.jitter / 1e3, loss=args.loss,
                     passivity=not args.no_passivity, path=args.path, udp=args.udp, seed=args.seed,
                     stop=stop_requested)
    faults = [f for f in r["faults"] if f]
    if args.json:
        print(json.dumps(_finite(r)))
        if faults:
            print(f"hapticbridge teleop demo: FAULT: {'; '.join(faults)}", file=sys.stderr)
        return 1 if faults else 0
    pas = "off" if args.no_passivity else "on"
    print(f"teleop demo: two simulated OMNIs, {args.path}, {r['seconds']:.1f} s device time "
          f"in {r['wall_seconds']:.1f} s, passivity {pas}, round trip {args.delay:g} ms"
          f"{f', jitter {args.jitter:g} ms' if args.jitter else ''}{f', loss {args.loss:g}' if args.loss else ''}"
          f"{' (stopped early)' if r['stopped'] else ''}")
    if math.isfinite(r["tracking_rms_mm"]):
        print(f"  tracking error (free motion)  RMS {r['tracking_rms_mm']:6.2f} mm, max {r['tracking_max_mm']:.2f} mm;"
              f" vs the leader one delay ago {_n(r['tracking_rms_delay_compensated_mm'], '.2f')} mm")
    else:
        print("  tracking error (free motion)  - (no engaged free-motion tick after the first "
              f"{min(0.5, 0.5 * r['seconds']):.2f} s)")
    if args.path == "press":
        if math.isfinite(r["force_rms_error_N"]):
            print(f"  force error (in contact)      RMS {r['force_rms_error_N']:6.2f} N, normal "
                  f"{r['normal_force_rms_error_N']:.2f} N (wall force {r['contact_force_mean_N']:.2f} N, "
                  f"in contact {100 * r['contact_fraction']:.0f} % of the time)")
        else:
            print("  force error (in contact)      - (the follower never touched the wall: "
                  "the hand reaches it after about 1 s)")
    print(f"  link latency                  one way {_n(r['link_age_ms_p50'], '.1f')} ms (device time), "
          f"round trip {_n(r['rtt_ms'], '.1f')} ms")
    print(f"  network energy                min {r['network_energy_min_J']:+.4f} J (passive if >= 0), "
          f"dissipated by the leader {r['leader_dissipated_J']:.4f} J")
    if faults:
        print(f"  FAULT: {'; '.join(faults)}")
    return 1 if faults else 0
