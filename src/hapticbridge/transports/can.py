"""``can:`` — custom OMNI firmware over CAN (python-can), the CAN mapping of
firmware_protocol/PROTOCOL.md (section 6; the database is firmware_protocol/omni.dbc).

    can:virtual:omni0?node=1         python-can's in-process virtual bus (tests, emulator)
    can:socketcan:can0?node=1        Linux SocketCAN
    can:slcan:/dev/ttyACM0?bitrate=1000000   serial-line CAN adapters

``node`` (0..15, default 1) is added to every base arbitration ID; ``bitrate``
is passed to python-can when given. The other options, the device clock,
link-loss and fault behaviour are those of the ``serial:`` transport (see
transports/serial.py): STATE arrives as three frames and is assembled on
the last; seq (8 bits) and t_us (24 bits) are unwrapped here (the seq where
the device time says it is, so a gap of more than 128 frames unwraps right).

Two hosts: several hosts on one bus are fine, for different nodes. A COMMAND or
CONFIG for our node from another sender means a second host drives our device:
seen while connecting, ``open`` refuses; seen later, it latches a link fault
(TransportError, output zero, enable 0) until ``clear_fault``. CAN has no
exclusive open, so this is detection, not prevention: the other host's commands
still reach the device. GET_INFO and HEARTBEAT of other hosts (a status tool)
are only counted (``foreign_host_frames``).
"""
from __future__ import annotations

import time
from typing import Any, Optional

from .. import protocol as P
from ..errors import DeviceLost, TransportError, URLError
from ..types import DeviceInfo
from .options import Option
from .serial import FirmwareTransport

__all__ = ["CanTransport", "open_bus"]


def open_bus(interface: str, channel: str, bitrate: Optional[int] = None) -> Any:
    """A python-can bus (``can.Bus``) on ``interface``:``channel``, as the host and the emulator
    open it (a ``virtual`` bus does not hear its own frames); DeviceLost if it cannot open."""
    import can
    kw: dict[str, Any] = {"interface": interface, "channel": channel}
    if bitrate:
        kw["bitrate"] = bitrate
    if interface == "virtual":
        kw["receive_own_messages"] = False
    try:
        return can.Bus(**kw)
    except Exception as exc:  # noqa: BLE001 - python-can raises many types
        raise DeviceLost(f"cannot open CAN bus {interface}:{channel}: {exc}") from exc


class CanTransport(FirmwareTransport):
    """The firmware protocol over a python-can bus, one device node."""

    scheme = "can"
    line_rate = "bitrate"
    seq_bits = 8
    time_bits = 24

    options = FirmwareTransport.options + (
        Option("node", int, 1, "the device's node, added to every base arbitration ID", low=0,
               high=P.CAN_NODE_MASK),
        Option("bitrate", int, None, "the bus bitrate (bit/s), passed to python-can", low=1,
               default_text="the interface's"),
    )

    def __init__(self, url, model=None) -> None:
        super().__init__(url, model)
        iface, _, channel = url.path.partition(":")
        if not iface or not channel:
            raise URLError(f"{url.text!r}: expected can:<interface>:<channel>?node=N, "
                           f"e.g. can:virtual:omni0 or can:socketcan:can0")
        self.interface, self.channel = iface, channel
        self.node: int = self.opts["node"]
        self.bitrate: Optional[int] = self.opts["bitrate"]
        self._bus: Optional[Any] = None          # a python-can Bus while open
        self._decoder = P.CanDecoder(self.node)
        self._cmd_id = P.CAN_BASE["COMMAND"] + self.node
        self._Message: Any = None                # python-can's Message class (while open)
        self.foreign_host_frames = 0   # host frames for our node from another sender
        self._foreign_commands = 0     # of which COMMAND or CONFIG (another host drives our node)

    def _open_link(self) -> None:
        import can
        self._bus = open_bus(self.interface, self.channel, self.bitrate)
        self._Message = can.Message
        self._decoder = P.CanDecoder(self.node)

    def _close_link(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001
                pass

    def _send_frame(self, arb: int, data: bytes) -> None:
        bus = self._bus
        if bus is None:
            raise DeviceLost(f"CAN bus {self.interface}:{self.channel} is closed")
        try:
            bus.send(self._Message(arbitration_id=arb, data=data, is_extended_id=False))
        except Exception as exc:  # noqa: BLE001 - CanError, OSError: bus off, adapter gone
            raise DeviceLost(f"CAN send on {self.interface}:{self.channel} failed: {exc}") from exc

    def _send(self, msg) -> None:
        for arb, data in P.can_encode(msg, self.node, to_device=True):
            self._send_frame(arb, data)

    def _send_command(self, seq, m1, m2, m3, enable) -> None:
        self._send_frame(self._cmd_id, P.can_encode_command(seq, m1, m2, m3, self.scale, enable))

    def _poll(self, timeout: float) -> list:
        bus = self._bus
        if bus is None:
            raise DeviceLost(f"CAN bus {self.interface}:{self.channel} is closed")
        dec = self._decoder
        out = []
        try:
            m = bus.recv(max(timeout, 0.0))
            while m is not None:
                if not (m.is_error_frame or m.is_remote_frame):
                    msg = dec.feed(m.arbitration_id, bytes(m.data))
                    if msg is not None:
                        if dec.last not in P.CAN_FROM_HOST:   # a host's frame: another host
                            out.append(msg)
                        elif getattr(m, "is_rx", True):     # not our own frame echoed back
                            self._foreign(dec.last)
                m = bus.recv(0.0)
        except Exception as exc:  # noqa: BLE001
            raise DeviceLost(f"CAN receive on {self.interface}:{self.channel} failed: {exc}") from exc
        return out

    def _foreign(self, name: str) -> None:
        self.foreign_host_frames += 1
        if name not in ("COMMAND", "CONFIG"):
            return
        self._foreign_commands += 1
        if self.is_open:
            self._latch(TransportError(
                f"another host is commanding CAN node {self.node} on {self.interface}:{self.channel} "
                f"(a {name} from another sender): two hosts must not drive one device; stop the "
                f"other one, then clear_fault()"))

    def _handshake(self) -> None:
        self._foreign_commands = 0
        # listen first (5 periods, ≥ 20 ms): a host driving the node commands every period,
        # and refusing before our GET_INFO and CONFIG leaves that host's session untouched
        end = time.perf_counter() + max(0.02, 5.0 / self.rate_hz)
        while not self._foreign_commands and time.perf_counter() < end:
            self._poll(max(0.0, end - time.perf_counter()))
        if not self._foreign_commands:
            super()._handshake()
        if self._foreign_commands:
            raise TransportError(
                f"CAN node {self.node} on {self.interface}:{self.channel} is already commanded by "
                f"another host ({self._foreign_commands} COMMAND/CONFIG frames from another sender "
                f"while connecting): two hosts must not drive one device")

    def _decoder_counters(self) -> dict:
        return self._decoder.counters()

    def link_stats(self) -> dict:
        s = super().link_stats()
        s["foreign_host_frames"] = self.foreign_host_frames
        return s

    def info(self) -> DeviceInfo:
        base = super().info()
        base.extra.update(interface=self.interface, channel=self.channel, node=self.node,
                          bitrate=self.bitrate)
        return base

