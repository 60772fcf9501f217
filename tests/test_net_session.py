"""net/session.py: NetOptions, build_config and open_session, option by option.

What the built ``zenoh.Config`` says is read back with ``get_json``; the few sessions opened
here are loopback-only, multicast off, and closed in ``finally``."""
from __future__ import annotations

import json
import logging
import time

import pytest

zenoh = pytest.importorskip("zenoh")

from hapticbridge.errors import HapticBridgeError  # noqa: E402
from hapticbridge.net.session import (  # noqa: E402
    MODES, NetError, NetOptions, build_config, command_keys, endpoints, free_port, is_loopback,
    open_session, parse_endpoint,
)


def get(cfg, key):
    return json.loads(cfg.get_json(key))


@pytest.fixture(autouse=True)
def _no_domain_env(monkeypatch):
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)


# -- defaults, endpoints, mode --------------------------------------------------------------

def test_defaults_are_a_single_machine_peer_that_listens_nowhere_and_never_multicasts():
    o = NetOptions()
    assert (o.mode, o.domain, o.namespace, o.multicast, o.insecure, o.tls) == ("peer", 0, "/omni", False, False,
                                                                               False)
    cfg = build_config(o)
    assert get(cfg, "mode") == "peer"
    assert get(cfg, "scouting/multicast/enabled") is False
    assert get(cfg, "listen/endpoints") == []       # not Zenoh's own default, tcp/[::]:0 (every interface)
    assert get(cfg, "connect/endpoints") == []
    assert get(cfg, "access_control/enabled") is False


def test_endpoints_go_to_the_config_as_given():
    lp, cp = free_port(), free_port()
    o = NetOptions(listen=(f"tcp/127.0.0.1:{lp}", f"udp/127.0.0.1:{lp}"), connect=(f"tcp/localhost:{cp}",))
    cfg = build_config(o)
    assert get(cfg, "listen/endpoints") == [f"tcp/127.0.0.1:{lp}", f"udp/127.0.0.1:{lp}"]
    assert get(cfg, "connect/endpoints") == [f"tcp/localhost:{cp}"]


def test_a_single_endpoint_string_is_one_endpoint_not_its_characters():
    assert NetOptions(listen="tcp/127.0.0.1:7447").listen == ("tcp/127.0.0.1:7447",)
    assert NetOptions(connect=["tcp/127.0.0.1:7447"]).connect == ("tcp/127.0.0.1:7447",)


@pytest.mark.parametrize("mode", MODES)
def test_every_mode_reaches_the_config(mode):
    assert get(build_config(NetOptions(mode=mode)), "mode") == mode


@pytest.mark.parametrize("mode", ["", "Peer", "server", None])
def test_a_bad_mode_is_refused_naming_the_modes(mode):
    with pytest.raises(NetError, match="peer, client, router"):
        NetOptions(mode=mode)


def test_netoptions_errors_are_the_projects_and_oserrors():
    with pytest.raises(HapticBridgeError):
        NetOptions(mode="x")
    with pytest.raises(OSError):
        NetOptions(mode="x")


@pytest.mark.parametrize("ep, where", [
    ("tcp127.0.0.1:7447", "PROTOCOL/ADDRESS"),
    ("", "PROTOCOL/ADDRESS"),
    ("tcp/", "PROTOCOL/ADDRESS"),
    ("tcp/127.0.0.1", "HOST:PORT"),
    ("tcp/127.0.0.1:99999", "0..65535"),
    ("tcp/127.0.0.1:port", "HOST:PORT"),
    ("tcp/:7447", "HOST:PORT"),
    ("tls/[::1:7447", "brackets"),
    ("foo/127.0.0.1:7447", "unknown protocol 'foo'"),
])
def test_a_malformed_endpoint_is_refused_with_its_form(ep, where):
    for kw in ({"listen": (ep,)}, {"connect": (ep,)}):
        with pytest.raises(NetError, match=where):
            NetOptions(**kw)


def test_parse_endpoint_reads_zenohs_form():
    assert parse_endpoint("tcp/127.0.0.1:7447") == ("tcp", "127.0.0.1", 7447)
    assert parse_endpoint("tls/[::1]:0") == ("tls", "::1", 0)
    assert parse_endpoint("tcp/localhost:7447?prio=1#iface=lo") == ("tcp", "localhost", 7447)
    assert parse_endpoint("unixsock-stream//tmp/zenoh.sock") == ("unixsock-stream", "/tmp/zenoh.sock", None)


@pytest.mark.parametrize("host, local", [
    ("127.0.0.1", True), ("127.3.4.5", True), ("::1", True), ("localhost", True), ("LOCALHOST", True),
    ("::ffff:127.0.0.1", True), ("0.0.0.0", False), ("::", False), ("192.168.1.5", False),
    ("10.0.0.1", False), ("omni-lab.example", False),
])
def test_loopback_means_this_machine_only(host, local):
    assert is_loopback(host) is local


def test_endpoints_helper_splits_commas_and_repeats():
    assert endpoints(["tcp/127.0.0.1:1, tcp/127.0.0.1:2", "tls/localhost:3"]) == (
        "tcp/127.0.0.1:1", "tcp/127.0.0.1:2", "tls/localhost:3")
    assert endpoints(None) == ()


@pytest.mark.parametrize("ns", ["omni", "/omni/", "//omni", "/a//b", "", "/**", "/om*", "/a$b", "/a#b", "/a?b"])
def test_a_bad_namespace_is_refused(ns):
    with pytest.raises(NetError, match="namespace"):
        NetOptions(namespace=ns)


# -- ROS_DOMAIN_ID ---------------------------------------------------------------------------

def test_domain_comes_from_ros_domain_id_unless_given(monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", "42")
    assert NetOptions().domain == 42
    assert NetOptions(domain=None).domain == 42
    assert NetOptions.from_env(domain=None).domain == 42
    assert NetOptions(domain=3).domain == 3
    assert NetOptions.from_env(domain=3).domain == 3
    monkeypatch.setenv("ROS_DOMAIN_ID", "")
    assert NetOptions().domain == 0


@pytest.mark.parametrize("env", ["abc", "-1", "233", "1.5"])
def test_a_bad_ros_domain_id_is_an_error_not_domain_zero(monkeypatch, env):
    monkeypatch.setenv("ROS_DOMAIN_ID", env)
    with pytest.raises(NetError, match="ROS_DOMAIN_ID"):
        NetOptions()
    assert NetOptions(domain=5).domain == 5     # an explicit domain does not read the environment


@pytest.mark.parametrize("domain", [-1, 233, True, "0", 1.0])
def test_a_bad_domain_is_refused(domain):
    with pytest.raises(NetError, match="domain id"):
        NetOptions(domain=domain)


# -- files -----------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["tls_ca", "tls_cert", "tls_key", "config_file"])
def test_a_missing_file_is_refused_naming_its_option(tmp_path, name):
    files = {}
    if name != "config_file":
        for n in ("tls_ca", "tls_cert", "tls_key"):
            (tmp_path / n).write_text("x")
            files[n] = str(tmp_path / n)
    files[name] = str(tmp_path / "nope.pem")
    with pytest.raises(NetError, match=f"{name}: no such file: .*nope.pem"):
        NetOptions(**files)


@pytest.mark.parametrize("given", [("tls_ca",), ("tls_cert",), ("tls_key",), ("tls_ca", "tls_cert"),
                                   ("tls_cert", "tls_key"), ("tls_ca", "tls_key")])
def test_half_a_tls_triple_is_refused_naming_what_is_missing(tmp_path, given):
    kw = {}
    for n in given:
        (tmp_path / n).write_text("x")
        kw[n] = str(tmp_path / n)
    with pytest.raises(NetError, match="all three of tls_ca, tls_cert and tls_key") as err:
        NetOptions(**kw)
    for n in {"tls_ca", "tls_cert", "tls_key"} - set(given):
        assert n in str(err.value)


def write_config(tmp_path, text):
    path = tmp_path / "zenoh.json5"
    path.write_text(text)
    return str(path)


def test_config_file_first_then_the_options(tmp_path):
    lp, cp = free_port(), free_port()
    path = write_config(tmp_path, f"""{{
      // a JSON5 file as Zenoh reads it
      mode: "router",
      listen: {{ endpoints: ["tcp/127.0.0.1:{lp}"] }},
      connect: {{ endpoints: ["tcp/127.0.0.1:{cp}"] }},
      queries_default_timeout: 1234,
    }}""")
    cfg = build_config(NetOptions(config_file=path))
    assert get(cfg, "mode") == "router"                       # the file's own, options at defaults
    assert get(cfg, "listen/endpoints") == [f"tcp/127.0.0.1:{lp}"]
    assert get(cfg, "connect/endpoints") == [f"tcp/127.0.0.1:{cp}"]
    assert get(cfg, "queries_default_timeout") == 1234
    assert get(cfg, "scouting/multicast/enabled") is False    # the file left it to the bridge: off

    other = free_port()
    cfg = build_config(NetOptions(config_file=path, mode="client", listen=(f"tcp/127.0.0.1:{other}",),
                                  connect=(f"tcp/127.0.0.1:{other}",)))
    assert get(cfg, "mode") == "client"
    assert get(cfg, "listen/endpoints") == [f"tcp/127.0.0.1:{other}"]
    assert get(cfg, "connect/endpoints") == [f"tcp/127.0.0.1:{other}"]
    assert get(cfg, "queries_default_timeout") == 1234        # what the options do not say stays the file's


def test_a_config_file_without_listen_does_not_listen_on_every_interface(tmp_path):
    path = write_config(tmp_path, "{ queries_default_timeout: 999 }")
    cfg = build_config(NetOptions(config_file=path))
    assert get(cfg, "listen/endpoints") == []
    assert get(zenoh.Config.from_file(path), "listen/endpoints") != []   # what Zenoh alone would do


def test_extra_pairs_apply_last():
    cfg = build_config(NetOptions(extra=(("queries_default_timeout", 4321),)))
    assert get(cfg, "queries_default_timeout") == 4321


def test_a_malformed_config_file_is_a_net_error_naming_it(tmp_path):
    path = write_config(tmp_path, "{ mode: ")
    with pytest.raises(NetError, match="zenoh config file .*zenoh.json5"):
        build_config(NetOptions(config_file=path))


def test_a_bad_extra_key_is_a_net_error_naming_it():
    with pytest.raises(NetError, match="no_such_key"):
        build_config(NetOptions(extra=(("no_such_key/at_all", 1),)))


# -- off this machine: mutual TLS or an explicit insecure=True ------------------------------

@pytest.mark.parametrize("kw, what", [
    ({"listen": ("tcp/0.0.0.0:7447",)}, "tcp/0.0.0.0:7447"),
    ({"listen": ("tcp/[::]:7447",)}, r"tcp/\[::\]:7447"),
    ({"listen": ("udp/192.168.1.5:7447",)}, "udp/192.168.1.5:7447"),
    ({"connect": ("tcp/192.0.2.7:7447",)}, "tcp/192.0.2.7:7447"),
    ({"connect": ("tcp/omni-lab.example:7447",)}, "omni-lab.example"),
    ({"multicast": True}, "multicast scouting"),
])
def test_plaintext_off_this_machine_is_refused_unless_insecure(kw, what, caplog):
    with pytest.raises(NetError, match=f"reaches off this machine.*{what}.*without mutual TLS") as err:
        build_config(NetOptions(**kw))
    assert "insecure=True" in str(err.value) and "tls_ca" in str(err.value)
    with pytest.raises(NetError):
        open_session(NetOptions(**kw))              # refused before anything binds or connects
    with caplog.at_level(logging.WARNING, logger="hapticbridge.net"):
        build_config(NetOptions(insecure=True, **kw))
    assert any("insecure=True" in r.getMessage() for r in caplog.records)


def test_a_config_files_plaintext_listener_off_the_machine_is_refused_too(tmp_path):
    path = write_config(tmp_path, '{ listen: { endpoints: ["tcp/0.0.0.0:7447"] } }')
    with pytest.raises(NetError, match="tcp/0.0.0.0:7447"):
        build_config(NetOptions(config_file=path))
    path = write_config(tmp_path, '{ scouting: { multicast: { enabled: true } } }')
    with pytest.raises(NetError, match="multicast"):
        build_config(NetOptions(config_file=path))


@pytest.mark.parametrize("ep", ["tcp/127.0.0.1:7447", "udp/127.0.0.1:7447", "tcp/localhost:7447",
                                "tcp/[::1]:7447", "unixsock-stream//tmp/hb.sock"])
def test_loopback_needs_no_tls(ep):
    build_config(NetOptions(listen=(ep,), connect=(ep,)))


def test_command_keys_cover_the_ros_command_topics_and_the_native_key():
    keys = command_keys(0, "/omni")
    assert keys == ("0/omni/servo_cf/**", "0/omni/servo_cp/**", "0/omni/servo_jp/**", "0/omni/state_command/**",
                    "omni/servo_cf/**", "omni/servo_cp/**", "omni/servo_jp/**", "omni/state_command/**",
                    "hapticbridge/0/omni/command", "hapticbridge/0/teleop/omni/**")
    assert command_keys(7, "/lab/omni")[0] == "7/lab/omni/servo_cf/**"
    ros2 = pytest.importorskip("hapticbridge.net.ros2")
    inbound = {t for t, (_, direction) in ros2.TOPICS.items() if direction == "in"}
    assert {k.split("/")[2] for k in keys[:4]} == inbound == {k.split("/")[1] for k in keys[4:8]}

    def covered(key):
        return any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in keys)

    for topic in inbound:                              # rmw_zenoh's key, as the server declares it
        assert covered(ros2.topic_key(0, f"/omni/{topic}", ros2.TOPICS[topic][0]))
    server = pytest.importorskip("hapticbridge.net.server")
    assert covered(server.native_key(0, "/omni", "command"))
    for topic in inbound:                              # zenoh-bridge-ros2dds' plain key
        assert covered(server.ros2dds_key("/omni", topic))
    teleop = pytest.importorskip("hapticbridge.teleop.zenoh_link")
    for role in ("leader", "follower"):
        assert covered(teleop.teleop_key(0, "/omni", role))
    for out in ("hapticbridge/0/omni/state", "hapticbridge/0/omni/info", "omni/measured_cp",
                ros2.topic_key(0, "/omni/measured_cp", "geometry_msgs/msg/PoseStamped")):
        assert not covered(out)                        # reading stays open


def test_command_subjects_need_mutual_tls():
    with pytest.raises(NetError, match="command_subjects .*mutual TLS"):
        NetOptions(command_subjects=("operator",))


# -- opening ----------------------------------------------------------------------------------

def test_open_session_on_loopback_and_a_sample_through():
    port = free_port()
    a = open_session(NetOptions(listen=(f"tcp/127.0.0.1:{port}",)))
    try:
        b = open_session(NetOptions(connect=(f"tcp/127.0.0.1:{port}",)))
        try:
            got = []
            sub = a.declare_subscriber("hbtest/x", lambda s: got.append(s.payload.to_bytes()))
            pub = b.declare_publisher("hbtest/x")
            deadline = time.monotonic() + 5
            while not got and time.monotonic() < deadline:
                pub.put(b"hello")
                time.sleep(0.02)
            assert got and got[0] == b"hello"
            sub.undeclare()
        finally:
            b.close()
    finally:
        a.close()


def test_open_session_failure_is_a_net_error_naming_the_endpoint_without_rust_paths():
    port = free_port()     # nobody listens: a client must reach a router at open
    with pytest.raises(NetError, match=f"cannot open a zenoh session \\(tcp/127.0.0.1:{port}\\)") as err:
        open_session(NetOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",)))
    assert ".rs:" not in str(err.value)


def test_no_shared_memory_transport_unless_a_config_file_asks():
    """The bridge's sessions leave nothing in /dev/shm when their process is killed: Zenoh's
    shared-memory transport is off (a config file's own setting stands)."""
    from hapticbridge.net.session import build_config
    assert json.loads(build_config(NetOptions()).get_json("transport/shared_memory/enabled")) is False
