"""The README, run: every code block and shell command of README.md is run here (some in a
shortened form, saying how) or listed in EXCLUDED with the reason, so the README cannot drift.

A new command or code block that is neither run nor listed fails
``test_every_readme_command_and_block_is_run_or_excluded``; so does an entry here that the
README no longer has. Commands run as ``python -m hapticbridge …`` in a fresh folder.
"""
from __future__ import annotations

import argparse
import ast
import csv
import json
import os
import queue
import re
import shlex
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TIMEOUT = 90.0          # s per command: generous, a loaded machine only makes them slower
SHELL_PREFIXES = ("hapticbridge ", "python ", "pip ", "export ")

# -- what each README command gets ------------------------------------------------------------
#: run by the test named (the line itself unless the note says how it is shortened)
RUN = {
    "pip install . && hapticbridge demo":
        "test_the_demo: the install is this suite's own; `demo --lockstep --seconds 0.5` (10 s "
        "of wall-clock time otherwise)",
    "hapticbridge fk 0.1 0.4 0.9": "test_kinematics_from_the_shell",
    "hapticbridge ik 180 -15 80 --mm": "test_kinematics_from_the_shell",
    "hapticbridge ik 0.4 0 0.1 --clamp --json": "test_kinematics_from_the_shell",
    "hapticbridge fk 0 15 20 --deg --gimbal 360 0 0": "test_kinematics_from_the_shell",
    "hapticbridge record mock:// -o session.mcap --seconds 30 --live":
        "recording fixture: lock-step `mock://?realtime=0`, `--seconds 0.5`, the live view on "
        "a free port (`--live-port 0`)",
    "hapticbridge plot session.mcap -o session.png": "test_plot",
    "hapticbridge export session.mcap --csv session.csv [--smooth]":
        "test_export: with --smooth, and the `--npz session.npz` of its comment",
    'hapticbridge run "replay:session.mcap?realtime=0" --seconds 30':
        "test_replay_through_the_pipeline (of the 0.5 s recording)",
    "hapticbridge emulate pty --hand circle": "test_emulator_on_a_pty",
    "hapticbridge run serial:/dev/pts/N --seconds 5":
        "test_emulator_on_a_pty: the printed device, with watchdog and link timeout of 1 s "
        "(the README's loaded-machine options, widened for a CI machine's stalls), --seconds 0.5",
    "hapticbridge emulate tcp:127.0.0.1:0": "test_emulator_on_tcp (and `info` on the URL it prints)",
    "hapticbridge teleop demo [--delay 200] [--no-passivity] [--jitter 5 --loss 0.05] [--json]":
        "test_teleop_demo: every option at once, --seconds 1.5 (6 s otherwise)",
    # benchmarks: seconds to minutes each, and figures that move with the machine's load;
    # their --help must offer every flag the README gives them
    "python tools/bench_kinematics.py --seconds 1": "test_benchmarks_offer_the_documented_flags",
    "python tools/bench_sim.py": "test_benchmarks_offer_the_documented_flags",
    "python tools/bench_servo.py --seconds 60 --rt": "test_benchmarks_offer_the_documented_flags",
    "python tools/bench_servo.py --quick": "test_benchmarks_offer_the_documented_flags",
    "python tools/bench_servo.py --poll-compare 5 --poll-modes thread,process":
        "test_benchmarks_offer_the_documented_flags",
    "python tools/bench_api.py --quick": "test_benchmarks_offer_the_documented_flags",
    "python tools/bench_cli.py --rounds 5 --seconds 6": "test_benchmarks_offer_the_documented_flags",
    "python tools/bench_import.py --runs 15": "test_benchmarks_offer_the_documented_flags",
    "python tools/bench_protocol.py --quick": "test_benchmarks_offer_the_documented_flags "
                                              "(and tests/test_bench_protocol.py runs it shortened)",
    "python tools/bench_openhaptics.py --seconds 5": "test_benchmarks_offer_the_documented_flags",
    "python tools/bench_teleop.py --quick": "test_benchmarks_offer_the_documented_flags",
    "python tools/bench_teleop_cli.py sessions": "test_benchmarks_offer_the_documented_flags",
    "python tools/bench_teleop_cli.py flood": "test_benchmarks_offer_the_documented_flags",
    "python tools/vm_floor.py --seconds 10 --cpu 1": "test_benchmarks_offer_the_documented_flags",
    "python tools/bench_zenoh.py --seconds 60": "test_benchmarks_offer_the_documented_flags",
}

#: not run here, and why
EXCLUDED = {
    "pip install -e '.[test]' && python -m pytest -q -n auto": "this suite itself (.ci/run runs it)",
    'export HAPTICBRIDGE_TELEOP_KEY=$(python -c "import secrets; print(secrets.token_hex(32))")':
        "a shell variable for the leader/follower pair below",
    "hapticbridge teleop follower mock:// --listen 127.0.0.1:47000 --clutch-button 0":
        "two long-running processes in two shells; tests/test_teleop_cli.py runs a leader and a "
        "follower over UDP",
    'hapticbridge teleop leader "mock://?hand=circle" --peer 127.0.0.1:47000':
        "see the follower",
    "hapticbridge serve mock:// --listen tcp/127.0.0.1:7447":
        "a long-running server on a fixed port; tests/test_cli_serve.py runs it on a free port with "
        "--seconds and subscribes to it with the plain zenoh API",
}

#: code blocks that are not run here, by their first line
EXCLUDED_BLOCKS = {
    "# test_my_floor.py — run with: python -m pytest test_my_floor.py":
        "run (and shown to be able to fail) by tests/test_pytest_plugin.py::"
        "test_the_readme_example_passes",
    "x = cos θ1 · r,  y = sin θ1 · r,  z = l1 + l2·sin θ2 − l3·cos θ3,  r = l2·cos θ2 + l3·sin θ3":
        "a formula, not code",
    "p_base = (l2 + z_hd/1000, x_hd/1000, l1 − l3 + y_hd/1000)      kin.vendor_position_mm_to_base":
        "formulas and the functions that compute them",
}

#: Python blocks that use names the prose defines: what they are given first
PRELUDES = {
    "from hapticbridge import stylus": "q, gimbal = [0.0, 0.26, 0.35], [6.283, 0.0, 0.0]",
}


# -- reading the README -------------------------------------------------------------------------
def _blocks(text: str) -> list[tuple[int, str, list[str]]]:
    """(line number, "indented" or the fence's language, lines) of every code block."""
    lines = text.splitlines()
    out, i, prev_blank = [], 0, True
    while i < len(lines):
        ln = lines[i]
        if ln.startswith("```"):
            j = i + 1
            while j < len(lines) and not lines[j].startswith("```"):
                j += 1
            out.append((i + 1, ln[3:].strip() or "text", lines[i + 1:j]))
            i, prev_blank = j + 1, False
            continue
        if prev_blank and ln.startswith("    ") and ln.strip():
            j = i
            while j < len(lines) and (lines[j].startswith("    ") or not lines[j].strip()):
                j += 1
            body = [b[4:] for b in lines[i:j]]
            while body and not body[-1].strip():
                body.pop()
            out.append((i + 1, "indented", body))
            i, prev_blank = j, True
            continue
        prev_blank = not ln.strip()
        i += 1
    return out


def _command(line: str) -> str:
    """A shell line without its trailing comment."""
    return re.sub(r"\s+#(\s.*)?$", "", line.strip()).strip()


def _is_shell(line: str) -> bool:
    return line.strip().startswith(SHELL_PREFIXES)


def _readme() -> str:
    return README.read_text(encoding="utf-8")


def _shell_lines(text: str) -> dict[str, str]:
    """Every shell command of the README (code blocks and inline `python tools/…` spans):
    command → the whole line (with its comment)."""
    found = {}
    for _, _, body in _blocks(text):
        for ln in body:
            if _is_shell(ln):
                found.setdefault(_command(ln), ln.strip())
    for m in re.finditer(r"`(python tools/[^`]+)`", text):
        line = " ".join(m.group(1).split())
        found.setdefault(line, line)
    return found


def _python_blocks(text: str) -> list[tuple[int, str]]:
    """(line number, code) of every block holding Python (shell lines left out)."""
    out = []
    for n, _, body in _blocks(text):
        code = [ln for ln in body if not _is_shell(ln)]
        if not any(ln.strip() and not ln.strip().startswith("#") for ln in code):
            continue            # a shell block: its comments are left
        out.append((n, "\n".join(code)))
    return out


def _first_line(code: str) -> str:
    return next(ln for ln in code.splitlines() if ln.strip()).strip()


def _drift(text: str) -> list[str]:
    """What of ``text`` (a README) this file neither runs nor excludes, and what it lists that
    ``text`` no longer has."""
    problems = []
    commands = _shell_lines(text)
    new = [c for c in commands if c not in RUN and c not in EXCLUDED]
    if new:
        problems.append("README commands neither run nor excluded by tests/test_readme.py (add each "
                        "to RUN with the test that runs it, or to EXCLUDED with the reason): "
                        + "; ".join(new))
    gone = [c for c in (*RUN, *EXCLUDED) if c not in commands]
    if gone:
        problems.append(f"tests/test_readme.py lists commands the README no longer has: {gone}")
    blocks = {_first_line(code): code for _, code in _python_blocks(text)}
    unparsed = [first for first, code in blocks.items() if first not in EXCLUDED_BLOCKS and not _parses(code)]
    if unparsed:
        problems.append(f"README code blocks neither Python nor in EXCLUDED_BLOCKS: {unparsed}")
    gone = [b for b in (*EXCLUDED_BLOCKS, *PRELUDES) if b not in blocks]
    if gone:
        problems.append(f"tests/test_readme.py lists code blocks the README no longer has: {gone}")
    return problems


def test_every_readme_command_and_block_is_run_or_excluded():
    assert _drift(_readme()) == []
    for command, note in RUN.items():           # each names the test (or fixture) that runs it
        assert re.match(r"\w+", note).group() in globals(), (command, note)


def test_ci_runs_the_readme_test_command():
    """.ci/run installs the test extra and runs the README's test command, word for word."""
    command = next(c for c in EXCLUDED if "python -m pytest" in c)
    install, run = (part.strip() for part in command.split("&&"))
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert run in ci, f".ci/run does not run the README's test command `{run}`"
    assert any(ln.strip().endswith(install.split(None, 2)[-1]) for ln in ci if "pip install" in ln)


def test_a_new_command_or_block_is_caught():
    text = _readme()
    for added, named in (("\n\n    hapticbridge frobnicate --now   # new\n", "hapticbridge frobnicate --now"),
                         ("\nSee `python tools/bench_new.py --fast`.\n", "python tools/bench_new.py --fast"),
                         ("\n\n    F = k · x   (Hooke)\n", "F = k · x   (Hooke)")):
        problems = _drift(text + added)
        assert problems and named in problems[0], (added, problems)
    first = next(iter(RUN))
    assert first in _drift(text.replace(first, "hapticbridge gone"))[-1]


def _parses(code: str) -> bool:
    try:
        ast.parse(code)
        return True
    except SyntaxError:
        return False


# -- running ----------------------------------------------------------------------------------
def _argv(command: str) -> list[str]:
    """A README command as argv for this interpreter (``hapticbridge`` → ``python -m hapticbridge``)."""
    words = shlex.split(command)
    if words[0] == "hapticbridge":
        return [sys.executable, "-m", "hapticbridge", *words[1:]]
    if words[0] == "python":
        return [sys.executable, *(str(ROOT / w) if w.startswith("tools/") else w for w in words[1:])]
    raise AssertionError(f"not a command this test runs: {command}")


def _run(argv: list[str], cwd: Path, rc: int = 0) -> subprocess.CompletedProcess:
    proc = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=TIMEOUT,
                          stdin=subprocess.DEVNULL)
    shown = " ".join(argv[2:] if argv[1:2] == ["-m"] else argv[1:])
    assert proc.returncode == rc, (f"`{shown}` exited {proc.returncode}, expected {rc}\n"
                                   f"stdout: {proc.stdout[-2000:]}\nstderr: {proc.stderr[-2000:]}")
    assert "Traceback" not in proc.stderr, f"`{shown}` printed a traceback:\n{proc.stderr[-3000:]}"
    return proc


def _hb(command: str, cwd: Path, rc: int = 0, **replace: str) -> subprocess.CompletedProcess:
    """Run a README command; ``replace`` maps a part of it to its shortened form."""
    assert command in RUN, command
    for old, new in replace.items():
        assert old in command, (old, command)
        command = command.replace(old, new)
    return _run(_argv(command), cwd, rc)


_PY_BLOCKS = [(n, code) for n, code in _python_blocks(_readme()) if _first_line(code) not in EXCLUDED_BLOCKS]


@pytest.mark.slow
@pytest.mark.parametrize("code", [c for _, c in _PY_BLOCKS], ids=[f"line{n}" for n, _ in _PY_BLOCKS])
def test_python_block_runs(code, tmp_path):
    prelude = PRELUDES.get(_first_line(code), "")
    script = tmp_path / "snippet.py"
    script.write_text(prelude + "\n" + code + "\n", encoding="utf-8")
    proc = _run([sys.executable, str(script)], tmp_path)
    if "dev.servo_cp(target)" in code:          # the API block: "< 0.001: settled within 1 mm"
        settled = float(proc.stdout.splitlines()[1])
        assert settled < 0.001, proc.stdout


@pytest.mark.slow
def test_the_demo(tmp_path):
    out = _hb("pip install . && hapticbridge demo", tmp_path,
              **{"pip install . && hapticbridge demo": "hapticbridge demo --lockstep --seconds 0.5"})
    assert re.search(r"demo: 0\.50* s of device time", out.stdout), out.stdout
    assert "deepest penetration" in out.stdout and "no fault" in out.stdout
    assert (tmp_path / "hapticbridge-demo.mcap").stat().st_size > 0
    assert (tmp_path / "hapticbridge-demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_kinematics_from_the_shell(tmp_path):
    from hapticbridge import kinematics as kin
    x, y, z = kin.fk([0.1, 0.4, 0.9])
    out = _hb("hapticbridge fk 0.1 0.4 0.9", tmp_path).stdout
    assert f"x={x:+.6f}  y={y:+.6f}  z={z:+.6f} m" in out and "within joint limits: yes" in out
    out = _hb("hapticbridge ik 180 -15 80 --mm", tmp_path).stdout
    assert "x=+0.180000  y=-0.015000  z=+0.080000 m" in out
    res = json.loads(_hb("hapticbridge ik 0.4 0 0.1 --clamp --json", tmp_path).stdout)
    assert res["clamped"] is True and res["target_m"] == [0.4, 0.0, 0.1]
    reach = kin.OMNI.l2 + kin.OMNI.l3
    p = res["position_m"]
    assert abs(((p[0] ** 2 + p[1] ** 2 + (p[2] - kin.OMNI.l1) ** 2) ** 0.5) - reach) < 1e-9
    out = _hb("hapticbridge fk 0 15 20 --deg --gimbal 360 0 0", tmp_path).stdout
    assert "stylus     q = (x, y, z, w)" in out and "pen " in out


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """The README's `record` command, shortened: a folder holding session.mcap."""
    d = tmp_path_factory.mktemp("readme-recording")
    out = _hb("hapticbridge record mock:// -o session.mcap --seconds 30 --live", d,
              **{"mock://": "mock://?realtime=0", "--seconds 30": "--seconds 0.5",
                 "--live": "--live --live-port 0"})
    assert "wrote session.mcap: 500 ticks, 0 dropped" in out.stdout + out.stderr
    return d


def test_record(recording):
    from hapticbridge import record
    assert len(record.load(recording / "session.mcap")) == 500


@pytest.mark.slow
def test_plot(recording):
    _hb("hapticbridge plot session.mcap -o session.png", recording)
    assert (recording / "session.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _readme_columns(text: str) -> set[str]:
    """The export columns the README lists (``raw1..3`` → raw1 raw2 raw3, ``qd1_rad_s..`` → 1 to 3,
    ``vx_m_s..`` → x, y, z)."""
    part = text.split("Export columns", 1)[1].split("SI units", 1)[0]
    names = set()
    for span in re.findall(r"`([^`]+)`", part):
        for tok in span.split():
            if tok.startswith("-"):
                continue
            if ".." not in tok:
                names.add(tok)
                continue
            first, last = tok.split("..")
            m = re.fullmatch(r"(\D+)(\d)(.*)", first)
            if m is None:               # vx_m_s.. → vx_m_s vy_m_s vz_m_s
                names.update(first.replace("x", c, 1) for c in "xyz")
                continue
            end = re.search(r"\d", last)
            for k in range(int(m.group(2)), (int(end.group()) if end else 3) + 1):
                names.add(f"{m.group(1)}{k}{m.group(3)}")
    return names


@pytest.mark.slow
def test_export(recording):
    _hb("hapticbridge export session.mcap --csv session.csv [--smooth]", recording,
        **{"[--smooth]": "--smooth"})
    with open(recording / "session.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert len(rows) == 1 + 500
    assert set(rows[0]) == _readme_columns(_readme()), "the CSV's columns are not the README's"
    _hb("hapticbridge export session.mcap --csv session.csv [--smooth]", recording,
        **{"--csv session.csv [--smooth]": "--npz session.npz"})
    import numpy as np
    with np.load(recording / "session.npz") as z:
        assert len(z["t_s"]) == 500


@pytest.mark.slow
def test_replay_through_the_pipeline(recording):
    # the README: "run stops at the end of the recording, says "end of the recording …", exit code 0"
    out = _hb('hapticbridge run "replay:session.mcap?realtime=0" --seconds 30', recording, rc=0)
    assert "end of the recording" in out.stdout + out.stderr


class _Background:
    """A long-running README command (an emulator): its first line, then Ctrl-C."""

    def __init__(self, command: str, cwd: Path) -> None:
        assert command in RUN, command
        self.proc = subprocess.Popen(_argv(command), cwd=cwd, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def first_line(self) -> str:
        try:
            line = self.lines.get(timeout=TIMEOUT)
        except queue.Empty:
            line = None
        assert line, f"no first line; stderr: {self.stop()[1][-2000:]}"
        return line.strip()

    def stop(self) -> tuple[int, str]:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)      # Ctrl-C
        try:
            rc = self.proc.wait(TIMEOUT)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        return rc, self.proc.stderr.read()

    def __enter__(self) -> "_Background":
        return self

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.proc.stdout.close()
        self.proc.stderr.close()


@pytest.mark.slow
def test_emulator_on_a_pty(tmp_path):
    with _Background("hapticbridge emulate pty --hand circle", tmp_path) as emu:
        url = emu.first_line()
        assert re.fullmatch(r"serial:/dev/pts/\d+", url), url
        # the README's loaded-machine options (100 ms, 0.25 s) trip, rightly, when a loaded CI
        # machine stalls a process longer (170 ms seen beside a burner and a parallel suite):
        # this test is about the command, so it gives the stalls room
        out = _hb("hapticbridge run serial:/dev/pts/N --seconds 5", tmp_path,
                  **{"serial:/dev/pts/N": f"{url}?watchdog_ms=1000&link_timeout=1",
                     "--seconds 5": "--seconds 0.5"})
        assert "run:" in out.stdout and "FAULT" not in out.stdout
        rc, err = emu.stop()
        assert rc == 0 and "Traceback" not in err, err


@pytest.mark.slow
def test_emulator_on_tcp(tmp_path):
    with _Background("hapticbridge emulate tcp:127.0.0.1:0", tmp_path) as emu:
        url = emu.first_line()
        assert re.fullmatch(r"serial:socket://127\.0\.0\.1:\d+", url), url
        out = _run([sys.executable, "-m", "hapticbridge", "info", "--json",
                    f"{url}?watchdog_ms=100&link_timeout=0.25"], tmp_path)
        assert json.loads(out.stdout)["info"]["transport"] == "serial"
        rc, err = emu.stop()
        assert rc == 0 and "Traceback" not in err, err


@pytest.mark.slow
def test_teleop_demo(tmp_path):
    cmd = "hapticbridge teleop demo [--delay 200] [--no-passivity] [--jitter 5 --loss 0.05] [--json]"
    out = _hb(cmd, tmp_path, **{"demo [": "demo --seconds 1.5 [", "[": "", "]": ""})
    res = json.loads(out.stdout)
    assert res["round_trip_delay_ms"] == 200 and res["passivity"] is False
    assert res["seconds"] > 1.4


@pytest.mark.slow
def test_benchmarks_offer_the_documented_flags(tmp_path):
    lines = _shell_lines(_readme())
    procs = {}
    for command, line in lines.items():
        if command.startswith("python tools/") and command in RUN:
            procs[command] = (set(re.findall(r"(?<![\w-])--[a-z][\w-]*", line)),
                              subprocess.Popen(_argv(" ".join(command.split()[:2]) + " --help"),
                                               cwd=tmp_path, text=True,
                                               stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                               stdin=subprocess.DEVNULL))
    assert procs
    for command, (flags, proc) in procs.items():
        out, err = proc.communicate(timeout=TIMEOUT)
        assert proc.returncode == 0, f"{command.split()[1]} --help: {err[-2000:]}"
        missing = [f for f in flags if f not in out]
        assert not missing, f"{command.split()[1]} does not offer {missing} (README: `{lines[command]}`)"


# -- the command table ------------------------------------------------------------------------
def _table_commands(text: str) -> dict[tuple[str, ...], set[str]]:
    """Command path → the flags its row names, from the README's "Command line" table."""
    section = text.split("## Command line", 1)[1].split("\n\n", 2)[1]
    out: dict[tuple[str, ...], set[str]] = {}
    for row in section.splitlines():
        cells = [c.strip() for c in row.strip().strip("|").split("|")]
        if len(cells) < 2 or not cells[0].startswith("`hapticbridge"):
            continue
        flags = set(re.findall(r"`(--[\w-]+)`", cells[1]))
        path: list[str] = []
        for k, piece in enumerate(cells[0].replace("`", "").split(" / ")):
            words = [w for w in piece.split() if w != "hapticbridge" and w.islower() and w.isalpha()]
            path = words if k == 0 else path[:-len(words)] + words
            out[tuple(path)] = flags
    return out


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:  # noqa: SLF001 - argparse keeps its subparsers here
        if isinstance(action, argparse._SubParsersAction):  # noqa: SLF001
            return dict(action.choices)
    return {}


def test_the_command_table_is_the_cli(capsys):
    from hapticbridge.cli import build_parser
    table = _table_commands(_readme())
    parser = build_parser()
    cli = {(name,): sub for name, sub in _subcommands(parser).items()}
    for (name,), sub in list(cli.items()):
        for role, p in _subcommands(sub).items():
            cli[(name, role)] = p
    listed = {path[:1] for path in table} | set(table)
    assert set(cli) <= listed, f"subcommands the README's table leaves out: {sorted(set(cli) - listed)}"
    assert set(table) <= set(cli), f"the README's table names unknown commands: {set(table) - set(cli)}"
    for path, flags in table.items():
        with pytest.raises(SystemExit) as ei:
            build_parser().parse_args([*path, "--help"])
        assert ei.value.code == 0
        helptext = capsys.readouterr().out
        missing = [f for f in flags if f not in helptext]
        assert not missing, f"`hapticbridge {' '.join(path)} --help` does not offer {missing}"
