"""The leader side: send the stylus state every tick, render the returned force.

``Leader(dev, link)`` puts the device in ``servo_cf`` at zero force (gravity
compensated) and adds, every servo tick (``dev.on_tick``), the follower's
feedback force: already mapped into this frame and scaled by the follower
(mapping.py), faded in and out with the link and the clutch, clamped to
``max_force`` and passed through the passivity controller (passivity.py).
Link loss: after ``timeout`` s of silence the force ramps to zero over
``fade`` s; when packets return it ramps back the same way (no jump).
The tick never calls the Link: it goes through a ``LinkIO`` (io.py), an I/O
thread on a UDP link with a device on its own clock, the tick itself in lock-step;
over Zenoh a ``ZenohLink`` (zenoh_link.py) is that servo side itself.
"""
from __future__ import annotations

from math import sqrt
from typing import TYPE_CHECKING, Any, Callable, Optional, Union

from .io import LinkIO
from .link import Link
from .packet import FLAG_ENGAGED, FLAG_PASSIVITY, KIND_LEADER
from .passivity import LeaderPassivity

if TYPE_CHECKING:
    from .zenoh_link import ZenohLink

__all__ = ["Leader"]


class Leader:
    """Drive a follower from ``dev``'s stylus over ``link`` (a leader-kind Link, or a
    ``ZenohLink("leader", ...)``: zenoh_link.py).

    ``passivity`` (default on): the TDPA controller on the force port;
    ``timeout`` (s, default 0.05): silence after which the link counts as lost;
    ``fade`` (s): force ramp time on loss and on return; ``max_force`` (N):
    clamp on the rendered force (default: the device's limit);
    ``max_damping`` (N·s/m): the passivity damper's bound; ``io``: "auto",
    "thread" or "tick" (see io.py).
    """

    def __init__(self, dev, link: "Union[Link, ZenohLink]", *, passivity: bool = True, timeout: float = 0.05,
                 fade: float = 0.05, max_force: Optional[float] = None, max_damping: float = 10.0,
                 damping: float = 0.0, filter_hz: Optional[float] = None, io: str = "auto") -> None:
        if link.kind != KIND_LEADER:
            raise ValueError("the leader needs a leader-kind Link")
        for name, v in (("timeout", timeout), ("fade", fade)):
            if not (v > 0.0 and v < float("inf")):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
        self.dev = dev
        self.link = link
        self._tap: Optional[Callable[[Any], None]] = None
        self.timeout = float(timeout)
        self.fade = float(fade)
        self.dt = dev.period
        self.max_force = float(dev.limits.max_force if max_force is None else max_force)
        if not self.max_force >= 0.0:
            raise ValueError(f"max_force must be >= 0 N, got {max_force!r}")
        self.passivity = LeaderPassivity(passivity, max_damping=max_damping)
        lockstep = bool(getattr(dev, "lockstep", False))
        # a UDP Link goes through a LinkIO; a ZenohLink is its own servo side (zenoh_link.py)
        self.io: "Union[LinkIO, ZenohLink]" = (
            LinkIO(link, mode=io, lockstep=lockstep) if isinstance(link, Link)
            else link.servo_io(mode=io, lockstep=lockstep, passivity=self.passivity))
        if not (damping >= 0.0 and damping < float("inf")):
            raise ValueError(f"damping must be a finite N·s/m >= 0, got {damping!r}")
        self.damping = float(damping)
        if filter_hz is None:
            self._a = 1.0
        else:
            if not (filter_hz > 0.0 and filter_hz < float("inf")):
                raise ValueError(f"filter_hz must be a positive frequency (Hz), got {filter_hz!r}")
            from math import exp, pi
            self._a = 1.0 - exp(-2.0 * pi * filter_hz * self.dt)
        self._filt = [0.0, 0.0, 0.0]
        self._prev = [0.0, 0.0, 0.0]
        self._have_prev = False
        self.level = 0.0                      # fade level 0..1
        self.network_force = [0.0, 0.0, 0.0]  # N, the follower's feedback as received
        self.rendered = [0.0, 0.0, 0.0]       # N, what this tick added
        self.follower_position = [0.0, 0.0, 0.0]
        self.engaged = False
        self.link_up = False
        self.link_losses = 0
        self.ticks = 0
        self._session: Optional[int] = None
        self._attached = False

    def attach(self) -> "Leader":
        """Zero force with gravity compensation, and the per-tick callback."""
        self.dev.servo_cf((0.0, 0.0, 0.0))
        self.io.start()
        if self.io.threaded and self.io.wake == "tap":
            self._tap = self.io.kick            # wakes the I/O thread once the tick's output is out
            self.dev.add_tap(self._tap)
        self.dev.on_tick(self.tick)
        self._attached = True
        return self

    def detach(self) -> None:
        """Remove the callback (and stop the I/O thread); the stylus is free of teleop forces."""
        self.dev.on_tick(None)
        if self._tap is not None:
            self.dev.remove_tap(self._tap)
            self._tap = None
        self.io.stop()
        self._attached = False

    def tick(self, view) -> tuple:
        """The on_tick callback (servo thread): returns the force to add (N)."""
        io, pc = self.io, self.passivity
        pkt = io.take()
        if pkt is not None:
            if io.session != self._session:
                if self._session is not None:
                    pc.reset_remote()
                self._session = io.session
            pc.update_remote(pkt.energy_in)
            nf, f = self.network_force, pkt.force
            nf[0], nf[1], nf[2] = f[0], f[1], f[2]
            fp = self.follower_position
            fp[0], fp[1], fp[2] = pkt.position
            self.engaged = bool(pkt.flags & FLAG_ENGAGED)
        up = io.silence() <= self.timeout
        if self.link_up and not up:
            self.link_losses += 1
        self.link_up = up
        target = 1.0 if (up and self.engaged) else 0.0
        lvl, step = self.level, self.dt / self.fade
        if lvl < target:
            lvl = min(target, lvl + step)
        elif lvl > target:
            lvl = max(target, lvl - step)
        self.level = lvl
        nf, fl, a = self.network_force, self._filt, self._a
        fl[0] += a * (nf[0] - fl[0])
        fl[1] += a * (nf[1] - fl[1])
        fl[2] += a * (nf[2] - fl[2])
        v = view.velocity
        b = self.damping
        fx, fy, fz = lvl * fl[0] - b * v[0], lvl * fl[1] - b * v[1], lvl * fl[2] - b * v[2]
        n2 = fx * fx + fy * fy + fz * fz
        m = self.max_force
        if n2 > m * m:
            k = m / sqrt(n2)
            fx, fy, fz = fx * k, fy * k, fz * k
        # the port's velocity: this tick's position increment, the same quantity the
        # follower's reference moves by, so that an ideal link is lossless tick by tick
        pos, pp, dt = view.position, self._prev, self.dt
        if self._have_prev:
            ux, uy, uz = (pos[0] - pp[0]) / dt, (pos[1] - pp[1]) / dt, (pos[2] - pp[2]) / dt
        else:
            ux = uy = uz = 0.0
            self._have_prev = True
        pp[0], pp[1], pp[2] = pos[0], pos[1], pos[2]
        fx, fy, fz = pc.step(fx, fy, fz, ux, uy, uz, dt)
        r = self.rendered
        r[0], r[1], r[2] = fx, fy, fz
        io.post(view.t, view.position, v, r, view.orientation, pc.energy_in, view.buttons,
                FLAG_PASSIVITY if pc.enabled else 0)
        self.ticks += 1
        return fx, fy, fz

    def status(self) -> dict:
        """Counters and energies for display (any thread)."""
        pc = self.passivity
        return {"link_up": self.link_up, "engaged": self.engaged, "level": self.level,
                "rendered_N": list(self.rendered), "rtt_s": self.link.last_rtt,
                "energy_in_J": pc.energy_in, "energy_out_J": pc.energy_out,
                "remote_in_J": pc.remote_in, "dissipated_J": pc.dissipated,
                "link_losses": self.link_losses, **self.link.counters, **self.io.status()}
