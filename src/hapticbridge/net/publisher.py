"""The publisher process of ``Device.serve``: the Zenoh session, off the servo process.

Run as ``python -m hapticbridge.net.publisher`` by net/server.Server, which writes its
configuration (a pickle) on this process's stdin and keeps the other end of a socket pair
(``AF_UNIX``, ``SOCK_SEQPACKET``: one message a datagram, in order, both ways).

This process owns the device's Zenoh session: it declares the publishers, liveliness
tokens, command subscribers and queryables (the keys and payloads of net/server's module
doc), polls the servo process's shared ring (net/ring.SharedTickRing) and publishes every
row since the last poll. The servo thread only packs its row: no wake-up, no GIL shared
with Zenoh's threads or with the publishing.

Messages to the serving process (net/framing.py: a command sample's bytes as they came,
the rest JSON, nothing pickled): ``("ready", endpoints, zid)`` or ``("error", kind,
text)`` once at start; ``("cmd", what, key, key_as_published, payload, seq)`` for
each sample on a command key (decoded, validated and applied there, where the device is); ``("query", id,
what)`` for the ``info`` and ``stats`` queryables; ``("fault?",)`` when a row shows a new
fault. From it (pickled: it started us): ``("state", commander, message)`` whenever those change, ``("fault", text)``,
``("reply", id, ok, text)`` and ``("stop",)`` (publish what the ring holds, then leave).
The end of the socket (the serving process gone) is a stop too.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import pickle
import socket
import sys
import threading
import time
from typing import Any, Callable, Optional

from .framing import encode_command, encode_json
from .ring import ROW, SharedTickRing

#: how the shared ring is polled (s): the next row is due one servo period after the last
#: (its wall clock, host_t); sleep until EARLY before that (a sleep overshoots by about that
#: much), then every POLL until it is there; a row later than LATE periods (a stopped or
#: lock-step device) is waited for every IDLE_POLL. A wake-up per row or two, not a fixed
#: fast poll: each wake of this process may land on the servo thread's CPU and delay its tick.
EARLY = 0.00006
POLL = 0.00002
LATE = 3.0
IDLE_POLL = 0.001
#: how long (s) a queryable waits for the serving process's reply, and how many wait at once
QUERY_TIMEOUT = 2.0
QUERIES = 4
#: close: how long (s) publishing the rows still in the ring may take (the rest is dropped)
DRAIN = 1.0
#: a command sample longer than this is cut (the serving process refuses it as too long)
MAX_COMMAND = 65537
#: how long (s) publishing waits for the text of a new fault (asked of the serving process)
FAULT_WAIT = 0.2
#: operating_state is re-published at least this often (s) when nothing changes
STATE_PERIOD = 0.1

STATE_CODES = {"starting": 0, "running": 1, "finished": 2, "error": 3}


def _less_timer_slack() -> None:
    """Ask Linux for a 1 µs timer slack (default 50 µs): the ring's short polls then sleep
    for about what they ask. Best effort; elsewhere nothing changes."""
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(29, 1000, 0, 0, 0)       # PR_SET_TIMERSLACK, ns
    except Exception:  # noqa: BLE001 - not Linux, no libc: the default slack
        pass


def _batch_policy() -> None:
    """SCHED_BATCH for this process and the threads it starts (Zenoh's, started after): a
    wake-up of ours never preempts the thread running on that CPU, so when the scheduler puts
    us beside the servo thread we run once it sleeps, not in the middle of its tick (measured:
    the tick's compute p99 beside serving 181-192 µs without, 87-89 µs with, p50 alike).
    Best effort (Linux)."""
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except (AttributeError, OSError):
        pass


class Topic:
    """One CRTK topic published: its key, publishers (the rmw_zenoh key's, and the
    zenoh-bridge-ros2dds key's when asked), gid, decimation; ``put(payload, attachment)``;
    ``att(seq, ns)``: its attachment (net/ros2.attachment_encoder: the gid packed once)."""

    __slots__ = ("name", "key", "pubs", "gid", "every", "token_key", "put", "att")

    def __init__(self, name: str, key: str, pubs: tuple, gid: bytes, every: int, token_key: str) -> None:
        from .ros2 import attachment_encoder
        self.name, self.key, self.pubs, self.gid, self.every, self.token_key = name, key, pubs, gid, every, token_key
        self.att = attachment_encoder(gid)
        if len(pubs) == 1:
            self.put = pubs[0].put
        else:
            puts = tuple(p.put for p in pubs)

            def put(payload: bytes, attachment: bytes) -> None:
                for fn in puts:
                    fn(payload, attachment=attachment)
            self.put = put


class Publisher:
    """The session, its declarations and the publishing loop (``run``); see the module doc."""

    def __init__(self, cfg: dict, sock: socket.socket) -> None:
        from . import cdr, ros2
        from .session import open_session
        self.cdr, self.ros2 = cdr, ros2
        self.cfg = cfg
        self.sock = sock
        self.send_lock = threading.Lock()
        self.ring = SharedTickRing(cfg["capacity"], name=cfg["ring"])
        self.model = cfg["model"]
        self.every: dict = cfg["every"]
        self.namespace, self.domain = cfg["namespace"], cfg["domain"]
        self.commander, self.message = "none", None
        self.fault_text: Optional[str] = None
        self.stop = False
        self.published = self.rows = self.dropped = self.publish_errors = 0
        self.last_publish_error: Optional[str] = None
        self._replies: dict = {}
        self._qid = 0
        self._qlock = threading.Lock()
        self.query_slots = threading.BoundedSemaphore(QUERIES)
        self.changed = threading.Event()     # state or fault text changed: operating_state anew
        self.fault_told = threading.Event()  # the serving process told the text of a new fault
        self.tokens: list = []
        self.entities: list = []
        self.topics: dict[str, Topic] = {}
        try:
            self.session = open_session(cfg["options"])
        except BaseException:
            self.ring.close()
            raise
        try:
            self.declare()
            self.endpoints = self.resolve_endpoints(cfg["port0"], tuple(cfg["configured"]))
        except BaseException:
            self.teardown()
            self.ring.close()
            raise

    # -- messages ---------------------------------------------------------------------------
    def send(self, *msg: Any) -> None:
        data = encode_json(*msg)
        try:
            with self.send_lock:
                self.sock.send(data)
        except OSError:          # the serving process is gone: run() stops on the socket's end
            self.stop = True

    def listen(self) -> None:
        """The serving process's messages (a thread), until ``stop`` or the socket's end."""
        while True:
            try:
                data = self.sock.recv(1 << 22)
            except OSError:
                data = b""
            if not data:
                self.stop = True
                return
            try:
                msg = pickle.loads(data)
                kind = msg[0]
            except Exception:  # noqa: BLE001 - never expected from the serving process; not fatal
                continue
            if kind == "state":
                self.commander, self.message = msg[1], msg[2]
                self.changed.set()
            elif kind == "fault":
                self.fault_text = msg[1]
                self.fault_told.set()
                self.changed.set()
            elif kind == "reply":
                with self._qlock:
                    slot = self._replies.get(msg[1])
                if slot is not None:
                    slot[1] = msg[2:]
                    slot[0].set()
            elif kind == "stop":
                self.stop = True
                return

    # -- declarations -------------------------------------------------------------------------
    def declare(self) -> None:
        import zenoh

        from .server import IN_TOPICS, OUT_TOPICS, native_key, ros2dds_key
        ros2, s = self.ros2, self.session
        dom, ns, node = self.domain, self.namespace, self.cfg["node_name"]
        zid = str(s.zid())
        qos = ros2.qos_string()
        liv = s.liveliness()
        self.tokens.append(liv.declare_token(ros2.node_token(dom, zid, 0, ns, node)))
        eid = 0
        cdr_enc = zenoh.Encoding("application/cdr")

        def entity(name: str, kind: str) -> tuple[str, str]:
            """The topic's rmw_zenoh key and the liveliness token of its next entity (MP, MS)."""
            nonlocal eid
            ros_type = ros2.TOPICS[name][0]
            tname = ros2.topic_name(ns, name)
            eid += 1
            return (ros2.topic_key(dom, tname, ros_type),
                    ros2.entity_token(dom, zid, 0, eid, kind, ns, node, tname, ros_type, qos))
        for name in OUT_TOPICS:
            key, tok = entity(name, "MP")
            pubs: tuple = (s.declare_publisher(key, encoding=cdr_enc),)
            if self.cfg["ros2dds"]:
                pubs += (s.declare_publisher(ros2dds_key(ns, name), encoding=cdr_enc),)
            self.entities.extend(pubs)
            gid = hashlib.sha256(tok.encode()).digest()[:16]
            self.topics[name] = Topic(name, key, pubs, gid, self.every.get(name, 1), tok)
            self.tokens.append(liv.declare_token(tok))
        skey = native_key(dom, ns, "state")
        self.state_pub = s.declare_publisher(skey)
        self.entities.append(self.state_pub)
        self.state_gid = hashlib.sha256(f"{zid}/{skey}".encode()).digest()[:16]
        if self.cfg["commands"]:
            for name in IN_TOPICS:
                key, tok = entity(name, "MS")
                self.command_sub(key, name)
                if self.cfg["ros2dds"]:
                    self.command_sub(ros2dds_key(ns, name), name)
                self.tokens.append(liv.declare_token(tok))
            self.command_sub(native_key(dom, ns, "command"), "command")
        for what in ("info", "stats"):
            self.entities.append(s.declare_queryable(native_key(dom, ns, what), self.queryable(what)))

    def command_sub(self, key: str, what: str) -> None:
        """A command subscription: each sample goes to the serving process as it comes
        (its key as published: that side checks it is exactly ``key``), then is counted in
        the ring's ``sent`` (the servo thread waits for a sent command to be applied), except
        a repeat of the last native command (a keepalive: it changes nothing there)."""
        ring, lock, sock = self.ring, self.send_lock, self.sock
        last: list = [b""]

        def on_sample(sample: Any) -> None:
            try:
                payload = bytes(sample.payload.to_bytes()[:MAX_COMMAND])
                got_key = str(sample.key_expr)
                # not waited for: a repeat of the last native command (a keepalive), and a
                # sample on another key (a wildcard put: refused there, by the key check)
                counted = got_key == key and (what != "command" or payload != last[0])
                with lock:       # counted first, then sent: its number rides with it
                    seq = ring.count_sent() if counted else 0
                    sock.send(encode_command(what, key, got_key, payload, seq))
                    if counted and what == "command":
                        last[0] = payload
            except OSError:      # the serving process is gone
                self.stop = True
            except Exception:  # noqa: BLE001 - never raised in a zenoh thread
                pass
        self.entities.append(self.session.declare_subscriber(key, on_sample))

    def queryable(self, what: str) -> Callable[[Any], None]:
        slots = self.query_slots

        def on_query(query: Any) -> None:
            if not slots.acquire(blocking=False):      # a flood of queries holds no more of
                try:                                   # Zenoh's threads (command samples need them)
                    query.reply_err(f"busy: {QUERIES} queries in flight")
                except Exception:  # noqa: BLE001
                    pass
                return
            try:
                self._answer(query, what)
            finally:
                slots.release()
        return on_query

    def _answer(self, query: Any, what: str) -> None:
        """Ask the serving process, reply with its answer (or an error after QUERY_TIMEOUT s)."""
        event = threading.Event()
        slot: list = [event, None]
        with self._qlock:
            self._qid += 1
            qid = self._qid
            self._replies[qid] = slot
        try:
            self.send("query", qid, what)
            if event.wait(QUERY_TIMEOUT) and slot[1] is not None:
                ok, text = slot[1]
                if ok:
                    query.reply(query.key_expr, text)
                else:
                    query.reply_err(text)
            else:
                query.reply_err(f"the serving process gave no {what} within {QUERY_TIMEOUT:g} s")
        except Exception:  # noqa: BLE001 - never raised in a zenoh thread
            pass
        finally:
            with self._qlock:
                self._replies.pop(qid, None)

    def resolve_endpoints(self, port0: bool, configured: tuple[str, ...]) -> tuple[str, ...]:
        """The listening locators: the admin space's (real ports) when a port was 0, else as
        configured (the options' listen endpoints, or the config file's)."""
        from .session import NetError
        if port0:
            zid = str(self.session.zid())
            for reply in self.session.get(f"@/{zid}/*", timeout=2.0):     # peer, router or client
                if reply.ok is not None:
                    try:
                        locs = json.loads(reply.ok.payload.to_string()).get("locators") or []
                    except (ValueError, AttributeError):
                        continue
                    if locs:
                        return tuple(str(x) for x in locs)
            raise NetError("serve(): the session gave no listening locator for a port-0 endpoint; "
                           "pass an explicit port (listen=('tcp/127.0.0.1:7447',))")
        return configured

    # -- publishing -----------------------------------------------------------------------
    def operating_state(self, key: tuple, t: float, tick: int) -> str:
        from ..control import MODE_NAMES
        fault_code, mode_code, commander, message, fault_text = key
        fault = (fault_text or f"fault code {fault_code}") if fault_code else None
        return json.dumps({"state": "FAULT" if fault_code else "ENABLED",
                           "mode": MODE_NAMES.get(mode_code, str(mode_code)), "fault": fault,
                           "commander": commander, "message": message, "t": t, "tick": tick})

    def counters(self, state: str = "running") -> None:
        self.ring.set_counters(self.published, self.rows, self.dropped, self.publish_errors, os.getpid(),
                               STATE_CODES[state], time.process_time())

    def run(self) -> None:
        """Publish every row of the ring from the first written, until ``stop``."""
        ring = self.ring
        cdr, ros2 = self.cdr, self.ros2
        read = ring.read_filled
        quat = [0.0, 0.0, 0.0, 1.0]     # the stylus quaternion, continuous from row to row
        model = self.model
        topics = self.topics
        t_js, t_cp, t_cv = topics["measured_js"], topics["measured_cp"], topics["measured_cv"]
        t_cf, t_bt, t_os = topics["measured_cf"], topics["buttons"], topics["operating_state"]
        every_state = self.every["state"]
        state_put, state_att = self.state_pub.put, ros2.attachment_encoder(self.state_gid)
        att_cp, att_cf, att_js, att_cv, att_bt, att_os = (t_cp.att, t_cf.att, t_js.att, t_cv.att,
                                                          t_bt.att, t_os.att)
        put_cf, put_cp, put_js, put_cv, put_bt, put_os = (t_cf.put, t_cp.put, t_js.put, t_cv.put,
                                                          t_bt.put, t_os.put)
        e_cf, e_cp, e_js, e_cv, e_bt = t_cf.every, t_cp.every, t_js.every, t_cv.every, t_bt.every
        names = ros2.JOINT_NAMES
        zero3 = (0.0, 0.0, 0.0)
        Q, QD, P, V, F, TQ = (ROW["q"], ROW["qd"], ROW["position"], ROW["velocity"],
                              ROW["force"], ROW["torque"])
        T, BT, FC, MC, HT = (ROW["t"].start, ROW["buttons"].start, ROW["fault_code"].start,
                             ROW["mode_code"].start, ROW["host_t"].start)
        enc_js, enc_cp, enc_tw = cdr.encode_joint_state, cdr.encode_pose_stamped, cdr.encode_twist_stamped
        enc_wr, enc_joy = cdr.encode_wrench_stamped, cdr.encode_joy
        next_n: Optional[int] = None
        os_seq = 0              # operating_state's own message counter (rmw_zenoh: a gap = a lost message)
        os_last = -math.inf
        # operating_state from the start, before any tick (a stopped or lock-step device too:
        # it is what a remote device takes for the server's heartbeat)
        t0, tick0, fault0, mode0 = self.cfg["initial"]
        self.fault_text = self.cfg.get("fault_text")
        os_key: tuple = (fault0, mode0, self.commander, self.message, self.fault_text)
        os_bytes = cdr.encode_string(self.operating_state(os_key, t0, tick0))
        os_ns = time.time_ns()
        last_t, last_n, last_ns = t0, tick0, os_ns
        fc_seen: Any = fault0      # the last raw fault code (the fault's text asked for on a change)
        monotonic, changed = time.monotonic, self.changed
        period = float(self.cfg.get("period", 0.001))
        late = LATE * period
        wall = time.time
        last_host = -math.inf     # the wall clock (s) of the newest row published
        drain_end = math.inf
        while True:
            stopping = self.stop            # publish what the ring holds, then leave
            if stopping:
                drain_end = min(drain_end, monotonic() + DRAIN)
            head = ring.head
            if next_n is None:
                next_n = ring.first
            if next_n is not None:
                if head - next_n > ring.capacity:     # overwritten already
                    self.dropped += head - ring.capacity - next_n
                    next_n = head - ring.capacity
                while next_n < head:
                    if stopping and monotonic() > drain_end:
                        self.dropped += head - next_n      # not published before close gave up
                        next_n = head
                        break
                    n = next_n
                    next_n += 1
                    try:
                        got = read(n, quat, model)     # the orientation, here
                        if got is None:
                            self.dropped += 1
                            continue
                        raw, v = got
                        ns = int(v[HT] * 1e9)
                        put = 0
                        # latency-critical first: measured_cf (a remote commander's round
                        # trip waits for it) and measured_cp (followers), then the native
                        # stream (remote devices), then the rest
                        if n % e_cf == 0:
                            put_cf(enc_wr(ns, v[F], zero3), attachment=att_cf(n // e_cf, ns))
                            put += 1
                        if n % e_cp == 0:
                            put_cp(enc_cp(ns, v[P], quat), attachment=att_cp(n // e_cp, ns))
                            put += 1
                        if n % every_state == 0:
                            state_put(raw, attachment=state_att(n, ns))
                            put += 1
                        if n % e_js == 0:
                            put_js(enc_js(ns, names, v[Q], v[QD], v[TQ]), attachment=att_js(n // e_js, ns))
                            put += 1
                        if n % e_cv == 0:
                            put_cv(enc_tw(ns, v[V], zero3), attachment=att_cv(n // e_cv, ns))
                            put += 1
                        if n % e_bt == 0:
                            b = int(v[BT])
                            put_bt(enc_joy(ns, (), (b & 1, (b >> 1) & 1)), attachment=att_bt(n // e_bt, ns))
                            put += 1
                        fc = v[FC]
                        if fc != fc_seen:
                            fc_seen = fc
                            if fc:      # its text is the serving process's: the first FAULT state carries it
                                self.fault_text = None
                                self.fault_told.clear()
                                self.send("fault?")
                                self.fault_told.wait(FAULT_WAIT)
                        key = (int(fc), int(v[MC]), self.commander, self.message, self.fault_text)
                        if key != os_key:
                            os_key = key
                            os_bytes = cdr.encode_string(self.operating_state(key, v[T], n))
                            os_last = -math.inf
                            os_ns = ns
                        last_t, last_n, last_ns = v[T], n, ns
                        last_host = v[HT]
                        now = monotonic()
                        if now - os_last >= STATE_PERIOD:
                            os_seq += 1
                            put_os(os_bytes, attachment=att_os(os_seq, os_ns))
                            os_last = now
                            put += 1
                        self.published += put
                        self.rows += 1
                    except Exception as exc:  # noqa: BLE001 - a put that failed: counted, the stream goes on
                        self.publish_errors += 1
                        self.last_publish_error = f"{type(exc).__name__}: {exc}"
                        ring.set_text("last_publish_error", self.last_publish_error)
                self.counters()
            if stopping:
                return
            try:      # no row (a stopped or lock-step device), or a new commander state
                if changed.is_set():
                    changed.clear()
                    key = (os_key[0], os_key[1], self.commander, self.message, self.fault_text)
                    if key != os_key:
                        os_key = key
                        os_bytes = cdr.encode_string(self.operating_state(os_key, last_t, last_n))
                        os_ns = last_ns
                        os_last = -math.inf
                now = monotonic()
                if now - os_last >= STATE_PERIOD:
                    os_seq += 1
                    t_os.put(os_bytes, attachment=att_os(os_seq, os_ns))
                    os_last = now
                    self.published += 1
            except Exception as exc:  # noqa: BLE001 - a failed put: counted, the process goes on
                self.publish_errors += 1
                self.last_publish_error = f"operating_state: {type(exc).__name__}: {exc}"
                ring.set_text("last_publish_error", self.last_publish_error)
            if ring.head == head:
                due = last_host + period - wall()      # s until the next row is due
                if due > EARLY:
                    time.sleep(due - EARLY)
                elif due > -late:
                    time.sleep(POLL)
                else:
                    time.sleep(IDLE_POLL)

    def teardown(self) -> None:
        """Undeclare everything and close the session (the ring stays: main closes it)."""
        for group in (self.entities, self.tokens):
            for ent in group:
                try:
                    ent.undeclare()
                except Exception:  # noqa: BLE001 - the session may be gone
                    pass
            group.clear()
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass


def main() -> int:
    cfg = pickle.load(sys.stdin.buffer)
    sock = socket.socket(fileno=cfg["fd"])
    logging.getLogger("hapticbridge").setLevel(logging.ERROR)   # the serving process warned already
    _less_timer_slack()
    _batch_policy()
    try:
        pub = Publisher(cfg, sock)
    except Exception as exc:  # noqa: BLE001 - told to the serving process, which raises it
        try:
            sock.send(encode_json("error", type(exc).__name__, str(exc)))
        except OSError:
            pass
        return 1
    ring = pub.ring
    pub.send("ready", pub.endpoints, str(pub.session.zid()))
    threading.Thread(target=pub.listen, name="hapticbridge-publisher-listen", daemon=True).start()
    code = 0
    try:
        pub.run()
        pub.counters("finished")
    except BaseException as exc:  # noqa: BLE001 - told through the ring; the serving process frees
        ring.set_text("io_error", f"{type(exc).__name__}: {exc}")
        pub.counters("error")
        code = 1
    finally:
        pub.teardown()
        ring.close()
    return code


if __name__ == "__main__":
    sys.exit(main())
