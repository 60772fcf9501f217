"""Mutual TLS and access control with Zenoh's own TLS (net/session.py), on loopback.

Certificates are made per module by tests/netcerts.py (a test CA, leaves it signs, a rogue CA
with its own leaf). A refused peer is shown refused by what it cannot do within a deadline
(receive the server's samples, deliver its own, count the server among its peers), after a
peer with a good certificate has shown that the listener works."""
from __future__ import annotations

import json
import time
import uuid

import pytest

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("cryptography")

from hapticbridge.net.session import NetError, NetOptions, build_config, command_keys, free_port, open_session  # noqa: E402

from netcerts import make_ca, make_leaf, make_pki  # noqa: E402

DEADLINE = 5.0     # s: for something that must happen
pytestmark = pytest.mark.slow      # a served device runs a publisher process
QUIET = 1.0        # s: for something that must not (a good link forms in ~50 ms)


def get(cfg, key):
    return json.loads(cfg.get_json(key))


def wait_for(cond, timeout=DEADLINE, step=None):
    """Poll ``cond`` (calling ``step`` first each time) until true or ``timeout`` s pass."""
    end = time.monotonic() + timeout
    while True:
        if step is not None:
            step()
        if cond():
            return True
        if time.monotonic() > end:
            return False
        time.sleep(0.02)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return make_pki(tmp_path_factory.mktemp("pki"))


def mtls(leaf, **kw):
    return NetOptions(tls_ca=leaf.ca, tls_cert=leaf.cert, tls_key=leaf.key, **kw)


class Listener:
    """A TLS-listening session that publishes ``<key>/out`` on demand and records ``<key>/in``."""

    def __init__(self, options, key):
        self.session = open_session(options)
        self.key = key
        self.got = []
        self.sub = self.session.declare_subscriber(f"{key}/in", lambda s: self.got.append(s.payload.to_bytes()))
        self.pub = self.session.declare_publisher(f"{key}/out")

    def close(self):
        self.session.close()


def exchange(listener, options, timeout):
    """Open a peer with ``options``; for up to ``timeout`` s both sides publish. Returns
    (what the listener received, what the peer received, the peer's peer ids)."""
    peer = open_session(options)
    try:
        seen = []
        peer.declare_subscriber(f"{listener.key}/out", lambda s: seen.append(s.payload.to_bytes()))
        pub = peer.declare_publisher(f"{listener.key}/in")
        tag = uuid.uuid4().hex.encode()
        listener.got.clear()

        def step():
            pub.put(tag)
            listener.pub.put(b"state")

        wait_for(lambda: tag in listener.got and seen, timeout, step)
        return [g for g in listener.got if g == tag], seen, list(peer.info.peers_zid())
    finally:
        peer.close()


@pytest.fixture(scope="module")
def server(pki):
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    lst = Listener(mtls(pki.server, listen=(ep,)), f"hbtls/{uuid.uuid4().hex[:8]}")
    lst.endpoint = ep
    lst.port = port
    try:
        yield lst
    finally:
        lst.close()


def test_two_sessions_with_the_test_cas_certificates_exchange_samples_over_tls(pki, server):
    for host in ("127.0.0.1", "localhost"):
        got, seen, peers = exchange(server, mtls(pki.client, connect=(f"tls/{host}:{server.port}",)), DEADLINE)
        assert got and seen, host
        assert str(server.session.info.zid()) in {str(z) for z in peers}


def open_many(options_list):
    """Sessions for each NetOptions, opened side by side (a refused TLS link takes ~0.5 s to open)."""
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(max_workers=max(1, len(options_list))) as pool:
        futures = [pool.submit(open_session, o) for o in options_list]
    sessions, error = [], None
    for f in futures:
        try:
            sessions.append(f.result())
        except Exception as exc:   # noqa: BLE001 - close the others, then raise the first
            error = error or exc
    if error is not None:
        for s in sessions:
            s.close()
        raise error
    return sessions


def refused(listener, cases, timeout):
    """Open one peer per (name, options) at once; for ``timeout`` s each publishes and the listener
    publishes. Returns {name: (what the listener got from it, what it received, its peer ids)}."""
    peers = {}
    opened = open_many([o for _, o in cases])
    try:
        for (name, _), peer in zip(cases, opened):
            seen: list = []
            peer.declare_subscriber(f"{listener.key}/out", lambda s, seen=seen: seen.append(1))
            peers[name] = (peer, peer.declare_publisher(f"{listener.key}/in"), name.encode(), seen)
        listener.got.clear()

        def step():
            for _, pub, tag, _ in peers.values():
                pub.put(tag)
            listener.pub.put(b"state")

        wait_for(lambda: False, timeout, step)
        return {name: ([g for g in listener.got if g == tag], seen, list(peer.info.peers_zid()))
                for name, (peer, _, tag, seen) in peers.items()}
    finally:
        for peer in opened:
            peer.close()


def test_peers_without_a_certificate_of_the_test_ca_cannot_connect(pki, server):
    """A rogue CA's certificate (trusting its own CA, or ours), no certificate at all (a TLS client
    that trusts our CA, so it would accept the server, but proves nothing), and a plain tcp/
    connect to the tls/ port: none receives the server's samples, delivers its own, or links."""
    assert exchange(server, mtls(pki.client, connect=(server.endpoint,)), DEADLINE)[0]   # the listener works
    cases = [
        ("rogue", mtls(pki.rogue, connect=(server.endpoint,))),
        ("rogue-trusting-our-ca", NetOptions(tls_ca=pki.ca, tls_cert=pki.rogue.cert, tls_key=pki.rogue.key,
                                             connect=(server.endpoint,))),
        ("no-certificate", NetOptions(connect=(server.endpoint,),
                                      extra=(("transport/link/tls/root_ca_certificate", pki.ca),))),
        ("plain-tcp", NetOptions(connect=(f"tcp/127.0.0.1:{server.port}",))),
    ]
    results = refused(server, cases, QUIET)
    assert results == {name: ([], [], []) for name, _ in cases}
    assert list(server.session.info.peers_zid()) == []


def test_the_connected_hosts_name_must_be_in_the_certificates_subject_alt_name(tmp_path):
    """rustls checks the endpoint's host against the SAN: an IP entry for tls/127.0.0.1, a DNS
    entry for tls/localhost; tls_verify_name=False (verify_name_on_connect) checks only the CA."""
    ca, ca_cert, ca_key = make_ca(tmp_path, "san-ca")
    dns_only = make_leaf(tmp_path, "dns-only", ca, ca_cert, ca_key, ips=())
    client = make_leaf(tmp_path, "client", ca, ca_cert, ca_key)
    port = free_port()
    lst = Listener(mtls(dns_only, listen=(f"tls/127.0.0.1:{port}",)), "hbtls/san")
    try:
        assert exchange(lst, mtls(client, connect=(f"tls/localhost:{port}",)), DEADLINE)[0]
        assert exchange(lst, mtls(client, connect=(f"tls/127.0.0.1:{port}",)), QUIET) == ([], [], [])
        assert exchange(lst, mtls(client, connect=(f"tls/127.0.0.1:{port}",), tls_verify_name=False),
                        DEADLINE)[0]
    finally:
        lst.close()


def test_tls_options_reach_zenohs_config(pki):
    cfg = build_config(mtls(pki.server, listen=("tls/127.0.0.1:7447",)))
    tls = get(cfg, "transport/link/tls")
    assert tls["root_ca_certificate"] == pki.ca and tls["enable_mtls"] is True
    assert (tls["listen_certificate"], tls["listen_private_key"]) == (pki.server.cert, pki.server.key)
    assert (tls["connect_certificate"], tls["connect_private_key"]) == (pki.server.cert, pki.server.key)
    assert tls["verify_name_on_connect"] is True and tls["close_link_on_expiration"] is True
    assert get(cfg, "transport/link/protocols") is None     # loopback: nothing restricted


# -- off this machine ------------------------------------------------------------------------

def test_off_the_machine_mutual_tls_is_accepted_and_limits_the_link_protocols_to_tls(pki):
    cfg = build_config(mtls(pki.server, listen=("tls/0.0.0.0:7447",), connect=("tls/192.0.2.7:7447",)))
    assert get(cfg, "transport/link/protocols") == ["tls"]   # gossip cannot open a plaintext link later


@pytest.mark.parametrize("kw, why", [
    ({"listen": ("tls/0.0.0.0:7447", "tcp/127.0.0.1:7448")}, "tcp/127.0.0.1:7448 is not TLS"),
    ({"listen": ("tls/0.0.0.0:7447",), "extra": (("transport/link/tls/enable_mtls", False),)},
     "without mutual authentication"),
    ({"listen": ("tls/0.0.0.0:7447",), "extra": (("transport/link/protocols", ["tls", "tcp"]),)},
     "protocols allows tcp"),
])
def test_off_the_machine_anything_short_of_mutual_tls_is_refused(pki, kw, why):
    with pytest.raises(NetError, match=why):
        build_config(mtls(pki.server, **kw))


def test_tls_without_certificates_off_the_machine_is_refused():
    with pytest.raises(NetError, match="no CA to authenticate peers"):
        build_config(NetOptions(listen=("tls/0.0.0.0:7447",)))


# -- the certificate files -------------------------------------------------------------------

def test_tls_files_are_checked_before_any_session(pki, tmp_path):
    with pytest.raises(NetError, match="is not the key of tls_cert"):
        NetOptions(tls_ca=pki.ca, tls_cert=pki.server.cert, tls_key=pki.client.key)
    with pytest.raises(NetError, match="tls_cert .*not a PEM certificate"):
        NetOptions(tls_ca=pki.ca, tls_cert=pki.server.key, tls_key=pki.server.key)
    with pytest.raises(NetError, match="tls_key .*not a PEM private key"):
        NetOptions(tls_ca=pki.ca, tls_cert=pki.server.cert, tls_key=pki.server.cert)
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("hello")
    with pytest.raises(NetError, match="tls_ca .*(not a PEM|no PEM)"):
        NetOptions(tls_ca=str(garbage), tls_cert=pki.server.cert, tls_key=pki.server.key)
    ca, ca_cert, ca_key = make_ca(tmp_path, "files-ca")
    old = make_leaf(tmp_path, "old", ca, ca_cert, ca_key, expired=True)
    with pytest.raises(NetError, match="expired on"):
        NetOptions(tls_ca=ca, tls_cert=old.cert, tls_key=old.key)
    locked = make_leaf(tmp_path, "locked", ca, ca_cert, ca_key, password=b"secret")
    with pytest.raises(NetError, match="encrypted"):
        NetOptions(tls_ca=ca, tls_cert=locked.cert, tls_key=locked.key)


def test_a_certificate_without_subject_alt_name_is_warned_about(tmp_path, caplog):
    import logging
    ca, ca_cert, ca_key = make_ca(tmp_path, "nosan-ca")
    bare = make_leaf(tmp_path, "bare", ca, ca_cert, ca_key, dns=(), ips=())
    with caplog.at_level(logging.WARNING, logger="hapticbridge.net"):
        NetOptions(tls_ca=ca, tls_cert=bare.cert, tls_key=bare.key)
    assert any("no subjectAltName" in r.getMessage() for r in caplog.records)


# -- access control: who may command ---------------------------------------------------------

def test_command_subjects_let_only_those_common_names_publish_commands(tmp_path):
    """Zenoh's access control on the serving session: a commander's puts on the command keys
    arrive; an authenticated observer's do not, though it reads the state; a loopback tcp peer
    (no certificate, no common name) cannot command either."""
    ca, ca_cert, ca_key = make_ca(tmp_path, "acl-ca")
    srv = make_leaf(tmp_path, "server", ca, ca_cert, ca_key)
    operator = make_leaf(tmp_path, "operator", ca, ca_cert, ca_key, common_name="operator")
    observer = make_leaf(tmp_path, "observer", ca, ca_cert, ca_key, common_name="observer")
    tls_port, tcp_port = free_port(), free_port()
    session = open_session(NetOptions(tls_ca=ca, tls_cert=srv.cert, tls_key=srv.key, domain=0, namespace="/omni",
                                      listen=(f"tls/127.0.0.1:{tls_port}", f"tcp/127.0.0.1:{tcp_port}"),
                                      command_subjects=("operator",)))
    keys = [k.replace("/**", "/geometry_msgs::msg::dds_::WrenchStamped_/RIHS01_0") for k in command_keys(0, "/omni")]
    got: list = []
    try:
        for k in command_keys(0, "/omni"):
            session.declare_subscriber(k, lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
        state = session.declare_publisher("hapticbridge/0/omni/state")

        def attempt(options, commander):
            """Until all arrive (a commander) or for QUIET s (anyone else)."""
            if commander:
                return peer_commands(options, keys, state, got, lambda a: a == set(keys), DEADLINE)
            return peer_commands(options, keys, state, got, bool, QUIET)

        assert attempt(NetOptions(tls_ca=ca, tls_cert=operator.cert, tls_key=operator.key,
                                  connect=(f"tls/127.0.0.1:{tls_port}",)), True) == set(keys)
        for options in (NetOptions(tls_ca=ca, tls_cert=observer.cert, tls_key=observer.key,
                                   connect=(f"tls/127.0.0.1:{tls_port}",)),
                        NetOptions(connect=(f"tcp/127.0.0.1:{tcp_port}",))):
            assert attempt(options, False) == set()      # reads the state, commands nothing
    finally:
        session.close()


def peer_commands(options, keys, state, got: list, done, timeout: float, query: bool = False) -> set:
    """The keys on which a peer session opened with ``options`` commanded the server session
    (``got``: its subscribers' (key, payload) pairs): once the peer reads the state (it is
    linked; ``state`` the server's state publisher), a fresh tag put on each of ``keys``, again
    with each state put, until ``done(arrived keys)`` or ``timeout`` s. ``query``: the peer's
    query of the info queryable must be answered too."""
    peer = open_session(options)
    try:
        seen: list = []
        peer.declare_subscriber("hapticbridge/0/omni/state", lambda s: seen.append(1))
        pubs = [peer.declare_publisher(k) for k in keys]
        tag = uuid.uuid4().hex.encode()

        def step():
            for p in pubs:
                p.put(tag)
            state.put(b"s")

        def arrived() -> set:
            return {k for k, v in got if v == tag}

        assert wait_for(lambda: seen, DEADLINE, step), "the peer never read the state"
        if query:
            replies = [r for r in peer.get("hapticbridge/0/omni/info", timeout=DEADLINE) if r.ok is not None]
            assert replies, "the peer's query had no answer"
        wait_for(lambda: done(arrived()), timeout, step)
        return arrived()
    finally:
        peer.close()


def test_command_subjects_and_a_config_files_access_control_do_not_mix(pki, tmp_path):
    path = tmp_path / "acl.json5"
    path.write_text('{ access_control: { enabled: true, default_permission: "allow" } }')
    with pytest.raises(NetError, match="not both"):
        build_config(mtls(pki.server, config_file=str(path), command_subjects=("operator",)))


def test_command_subjects_build_zenohs_access_control_for_the_domain_and_namespace(pki):
    acl = get(build_config(mtls(pki.server, domain=3, namespace="/lab/omni", command_subjects=("op1", "op2"))),
              "access_control")
    assert acl["enabled"] is True
    # every key: a rule on command_keys(3, "/lab/omni") alone misses a wildcard put overlapping them
    assert {tuple(r["key_exprs"]) for r in acl["rules"]} == {("**",)}
    assert {(r["permission"], tuple(r["messages"]), tuple(r["flows"])) for r in acl["rules"]} == {
        ("deny", ("put", "delete"), ("ingress",)), ("allow", ("put", "delete"), ("ingress",))}
    assert [s.get("cert_common_names") for s in acl["subjects"]] == [None, ["op1", "op2"]]


def test_the_documented_access_control_file_is_what_command_subjects_builds(pki, tmp_path):
    """docs/network.md's access_control example (for --zenoh-config) equals command_subjects'
    section for domain 0, /omni, common name "operator", up to the ids."""
    import pathlib
    import re
    doc = (pathlib.Path(__file__).resolve().parents[1] / "docs" / "network.md").read_text()
    block = re.search(r"<!-- access-control-example -->\n```json5\n(.*?)```", doc, re.S)
    assert block, "docs/network.md lost its access-control example"
    path = tmp_path / "acl.json5"
    path.write_text(block.group(1))
    from_file = get(build_config(mtls(pki.server, config_file=str(path))), "access_control")
    built = get(build_config(mtls(pki.server, domain=0, command_subjects=("operator",))), "access_control")

    def shape(acl):
        rules = sorted((r["permission"], tuple(r["messages"]), tuple(r["flows"]), tuple(r["key_exprs"]))
                       for r in acl["rules"])
        perm = {r["id"]: r["permission"] for r in acl["rules"]}
        cns = {s["id"]: tuple(s.get("cert_common_names") or ()) for s in acl["subjects"]}
        policies = sorted((tuple(perm[r] for r in p["rules"]), tuple(cns[s] for s in p["subjects"]))
                          for p in acl["policies"])
        return acl["enabled"], acl["default_permission"], rules, policies

    assert shape(from_file) == shape(built)


# -- a served device over TLS: who can command it ----------------------------------------------

def served_over_tls(pki, **serve_kw):
    """A mock device (real time, no hand) served on a tls/127.0.0.1 listener, and that endpoint."""
    import hapticbridge as hb
    port = free_port()
    dev = hb.open("mock://?hand=none")
    try:
        srv = dev.serve(listen=(f"tls/127.0.0.1:{port}",), tls_ca=pki.ca, tls_cert=pki.server.cert,
                        tls_key=pki.server.key, command_timeout=30.0, **serve_kw)
        dev.start()
    except BaseException:
        dev.close()
        raise
    return dev, srv, f"tls/127.0.0.1:{port}"


def command_attempt(options, topic_keys, payloads, timeout, until, linked=False):
    """Open a peer for each of ``options`` (one NetOptions or a list) at once; each publishes every
    payload on its key every 20 ms for up to ``timeout`` s or until ``until()`` (``linked``: from
    the moment every peer has seen a measured_cp sample, within DEADLINE). Returns, per peer,
    whether it saw a measured_cp sample (one bool for one NetOptions)."""
    from hapticbridge.net import ros2
    many = isinstance(options, (list, tuple))
    seen: list = []
    pubs: list = []
    peers = open_many(list(options) if many else [options])
    try:
        for peer in peers:
            got: list = []
            seen.append(got)
            peer.declare_subscriber(ros2.topic_key(0, "/omni/measured_cp", "geometry_msgs/msg/PoseStamped"),
                                    lambda s, got=got: got.append(1))
            pubs.extend((peer.declare_publisher(k), p) for k, p in zip(topic_keys, payloads))

        def step():
            for pub, payload in pubs:
                pub.put(payload)

        if linked:
            assert wait_for(lambda: all(seen), DEADLINE, step), "a peer never read measured_cp"
        wait_for(until, timeout, step)
        saw = [bool(g) for g in seen]
        return saw if many else saw[0]
    finally:
        for peer in peers:
            peer.close()


def servo_cf_key():
    from hapticbridge.net import ros2
    return ros2.topic_key(0, "/omni/servo_cf", "geometry_msgs/msg/WrenchStamped")


def test_only_an_authenticated_publishers_servo_cf_moves_a_device_served_over_tls(pki):
    from hapticbridge.net import cdr
    force = (0.0, 0.0, 0.5)
    dev, srv, ep = served_over_tls(pki)
    try:
        payload = cdr.encode_wrench_stamped(time.time_ns(), force, (0.0, 0.0, 0.0))
        port = ep.rsplit(":", 1)[1]
        unauthenticated = [mtls(pki.rogue, connect=(ep,)),                                # a rogue CA's certificate
                           NetOptions(connect=(ep,),                                      # no certificate
                                      extra=(("transport/link/tls/root_ca_certificate", pki.ca),)),
                           NetOptions(connect=(f"tcp/127.0.0.1:{port}",))]                # plain tcp to the TLS port
        saw = command_attempt(unauthenticated, [servo_cf_key()], [payload], QUIET,
                              lambda: srv.status()["commands"] > 0)
        assert saw == [False, False, False]                                       # they read nothing
        assert srv.status()["commands"] == 0 and srv.status()["command_errors"] == 0   # nor command
        assert dev.state().mode != "cf" and dev.measured_cf().tolist() == [0.0, 0.0, 0.0]
        command_attempt(mtls(pki.client, connect=(ep,)), [servo_cf_key()], [payload], DEADLINE,
                        lambda: dev.state().mode == "cf", linked=True)
        assert dev.state().mode == "cf" and srv.status()["commands"] >= 1
        assert wait_for(lambda: dev.measured_cf().tolist() == list(force))
    finally:
        dev.close()


def test_serve_command_subjects_let_only_the_operator_command_and_everyone_authenticated_read(tmp_path):
    """dev.serve(command_subjects=...): an authenticated observer reads measured_cp but none of its
    commands (rmw_zenoh key, zenoh-bridge-ros2dds plain key, the native key) is applied."""
    from hapticbridge.net import cdr
    ca, ca_cert, ca_key = make_ca(tmp_path, "serve-acl-ca")
    server_leaf = make_leaf(tmp_path, "server", ca, ca_cert, ca_key)
    operator = make_leaf(tmp_path, "operator", ca, ca_cert, ca_key)
    observer = make_leaf(tmp_path, "observer", ca, ca_cert, ca_key)

    class P:   # the pki shape served_over_tls reads
        pass
    p = P()
    p.ca, p.server = ca, server_leaf
    dev, srv, ep = served_over_tls(p, command_subjects=("operator",), ros2dds=True)
    try:
        wrench = cdr.encode_wrench_stamped(time.time_ns(), (0.0, 0.0, 0.5), (0.0, 0.0, 0.0))
        native = json.dumps({"op": "servo_cf", "args": [[0.0, 0.0, 0.5]], "kwargs": {}, "n": 1}).encode()
        keys = [servo_cf_key(), "omni/servo_cf", "hapticbridge/0/omni/command"]
        command_attempt(mtls(observer, connect=(ep,)), keys, [wrench, wrench, native], QUIET,
                        lambda: srv.status()["commands"] > 0, linked=True)     # it reads the device
        assert srv.status()["commands"] == 0 and dev.state().mode != "cf"   # it commands nothing
        for key, payload in zip(keys, [wrench, wrench, native]):
            before = srv.status()["commands"]
            command_attempt(mtls(operator, connect=(ep,)), [key], [payload], DEADLINE,
                            lambda: srv.status()["commands"] > before, linked=True)
            assert srv.status()["commands"] > before, key
        assert dev.state().mode == "cf"
    finally:
        dev.close()


def test_a_remote_device_over_tls_as_documented(pki):
    import hapticbridge as hb
    from hapticbridge.errors import HapticBridgeError
    dev, srv, ep = served_over_tls(pki)
    try:
        def url(leaf, timeout):
            return (f"zenoh:/omni?connect={ep}&tls-ca={leaf.ca}&tls-cert={leaf.cert}&tls-key={leaf.key}"
                    f"&timeout={timeout}")
        with hb.open(url(pki.client, DEADLINE)) as remote:
            assert remote.state().tick > 0
        with pytest.raises(HapticBridgeError, match="within"):
            hb.open(url(pki.rogue, QUIET))
    finally:
        dev.close()


@pytest.mark.slow
def test_the_documented_openssl_recipe_makes_certificates_that_work(tmp_path):
    """docs/network.md's CA and certificate commands, run with bash and openssl in a scratch
    directory: omni-host serves on tls/127.0.0.1 (its SAN has IP:127.0.0.1), operator connects,
    and with command_subjects=("operator",) its command arrives (the common name is right)."""
    import pathlib
    import re
    import shutil
    import subprocess
    if shutil.which("openssl") is None or shutil.which("bash") is None:
        pytest.skip("needs openssl and bash")
    doc = (pathlib.Path(__file__).resolve().parents[1] / "docs" / "network.md").read_text()
    section = doc[doc.index("### Making a CA and certificates"):]
    script = re.search(r"```\n(.*?)```", section, re.S).group(1)
    done = subprocess.run(["bash", "-euc", script], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    d = str(tmp_path) + "/"
    port = free_port()
    host = open_session(NetOptions(tls_ca=d + "ca.pem", tls_cert=d + "omni-host.pem", tls_key=d + "omni-host.key",
                                   listen=(f"tls/127.0.0.1:{port}",), command_subjects=("operator",)))
    try:
        got: list = []
        host.declare_subscriber("hapticbridge/0/omni/command", lambda s: got.append(s.payload.to_bytes()))
        peer = open_session(NetOptions(tls_ca=d + "ca.pem", tls_cert=d + "operator.pem", tls_key=d + "operator.key",
                                       connect=(f"tls/127.0.0.1:{port}",)))
        try:
            pub = peer.declare_publisher("hapticbridge/0/omni/command")
            assert wait_for(lambda: b"go" in got, DEADLINE, lambda: pub.put(b"go"))
        finally:
            peer.close()
    finally:
        host.close()


WILDCARD_COMMAND_KEYS = ["hapticbridge/0/omni/*", "hapticbridge/0/*/command", "hapticbridge/**",
                         "0/*/servo_cf/**", "0/omni/*/geometry_msgs::msg::dds_::WrenchStamped_/**", "**"]


@pytest.mark.parametrize("subjects", [("operator",), ()], ids=["command_subjects", "no_subjects"])
def test_a_wildcard_put_overlapping_a_command_key_commands_nothing(tmp_path, subjects):
    """Zenoh's access control applies a rule only to keys it includes, and a subscriber
    receives a wildcard put that overlaps its key: the server takes a command only on its
    exact key, so an observer's put on hapticbridge/**, ** … is dropped (and counted)."""
    from hapticbridge.net import cdr
    ca, ca_cert, ca_key = make_ca(tmp_path, "wild-ca")
    server_leaf = make_leaf(tmp_path, "server", ca, ca_cert, ca_key)
    observer = make_leaf(tmp_path, "observer", ca, ca_cert, ca_key)

    class P:
        pass
    p = P()
    p.ca, p.server = ca, server_leaf
    kw = {"command_subjects": subjects} if subjects else {}
    dev, srv, ep = served_over_tls(p, **kw)
    try:
        wrench = cdr.encode_wrench_stamped(time.time_ns(), (0.0, 0.0, 0.5), (0.0, 0.0, 0.0))
        native = json.dumps({"op": "servo_cf", "args": [[0.0, 0.0, 0.5]], "kwargs": {}, "n": 1}).encode()
        payloads = [wrench if "servo_cf" in k or "Wrench" in k else native for k in WILDCARD_COMMAND_KEYS]
        command_attempt(mtls(observer, connect=(ep,)), WILDCARD_COMMAND_KEYS, payloads, QUIET,
                        lambda: srv.status()["commands"] > 0, linked=True)
        assert srv.status()["commands"] == 0, srv.status()
        assert dev.state().mode != "cf" and dev.measured_cf().tolist() == [0.0, 0.0, 0.0]
    finally:
        dev.close()


def test_command_subjects_refuse_an_observers_wildcard_put_and_still_let_it_read(tmp_path):
    """The access control (on every key) stops an observer's put on a wildcard key overlapping
    the command keys before the session's subscribers; the observer still reads, queries, and
    opens a remote device; the operator still commands."""
    import hapticbridge as hb
    ca, ca_cert, ca_key = make_ca(tmp_path, "acl-wild-ca")
    srv = make_leaf(tmp_path, "server", ca, ca_cert, ca_key)
    operator = make_leaf(tmp_path, "operator", ca, ca_cert, ca_key, common_name="operator")
    observer = make_leaf(tmp_path, "observer", ca, ca_cert, ca_key, common_name="observer")
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    session = open_session(NetOptions(tls_ca=ca, tls_cert=srv.cert, tls_key=srv.key, domain=0, namespace="/omni",
                                      listen=(ep,), command_subjects=("operator",)))
    got: list = []
    try:
        for k in command_keys(0, "/omni"):
            session.declare_subscriber(k, lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
        state = session.declare_publisher("hapticbridge/0/omni/state")
        session.declare_queryable("hapticbridge/0/omni/info", lambda q: q.reply(q.key_expr, b"{}"))

        def attempt(leaf, keys, until_all):
            return peer_commands(mtls(leaf, connect=(ep,)), keys, state, got, bool,
                                 DEADLINE if until_all else QUIET, query=True)

        assert attempt(observer, WILDCARD_COMMAND_KEYS, False) == set()
        assert attempt(operator, ["hapticbridge/0/omni/command"], True) == {"hapticbridge/0/omni/command"}
    finally:
        session.close()
    # a served device under command_subjects: an observer's remote device reads it
    p = type("P", (), {})()
    p.ca, p.server = ca, srv
    dev, _, dep = served_over_tls(p, command_subjects=("operator",))
    try:
        url = (f"zenoh:/omni?connect={dep}&tls-ca={observer.ca}&tls-cert={observer.cert}&tls-key={observer.key}"
               f"&timeout={DEADLINE}&keepalive=0")
        with hb.open(url) as remote:
            assert remote.state().tick > 0 and remote.info().model
    finally:
        dev.close()
