"""A plain Python client for either end of a teleop link (robot drivers, simulators).

    from hapticbridge.teleop import TeleopClient
    # a robot driver acting as the follower of a hapticbridge leader:
    with TeleopClient("follower", listen="127.0.0.1:47000", key=key) as c:
        while running:
            pkt = c.receive()                 # newest leader state or None
            if pkt: robot.move_to(pkt.position)
            c.send(t, robot.position, robot.velocity, force=contact_force_in_leader_frame,
                   flags=FLAG_ENGAGED)

The client does no control; it speaks the packet format (packet.py) with the
link's checks (link.py): the handshake and per-session keys (handshake.py),
HMAC, peer lock, replay window, drop counters. A session is set up inside
``send`` and ``receive`` (the first ``send`` of a leader returns False: its
HELLO went instead); ``connect`` waits for one.
``energy_in`` is for peers that run passivity (see passivity.py); a client
that does not can leave it at 0, and a hapticbridge leader then dissipates
everything its force would put out beyond zero, i.e. renders nothing: pass
``passivity=False`` to the hapticbridge side or report your port's energy.
"""
from __future__ import annotations

import time
from typing import Callable, Optional, Sequence, Union

from .impair import Impairment
from .link import Link, TeleopSecurityError, UdpEndpoint, is_loopback, parse_address
from .packet import KIND_FOLLOWER, KIND_LEADER, Packet, load_key

__all__ = ["TeleopClient", "open_link"]

DEFAULT_PORT = 47000


def open_link(role: str, *, listen: Union[str, tuple, None] = None, peer: Union[str, tuple, None] = None,
              key: Optional[bytes] = None, key_file=None, impairment: Optional[Impairment] = None,
              clock: Callable[[], float] = time.monotonic) -> Link:
    """A UDP Link for ``role`` ("leader" sends leader packets, "follower" the other kind).

    ``listen``: local "HOST:PORT" (default 127.0.0.1, port 0 = any); ``peer``:
    remote "HOST:PORT" (a leader needs one; a follower without one locks onto
    the first authenticated leader). ``key``/``key_file``: the pre-shared key,
    else ``$HAPTICBRIDGE_TELEOP_KEY``; a non-loopback address without one is
    refused (TeleopSecurityError).
    """
    if role not in ("leader", "follower"):
        raise ValueError(f"role must be 'leader' or 'follower', got {role!r}")
    if key is None:
        key = load_key(key_file)
    local = parse_address(listen) if isinstance(listen, str) else (tuple(listen) if listen else ("127.0.0.1", 0))
    remote = parse_address(peer) if isinstance(peer, str) else (tuple(peer) if peer else None)
    if role == "leader" and remote is None:
        raise ValueError("a leader needs a peer address (HOST:PORT of the follower)")
    if key is None:
        for host in (local[0],) + ((remote[0],) if remote else ()):
            if not is_loopback(host):
                raise TeleopSecurityError(
                    f"refusing to use the non-loopback address {host!r} without a key: set "
                    f"$HAPTICBRIDGE_TELEOP_KEY or give a key file")
    if remote is not None:
        import socket
        remote = socket.getaddrinfo(remote[0], remote[1], type=socket.SOCK_DGRAM)[0][4][:2]
    ep = UdpEndpoint(local)
    try:
        return Link(ep, kind=KIND_LEADER if role == "leader" else KIND_FOLLOWER, peer=remote, key=key,
                    clock=clock, impairment=impairment)
    except BaseException:
        ep.close()
        raise


class TeleopClient:
    """One end of a teleop link for an application: ``send`` states, ``receive`` the peer's.

    ``role``: "leader" or "follower" (what this end sends). See ``open_link``
    for the addresses and the key.
    """

    def __init__(self, role: str, *, listen=None, peer=None, key: Optional[bytes] = None, key_file=None,
                 impairment: Optional[Impairment] = None) -> None:
        self.role = role
        self.link = open_link(role, listen=listen, peer=peer, key=key, key_file=key_file,
                              impairment=impairment)

    @property
    def address(self) -> tuple:
        """The local (host, port)."""
        return self.link.address

    def send(self, t: float, position: Sequence[float], velocity: Sequence[float] = (0.0, 0.0, 0.0),
             force: Sequence[float] = (0.0, 0.0, 0.0), *, orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
             buttons: int = 0, flags: int = 0, energy_in: float = 0.0) -> bool:
        """Send one state: time t (s), position (m), velocity (m/s), force (N). False: no session yet."""
        return self.link.send(t, position, velocity, force, orientation=orientation,
                              energy_in=energy_in, buttons=buttons, flags=flags)

    def connect(self, timeout: float = 5.0) -> bool:
        """Block up to ``timeout`` s for a session (a leader: the handshake; a follower: also
        the leader's first state, then in ``latest``). False when none came."""
        return self.link.wait_established(timeout)

    @property
    def established(self) -> bool:
        """Whether a session is set up."""
        return self.link.established

    def receive(self) -> Optional[Packet]:
        """The newest valid packet since the last call, or None (never blocks)."""
        return self.link.poll()

    def wait(self, timeout: float) -> Optional[Packet]:
        """Block up to ``timeout`` s for a valid packet."""
        end = time.monotonic() + timeout
        while True:
            pkt = self.link.poll()
            if pkt is not None:
                return pkt
            left = end - time.monotonic()
            if left <= 0:
                return None
            self.link.endpoint.wait(min(left, 0.01))

    @property
    def latest(self) -> Optional[Packet]:
        return self.link.latest

    @property
    def counters(self) -> dict:
        """sent, received, accepted and the drops by reason."""
        return dict(self.link.counters)

    def silence(self) -> float:
        """Seconds since the last valid packet (inf before the first)."""
        return self.link.silence()

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> "TeleopClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
