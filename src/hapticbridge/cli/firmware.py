"""``hapticbridge emulate URL``: serve the simulated OMNI behind the firmware protocol."""
from __future__ import annotations

import argparse

from .session import seconds

__all__ = ["register"]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "emulate", help="serve a simulated OMNI behind the firmware protocol (pty, tcp, CAN)",
        description="Run the firmware emulator. The first line of output is the URL to "
                    "connect to: pty → serial:/dev/pts/N; tcp:127.0.0.1:0 → "
                    "serial:socket://127.0.0.1:PORT; can:<interface>:<channel>?node=N.")
    p.add_argument("url", help="pty | tcp:HOST:PORT | can:<interface>:<channel>?node=N")
    p.add_argument("--rate", type=int, default=1000, help="state stream rate at boot (Hz)")
    p.add_argument("--watchdog-ms", type=float, default=10.0, help="command watchdog at boot (ms)")
    p.add_argument("--model", default="omni", choices=("omni", "touch"))
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated arm")
    p.add_argument("--hand", default="none", choices=("none", "still", "circle", "figure8"),
                   help="a simulated hand on the stylus (default none: the arm alone on a bench)")
    p.add_argument("--seconds", type=seconds, default=None, help="stop after this long (default: never)")
    p.add_argument("--spin-us", type=int, default=100,
                   help="busy-wait this long before each frame for timing precision (µs)")
    p.add_argument("--rt", action="store_true",
                   help="run the firmware thread SCHED_FIFO if permitted (opt-in; for benchmarks)")
    p.add_argument("--control", action="store_true",
                   help="read JSON commands on stdin ({\"inject\": \"drop\", \"n\": 5}, {\"status\": true}); "
                        "end when stdin closes")
    p.set_defaults(func=cmd_emulate)


def cmd_emulate(args: argparse.Namespace) -> int:
    import sys

    from ..sim.emulator import serve_forever
    if args.url.startswith("tcp:"):
        port = args.url.rpartition(":")[2]
        if not (port.isdigit() and 0 <= int(port) <= 65535):
            print(f"emulate: {args.url!r}: expected tcp:HOST:PORT with a port in 0..65535 "
                  f"(0: any free port)", file=sys.stderr)
            return 2
    if args.url.startswith("can:virtual"):
        print("note: a python-can virtual bus exists only inside this process; from Python use "
              "hb.emulate('can:virtual:…') next to your host code", file=sys.stderr)
    try:
        return serve_forever(args.url, control=args.control, seconds=args.seconds, model=args.model,
                             seed=args.seed, rate_hz=args.rate, watchdog_ms=args.watchdog_ms,
                             spin_us=args.spin_us, rt=args.rt, hand=args.hand)
    except OSError as exc:      # a busy port, an address not ours, no such CAN channel
        print(f"emulate: cannot serve {args.url}: {exc.strerror or exc}", file=sys.stderr)
        return 1
