"""Teleoperation: a leader OMNI drives a follower over the network, forces come back.

Position-force bilateral control over an authenticated UDP link (link.py,
packet.py), stable under delay by time-domain passivity (passivity.py), with
a workspace mapping and clutch (mapping.py), network impairment for tests
and demos (impair.py), the two sides (leader.py, follower.py) and a plain
client for other applications (client.py). ``demo.run_demo`` joins two
simulated OMNIs in lock-step. Over Eclipse Zenoh (security from Zenoh's TLS):
``ZenohLink`` (zenoh_link.py; zenoh is imported when one opens).
"""
from __future__ import annotations

from .client import TeleopClient, open_link
from .follower import Follower
from .impair import Impairment
from .leader import Leader
from .link import DROP_REASONS, Link, MemoryEndpoint, TeleopSecurityError, UdpEndpoint, memory_pair
from .mapping import Clutch, WorkspaceMapping
from .packet import (FLAG_ENGAGED, FLAG_HOLDING, FLAG_PASSIVITY, KIND_FOLLOWER, KIND_LEADER, Packet,
                     PacketCodec, PacketError, load_key)
from .passivity import FollowerPassivity, LeaderPassivity
from .zenoh_link import ZenohLink

__all__ = ["TeleopClient", "open_link", "Follower", "Leader", "Impairment", "Link", "UdpEndpoint",
           "MemoryEndpoint", "memory_pair", "TeleopSecurityError", "DROP_REASONS", "Clutch",
           "WorkspaceMapping", "Packet", "PacketCodec", "PacketError", "load_key", "KIND_LEADER",
           "KIND_FOLLOWER", "FLAG_ENGAGED", "FLAG_HOLDING", "FLAG_PASSIVITY", "LeaderPassivity",
           "FollowerPassivity", "ZenohLink"]
