"""The emulator in a child process, and the child's side: ``hapticbridge emulate``.

:class:`EmulatorProcess` starts ``python -m hapticbridge emulate URL --control``
and drives it with JSON lines over the child's stdin/stdout
(``{"inject": "drop", "n": 5}``, ``{"status": true}``); :func:`serve_forever`
is that command: it runs an :class:`~hapticbridge.sim.emulator.Emulator`,
prints its URL first and answers the JSON lines.
"""
from __future__ import annotations

import json
import select
import subprocess
import sys
import threading
import time
from typing import IO, Any, Callable, Optional

from .. import protocol as P
from ..errors import TransportError

__all__ = ["EmulatorProcess", "serve_forever"]


class EmulatorProcess:
    """``python -m hapticbridge emulate URL --control`` as a child process.

    Same ``url``, ``inject``, ``status`` and ``close`` as :class:`Emulator`;
    commands travel as JSON lines over the child's stdin/stdout.
    """

    def __init__(self, url: str = "pty", *, model: str = "omni", seed: int = 0,
                 rate_hz: int = P.DEFAULT_RATE_HZ, watchdog_ms: float = P.DEFAULT_WATCHDOG_US / 1000,
                 spin_us: int = 100, rt: bool = False, hand: str = "none",
                 start_timeout: float = 20.0) -> None:
        cmd = [sys.executable, "-m", "hapticbridge", "emulate", url, "--control",
               "--model", str(model), "--seed", str(seed), "--rate", str(rate_hz),
               "--watchdog-ms", str(watchdog_ms), "--spin-us", str(spin_us),
               "--hand", str(hand)] + (["--rt"] if rt else [])
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, bufsize=1)
        assert self.proc.stdin is not None and self.proc.stdout is not None   # PIPE gives both
        self._stdin: IO[str] = self.proc.stdin
        self._stdout: IO[str] = self.proc.stdout
        self._lock = threading.Lock()
        first = self._readline(start_timeout)
        if not first or not (first.startswith("serial:") or first.startswith("can:")):
            err = ""
            try:
                self.proc.kill()
                err = self.proc.communicate(timeout=5)[1]
            except Exception:  # noqa: BLE001
                pass
            raise TransportError(f"the emulator did not start ({first!r}): {err.strip()[-800:]}")
        self.url = first.strip()

    def _readline(self, timeout: float) -> str:
        ready, _, _ = select.select([self._stdout], [], [], timeout)
        if not ready:
            return ""
        return self._stdout.readline()

    def _call(self, req: dict[str, Any], timeout: float = 10.0) -> dict[str, Any]:
        with self._lock:
            if self.proc.poll() is not None:
                raise TransportError(f"the emulator process exited (code {self.proc.returncode})")
            self._stdin.write(json.dumps(req) + "\n")
            self._stdin.flush()
            line = self._readline(timeout)
        if not line:
            raise TransportError("the emulator process did not answer")
        reply: dict[str, Any] = json.loads(line)
        if "error" in reply:
            raise ValueError(reply["error"])
        return reply

    def inject(self, kind: str, **params: Any) -> None:
        """See :meth:`Emulator.inject`."""
        self._call({"inject": kind, **params})

    def status(self) -> dict[str, Any]:
        """See :meth:`Emulator.status`."""
        return self._call({"status": True})

    def close(self) -> None:
        """End the child (stdin closing ends it; killed after 5 s) and close its pipes."""
        if self.proc.poll() is None:
            try:
                self._stdin.close()
            except OSError:
                pass
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        for f in (self.proc.stdout, self.proc.stderr):
            if f:
                f.close()

    def __enter__(self) -> "EmulatorProcess":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve_forever(url: str, *, control: bool = False, seconds: Optional[float] = None,
                  print_fn: Callable[[str], None] = print, **options: Any) -> int:
    """The ``hapticbridge emulate`` command: print the URL first, then serve.

    With ``control``, JSON lines on stdin drive it (``{"inject": "drop", "n": 5}``,
    ``{"status": true}``); stdin closing ends it.
    """
    from .emulator import Emulator     # the child's side only: the parent needs no firmware
    emu = Emulator(url, **options)
    try:
        print_fn(emu.url)
        sys.stdout.flush()
        deadline = None if seconds is None else time.monotonic() + seconds
        if control:
            for line in sys.stdin:
                line = line.strip()
                if not line:
                    continue
                try:
                    req = json.loads(line)
                    if "status" in req:
                        reply = emu.status()
                    else:
                        kind = req.pop("inject")
                        emu.inject(kind, **req)
                        reply = {"ok": True}
                except Exception as exc:  # noqa: BLE001 - report, keep serving
                    reply = {"error": f"{type(exc).__name__}: {exc}"}
                print_fn(json.dumps(reply))
                sys.stdout.flush()
                if deadline is not None and time.monotonic() > deadline:
                    break
        else:
            while deadline is None or time.monotonic() < deadline:
                time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        emu.close()
    return 0
