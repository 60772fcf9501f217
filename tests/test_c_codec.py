"""The portable C codec: compiled with the system compiler, checked against the
golden vectors and against the Python codec on random messages."""
from __future__ import annotations

import json
import random
import shutil
import subprocess
from pathlib import Path

import pytest

from hapticbridge import protocol as P

C_DIR = Path(__file__).resolve().parent.parent / "firmware_protocol" / "c"
CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
pytestmark = [pytest.mark.skipif(CC is None, reason="no C compiler on this machine"),
              pytest.mark.slow]   # each compiles C with the system compiler


@pytest.fixture(scope="module")
def test_program(tmp_path_factory):
    exe = tmp_path_factory.mktemp("ccodec") / "test_vectors"
    r = subprocess.run([CC, "-std=c99", "-O2", "-Wall", "-Wextra", "-Wpedantic", "-Werror",
                        "-o", str(exe), str(C_DIR / "test_vectors.c"), str(C_DIR / "hb_protocol.c")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return exe


def test_c_codec_matches_the_golden_vectors(test_program):
    r = subprocess.run([str(test_program), str(C_DIR.parent / "vectors")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 failures" in r.stdout
    n_serial = len(json.loads((C_DIR.parent / "vectors" / "serial.json").read_text())["vectors"])
    assert f"serial: {n_serial} vectors, stream recovered {n_serial}/{n_serial}" in r.stdout


def _random_message(rng: random.Random):
    kind = rng.randrange(7)
    r32, s32 = lambda: rng.randrange(2**32), lambda: rng.randrange(-2**31, 2**31)
    if kind == 0:
        return P.State(r32(), r32(), s32(), s32(), s32(), rng.randrange(65536), rng.randrange(65536),
                       rng.randrange(65536), rng.randrange(256), rng.randrange(256))
    if kind == 1:
        return P.Command(r32(), rng.randrange(-32768, 32768), rng.randrange(-32768, 32768),
                         rng.randrange(-32768, 32768), rng.randrange(1, 128), rng.random() < 0.5)
    if kind == 2:
        return P.Hello(rng.randrange(256), rng.randrange(256), rng.randrange(256), rng.randrange(256),
                       rng.randrange(1, 2**32), r32())
    if kind == 3:
        return P.Heartbeat(r32(), rng.randrange(256))
    if kind == 4:
        return P.Fault(rng.randrange(65536), r32())
    if kind == 5:
        return P.Config(rng.randrange(1, 65536), r32(), rng.randrange(256))
    return P.GetInfo()


def _fields(msg):
    return {k: int(v) for k, v in msg._asdict().items()}


def test_c_codec_agrees_with_python_on_random_messages(test_program, tmp_path):
    rng = random.Random(1234)
    serial, can, bad = [], [], []
    for i in range(400):
        msg = _random_message(rng)
        serial.append({"name": f"r{i}", "message": P.message_name(msg), "fields": _fields(msg),
                       "frame": P.encode(msg).hex()})
        if isinstance(msg, P.State):
            msg = msg._replace(enc1=msg.enc1 >> 8, enc2=msg.enc2 >> 8, enc3=msg.enc3 >> 8)  # int24
        node, to_dev = rng.randrange(16), rng.random() < 0.5
        can.append({"name": f"c{i}", "message": P.message_name(msg), "node": node,
                    "to_device": to_dev, "fields": _fields(msg),
                    "frames": [{"id": a, "data": d.hex()} for a, d in P.can_encode(msg, node, to_device=to_dev)]})
        # a corrupted copy: the C decoder must refuse it exactly as Python does
        frame = bytearray(P.encode(msg))
        frame[rng.randrange(len(frame) - 1)] ^= 1 << rng.randrange(8)
        try:
            P.decode_frame(bytes(frame))
        except P.FrameError as exc:
            bad.append({"name": f"b{i}", "frame": bytes(frame).hex(), "error": exc.kind})
    for i in range(300):       # random garbage frames: both decoders refuse them the same way
        junk = bytes(rng.randrange(1, 256) for _ in range(rng.randrange(1, 40))) + b"\x00"
        try:
            P.decode_frame(junk)
        except P.FrameError as exc:
            bad.append({"name": f"g{i}", "frame": junk.hex(), "error": exc.kind})
    (tmp_path / "serial.json").write_text(json.dumps({"vectors": serial, "invalid": bad}))
    (tmp_path / "can.json").write_text(json.dumps({"vectors": can}))
    r = subprocess.run([str(test_program), str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    assert "serial: 400 vectors, stream recovered 400/400" in r.stdout and "can: 400 vectors" in r.stdout


def _build(tmp_path, name, *sources):
    exe = tmp_path / name
    r = subprocess.run([CC, "-std=c99", "-O2", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-o", str(exe),
                        *[str(C_DIR / s) for s in sources]], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return exe


def test_c_reference_firmware_logic(tmp_path):
    exe = _build(tmp_path, "test_firmware", "test_firmware.c", "hb_firmware.c", "hb_protocol.c")
    r = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "firmware: 0 checks failed" in r.stdout


def test_the_serial_transport_drives_the_c_reference_firmware_on_a_pty(tmp_path):
    """Interoperability: the Python host and the C firmware, over a real pty."""
    import time

    from hapticbridge.errors import TransportError
    from hapticbridge.transports.base import parse_url
    from hapticbridge.transports.serial import SerialTransport
    from hapticbridge.types import MotorCommand, RawSample

    exe = _build(tmp_path, "pty_firmware", "pty_firmware.c", "hb_firmware.c", "hb_protocol.c")
    proc = subprocess.Popen([str(exe), "30"], stdout=subprocess.PIPE, text=True)
    try:
        url = proc.stdout.readline().strip()
        assert url.startswith("serial:/dev/")
        # a watchdog a loaded machine's stalls do not trip (40 ms did, beside a CPU burner)
        t = SerialTransport(parse_url(url + "?watchdog_ms=200&link_timeout=0.5"))
        t.open()
        assert t.hello.serial == 0xC0DE and t.hello.major == P.PROTOCOL_MAJOR
        s, c = RawSample(), MotorCommand()

        def pump(n, m1, enable, write=True):
            got, errors, guard = [], [], time.monotonic() + 20
            while len(got) < n:
                assert time.monotonic() < guard
                try:
                    if t.read(s, 0.05):
                        got.append(s.copy())
                        if write:
                            c.values[:] = [m1, 0, 0]
                            c.enable, c.seq = enable, s.seq
                            t.write(c)
                except TransportError as exc:
                    errors.append(exc)
            return got, errors

        samples, errors = pump(100, 2560, True)       # the toy arm moves 10 counts per tick
        assert errors == [] and samples[-1].joints[0] - samples[0].joints[0] >= 500
        _, errors = pump(400, 0, False, write=False)  # silence (0.4 s): the C watchdog trips
        assert any("watchdog of" in str(e) for e in errors) and t.last_fault.code == P.FAULT_WATCHDOG
        pump(3, 0, False)                              # re-arm
        samples, errors = pump(50, 2560, True)
        assert errors == [] and samples[-1].joints[0] > samples[0].joints[0]
        assert t.lost == 0 and t.link_stats()["decoder"]["errors"] == 0
        t.close()
    finally:
        proc.kill()
        proc.wait(5)
        proc.stdout.close()
