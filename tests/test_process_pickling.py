"""Process mode sends on_tick functions to the servo process by value (cloudpickle): a user's
script needs no __main__ guard and no module of its own, as the README says."""
from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.slow   # a script in a child interpreter

SCRIPT = textwrap.dedent('''
    import math
    import threading

    import hapticbridge as hb

    LIFT = 0.25                        # N, a module global the function reads

    def lift(view):                    # module level of the script itself (__main__)
        return (0.0, 0.0, LIFT * math.cos(0.0))

    def make_push(fx):
        def push(view):                # a closure over fx
            return (fx, 0.0, 0.0)
        return push

    def show(label, st):
        print(label, " ".join(f"{x:.6f}" for x in st.force), flush=True)

    with hb.open("mock://?realtime=0&hand=none", process=True) as dev:
        for label, fn in (("module", lift), ("lambda", lambda v: (0.0, -0.15, 0.0)),
                          ("closure", make_push(0.35))):
            dev.on_tick(fn)
            show(label, dev.run(0.01))
        lock = threading.Lock()

        def guarded(view):             # holds a lock: cannot leave this process
            with lock:
                return None

        def calls_the_device(view):    # the global dev: cannot go to its own servo process
            return dev.measured_cf()

        for fn in (guarded, calls_the_device):
            try:
                dev.on_tick(fn)
            except hb.CommandError as exc:
                print("refused", exc, flush=True)
        show("after", dev.run(0.01))   # the closure still runs: a refused command changes nothing
''')


def test_a_script_without_main_guard_sends_functions_lambdas_and_closures(tmp_path):
    script = tmp_path / "my_app.py"
    script.write_text(SCRIPT)
    proc = subprocess.run([sys.executable, "my_app.py"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    forces = {ln.split()[0]: [float(x) for x in ln.split()[1:]] for ln in lines if not ln.startswith("refused")}
    assert forces["module"] == [0.0, 0.0, 0.25]
    assert forces["lambda"] == [0.0, -0.15, 0.0]
    assert forces["closure"] == [0.35, 0.0, 0.0]
    assert forces["after"] == [0.35, 0.0, 0.0]
    refused = [ln for ln in lines if ln.startswith("refused")]
    assert len(refused) == 2, proc.stdout
    assert "guarded cannot be sent to the servo process" in refused[0] and "lock" in refused[0]
    assert "calls_the_device cannot be sent" in refused[1] and "the device itself" in refused[1]
    assert "Traceback" not in proc.stderr
