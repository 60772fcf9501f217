"""``hapticbridge demo | info | run``: the main job and a live view of any device."""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any, Optional

DEMO_URL = "mock://"

from .recording import (add_live_options, add_record_options, check_target, finish_session,  # noqa: E402
                        start_live, start_recording)
from .session import StatusLine, Stopped, graceful, run_for, seconds  # noqa: E402


def register(sub) -> None:
    p = sub.add_parser("demo", help="the main job on the simulated OMNI: a hand tracing a path "
                                    "into a virtual wall rendered at 1 kHz",
                       description="Open the simulated OMNI, let a simulated hand trace a circle "
                                   "that dips into a virtual wall (a horizontal plane) and render "
                                   "the wall at 1 kHz. Prints a live status line and a summary.")
    p.add_argument("--seconds", type=seconds, default=10.0,
                   help="device time to run (default 10 s; whole servo ticks, at least one)")
    p.add_argument("--url", default=DEMO_URL, help="device URL (default: the simulated OMNI, mock://)")
    p.add_argument("--lockstep", action="store_true", help="virtual time, as fast as the CPU allows")
    p.add_argument("--stiffness", type=float, default=700.0, help="wall stiffness (N/m), default 700")
    p.add_argument("--seed", type=int, default=0, help="simulation seed")
    _common(p)
    add_record_options(p, default="hapticbridge-demo.mcap")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("info", help="open a device and print what it is and where the stylus is")
    p.add_argument("url", nargs="?", default=DEMO_URL)
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--options", action="store_true",
                   help="list the query options of the URL's scheme (name, type, default, meaning) "
                        "and check the URL's own, without opening the device (e.g. serial:)")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("run", help="run the servo loop on a device with a live status line (Ctrl-C stops)")
    p.add_argument("url", nargs="?", default=DEMO_URL)
    p.add_argument("--seconds", type=seconds, default=None,
                   help="stop after this much device time (default: Ctrl-C, SIGTERM or the end of a replay)")
    p.add_argument("--hold", action="store_true", help="hold the present pose instead of free")
    p.add_argument("--process", action="store_true", help="run the servo loop in its own process")
    _common(p)
    p.set_defaults(func=cmd_run)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rt", action="store_true", help="SCHED_FIFO priority for the servo thread when permitted")
    p.add_argument("--cpu", type=int, default=None, help="pin the servo thread to this CPU")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    add_live_options(p)


def _vec(v, scale=1.0, fmt="{:+7.1f}") -> str:
    return "(" + ", ".join(fmt.format(x * scale) for x in v) + ")"


def _num(value, fmt: str) -> str:
    """A statistic, or "-" while there is none yet (no period measured)."""
    return "-" if value is None else format(value, fmt)


def _status(dev, extra: str = "") -> str:
    """The live status line (reads ``dev.stats()``: call it only to show it)."""
    st = dev.state()
    s = dev.stats()
    fault = _fault(st.fault)
    ended = _replay_end(dev)
    tail = f"  FAULT: {fault}" if fault else (f"  {ended}" if ended else "")
    return (f"t={st.t:7.2f} s  rate={_num(s['rate_hz'], '7.1f')} Hz  |period-1ms| p99="
            f"{_num(s.get('jitter_p99_us'), '6.1f')} µs  missed={s['missed']}  p={_vec(st.position, 1000)} mm"
            f"  |F|={math.sqrt(sum(f * f for f in st.force)):4.2f} N{extra}{tail}")


def _replay_end(dev) -> Optional[str]:
    """"end of the recording FILE (t = … s)" once a replay has played to its end, else None.

    A replay that reached its end ended normally: the command says so and exits 0,
    whether or not the link-lost fault that follows the last tick has latched yet."""
    from ..transports.replay import END_OF_RECORDING
    tr = getattr(dev, "transport", None)
    if tr is not None and getattr(tr, "scheme", "") == "replay" and tr.finished:
        return tr.end_message
    fault = dev.fault or ""
    return fault[fault.index(END_OF_RECORDING):] if END_OF_RECORDING in fault else None


def _fault(fault: Optional[str]) -> Optional[str]:
    """A latched fault, except the end of a replay (a normal end, see _replay_end)."""
    from ..transports.replay import END_OF_RECORDING
    return None if fault is None or END_OF_RECORDING in fault else fault


def _replay_room(dev):
    """``room()`` for run_for: the device time a replay has left (inf for anything else)."""
    tr = getattr(dev, "transport", None)
    period = getattr(dev, "period", None) or 1e-3
    if getattr(tr, "scheme", "") != "replay":
        return lambda: math.inf

    def room() -> float:
        n = tr.remaining_ticks
        return math.inf if n is None else n * period
    return room


def _open(url: str, args, **extra):
    import hapticbridge as hb
    return hb.open(url, rt=getattr(args, "rt", False), cpu=getattr(args, "cpu", None),
                   process=getattr(args, "process", False), **extra)


class Wall:
    """A horizontal virtual wall z ≥ height rendered as a spring-damper (N/m, N·s/m).

    The stylus is pushed up whenever it goes below ``height`` (m, base frame).
    Keeps the deepest penetration (m), the ticks in contact and the largest
    force it asked for (N, before the device's safety limits)."""

    def __init__(self, height: float, stiffness: float, damping: float = 2.0) -> None:
        self.height, self.k, self.b = height, stiffness, damping
        self.max_penetration = 0.0
        self.max_force = 0.0
        self.contact_ticks = 0

    def __call__(self, view):
        pen = self.height - view.position[2]
        if pen <= 0.0:
            return None
        if pen > self.max_penetration:
            self.max_penetration = pen
        self.contact_ticks += 1
        vz = view.velocity[2]
        fz = self.k * pen - (self.b * vz if vz < 0.0 else 0.0)
        if fz > self.max_force:
            self.max_force = fz
        return (0.0, 0.0, fz)


def cmd_demo(args) -> int:
    from ..sim.hand import CircleHand
    url = args.url
    if url == DEMO_URL:
        url = f"mock://?seed={args.seed}" + ("&realtime=0" if args.lockstep else "")
    if not check_target(args, "demo"):
        return 1
    live = StatusLine(args.quiet)
    with graceful(), _open(url, args) as dev:
        sim = dev.simulator
        if sim is None:
            print(f"demo: {url} is not a simulated device; the demo needs mock://", file=sys.stderr)
            return 2
        center = sim.tip_position()          # the start pose: the same for a seed, every run
        radius = 0.03
        wall = Wall(height=center[2] - 0.5 * radius, stiffness=args.stiffness)
        sim.set_hand(CircleHand(center=center, radius=radius, freq=0.5, plane="xz"))
        dev.on_tick(wall)
        dev.free()
        view = start_live(dev, args)       # first: a busy port leaves no recording behind
        rec = start_recording(dev, args)   # before the first tick
        t0, tick0 = dev.state().t, dev.state().tick

        def line() -> str:
            return _status(dev, f"  deepest in wall={wall.max_penetration * 1000:4.1f} mm")

        try:
            run_for(dev, args.seconds, lambda: live.show(line), step=0.05)
        except Stopped:
            pass
        dev.stop()   # the summary, the status line and the recording: the same ticks, none after
        live.show(line, force=True)
        live.done()
        st, stats = dev.state(), dev.stats()
        files = finish_session(rec, view, prog="demo")
        ticks = st.tick - tick0
        summary = {
            "url": url, "device_time_s": round(st.t - t0, 6), "ticks": ticks,
            "rate_hz": stats["rate_hz"], "period_p50_us": stats["period_p50_us"],
            "period_p99_us": stats["period_p99_us"], "period_max_us": stats["period_max_us"],
            "missed": stats["missed"], "compute_p50_us": stats["compute_p50_us"],
            "compute_p99_us": stats["compute_p99_us"],
            "wall_height_m": wall.height, "wall_stiffness_N_per_m": wall.k,
            "max_penetration_mm": round(wall.max_penetration * 1000, 3),
            "contact_fraction": round(wall.contact_ticks / max(1, ticks), 4),
            "max_force_N": round(wall.max_force, 4), "fault": st.fault,
            "recording": files[0] if files else None, "plot": files[1] if files else None,
        }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"demo: {summary['device_time_s']:.3f} s of device time on {url}: {ticks} ticks at "
              f"{_num(summary['rate_hz'], '.1f')} Hz, period p50 {_num(summary['period_p50_us'], '.1f')} µs, "
              f"p99 {_num(summary['period_p99_us'], '.1f')} µs, {summary['missed']} missed")
        print(f"      wall at z = {wall.height * 1000:.1f} mm, k = {wall.k:.0f} N/m: in contact "
              f"{summary['contact_fraction'] * 100:.0f}% of ticks, deepest penetration "
              f"{summary['max_penetration_mm']:.2f} mm, peak wall force {summary['max_force_N']:.2f} N"
              + (f"; FAULT: {st.fault}" if st.fault else "; no fault"))
        if files:
            print(f"      recorded {files[0]} (every tick; open it in Foxglove)"
                  + (f", plot {files[1]}" if files[1] else ""))
        if summary["missed"] > 0.001 * max(1, ticks) and not args.rt and not args.lockstep:
            print("      note: missed ticks mean the OS woke the servo thread late (busy or virtual "
                  "machine); --rt asks for SCHED_FIFO, see the README's Benchmarks")
    return 1 if st.fault else 0


def _url_options(args) -> int:
    """``info --options URL``: the scheme's declared options; the URL's own are checked."""
    from ..transports.base import parse_url, transport_class
    from ..transports.options import options_text
    from ..net.remote import RemoteScheme, is_remote_url, parse_remote_url
    cls: Any
    if is_remote_url(args.url):              # a device served elsewhere: zenoh:/NAMESPACE?…
        url, cls = parse_remote_url(args.url), RemoteScheme
    else:
        url = parse_url(args.url)
        cls = transport_class(url.scheme)
    values = cls.parse_options(url)          # a URLError for an unknown or ill-typed option
    given = {k: values[k] for k in url.params if k in values}
    if args.json:
        print(json.dumps({"scheme": url.scheme, "options": [
            {"name": o.name, "type": o.type_name, "default": o.default, "default_text": o.default_str,
             "range": o.range_str, "doc": o.doc} for o in cls.options], "given": given},
            indent=2, default=str))
        return 0
    print(f"{url.scheme}: options ({url.scheme}:…?name=value&…)")
    print(options_text(cls))
    if given:
        print("  this URL: " + ", ".join(f"{k}={v!r}" for k, v in given.items()))
    return 0


def cmd_info(args) -> int:
    if args.options:
        return _url_options(args)
    import hapticbridge as hb
    out: dict[str, Any]
    with hb.open(args.url) as dev:
        dev.run(0.05)
        info, st, model = dev.info(), dev.state(), dev.model
        out = {"info": info.as_dict(), "model": {
            "name": model.name, "l1": model.l1, "l2": model.l2, "l3": model.l3,
            "counts_per_rev": model.counts_per_rev, "max_force_N": model.max_force,
            "torque_limits_Nm": list(model.torque_limits)},
            "state": st.as_dict(), "clock": dev.clock, "rate_hz": dev.rate_hz}
    if args.json:
        print(json.dumps(out, indent=2, default=str))
        return 0
    i = out["info"]
    print(f"{args.url}: {i['model']} via {i['transport']} ({dev.clock} clock, {out['rate_hz']:.0f} Hz)")
    for key in ("serial", "firmware", "vendor"):
        if i.get(key):
            print(f"  {key}: {i[key]}")
    for key, value in (i.get("extra") or {}).items():
        print(f"  {key}: {value}")
    print(f"  links l1, l2, l3 = {model.l1 * 1000:.2f}, {model.l2 * 1000:.2f}, {model.l3 * 1000:.2f} mm; "
          f"max force {model.max_force} N; {model.counts_per_rev} counts/rev")
    print(f"  joints (deg) {_vec([math.degrees(x) for x in st.q])}  tip (mm) {_vec(st.position, 1000)}"
          f"  buttons {st.buttons:#x}" + (f"  FAULT: {st.fault}" if st.fault else ""))
    return 0


def cmd_run(args) -> int:
    live = StatusLine(args.quiet)
    with graceful(), _open(args.url, args) as dev:
        view = start_live(dev, args)   # before the first tick (its first start holds the GIL ~2 ms)
        seconds = args.seconds
        if args.hold:          # its first ticks are part of --seconds (the pose to hold is read)
            dev.run(0.01)
            dev.hold()
            if seconds is not None:
                seconds = max(dev.period, seconds - dev.state().t)
        stalled = None
        try:
            run_for(dev, seconds, lambda: live.show(lambda: _status(dev)), room=_replay_room(dev))
        except Stopped as exc:   # reported as the fault or the replay's end if either is why
            stalled = None if dev.fault else str(exc)
        dev.stop()
        finish_session(None, view)
        live.show(lambda: _status(dev), force=True)
        live.done()
        stats, st = dev.stats(), dev.state()
        ended, fault = _replay_end(dev), _fault(st.fault)
    if args.json:
        state = dict(st.as_dict(), fault=fault)
        print(json.dumps({"stats": stats, "state": state, "ended": ended or stalled}, indent=2, default=str))
    else:
        print(f"run: {stats['ticks']} ticks at {_num(stats['rate_hz'], '.1f')} Hz, period p99 "
              f"{_num(stats['period_p99_us'], '.1f')} µs, max {_num(stats['period_max_us'], '.1f')} µs, "
              f"{stats['missed']} missed" + (f"; FAULT: {fault}" if fault else "")
              + (f"; {ended}" if ended else "")
              + (f"; stopped at t = {st.t:.3f} s: {stalled}" if stalled else ""))
    return 1 if fault or stalled else 0
