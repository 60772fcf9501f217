"""Live view: a Foxglove WebSocket server streaming the stylus while a device runs.

    with hb.open("mock://") as dev, LiveView(dev, port=8765):
        dev.run(60.0)        # open Foxglove → "Open connection" → ws://127.0.0.1:8765

Topics: ``/omni/pose`` (foxglove.PoseInFrame, frame "base"), ``/tf``
(foxglove.FrameTransform base → stylus), ``/omni/joints``
(foxglove.JointStates), ``/omni/force`` (JSON: x, y, z, norm in N, base
frame), ``/omni/force_arrow`` (foxglove.SceneUpdate: the commanded force
as an arrow at the tip, 5 cm per N, in the 3D panel) and ``/omni/status``
(JSON: t, tick, buttons, fault). A background
thread samples ``dev.state()`` at ``rate_hz`` (default 60 Hz): nothing runs
on the servo thread, and a sample (``state()`` + ``publish``, ~40 µs) holds
the GIL only a few µs at a stretch. The first ``start()`` in a process loads
foxglove's compiled extension, one piece of 1–3 ms holding the GIL: start the
view before the loop's first tick when the loop must not see it (the CLI does). The
server binds 127.0.0.1 unless told otherwise.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Any, Optional

__all__ = ["LiveView", "DEFAULT_PORT"]

DEFAULT_PORT = 8765
_JOINTS = ("waist", "shoulder", "elbow", "yaw", "pitch", "roll")
_FORCE_SCHEMA = {"type": "object", "properties": {k: {"type": "number"} for k in ("x", "y", "z", "norm")}}
_STATUS_SCHEMA = {"type": "object", "properties": {
    "t": {"type": "number"}, "tick": {"type": "integer"}, "buttons": {"type": "integer"},
    "fault": {"type": ["string", "null"]}}}


ARROW_M_PER_N = 0.05


def arrow_rotation(f) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) turning +x onto the direction of ``f``
    (identity for a zero force): axis x × d, w = 1 + d·x, normalised."""
    n = math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2)
    if n <= 1e-9:
        return (0.0, 0.0, 0.0, 1.0)
    dx, dy, dz = f[0] / n, f[1] / n, f[2] / n
    qx, qy, qz, qw = 0.0, -dz, dy, 1.0 + dx
    if qw < 1e-9:           # f along −x: half a revolution about z
        return (0.0, 0.0, 1.0, 0.0)
    qn = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    return (qx / qn, qy / qn, qz / qn, qw / qn)


def _force_arrow(ts, tail, f):
    """A SceneUpdate with the force ``f`` (N, base frame) as an arrow from ``tail``."""
    from foxglove.messages import ArrowPrimitive, Color, Pose, Quaternion, SceneEntity, SceneUpdate
    n = math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2)
    qx, qy, qz, qw = arrow_rotation(f)
    length = n * ARROW_M_PER_N
    arrow = ArrowPrimitive(pose=Pose(position=tail, orientation=Quaternion(x=qx, y=qy, z=qz, w=qw)),
                           shaft_length=0.8 * length, shaft_diameter=0.003, head_length=0.2 * length,
                           head_diameter=0.008, color=Color(r=1.0, g=0.3, b=0.1, a=1.0 if n > 1e-9 else 0.0))
    return SceneUpdate(entities=[SceneEntity(timestamp=ts, frame_id="base", id="force", arrows=[arrow])])


class LiveView:
    """Stream ``dev``'s state to Foxglove over WebSocket (a context manager).

    ``port=0`` picks a free port (see ``.port``). ``rate_hz`` between 1 and 500.
    """

    def __init__(self, dev, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 rate_hz: float = 60.0, name: str = "hapticbridge") -> None:
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ValueError(f"port must be an int in 0..65535, got {port!r}")
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and 1 <= rate_hz <= 500):
            raise ValueError(f"rate_hz must be between 1 and 500, got {rate_hz!r}")
        self.dev, self.host, self.requested_port = dev, host, port
        self.rate_hz = float(rate_hz)
        self.name = name
        self.server: Any = None         # foxglove's WebSocketServer once started
        self.published = 0
        self.error: Optional[BaseException] = None
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    @property
    def port(self) -> int:
        """The port the server listens on (after ``start``)."""
        return self.server.port if self.server is not None else self.requested_port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def start(self) -> "LiveView":
        import foxglove
        from foxglove.channels import (FrameTransformChannel, JointStatesChannel, PoseInFrameChannel,
                                       SceneUpdateChannel)
        if self.server is not None:
            return self
        ctx = self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=self.name, host=self.host, port=self.requested_port,
                                                context=ctx)
        except Exception as exc:  # noqa: BLE001 - port in use, bad host…
            raise OSError(f"cannot start the Foxglove live view on {self.host}:{self.requested_port}: {exc}") from exc
        self._pose = PoseInFrameChannel("/omni/pose", context=ctx)
        self._tf = FrameTransformChannel("/tf", context=ctx)
        self._joints = JointStatesChannel("/omni/joints", context=ctx)
        self._force = foxglove.Channel("/omni/force", schema=_FORCE_SCHEMA, context=ctx)
        self._status = foxglove.Channel("/omni/status", schema=_STATUS_SCHEMA, context=ctx)
        self._arrow = SceneUpdateChannel("/omni/force_arrow", context=ctx)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="hapticbridge-live", daemon=True)
        self._thread.start()
        return self

    def publish(self, st) -> None:
        """Publish one DeviceState snapshot on every topic."""
        from foxglove.messages import (FrameTransform, JointState, JointStates, Pose, PoseInFrame,
                                       Quaternion, Timestamp, Vector3)
        now = time.time_ns()
        ts = Timestamp(sec=now // 1_000_000_000, nsec=now % 1_000_000_000)
        p, o = [float(x) for x in st.position], [float(x) for x in st.orientation]
        pos, rot = Vector3(x=p[0], y=p[1], z=p[2]), Quaternion(x=o[0], y=o[1], z=o[2], w=o[3])
        self._pose.log(PoseInFrame(timestamp=ts, frame_id="base", pose=Pose(position=pos, orientation=rot)),
                       log_time=now)
        self._tf.log(FrameTransform(timestamp=ts, parent_frame_id="base", child_frame_id="stylus",
                                    translation=pos, rotation=rot), log_time=now)
        q, qd, tau, g = st.q, st.qd, st.torque, st.gimbal
        joints = [JointState(name=_JOINTS[i], position=float(q[i]), velocity=float(qd[i]), effort=float(tau[i]))
                  for i in range(3)] + [JointState(name=_JOINTS[3 + i], position=float(g[i])) for i in range(3)]
        self._joints.log(JointStates(timestamp=ts, joints=joints), log_time=now)
        f = [float(x) for x in st.force]
        self._force.log({"x": f[0], "y": f[1], "z": f[2], "norm": math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2)},
                        log_time=now)
        self._status.log({"t": float(st.t), "tick": int(st.tick), "buttons": int(st.buttons), "fault": st.fault},
                         log_time=now)
        self._arrow.log(_force_arrow(ts, pos, f), log_time=now)
        self.published += 1

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            try:
                self.publish(self.dev.state())
            except Exception as exc:  # noqa: BLE001 - the view must never take the device down
                self.error = exc
            nxt += period
            delay = nxt - time.monotonic()
            if delay < 0:
                nxt = time.monotonic()
                delay = 0
            self._stop.wait(delay)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    def __enter__(self) -> "LiveView":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
