"""The device on the network: Eclipse Zenoh, in the shape ROS 2 (rmw_zenoh) reads.

- ``session.py``: the one place a Zenoh session is configured (endpoints, mode,
  multicast scouting off unless asked, TLS with mutual authentication, a config file);
- ``ros2.py``: rmw_zenoh conventions (key expressions, type hashes, liveliness
  tokens, QoS strings, the sample attachment) and the CRTK topic table;
- ``cdr.py``: the CRTK messages in CDR (fast fixed-layout encoders, checked against rosbags);
- ``server.py``: ``Device.serve``: the servo loop's samples published, remote commands taken;
- ``remote.py``: ``hb.open("zenoh:/omni?connect=...")``: a served device with the local API.

Nothing here is imported by ``import hapticbridge``: zenoh loads when a session opens.
"""
