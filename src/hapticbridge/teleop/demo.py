"""Two simulated OMNIs in one process: the teleop demo, the tests' and the benchmark's rig.

``run_demo(...)`` opens a leader and a follower ``mock://`` device in
lock-step (virtual time), joins them with a Link pair (in memory, or real
UDP sockets on 127.0.0.1) impaired in device time (so the delay is exact),
lets a simulated hand on the leader trace a path (``"press"``: down into a
wall that stands in the follower's world, then sliding along it;
``"circle"``: a horizontal circle in free space) and steps both devices
alternately, one servo tick each. It returns the summary figures and, with
``series=True``, the per-tick series (numpy arrays) for tests and plots.
"""
from __future__ import annotations

import math
import os
import time
from typing import Callable, Optional

import numpy as np

from .. import open as _open
from ..sim.hand import CircleHand, RecordedHand
from .environment import Wall, attach_wall
from .follower import Follower
from .impair import Impairment
from .leader import Leader
from .link import Link, UdpEndpoint, memory_pair
from .mapping import WorkspaceMapping
from .packet import KIND_FOLLOWER, KIND_LEADER

__all__ = ["run_demo", "open_pair", "TeleopRig", "press_path", "WALL_DEPTH"]

#: the follower's wall stands this far (m) below where its tip starts
WALL_DEPTH = 0.010


def press_path(p0, depth: float = 0.025, slide: float = 0.02, t_down: float = 0.3,
               t_press: float = 1.3, seconds: float = 6.0) -> RecordedHand:
    """A hand that rests, moves ``depth`` (m) straight down, then slides ±``slide`` (m) in x."""
    x, y, z = p0
    ts, ps = [0.0, t_down, t_press], [(x, y, z), (x, y, z), (x, y, z - depth)]
    t, k = t_press, 0
    while t < seconds + 1.0:
        t += 1.0
        k += 1
        ps.append((x + (slide if k % 2 else -slide) * (1.0 if k > 1 else 0.5), y, z - depth))
        ts.append(t)
    return RecordedHand(ts, ps)


class TeleopRig:
    """A leader and a follower device, their Links and sides, stepped in lock-step."""

    def __init__(self, *, delay: float = 0.0, jitter: float = 0.0, loss: float = 0.0,
                 reorder: float = 0.0, duplicate: float = 0.0, passivity: bool = True,
                 seed: int = 0, udp: bool = False, key: Optional[bytes] = None, clutch=0,
                 mapping: Optional[WorkspaceMapping] = None, stiffness: Optional[float] = None,
                 timeout: float = 0.05, wall: Optional[float] = 2000.0,
                 leader_options: Optional[dict] = None, follower_options: Optional[dict] = None) -> None:
        """``delay``: ROUND-TRIP delay (s), half each way; ``jitter``: per direction (s);
        ``wall``: the follower's wall stiffness (N/m) or None for free space."""
        self.leader_dev = _open(f"mock://?realtime=0&seed={seed}&hand=none&tremor=0")
        self.follower_dev = _open(f"mock://?realtime=0&seed={seed + 1}&hand=none&tremor=0")
        devs = (self.leader_dev, self.follower_dev)
        for d in devs:
            d.run(0.002)
        clock_l = lambda: self.leader_dev.time      # noqa: E731 - device time (s)
        clock_f = lambda: self.follower_dev.time    # noqa: E731
        imp = dict(delay=delay / 2.0, jitter=jitter, loss=loss, reorder=reorder, duplicate=duplicate)
        imp_l = Impairment(seed=seed * 2 + 11, **imp)
        imp_f = Impairment(seed=seed * 2 + 12, **imp)
        if udp:
            key = key or os.urandom(32)
            ep_l, ep_f = UdpEndpoint(("127.0.0.1", 0)), UdpEndpoint(("127.0.0.1", 0))
            self.leader_link = Link(ep_l, kind=KIND_LEADER, peer=ep_f.address, key=key,
                                    clock=clock_l, impairment=imp_l)
            self.follower_link = Link(ep_f, kind=KIND_FOLLOWER, key=key, clock=clock_f, impairment=imp_f)
        else:
            ep_l, ep_f = memory_pair()
            self.leader_link = Link(ep_l, kind=KIND_LEADER, peer=ep_f.address, key=key,
                                    clock=clock_l, impairment=imp_l)
            self.follower_link = Link(ep_f, kind=KIND_FOLLOWER, key=key, clock=clock_f, impairment=imp_f)
        self.leader = Leader(self.leader_dev, self.leader_link, passivity=passivity, timeout=timeout,
                             **(leader_options or {}))
        self.follower = Follower(self.follower_dev, self.follower_link, mapping=mapping, clutch=clutch,
                                 passivity=passivity, stiffness=stiffness, timeout=timeout,
                                 **(follower_options or {}))
        self.leader_p0 = tuple(self.leader_sim.tip_position())
        self.follower_p0 = tuple(self.follower_sim.tip_position())
        self.wall = None
        if wall is not None:
            fz = self.follower_p0[2] - WALL_DEPTH
            self.wall = Wall((self.follower_p0[0], self.follower_p0[1], fz), (0.0, 0.0, 1.0), stiffness=wall)
            attach_wall(self.follower_dev, self.wall)
        self.leader.attach()
        self.follower.attach()

    @property
    def leader_sim(self):
        return self.leader_dev.simulator

    @property
    def follower_sim(self):
        return self.follower_dev.simulator

    def step(self) -> None:
        """One servo tick of each device: the leader first, then the follower."""
        self.leader_dev.run(self.leader_dev.period)
        self.follower_dev.run(self.follower_dev.period)

    def run(self, seconds: float, record: Optional[dict] = None,
            stop: Optional[Callable[[], bool]] = None) -> int:
        """Step both devices for ``seconds`` of device time; with ``record`` (a dict) append series.
        ``stop()`` is asked every 50 ticks: True ends the run early. Returns the ticks run."""
        n = int(round(seconds * self.leader_dev.rate_hz))
        for i in range(n):
            if stop is not None and i % 50 == 0 and stop():
                return i
            self.step()
            if record is not None:
                self._sample(record)
        return n

    def _sample(self, r: dict) -> None:
        ls, fs = self.leader_sim, self.follower_sim
        lp, fp = ls.tip_position(), fs.tip_position()
        mp = self.follower.mapping
        r.setdefault("t", []).append(ls.t)
        r.setdefault("leader", []).append(lp)
        r.setdefault("follower", []).append(fp)
        r.setdefault("mapped", []).append(mp.position(*lp))
        r.setdefault("rendered", []).append(tuple(self.leader.rendered))
        wf = self.wall.force_now if self.wall is not None else (0.0, 0.0, 0.0)
        r.setdefault("wall", []).append(mp.force(*wf))
        r.setdefault("engaged", []).append(self.follower.clutch.engaged)
        lpc, fpc = self.leader.passivity, self.follower.passivity
        r.setdefault("energy", []).append(lpc.energy_in - lpc.energy_out + fpc.energy_in - fpc.energy_out)
        pk = self.follower_link.latest
        r.setdefault("age", []).append(fs.t - pk.t_device if pk is not None else math.nan)

    def close(self) -> None:
        for d in (self.leader_dev, self.follower_dev):
            d.close()
        self.leader_link.close()
        self.follower_link.close()

    def __enter__(self) -> "TeleopRig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_pair(**kw) -> TeleopRig:
    """A TeleopRig (see its arguments)."""
    return TeleopRig(**kw)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def summarise(rec: dict, delay: float, settle: float = 0.5) -> dict:
    """Figures from a recorded run (SI units; errors also in mm). The first ``settle`` s
    (at most half the run) are left out; a figure with no tick to measure is nan."""
    t = np.asarray(rec.get("t", ()), dtype=float)
    if not t.size:
        raise ValueError("nothing to summarise: the run recorded no tick")
    t = t - t[0]
    settle = min(settle, 0.5 * float(t[-1]))
    lp, fp, mp = (np.asarray(rec[k]) for k in ("leader", "follower", "mapped"))
    rend, wall = np.asarray(rec["rendered"]), np.asarray(rec["wall"])
    energy = np.asarray(rec["energy"])
    ok = (t >= settle) & np.asarray(rec["engaged"])
    contact = ok & (np.linalg.norm(wall, axis=1) > 0.05)
    free = ok & ~contact
    err = np.linalg.norm(fp - mp, axis=1)
    # against the leader as it was one one-way delay ago (what the follower can know)
    k = int(round(delay / 2.0 / 0.001))
    err_d = np.linalg.norm(fp[k:] - mp[:len(mp) - k], axis=1) if k else err
    ok_d = ok[k:] & free[k:]
    ferr = np.linalg.norm(rend - wall, axis=1)
    nerr = rend[:, 2] - wall[:, 2]             # along the wall normal (the demo's wall is z-up)
    half = len(t) // 2
    z = lp[:, 2]
    age = np.asarray(rec["age"], dtype=float)
    return {
        "seconds": float(t[-1]) if len(t) else 0.0,
        "round_trip_delay_ms": delay * 1e3,
        "tracking_rms_mm": _rms(err[free]) * 1e3,
        "tracking_rms_delay_compensated_mm": _rms(err_d[ok_d]) * 1e3,
        "tracking_max_mm": float(err[free].max() * 1e3) if free.any() else float("nan"),
        "force_rms_error_N": _rms(ferr[contact]),
        "normal_force_rms_error_N": _rms(nerr[contact]),
        "contact_force_mean_N": float(np.linalg.norm(wall[contact], axis=1).mean()) if contact.any() else 0.0,
        "contact_fraction": float(contact.sum() / max(1, ok.sum())),
        "network_energy_min_J": float(energy.min()) if energy.size else 0.0,
        "network_energy_final_J": float(energy[-1]) if energy.size else 0.0,
        "leader_z_std_first_half_mm": float(np.std(z[:half]) * 1e3) if half else float("nan"),
        "leader_z_std_second_half_mm": float(np.std(z[half:]) * 1e3),
        "link_age_ms_p50": float(np.nanmedian(age) * 1e3) if np.isfinite(age).any() else float("nan"),
    }


def run_demo(*, seconds: float = 6.0, delay: float = 0.0, jitter: float = 0.0, loss: float = 0.0,
             passivity: bool = True, path: str = "press", seed: int = 0, udp: bool = False,
             wall: Optional[float] = 2000.0, radius: float = 0.03, freq: float = 1.0,
             series: bool = False, stop: Optional[Callable[[], bool]] = None, **rig) -> dict:
    """Run the two-OMNI demo in lock-step and summarise it (see the module doc).

    ``delay``: round-trip delay (s); ``path``: "press" or "circle"; ``stop()``:
    asked every 50 ticks, True ends the run early (``stopped`` in the result)."""
    t0 = time.perf_counter()
    with TeleopRig(delay=delay, jitter=jitter, loss=loss, passivity=passivity, seed=seed, udp=udp,
                   wall=wall if path == "press" else None, **rig) as r:
        hand: "RecordedHand | CircleHand"
        if path == "press":
            hand = press_path(r.leader_p0, seconds=seconds)
        elif path == "circle":
            hand = CircleHand(r.leader_p0, radius=radius, freq=freq, plane="xy", ramp=0.5,
                              stiffness=400.0, damping=4.0)
        else:
            raise ValueError(f"path must be 'press' or 'circle', got {path!r}")
        r.leader_sim.set_hand(hand)
        rec: dict = {}
        n = int(round(seconds * r.leader_dev.rate_hz))
        ran = r.run(seconds, rec, stop=stop)
        if not ran:             # stopped before the first tick: one, so there is something to report
            r.step()
            r._sample(rec)
        out = summarise(rec, delay)
        out["stopped"] = ran < n
        out.update(passivity=passivity, path=path, jitter_ms=jitter * 1e3, loss=loss, udp=udp,
                   drops={**r.leader_link.drops, **{f"follower_{k}": v for k, v in r.follower_link.drops.items()}},
                   packets_sent=r.leader_link.counters["sent"] + r.follower_link.counters["sent"],
                   leader_dissipated_J=r.leader.passivity.dissipated,
                   follower_dissipated_J=r.follower.passivity.dissipated,
                   rtt_ms=(r.leader_link.last_rtt * 1e3 if r.leader_link.last_rtt is not None else None),
                   wall_one_way_ms=(r.follower_link.last_one_way_wall * 1e3
                                    if r.follower_link.last_one_way_wall is not None else None),
                   faults=[r.leader_dev.fault, r.follower_dev.fault],
                   wall_seconds=time.perf_counter() - t0)
        if series:
            out["series"] = {k: np.asarray(v) for k, v in rec.items()}
        return out
