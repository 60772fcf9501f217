"""The follower side: track the leader with ``servo_cp``, send the force back.

Every servo tick (``dev.on_tick``) the follower takes the newest leader
packet, maps its position into this workspace (mapping.py), moves its
position reference toward it (the step shortened by the passivity controller
when the energy budget says so, passivity.py) and streams that reference to
the Cartesian impedance controller, the leader's velocity fed forward. It
sends back its own state and the feedback force: minus the impedance
controller's force (what the world pushes back with), mapped and scaled into
the leader's frame.

The clutch (a button mask on the LEADER's stylus, default button 1): open,
the follower holds its reference and the leader moves freely; closed again,
the mapping re-anchors so nothing jumps. Link loss: after ``timeout`` s of
silence the clutch is forced open (the follower holds); when packets return
it re-engages anchored, without a jump.

The tick never calls the Link: it takes the newest leader packet from, and
posts its own state to, a ``LinkIO`` (io.py); on a UDP link with a device on
its own clock an I/O thread does the network work (``io="thread"``), in
lock-step the tick pumps the same slots itself (``io="tick"``). Over Zenoh a
``ZenohLink`` (zenoh_link.py) is that servo side itself: an I/O thread publishes.
"""
from __future__ import annotations

from math import sqrt
from typing import TYPE_CHECKING, Any, Optional, Union

from ..errors import FaultError
from ..view import ServoView
from .io import LinkIO
from .link import Link
from .mapping import Clutch, WorkspaceMapping
from .packet import FLAG_ENGAGED, FLAG_HOLDING, FLAG_PASSIVITY, KIND_FOLLOWER
from .passivity import FollowerPassivity

if TYPE_CHECKING:
    from .zenoh_link import ZenohLink

__all__ = ["Follower", "DEFAULT_DAMPING"]

#: N·s/m: the follower's Cartesian damping by default; more damps the follower but is felt
#: as drag through the feedback and, with the 2-3 tick loop delay, couples worse
DEFAULT_DAMPING = 2.0


class Follower:
    """Track the leader at the other end of ``link`` (a follower-kind Link, or a
    ``ZenohLink("follower", ...)``: zenoh_link.py) with ``dev``.

    ``mapping``: a WorkspaceMapping (default identity, re-anchored at the
    first engagement); ``clutch``: a Clutch or a button mask (0: always
    engaged); ``stiffness``/``damping``: the Cartesian servo_cp gains (N/m,
    N·s/m; default the model's nominal stiffness, 700 on the OMNI, and
    ``DEFAULT_DAMPING``) with the joint-space part off, so that the
    controller's Cartesian force IS the force the follower exerts;
    ``feedback``: what goes back, "controller" (that force, damping included)
    or "spring" (its spring part only); ``passivity`` (default on);
    ``timeout`` (s); ``io``: "auto", "thread" or "tick" (see io.py).
    """

    def __init__(self, dev: Any, link: "Union[Link, ZenohLink]", *, mapping: Optional[WorkspaceMapping] = None,
                 clutch: Any = 1, stiffness: Optional[float] = None, damping: Optional[float] = None,
                 passivity: bool = True, timeout: float = 0.05, feedback: str = "controller",
                 io: str = "auto") -> None:
        if feedback not in ("spring", "controller"):
            raise ValueError(f"feedback must be 'spring' or 'controller', got {feedback!r}")
        self.feedback_mode = feedback
        if link.kind != KIND_FOLLOWER:
            raise ValueError("the follower needs a follower-kind Link")
        if not (timeout > 0.0 and timeout < float("inf")):
            raise ValueError(f"timeout must be a positive number of seconds, got {timeout!r}")
        self.dev = dev
        self.link = link
        self._tap: Any = None
        self.mapping = mapping or WorkspaceMapping()
        self.clutch = clutch if isinstance(clutch, Clutch) else Clutch(clutch)
        limits = dev.limits
        self.stiffness = dev.model.nominal_stiffness if stiffness is None else float(stiffness)
        self.damping = DEFAULT_DAMPING if damping is None else float(damping)
        for name, v, hi in (("stiffness (N/m)", self.stiffness, limits.max_stiffness),
                            ("damping (N·s/m)", self.damping, limits.max_damping)):
            if not (0.0 <= v <= hi):
                raise ValueError(f"follower {name} must be in [0, {hi}], got {v!r}")
        self.timeout = float(timeout)
        self.max_force = float(limits.max_force)
        self.passivity = FollowerPassivity(passivity, gain=self.mapping.power_gain)
        lockstep = bool(getattr(dev, "lockstep", False))
        # a UDP Link goes through a LinkIO; a ZenohLink is its own servo side (zenoh_link.py)
        self.io: "Union[LinkIO, ZenohLink]" = (
            LinkIO(link, mode=io, lockstep=lockstep) if isinstance(link, Link)
            else link.servo_io(mode=io, lockstep=lockstep, passivity=self.passivity))
        self.reference = [0.0, 0.0, 0.0]      # m, the position target streamed to servo_cp
        self.target = [0.0, 0.0, 0.0]         # m, the mapped leader position
        self.leader_position = [0.0, 0.0, 0.0]
        self.leader_velocity = [0.0, 0.0, 0.0]
        self.leader_buttons = 0
        self.feedback = [0.0, 0.0, 0.0]       # N, sent to the leader (leader frame)
        self.have_leader = False
        self.link_up = False
        self.link_losses = 0
        self.ticks = 0
        self._session: Any = None
        self._ref_set = False
        self._streaming = False

    def attach(self) -> "Follower":
        """Hold the present pose and install the per-tick callback."""
        self.dev.hold()
        self.io.start()
        if self.io.threaded and self.io.wake == "tap":
            self._tap = self.io.kick            # wakes the I/O thread once the tick's output is out
            self.dev.add_tap(self._tap)
        self.dev.on_tick(self.tick)
        return self

    def detach(self) -> None:
        """Remove the callback (and stop the I/O thread); the device holds where it is."""
        self.dev.on_tick(None)
        if self._tap is not None:
            self.dev.remove_tap(self._tap)
            self._tap = None
        self.io.stop()
        self.dev.hold()

    def tick(self, view: ServoView) -> None:
        """The on_tick callback (servo thread): it streams the reference through the view,
        for the next tick (``next_tick=True``: the passivity step and the feedback are
        computed from this tick's force; refused while a fault is latched)."""
        io, pc, mp = self.io, self.passivity, self.mapping
        pkt = io.take()
        if pkt is not None:
            if io.session != self._session:
                if self._session is not None:
                    pc.reset_remote()
                self._session = io.session
            pc.update_remote(pkt.energy_in)
            lp, lv = self.leader_position, self.leader_velocity
            lp[0], lp[1], lp[2] = pkt.position
            lv[0], lv[1], lv[2] = pkt.velocity
            self.leader_buttons = pkt.buttons
            self.have_leader = True
        up = self.have_leader and io.silence() <= self.timeout
        if self.link_up and not up:
            self.link_losses += 1
        self.link_up = up
        ref, p = self.reference, view.position
        if not self._ref_set:
            ref[0], ref[1], ref[2] = p[0], p[1], p[2]
            self._ref_set = True
        engaged, edge = self.clutch.update(self.leader_buttons, allowed=up)
        if self.feedback_mode == "spring":    # the spring part of the impedance force (N) ...
            k = self.stiffness
            fx, fy, fz = k * (ref[0] - p[0]), k * (ref[1] - p[1]), k * (ref[2] - p[2])
        else:                                 # or all of it, damping included
            f = view.force
            fx, fy, fz = f[0], f[1], f[2]
        n2, m = fx * fx + fy * fy + fz * fz, self.max_force
        if n2 > m * m:                        # ... as the safety clamp will apply it
            k = m / sqrt(n2)
            fx, fy, fz = fx * k, fy * k, fz * k
        if engaged:
            lp, lv = self.leader_position, self.leader_velocity
            if edge:
                mp.anchor(lp, ref)
            tx, ty, tz = mp.position(lp[0], lp[1], lp[2])
            tg = self.target
            tg[0], tg[1], tg[2] = tx, ty, tz
            wx, wy, wz = tx - ref[0], ty - ref[1], tz - ref[2]
            dx, dy, dz = pc.step(wx, wy, wz, fx, fy, fz)
            limited = dx != wx or dy != wy or dz != wz
            vel = (0.0, 0.0, 0.0) if limited else mp.velocity(lv[0], lv[1], lv[2])
            try:
                used = view.servo_cp((ref[0] + dx, ref[1] + dy, ref[2] + dz), self.stiffness,
                                     self.damping, True, joint_stiffness=0.0, joint_damping=0.0,
                                     velocity=vel, next_tick=True)
            except FaultError:                # latched: output zero, the reference moves on
                used = (ref[0] + dx, ref[1] + dy, ref[2] + dz)
            ref[0], ref[1], ref[2] = used
            self._streaming = True
        elif self._streaming:                 # holding: the reference stays, nothing fed forward
            try:
                view.servo_cp(ref, self.stiffness, self.damping, True, joint_stiffness=0.0,
                              joint_damping=0.0, next_tick=True)
            except FaultError:
                pass
            self._streaming = False
        bx, by, bz = mp.force(fx, fy, fz)
        fb = self.feedback
        fb[0], fb[1], fb[2] = -bx, -by, -bz
        flags = (FLAG_ENGAGED if engaged else FLAG_HOLDING) | (FLAG_PASSIVITY if pc.enabled else 0)
        io.post(view.t, p, view.velocity, fb, view.orientation, pc.energy_in, 0, flags)
        self.ticks += 1
        return None

    def status(self) -> dict:
        """Counters and energies for display (any thread)."""
        pc = self.passivity
        return {"link_up": self.link_up, "engaged": self.clutch.engaged, "reference_m": list(self.reference),
                "feedback_N": list(self.feedback), "energy_in_J": pc.energy_in,
                "energy_out_J": pc.energy_out, "remote_in_J": pc.remote_in,
                "dissipated_J": pc.dissipated, "link_losses": self.link_losses, **self.link.counters,
                **self.io.status()}
