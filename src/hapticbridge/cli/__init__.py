"""The ``hapticbridge`` command line: thin, every subcommand calls the library.

Each module listed in ``COMMAND_MODULES`` defines ``register(subparsers)``,
which adds its subcommands and sets ``func`` on each parser. ``func(args)``
returns the process exit code. A command's handler is named ``cmd_<command>``
(``cmd_record``; a subcommand's ``cmd_<command>_<sub>``: ``cmd_teleop_leader``).
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Optional, Sequence

COMMAND_MODULES = [
    "hapticbridge.cli.kin",        # fk, ik
    "hapticbridge.cli.device",     # demo, info, run
    "hapticbridge.cli.firmware",   # emulate
    "hapticbridge.cli.recording",  # record, export, plot
    "hapticbridge.cli.teleop",     # teleop leader/follower/demo
    "hapticbridge.cli.net",        # serve
]


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__
    parser = argparse.ArgumentParser(
        prog="hapticbridge",
        description="Bridge to the OMNI PHANToM / Geomagic Touch. SI units, base frame.")
    parser.add_argument("--version", action="version", version=f"hapticbridge {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from ..errors import HapticBridgeError
    from .session import terminate_gracefully
    try:
        with terminate_gracefully():   # Ctrl-C and SIGTERM stop a command at its next step
            return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    except HapticBridgeError as exc:   # a clear message, not a traceback
        print(f"hapticbridge {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:             # a file or port the system refused: one line too
        what = f"{exc.strerror}: {exc.filename}" if exc.strerror and exc.filename else (exc.strerror or exc)
        print(f"hapticbridge {args.command}: error: {what}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
