"""``hapticbridge serve``: a device on Zenoh as a user runs it, checked with the plain zenoh API.

Loopback only, free ports, multicast scouting off (net.session's default); every session is
closed in ``finally`` and every wait has a deadline.
"""
from __future__ import annotations

import contextlib
import json
import math
import queue
import signal
import socket
import threading
import time

import pytest

from cli_helpers import kill_group, run_cli, spawn

pytestmark = pytest.mark.slow          # every test here starts `hapticbridge serve`

DEADLINE = 20.0          # s: generous, a loaded machine only makes things slower


def _key(topic: str, namespace: str = "/omni", domain: int = 0) -> str:
    from hapticbridge.net import ros2
    return ros2.topic_key(domain, ros2.topic_name(namespace, topic), ros2.TOPICS[topic][0])


def _session(endpoint: str):
    from hapticbridge.net.session import NetOptions, open_session
    return open_session(NetOptions(connect=(endpoint,)))


def _endpoint() -> str:
    from hapticbridge.net.session import free_port
    return f"tcp/127.0.0.1:{free_port()}"


class _Lines:
    """A child's stream read by a thread: ``until(text)`` waits (deadline) for a line holding it."""

    def __init__(self, stream) -> None:
        self.q: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._pump, args=(stream,), daemon=True).start()

    def _pump(self, stream) -> None:
        for line in stream:
            self.q.put(line)
        self.q.put(None)

    def until(self, text: str, timeout: float = DEADLINE) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.q.get(timeout=max(0.01, end - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                break
            self.seen.append(line)
            if text in line:
                return line
        raise AssertionError(f"{text!r} never came:\n" + "".join(self.seen))

    def rest(self) -> str:
        out = []
        while True:
            try:
                line = self.q.get(timeout=DEADLINE)
            except queue.Empty:
                break
            if line is None:
                break
            out.append(line)
        self.seen.extend(out)
        return "".join(out)


def _wait(cond, what: str, timeout: float = DEADLINE) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"no {what} within {timeout} s")
        time.sleep(0.01)


@contextlib.contextmanager
def serve_process(argv: list):
    """``hapticbridge ARGV`` in its own process (cli_helpers.spawn), killed with its group at the
    end if it still runs."""
    proc = spawn(argv)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            kill_group(proc)
            proc.communicate()


def interrupt(proc, sig=signal.SIGINT) -> str:
    """Stop a serve process as Ctrl-C (or ``sig``) does; its stdout (``--json``: the summary)."""
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=DEADLINE + 10)
    return out


def test_serve_publishes_measured_cp_that_rosbags_decodes_and_takes_servo_cf():
    """The README's command on a free port: measured_cp samples on rmw_zenoh's key decode with
    rosbags (base frame, metres, a unit quaternion, the attachment's tick and wall-clock stamp);
    a WrenchStamped on servo_cf is a remote command, garbage on it is refused and counted; the
    JSON summary says so; exit 0 on Ctrl-C."""
    from rosbags.typesys import Stores, get_typestore

    from hapticbridge.net import cdr, ros2
    ts = get_typestore(Stores.ROS2_JAZZY)
    ep = _endpoint()
    with serve_process(["serve", "mock://", "--listen", ep, "--seconds", "60", "--json", "--quiet"]) as proc:
        got: list = []
        err = _Lines(proc.stderr)
        assert ep in err.until("listening on")           # the banner, before the first tick
        s = _session(ep)
        try:
            s.declare_subscriber(_key("measured_cp"),
                                 lambda smp: got.append((smp.payload.to_bytes(), smp.attachment.to_bytes())))
            _wait(lambda: len(got) >= 20, "20 measured_cp samples")
            pub = s.declare_publisher(_key("servo_cf"))
            t = time.time_ns()
            pub.put(cdr.encode_wrench_stamped(t, (0.0, 0.0, 0.5), (0.0, 0.0, 0.0)),
                    attachment=ros2.encode_attachment(1, t, bytes(16)))
            pub.put(b"\x00\x01\x00\x00 not a wrench")

            def counted() -> bool:               # the server's stats queryable: both taken?
                for reply in s.get("hapticbridge/0/omni/stats", timeout=2.0):
                    if reply.ok is not None:
                        st = json.loads(reply.ok.payload.to_string())["serve"]
                        return st["commands"] >= 1 and st["command_errors"] >= 1
                return False
            _wait(counted, "the command and the refusal counted")
            out = interrupt(proc, signal.SIGINT)      # Ctrl-C (--seconds is only a cap here)
        finally:
            s.close()
    assert proc.returncode == 0, err.rest()
    summary = json.loads(out)
    assert summary["endpoints"] == [ep] and summary["namespace"] == "/omni" and summary["fault"] is None
    assert summary["commands"] >= 1 and summary["command_errors"] >= 1 and summary["last_command_error"]
    assert summary["published"] >= len(got) > 0 and summary["ticks"] > 0

    seqs = []
    for payload, attachment in got[:50]:
        msg = ts.deserialize_cdr(payload, "geometry_msgs/msg/PoseStamped")
        seq, stamp_ns, gid = ros2.decode_attachment(attachment)
        seqs.append(seq)
        assert msg.header.frame_id == ros2.BASE_FRAME == "base"
        assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == stamp_ns
        assert abs(stamp_ns - time.time_ns()) < 600e9           # the serving host's wall clock
        p, q = msg.pose.position, msg.pose.orientation
        assert 0.05 < math.sqrt(p.x ** 2 + p.y ** 2 + p.z ** 2) < 0.5       # metres, in reach
        assert math.sqrt(q.x ** 2 + q.y ** 2 + q.z ** 2 + q.w ** 2) == pytest.approx(1.0, abs=1e-6)
        assert len(gid) == 16
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)   # the tick numbers, increasing


def test_json_summary_names_what_was_served():
    """Lock-step (``realtime=0``): --seconds is exact ticks; the namespace, domain, endpoint
    and counters are in the summary; the banner went to stderr, stdout is the JSON alone."""
    ep = _endpoint()
    r = run_cli(["serve", "mock://?realtime=0", "--listen", ep, "--namespace", "/arm", "--domain", "7",
                 "--rate", "100", "--seconds", "0.5", "--json", "--quiet"], timeout=60)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["url"] == "mock://?realtime=0" and s["namespace"] == "/arm" and s["domain"] == 7
    assert s["endpoints"] == [ep] and s["connect"] == [] and s["tls"] is False
    assert s["ticks"] == 500 and s["device_time_s"] == pytest.approx(0.5)
    assert s["fault"] is None and s["io_error"] is None and s["ended"] is None
    assert s["commands"] == 0 and s["command_errors"] == 0 and s["commander"] == "none"
    assert isinstance(s["published"], int) and isinstance(s["dropped"], int)
    assert 0 < s["published"] < 600        # --rate 100: every 10th tick (6 samples a tick otherwise)
    assert s["rows"] + s["dropped"] == s["ticks"]      # every tick published or counted as dropped
    assert s["stats"]["ticks"] >= 500 and "published" in s["serve"]
    assert "zenoh:/arm?connect=" + ep + "&domain=7" in r.stderr       # the hb.open URL to use
    assert "ros2 topic echo /arm/measured_cp" in r.stderr and "ROS_DOMAIN_ID=7" in r.stderr


@pytest.mark.parametrize("sig, process", [(signal.SIGTERM, False), (signal.SIGINT, False), (signal.SIGTERM, True)],
                         ids=["sigterm", "ctrl-c", "sigterm-process-mode"])
def test_sigterm_and_ctrl_c_stop_cleanly_with_a_summary(sig, process):
    """Also in process mode (the server in the servo process). While it serves, serving the
    served device again (``serve zenoh:...``) is refused in one line: serve it where it is opened."""
    ep = _endpoint()
    argv = ["serve", "mock://", "--listen", ep, "--json", "--quiet", *(["--process"] if process else [])]
    with serve_process(argv) as proc:
        err = _Lines(proc.stderr)
        err.until("listening on")
        s = _session(ep)
        got: list = []
        try:
            s.declare_subscriber(_key("measured_js"), lambda smp: got.append(1))
            _wait(lambda: len(got) >= 5, "measured_js samples")   # it is serving
        finally:
            s.close()
        if sig == signal.SIGINT:
            again = run_cli(["serve", f"zenoh:/omni?connect={ep}", "--listen", _endpoint(), "--seconds", "0.1"],
                            timeout=60)
            assert again.returncode == 1 and "already served" in again.stderr, again.stderr
            assert len(again.stderr.strip().splitlines()) == 1 and "listening on" not in again.stdout
        out = interrupt(proc, sig)
    assert proc.returncode == 0, err.rest()
    s = json.loads(out)
    assert s["fault"] is None and s["ticks"] > 0 and s["published"] > 0
    assert "Traceback" not in "".join(err.seen)


def test_a_latched_fault_shows_in_the_status_line_and_operating_state_and_exits_1():
    """A firmware fault (overcurrent, on the emulated serial device) latches: the status line
    says FAULT, operating_state (JSON) says FAULT with the reason to remote readers, the
    summary names it, exit 1 (as ``run``)."""
    import hapticbridge as hb
    from hapticbridge.net import cdr
    ep = _endpoint()
    states: list = []
    with hb.emulate("tcp:127.0.0.1:0", seed=1) as emu:
        url = f"{emu.url}?watchdog_ms=1000&link_timeout=1"
        with serve_process(["serve", url, "--listen", ep, "--json"]) as proc:
            err = _Lines(proc.stderr)
            err.until("listening on")
            s = _session(ep)
            try:
                s.declare_subscriber(_key("operating_state"), lambda smp: states.append(
                    json.loads(cdr.decode_string(smp.payload.to_bytes()))))
                _wait(lambda: any(st["state"] == "ENABLED" for st in states), "an ENABLED operating_state")
                emu.inject("fault")
                line = err.until("FAULT")
                _wait(lambda: any(st["state"] == "FAULT" for st in states), "a FAULT operating_state")
            finally:
                s.close()
            out = interrupt(proc, signal.SIGINT)          # Ctrl-C: the summary, and exit 1 for the fault
    assert proc.returncode == 1, err.rest()
    summary = json.loads(out)
    assert line.startswith("t=") and "zenoh: published=" in line and "FAULT: " in line   # the status line
    assert summary["fault"] and summary["fault"] in line
    first = next(st for st in states if st["state"] == "FAULT")
    assert first["fault"] == summary["fault"]


@pytest.mark.parametrize("argv, words", [
    (["--listen", "127.0.0.1:7447"], "a Zenoh endpoint looks like tcp/127.0.0.1:7447"),
    (["--connect", "nowhere"], "a Zenoh endpoint looks like"),
    (["--namespace", "omni"], "a ROS 2 namespace looks like /omni"),
    (["--namespace", "/omni/"], "a ROS 2 namespace looks like /omni"),
    (["--domain", "233"], "a ROS 2 domain id is an integer 0..232"),
    (["--domain", "x"], "a ROS 2 domain id is an integer 0..232"),
    (["--rate", "0"], "positive, finite rate in Hz"),
    (["--rate", "nan"], "positive, finite rate in Hz"),
    (["--command-timeout", "-1"], "positive, finite number of seconds"),
    (["--seconds", "0"], "positive, finite number of seconds"),
    (["--tls-ca", "ca.pem"], "--tls-ca, --tls-cert and --tls-key go together"),
])
def test_bad_flags_exit_2_with_the_reason(argv, words, capsys):
    from hapticbridge.cli import main
    try:
        rc = main(["serve", "mock://?realtime=0", *argv])
    except SystemExit as exc:             # argparse's refusal
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, err
    assert words in err and "Traceback" not in err


def test_refusals_exit_1_in_one_line_before_serving(tmp_path):
    """A missing file names its flag (nothing opened); a busy port names the endpoint."""
    r = run_cli(["serve", "mock://?realtime=0", "--zenoh-config", str(tmp_path / "none.json5"),
                 "--seconds", "0.1"], timeout=60)
    assert r.returncode == 1 and r.stderr.strip().splitlines() == [
        f"hapticbridge serve: error: --zenoh-config: no such file: {tmp_path / 'none.json5'}"]
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = run_cli(["serve", "mock://?realtime=0", "--listen", f"tcp/127.0.0.1:{port}", "--seconds", "0.1"],
                    timeout=60)
    assert r.returncode == 1, r.stderr
    assert f"tcp/127.0.0.1:{port}" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_plaintext_off_this_machine_is_refused_before_the_device_opens():
    """A tcp/ endpoint beyond loopback without mutual TLS: refused (exit 1) naming --insecure and
    the TLS flags, before anything listens or the device opens (no banner)."""
    from hapticbridge.net.session import free_port
    for flag, ep in (("--listen", f"tcp/0.0.0.0:{free_port()}"), ("--connect", "tcp/192.0.2.1:7447")):
        r = run_cli(["serve", "mock://?realtime=0", flag, ep, "--seconds", "0.1"], timeout=60)
        assert r.returncode == 1, r.stderr
        assert "refusing" in r.stderr and ep in r.stderr and "--insecure" in r.stderr and "--tls-ca" in r.stderr
        assert "listening on" not in r.stdout + r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run_cli(["serve", "mock://?realtime=0", "--listen", _endpoint(), "--command-subject", "leader",
                 "--seconds", "0.1"], timeout=60)
    assert r.returncode == 1 and "listening on" not in r.stdout and "Traceback" not in r.stderr, r.stderr



def test_serve_over_mutual_tls(tmp_path):
    """--listen tls/… with --tls-ca/--tls-cert/--tls-key: a peer with a certificate of the same CA
    receives measured_cp; the banner's hb.open URL asks for the caller's own certificate."""
    pytest.importorskip("cryptography")
    from hapticbridge.net.session import NetOptions, free_port, open_session
    from netcerts import make_pki
    pki = make_pki(tmp_path)
    ep = f"tls/127.0.0.1:{free_port()}"
    with serve_process(["serve", "mock://", "--listen", ep, "--tls-ca", pki.ca, "--tls-cert", pki.server.cert,
                        "--tls-key", pki.server.key, "--json", "--quiet"]) as proc:
        got: list = []
        err = _Lines(proc.stderr)
        err.until("listening on")
        python = err.until("Python:")
        assert f"connect={ep}&tls-ca=" in python and "tls-cert=" in python and "tls-key=" in python
        s = open_session(NetOptions(connect=(ep,), tls_ca=pki.client.ca, tls_cert=pki.client.cert,
                                    tls_key=pki.client.key))
        try:
            s.declare_subscriber(_key("measured_cp"), lambda smp: got.append(1))
            _wait(lambda: len(got) >= 5, "measured_cp over TLS")
        finally:
            s.close()
        out = interrupt(proc, signal.SIGINT)
    assert proc.returncode == 0, err.rest()
    summary = json.loads(out)
    assert summary["tls"] is True and summary["endpoints"] == [ep]


def test_every_serve_command_in_docs_network_parses_and_names_a_known_scheme():
    """docs/network.md's `hapticbridge serve ...` lines are commands serve takes: the flags parse
    and the URL's scheme exists (``omni://`` does not)."""
    import shlex
    from pathlib import Path

    from hapticbridge.cli import build_parser
    from hapticbridge.transports.base import parse_url, transport_class
    text = (Path(__file__).resolve().parents[1] / "docs" / "network.md").read_text(encoding="utf-8")
    joined = text.replace("\\\n", " ")
    commands = [ln.strip() for ln in joined.splitlines() if ln.strip().startswith("hapticbridge serve ")]
    assert len(commands) >= 3
    for command in commands:
        words = shlex.split(command, comments=True)[1:]
        args = build_parser().parse_args(words)
        transport_class(parse_url(args.url).scheme)          # a URLError for an unknown scheme
