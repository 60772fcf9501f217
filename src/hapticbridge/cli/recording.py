"""``hapticbridge record | export | plot``: recordings from the command line.

Also helpers for other subcommands (demo, run): ``add_live_options(parser)``
and ``start_live(dev, args)`` (the ``--live`` Foxglove view), and
``add_record_options`` / ``start_recording`` (the ``-o/--record`` file).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Optional

from ..errors import HapticBridgeError
from .session import StatusLine, Stopped, graceful, run_for, seconds

MCAP_MAGIC = b"\x89MCAP0\r\n"


def register(sub) -> None:
    p = sub.add_parser("record", help="record every servo tick of a device to an MCAP file (Ctrl-C stops)",
                       description="Record every servo tick (state, pose, joints, forces, faults) to an "
                                   "MCAP file that Foxglove and the mcap tools open. Ctrl-C stops cleanly.")
    p.add_argument("url", help="device URL, e.g. mock:// or serial:/dev/ttyACM0")
    p.add_argument("-o", "--output", required=True,
                   help="the .mcap file to write (an existing file that is not a recording: only with --force)")
    p.add_argument("--profile", choices=("default", "ros2"), default="default",
                   help="default: hapticbridge.OmniState every tick + Foxglove topics; ros2: the CRTK topics "
                        "(measured_js/cp/cv/cf, buttons, operating_state) as ROS 2 CDR messages, one each per "
                        "tick, that ros2 bag info / play read (Jazzy or later)")
    p.add_argument("--namespace", default=None,
                   help="--profile ros2: the topics' namespace (default /omni)")
    p.add_argument("--force", action="store_true", help="overwrite the output even if it is not an MCAP recording")
    p.add_argument("--seconds", type=seconds, default=None,
                   help="stop after this much device time (s; whole servo ticks, at least one)")
    p.add_argument("--duration", type=seconds, dest="seconds", help=argparse.SUPPRESS)  # the old name
    p.add_argument("--hold", action="store_true", help="hold the present pose instead of free")
    p.add_argument("--plot", metavar="PNG", default=None, help="also write the summary plot here")
    p.add_argument("--viz-every", type=int, default=10,
                   help="ticks between Foxglove pose/tf/joint messages (default 10; /omni/state has every tick; "
                        "not with --profile ros2)")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    p.add_argument("--rt", action="store_true", help="SCHED_FIFO for the servo thread when permitted")
    p.add_argument("--cpu", type=int, default=None, help="pin the servo thread to this CPU")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_live_options(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("export", help="export a recording to CSV or NPZ (columns and units in the README)")
    p.add_argument("file", help="the .mcap recording")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--csv", metavar="OUT", help="write a CSV file")
    g.add_argument("--npz", metavar="OUT", help="write a compressed NumPy .npz file")
    p.add_argument("--smooth", action="store_true",
                   help="add RTS-smoothed joint angles and velocities (filterpy's RTS smoother; "
                        "offline, roughly 0.3 ms a tick)")
    p.add_argument("--noise", type=float, default=2e-4, help="smoothing: angle noise σ (rad), default 2e-4")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("plot", help="plot a recording: 3D path, joint angles, force, servo period histogram")
    p.add_argument("file", help="the .mcap recording")
    p.add_argument("-o", "--output", default=None, help="image file (default: FILE with .png)")
    p.set_defaults(func=cmd_plot)


# -- helpers other subcommands use ------------------------------------------------
def add_live_options(p: argparse.ArgumentParser) -> None:
    """``--live`` and ``--live-port`` (Foxglove WebSocket view on 127.0.0.1)."""
    from ..live import DEFAULT_PORT
    p.add_argument("--live", action="store_true",
                   help="serve a Foxglove WebSocket live view (pose, joints, forces) on 127.0.0.1")
    p.add_argument("--live-port", type=int, default=DEFAULT_PORT, help=f"live view port (default {DEFAULT_PORT})")


def start_live(dev, args):
    """Start the live view if ``--live`` was given (None otherwise); say where it is."""
    if not getattr(args, "live", False):
        return None
    from ..live import LiveView
    try:
        view = LiveView(dev, port=args.live_port).start()
    except (OSError, ValueError) as exc:     # a busy port, a port out of range
        raise HapticBridgeError(str(exc)) from None
    print(f"live view: Foxglove → Open connection → {view.url}", file=sys.stderr)
    return view


def add_record_options(p: argparse.ArgumentParser, default: Optional[str] = None) -> None:
    """``-o/--record FILE.mcap`` and ``--no-record``."""
    p.add_argument("-o", "--record", metavar="FILE.mcap", default=default,
                   help="record the session to this MCAP file" + (f" (default {default})" if default else ""))
    p.add_argument("--no-record", action="store_true", help="do not record")
    p.add_argument("--force", action="store_true",
                   help="overwrite the recording file even if it is not an MCAP recording")


def check_target(args, prog: str, attr: str = "record") -> bool:
    """Refuse (one line on stderr, False) to write a recording over a regular file that is
    not one (a script, a CSV…; an empty file is fine) unless ``--force``; a folder that
    does not exist is refused too."""
    path = getattr(args, attr, None)
    if not path or getattr(args, "no_record", False) or getattr(args, "force", False):
        return True
    if os.path.isdir(path):
        print(f"{prog}: {path} is a directory; give a file name ending in .mcap", file=sys.stderr)
        return False
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        print(f"{prog}: cannot write {path}: no folder {folder}", file=sys.stderr)
        return False
    if not os.path.isfile(path):       # nothing there yet, or a device (/dev/null…)
        return True
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        print(f"{prog}: cannot check {path}: {exc.strerror or exc}", file=sys.stderr)
        return False
    if head and head != MCAP_MAGIC:
        print(f"{prog}: {path} exists and is not an MCAP recording: not overwriting it "
              f"(--force to overwrite)", file=sys.stderr)
        return False
    return True


def _output_folder(path: str, prog: str) -> bool:
    """The folder an output file goes to exists (else one line on stderr, False)."""
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(folder):
        return True
    print(f"{prog}: cannot write {path}: no folder {folder}", file=sys.stderr)
    return False


def start_recording(dev, args, **options):
    """A started Recorder for ``--record`` (None if not asked for or ``--no-record``)."""
    path = getattr(args, "record", None)
    if not path or getattr(args, "no_record", False):
        return None
    from ..record import Recorder
    return Recorder(dev, path, **options).start()


def _mb(n: int) -> str:
    return f"{n / 1e6:6.2f} MB"


def _progress(rec, dev) -> str:
    s = rec.poll()
    line = (f"recording {s.get('path', '')}: t={dev.time:8.2f} s  ticks={s.get('ticks', 0)}  "
            f"saved={s.get('saved', 0)}  dropped={s.get('dropped', 0)}  {_mb(s.get('bytes', 0))}")
    if s.get("error"):
        line += f"  ERROR: {s['error']}"
    return line


def cmd_record(args) -> int:
    import hapticbridge as hb
    from ..record import Recorder, RecordingError
    if args.namespace is not None and args.profile != "ros2":
        print("record: --namespace applies to --profile ros2 (the default profile's topics are fixed)",
              file=sys.stderr)
        return 2
    if args.namespace is not None:
        from ..recording.ros2 import check_namespace
        try:
            check_namespace(args.namespace)
        except ValueError as exc:
            print(f"record: {exc}", file=sys.stderr)
            return 2
    if not check_target(args, "record", "output"):
        return 1
    if args.plot and not _output_folder(args.plot, "record"):
        return 1
    live = StatusLine(args.quiet)
    status = 0
    summary = {}
    with graceful(), hb.open(args.url, rt=args.rt, cpu=args.cpu) as dev:
        if args.hold:
            dev.hold()
        view = start_live(dev, args)   # first: a busy port leaves no file behind
        options = dict(profile="ros2", namespace=args.namespace) if args.profile == "ros2" else {}
        rec = Recorder(dev, args.output, viz_every=args.viz_every, compression=args.compression, **options)
        try:
            rec.start()
        except RecordingError as exc:
            if view is not None:
                view.stop()
            print(f"record: {exc}", file=sys.stderr)
            return 1
        try:
            run_for(dev, args.seconds, lambda: live.show(lambda: _progress(rec, dev)),
                    room=lambda: 0.0 if rec.poll().get("error") else float("inf"))   # disk full…
        except Stopped as exc:
            print(f"record: {exc}", file=sys.stderr)
            status = 1
        finally:
            if view is not None:
                view.stop()
            live.done()
            try:
                summary = rec.stop()
            except RecordingError as exc:
                summary = dict(rec.summary or {})
                print(f"record: {exc}", file=sys.stderr)
                status = 1
    if args.plot and status == 0:
        from ..recording.plot import plot_recording
        from ..record import load
        try:
            summary["plot"] = plot_recording(load(args.output), args.plot)
        except (ValueError, OSError, RecordingError) as exc:
            print(f"record: no plot: {exc}", file=sys.stderr)
            status = 1
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(f"wrote {args.output}: {summary.get('saved', 0)} ticks, {summary.get('dropped', 0)} dropped, "
              f"{_mb(summary.get('bytes', 0)).strip()}" + (f"; plot {summary['plot']}" if summary.get("plot") else ""))
    return status


def cmd_export(args) -> int:
    from ..record import RecordingError, load
    from ..recording.export import to_csv, to_npz
    try:
        rec = load(args.file)
    except RecordingError as exc:
        print(f"export: {exc}", file=sys.stderr)
        return 1
    out = args.csv or args.npz
    if not _output_folder(out, "export"):
        return 1
    writer = to_csv if args.csv else to_npz
    opts = {"noise_rad": args.noise} if args.smooth else {}
    n = writer(rec, out, smooth=args.smooth, **opts)
    note = "  (the file was truncated: its last chunk was lost)" if rec.truncated else ""
    if rec.damaged:
        note += f"  ({len(rec.damaged)} damaged part(s) left out, {rec.gaps} ticks missing)"
    print(f"wrote {out}: {n} rows{note}")
    return 0


def cmd_plot(args) -> int:
    from ..record import RecordingError, load
    from ..recording.plot import plot_recording
    try:
        rec = load(args.file)
    except RecordingError as exc:
        print(f"plot: {exc}", file=sys.stderr)
        return 1
    out = args.output or os.path.splitext(args.file)[0] + ".png"
    if not _output_folder(out, "plot"):
        return 1
    try:
        out = plot_recording(rec, out)
    except (ValueError, OSError) as exc:
        print(f"plot: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {out}")
    return 0


def finish_session(rec, view=None, *, plot: bool = True, prog: str = "hapticbridge"):
    """Stop the live view and the recorder; plot the recording next to it.
    Returns (mcap path, png path or None), or None when nothing was recorded."""
    if view is not None:
        view.stop()
    if rec is None:
        return None
    from ..record import RecordingError, load
    try:
        rec.stop()
    except RecordingError as exc:
        print(f"{prog}: the recording failed: {exc}", file=sys.stderr)
        return None
    png = None
    if plot:
        from ..recording.plot import plot_recording
        try:
            png = plot_recording(load(rec.path), os.path.splitext(rec.path)[0] + ".png")
        except (ValueError, OSError, RecordingError) as exc:   # no ticks, a file gone meanwhile…
            print(f"{prog}: no plot: {exc}", file=sys.stderr)
    return rec.path, png
