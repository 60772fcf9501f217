"""The emulator's links: the medium between the firmware and one host, with its framing.

A link carries messages (:data:`hapticbridge.protocol.Message`) both ways and
knows how the medium corrupts them; the firmware (sim/firmware.py) never sees
bytes. :class:`SerialLink` frames them for a byte stream (:class:`ByteLink`:
a pty or a TCP connection) with the serial framing of ``hapticbridge.protocol``;
:class:`CanLink` puts them on a python-can bus with the protocol's CAN
mapping, on a bus opened as the host transport opens it (transports/can.py).
"""
from __future__ import annotations

import collections
import os
import random
import select
import socket
import time
from typing import Any, Optional, Protocol, Sequence, Union

from .. import protocol as P
from ..errors import URLError

__all__ = ["Link", "ByteStream", "ByteLink", "SerialLink", "CanLink", "open_link"]

#: what recv_messages returns when nothing arrived (no allocation on the firmware loop's idle polls)
_NOTHING: tuple = ()


class Link(Protocol):
    """What the emulator needs of a link."""

    url: str

    def wait(self, timeout: float) -> None:
        """Sleep up to ``timeout`` seconds, waking early when something arrives."""

    def recv_messages(self) -> Sequence[P.Message]:
        """The host's messages that arrived since the last call (corrupt ones counted, dropped)."""

    def send_message(self, msg: P.Message, corrupt: bool = False) -> bool:
        """Send ``msg`` (``corrupt``: damaged as the medium would, so the host drops it);
        False when it did not leave (unplugged, nobody connected, nobody reading)."""

    def send_garbage(self, rng: random.Random, n: int) -> None:
        """Put about ``n`` bytes of noise on the medium."""

    def reset(self) -> None:
        """Forget a partly received frame (the firmware rebooted)."""

    def unplug(self, down: bool) -> None:
        """Cut the medium (``down``) or restore it."""

    def counters(self) -> dict[str, int]:
        """The receive side's frame and error counters."""

    def close(self) -> None:
        """Release the medium."""


class ByteStream(Protocol):
    """A byte stream a :class:`SerialLink` frames (a :class:`ByteLink`, or a test's stand-in)."""

    def wait(self, timeout: float) -> None: ...

    def recv(self) -> bytes: ...

    def send(self, data: bytes) -> bool: ...

    def unplug(self, down: bool) -> None: ...

    def close(self) -> None: ...


class ByteLink:
    """A byte stream: a pty master (``pty``) or one accepted TCP connection (``tcp:HOST:PORT``).

    ``url`` is what a host opens (``serial:/dev/pts/N``, ``serial:socket://HOST:PORT``).
    """

    def __init__(self, url: str) -> None:
        self.listener: Optional[socket.socket] = None
        self.conn: Optional[socket.socket] = None
        self.fd = -1
        self.slave_fd = -1
        self.down = False
        if url == "pty":
            import pty
            import tty
            self.fd, self.slave_fd = pty.openpty()
            tty.setraw(self.slave_fd)            # no echo, no line discipline
            os.set_blocking(self.fd, False)
            self.url = "serial:" + os.ttyname(self.slave_fd)
        elif url.startswith("tcp:"):
            host, _, port = url[4:].rpartition(":")
            try:
                port_n = int(port)
            except ValueError:
                raise URLError(f"emulator URL {url!r}: expected tcp:HOST:PORT") from None
            self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.listener.bind((host or "127.0.0.1", port_n))
            self.listener.listen(1)
            self.listener.setblocking(False)
            h, p = self.listener.getsockname()[:2]
            self.url = f"serial:socket://{h}:{p}"
        else:  # pragma: no cover - dispatch guarantees the forms
            raise URLError(f"unknown emulator link {url!r}")

    def _accept(self) -> None:
        if self.listener is None or self.conn is not None or self.down:
            return
        try:
            conn, _ = self.listener.accept()
        except (BlockingIOError, OSError):
            return
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.conn = conn

    def _rfd(self):
        if self.listener is not None:
            return self.conn
        return self.fd

    def wait(self, timeout: float) -> None:
        """Sleep up to ``timeout`` seconds, waking early when bytes arrive."""
        self._accept()
        fds = [] if self.down else [f for f in (self._rfd(), self.listener if self.conn is None else None)
                                    if f is not None and f != -1]
        if timeout <= 0:
            return
        if fds:
            try:
                select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                time.sleep(timeout)
        else:
            time.sleep(timeout)

    def recv(self) -> bytes:
        if self.down:
            return b""
        self._accept()
        try:
            if self.listener is not None:
                if self.conn is None:
                    return b""
                data = self.conn.recv(65536)
                if not data:           # the host closed the connection
                    self.conn.close()
                    self.conn = None
                return data
            return os.read(self.fd, 65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            if self.conn is not None:
                self.conn.close()
                self.conn = None
            return b""

    def send(self, data: bytes) -> bool:
        if self.down or not data:
            return False
        try:
            if self.listener is not None:
                if self.conn is None:
                    return False
                self.conn.send(data)
            else:
                os.write(self.fd, data)
            return True
        except (BlockingIOError, InterruptedError):
            return False            # nobody reading: a UART drops the bytes
        except OSError:
            if self.conn is not None:
                self.conn.close()
                self.conn = None
            return False

    def unplug(self, down: bool) -> None:
        self.down = down
        if down and self.conn is not None:
            self.conn.close()
            self.conn = None

    def close(self) -> None:
        for s in (self.conn, self.listener):
            if s is not None:
                s.close()
        for fd in (self.fd, self.slave_fd):
            if fd != -1:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.conn = self.listener = None
        self.fd = self.slave_fd = -1


class SerialLink:
    """The serial framing (COBS ‖ CRC-16 ‖ 0x00) over a byte stream."""

    def __init__(self, stream: ByteStream, url: str = "") -> None:
        self.stream = stream
        self.url = url or getattr(stream, "url", "")
        self.decoder = P.FrameDecoder()

    def wait(self, timeout: float) -> None:
        self.stream.wait(timeout)

    def recv_messages(self) -> Sequence[P.Message]:
        data = self.stream.recv()
        if not data:
            return _NOTHING
        out = self.decoder.feed(data)   # a new list each call: ours to extend
        data = self.stream.recv()
        while data:
            out += self.decoder.feed(data)
            data = self.stream.recv()
        return out

    def send_message(self, msg: P.Message, corrupt: bool = False) -> bool:
        frame = P.encode(msg)
        if corrupt:
            b = bytearray(frame)
            i = len(b) // 2
            x = b[i] ^ 0x5A
            b[i] = x if x else 0x01     # never a delimiter: the frame stays one frame
            frame = bytes(b)
        return self.stream.send(frame)

    def send_garbage(self, rng: random.Random, n: int) -> None:
        self.stream.send(bytes(rng.randrange(1, 256) for _ in range(n)))

    def reset(self) -> None:
        self.decoder.reset()

    def unplug(self, down: bool) -> None:
        self.stream.unplug(down)

    def counters(self) -> dict[str, int]:
        return self.decoder.counters()

    def close(self) -> None:
        self.stream.close()


class CanLink:
    """One device node on a python-can bus (any interface; ``virtual`` is in-process)."""

    def __init__(self, url: str) -> None:
        from ..transports.base import parse_url
        from ..transports.can import CanTransport, open_bus
        from ..transports.options import parse_query
        parsed = parse_url(url)
        iface, _, channel = parsed.path.partition(":")
        if not iface or not channel:
            raise URLError(f"emulator URL {url!r}: expected can:<interface>:<channel>?node=N")
        # the bus options are the host transport's, declared once: refused (URLError) alike
        schema = [o for o in CanTransport.options if o.name in ("node", "bitrate")]
        opts = parse_query(schema, parsed.params, url, "the CAN emulator")
        self.node: int = opts["node"]
        self.bitrate: Optional[int] = opts["bitrate"]
        self.decoder = P.CanDecoder(self.node)
        self.bus = open_bus(iface, channel, self.bitrate)
        import can
        self._msg = can.Message
        self.url = f"can:{iface}:{channel}?node={self.node}"
        self.down = False
        self._pending: collections.deque[Any] = collections.deque()

    def wait(self, timeout: float) -> None:
        if timeout <= 0:
            return
        if self.down:
            time.sleep(timeout)
            return
        m = self.bus.recv(timeout)
        if m is not None:
            self._pending.append(m)

    def recv_messages(self) -> Sequence[P.Message]:
        out: list[P.Message] = []
        pend = self._pending
        dec = self.decoder
        while True:
            m = pend.popleft() if pend else self.bus.recv(0.0)
            if m is None:
                break
            if self.down:
                continue
            msg = dec.feed(m.arbitration_id, bytes(m.data))
            # a device's frames (another emulator on the bus) are not for us
            if msg is not None and dec.last not in P.CAN_FROM_DEVICE:
                out.append(msg)
        return out

    def send_message(self, msg: P.Message, corrupt: bool = False) -> bool:
        if self.down:
            return False
        for arb, data in P.can_encode(msg, self.node, to_device=False):
            if corrupt:
                data = bytes(data[:-1]) if data else b"\x00"  # a wrong DLC: dropped by the receiver
            self._send_raw(arb, data)
        return True

    def send_garbage(self, rng: random.Random, n: int) -> None:
        for _ in range(max(1, n // 8)):
            self._send_raw((rng.randrange(0x80, 0x7FF) & ~0xF) | self.node,
                           bytes(rng.randrange(256) for _ in range(rng.randrange(9))))

    def _send_raw(self, arb: int, data: bytes) -> None:
        try:
            self.bus.send(self._msg(arbitration_id=arb, data=data, is_extended_id=False))
        except Exception:  # noqa: BLE001 - a full bus drops the frame, like hardware
            pass

    def reset(self) -> None:
        pass                        # a host sends one-frame messages only: nothing to forget

    def unplug(self, down: bool) -> None:
        self.down = down

    def counters(self) -> dict[str, int]:
        return self.decoder.counters()

    def close(self) -> None:
        self.bus.shutdown()


def open_link(url: str) -> Union[SerialLink, CanLink]:
    """The link an emulator URL names: ``pty``, ``tcp:HOST:PORT`` or ``can:<interface>:<channel>?node=N``."""
    if url == "pty" or url.startswith("tcp:"):
        return SerialLink(ByteLink(url))
    if url.startswith("can:"):
        return CanLink(url)
    raise URLError(f"emulator URL {url!r}: expected pty, tcp:HOST:PORT or "
                   f"can:<interface>:<channel>?node=N")
