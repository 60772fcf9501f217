"""``replay:FILE.mcap``: a recording played back through the whole pipeline.

    dev = hb.open("replay:session.mcap?realtime=0")   # lock-step, tick for tick

The transport hands out the RAW readings that were recorded (joint and gimbal
values in the original transport's units, buttons, status, device time,
sequence numbers) and declares the original units and calibration, so
calibration → estimator → kinematics → controller → safety run again on
exactly the inputs they had. In lock-step (``realtime=0``) every read is
the next recorded tick; with the same estimator mode the replayed tip
positions equal the recorded ones bit for bit when the recording started at
the device's first tick (``dev.record`` right after ``open``), and after the
estimator's short start-up transient otherwise. Motor commands are accepted
and counted, never sent anywhere.

URL options:
- ``realtime`` (default 1): 1 = host clock, the newest recorded tick at the
  recorded timing (times ``speed``); 0 = virtual clock, one tick per read.
- ``speed`` (default 1.0): playback speed with ``realtime=1``.
- ``loop`` (default 0): 1 = start again at the end (device time keeps
  increasing); the first sample of each new pass is marked
  ``discontinuity``, so the pipeline restarts its estimate there (at rest)
  rather than taking the jump back to the first pose for a velocity, and
  every pass replays like the first. Without it the recording ends: once
  its last tick has been delivered ``finished`` is True (``end_message``
  says so), and the next read raises DeviceLost("end of the recording …"),
  which latches the link-lost fault; the last tick's readings stay in the pipeline.
  ``remaining_ticks`` is what is left to play (None when looping): the
  command line runs exactly that far and reports the end as a normal end.
"""
from __future__ import annotations

import os
from time import perf_counter
from typing import Optional

from ..errors import DeviceLost, TransportError, URLError
from ..model import OMNI, DeviceModel
from ..types import DeviceInfo, MotorCommand, RawSample
from .base import Clock, DeviceURL, Transport
from .options import MODEL, Option

__all__ = ["ReplayTransport", "END_OF_RECORDING"]

END_OF_RECORDING = "end of the recording"


class ReplayTransport(Transport):
    """Plays the raw readings of a hapticbridge MCAP recording back as RawSamples."""

    scheme = "replay"
    clock = Clock.HOST
    options = (
        Option("realtime", bool, True, "1: the recorded timing (times speed), host clock; "
                                       "0: lock-step, one recorded tick a read"),
        Option("speed", float, 1.0, "playback speed with realtime=1", low=0.0, low_exclusive=True),
        Option("loop", bool, False, "1: start again at the end (device time keeps increasing)"),
        MODEL,
    )

    def __init__(self, url: DeviceURL, model: DeviceModel = OMNI) -> None:
        super().__init__(url, model)
        if not url.path:
            raise URLError(f"{url.text!r}: give the recording, e.g. replay:session.mcap")
        self.path = url.path
        self.realtime: bool = self.opts["realtime"]
        self.speed: float = self.opts["speed"]
        self.loop: bool = self.opts["loop"]
        self.clock = Clock.HOST if self.realtime else Clock.VIRTUAL
        self._load()
        self.index = 0
        self.finished = False
        self.commands = 0
        self.last_command_values = (0.0, 0.0, 0.0)

    def _load(self) -> None:
        from ..record import RecordingError, load
        if not os.path.exists(self.path):
            raise TransportError(f"replay: no such recording {self.path!r}")
        try:
            rec = load(self.path)
        except RecordingError as exc:
            raise TransportError(f"replay: {exc}") from exc
        if len(rec) == 0:
            raise TransportError(f"replay: {self.path} holds no ticks")
        if "hapticbridge_ros2" in rec.metadata:      # recording/ros2.py: CRTK topics, no raw readings
            raise TransportError(f"replay: {self.path} is a ROS 2 form recording (profile ros2): it holds no "
                                 f"raw readings to play through the pipeline; replay a default-profile "
                                 f"recording, or play this one with ros2 bag play")
        dev = rec.metadata.get("device", {})
        for attr in ("joint_units", "gimbal_units", "torque_units"):
            units = dev.get(attr)
            if not units:
                raise TransportError(f"replay: {self.path} does not say its {attr} (not made by Recorder?)")
            setattr(self, attr, units)
        recorded_model = rec.metadata.get("model", {}).get("name")
        if recorded_model and recorded_model.upper() != self.model.name.upper():
            raise TransportError(f"replay: {self.path} was recorded on model {recorded_model}, "
                                 f"opened as {self.model.name}; add ?model={recorded_model.lower()}")
        cal = rec.metadata.get("calibration", {}).get("calibration")
        self._calibration = cal if isinstance(cal, dict) else {}
        self.recording = rec
        self.source_info = dev
        self.recorded_period = float(rec.periods.mean()) if len(rec) > 1 else 1.0 / float(
            dev.get("servo_rate_hz", 1000.0))
        # plain Python lists for the hot path
        self._t = rec.t.tolist()
        self._seq = rec.seq.tolist()
        self._raw = rec.raw.tolist()
        self._gim = rec.raw_gimbal.tolist()
        self._buttons = rec.buttons.tolist()
        self._status = rec.status.tolist()
        self._span = self._t[-1] - self._t[0] + self.recorded_period

    # -- life cycle --------------------------------------------------------------
    def open(self) -> None:
        self.index = 0
        self.finished = False
        self._laps = 0
        self._wall0 = perf_counter()
        self.is_open = True

    def close(self) -> None:
        self.is_open = False

    def calibration_defaults(self) -> dict:
        """The calibration the recording was made with (its metadata)."""
        return dict(self._calibration)

    def info(self) -> DeviceInfo:
        d = self.source_info
        return DeviceInfo(url=self.url.text, transport=self.scheme, model=self.model.name,
                          serial=str(d.get("serial", "")), firmware=str(d.get("firmware", "")),
                          vendor=str(d.get("vendor", "")), clock=self.clock,
                          extra={"recording": self.path, "ticks": len(self._t),
                                 "duration_s": self._span, "source_url": d.get("url", ""),
                                 "source_transport": d.get("transport", ""),
                                 "truncated": self.recording.truncated})

    # -- I/O ------------------------------------------------------------------
    def _target_index(self) -> int:
        """Host clock: the newest tick whose recorded time has passed."""
        elapsed = (perf_counter() - self._wall0) * self.speed
        n = len(self._t)
        if self.loop:
            laps, rem = divmod(elapsed, self._span)
            self._laps = int(laps)
        else:
            rem = elapsed
        t = self._t[0] + rem
        i = self.index
        if t < self._t[i]:     # a new lap began (loop): search from the top
            i = 0
        while i + 1 < n and self._t[i + 1] <= t:
            i += 1
        return i

    @property
    def end_message(self) -> str:
        """How the recording ends: "end of the recording FILE (t = last tick's time s)"."""
        return f"{END_OF_RECORDING} {self.path} (t = {self._t[-1]:.3f} s)"

    @property
    def remaining_ticks(self) -> Optional[int]:
        """Recorded ticks not yet delivered (None when looping: it never ends)."""
        if self.loop:
            return None
        if self.finished:
            return 0
        n = len(self._t)
        return n - self.index if not self.realtime else n - 1 - self.index

    def read(self, sample: RawSample, timeout: Optional[float] = None) -> bool:
        if not self.is_open:
            raise TransportError(f"{self.url.text!r} is not open")
        n = len(self._t)
        if self.finished and not self.loop:   # the last sample was delivered: the device is gone
            raise DeviceLost(self.end_message)
        if self.realtime:
            prev, prev_laps = self.index, self._laps
            i = self._target_index()
            wrapped = self._laps != prev_laps
            fresh = i != prev or wrapped or sample.seq == -1
            self.index = i
            if not self.loop and i == n - 1:
                self.finished = True
        else:
            i = self.index
            laps = self._laps
            wrapped = laps > 0 and i == 0
            fresh = not self.finished
            if i + 1 < n:
                self.index = i + 1
            elif self.loop:
                self.index = 0
                self._laps += 1
            else:
                self.finished = True
        if self.realtime:
            laps = self._laps
        sample.t = self._t[i] + laps * self._span
        sample.seq = self._seq[i]
        j, g, rj, rg = sample.joints, sample.gimbal, self._raw[i], self._gim[i]
        j[0], j[1], j[2] = rj[0], rj[1], rj[2]
        g[0], g[1], g[2] = rg[0], rg[1], rg[2]
        sample.buttons = self._buttons[i]
        sample.status = self._status[i]
        sample.fresh = fresh
        sample.discontinuity = wrapped   # the pose jumps back to the first tick's
        return fresh

    def write(self, cmd: MotorCommand) -> None:
        """Accepted and counted; a replay drives no motors."""
        if not self.is_open:
            raise TransportError(f"{self.url.text!r} is not open")
        self.commands += 1
        v = cmd.values
        self.last_command_values = (v[0], v[1], v[2]) if cmd.enable else (0.0, 0.0, 0.0)
