"""The Foxglove WebSocket live view: a client connects and is offered the topics."""
from __future__ import annotations

import base64
import json
import os
import socket
import struct
import time

import pytest

import hapticbridge as hb
from hapticbridge.live import LiveView


def _ws_connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
               f"Sec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = s.recv(1)
        if not chunk:
            raise ConnectionError("closed during the handshake")
        head += chunk
    assert b" 101 " in head.split(b"\r\n")[0], head
    return s


def _recv_exact(s: socket.socket, n: int) -> bytes:
    out = b""
    while len(out) < n:
        chunk = s.recv(n - len(out))
        if not chunk:
            raise ConnectionError("closed")
        out += chunk
    return out


def _frames(s: socket.socket, until: float):
    """Yield (opcode, payload) of server frames (unmasked) until the deadline."""
    while time.monotonic() < until:
        b0, b1 = _recv_exact(s, 2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", _recv_exact(s, 2))[0]
        elif n == 127:
            n = struct.unpack(">Q", _recv_exact(s, 8))[0]
        yield b0 & 0x0F, _recv_exact(s, n)


def test_live_view_serves_pose_joints_and_force():
    with hb.open("mock://?realtime=0") as dev, LiveView(dev, port=0, rate_hz=50) as view:
        assert view.port > 0 and view.url.startswith("ws://127.0.0.1:")
        s = _ws_connect(view.port)
        topics = {}
        try:
            for op, payload in _frames(s, time.monotonic() + 5):
                if op == 1:
                    msg = json.loads(payload)
                    if msg.get("op") == "advertise":
                        topics.update({c["topic"]: c["schemaName"] for c in msg["channels"]})
                if {"/omni/pose", "/tf", "/omni/joints", "/omni/force", "/omni/status",
                        "/omni/force_arrow"} <= set(topics):
                    break
        finally:
            s.close()
        assert topics["/omni/pose"] == "foxglove.PoseInFrame"
        assert topics["/tf"] == "foxglove.FrameTransform"
        assert topics["/omni/joints"] == "foxglove.JointStates"
        assert topics["/omni/force_arrow"] == "foxglove.SceneUpdate"
        deadline = time.monotonic() + 5
        while view.published < 3 and time.monotonic() < deadline:
            dev.run(0.01)
            time.sleep(0.01)
        assert view.published >= 3 and view.error is None


def test_force_arrow_points_along_the_force():
    from foxglove.messages import Timestamp, Vector3
    from hapticbridge.live import _force_arrow, arrow_rotation
    for f in ([0.0, 0.0, 1.0], [0.0, -2.0, 0.0], [-1.0, 0.0, 0.0], [0.3, 0.4, -1.2], [2.0, 0.0, 0.0]):
        qx, qy, qz, qw = arrow_rotation(f)
        assert abs(qx * qx + qy * qy + qz * qz + qw * qw - 1.0) < 1e-12
        # +x turned by q: the first column of its rotation matrix
        x = (1 - 2 * (qy ** 2 + qz ** 2), 2 * (qx * qy + qz * qw), 2 * (qx * qz - qy * qw))
        n = sum(c * c for c in f) ** 0.5
        assert all(abs(x[i] - f[i] / n) < 1e-9 for i in range(3)), (f, x)
        assert len(_force_arrow(Timestamp(sec=0, nsec=0), Vector3(x=0.1, y=0.0, z=0.05), f).encode()) > 40
    assert arrow_rotation([0.0, 0.0, 0.0]) == (0.0, 0.0, 0.0, 1.0)


def test_live_view_refuses_bad_options_and_a_busy_port():
    with hb.open("mock://?realtime=0") as dev:
        with pytest.raises(ValueError, match="port"):
            LiveView(dev, port=70000)
        with pytest.raises(ValueError, match="rate_hz"):
            LiveView(dev, rate_hz=0)
        with LiveView(dev, port=0) as first:
            with pytest.raises(OSError, match="cannot start"):
                LiveView(dev, port=first.port).start()
