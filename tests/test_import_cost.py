"""What opening a device imports: no scipy/filterpy/matplotlib for the default estimator.

Import *time* is a benchmark (tools/bench_import.py); these tests only check
which heavy modules got loaded, in fresh interpreters, which does not move with
machine load.
"""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow   # every test here starts a fresh interpreter

#: heavy modules none of which ``hb.open('mock://')`` or ``info mock://`` needs
HEAVY = ("scipy", "filterpy", "matplotlib", "mcap", "foxglove", "cryptography", "serial", "can")


def _run(code: str) -> list:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_opening_a_mock_device_imports_no_scipy_filterpy_or_matplotlib():
    loaded = _run("import hapticbridge as hb; d = hb.open('mock://?realtime=0'); d.close(); "
                  "import sys, json; "
                  "print(json.dumps(sorted(m for m in ('scipy','filterpy','matplotlib') "
                  "if m in sys.modules)))")
    assert loaded == []


def test_info_mock_imports_no_heavy_module():
    loaded = _run("import contextlib, io, json, sys\n"
                  "from hapticbridge.cli import main\n"
                  "with contextlib.redirect_stdout(io.StringIO()):\n"
                  "    rc = main(['info', 'mock://'])\n"
                  "assert rc == 0, rc\n"
                  f"print(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))")
    assert loaded == []


def test_filterpy_mode_imports_filterpy_when_asked():
    loaded = _run("import sys, json\n"
                  "from hapticbridge.estimation import JointEstimator\n"
                  "before = 'filterpy' in sys.modules\n"
                  "est = JointEstimator(mode='filterpy')\n"
                  "est.update(0.1, 0.2, 0.3); est.update(0.1, 0.2, 0.3, dt=0.002)\n"
                  "assert est.filters is not None and len(est.filters) == 3\n"
                  "print(json.dumps([before, 'filterpy' in sys.modules, est.q]))")
    before, after, q = loaded
    assert before is False and after is True
    assert q == pytest.approx([0.1, 0.2, 0.3])


def test_bench_import_reports_json_and_the_heavy_modules():
    """tools/bench_import.py runs (one round) and says which heavy modules each case loaded;
    its timings are figures, not asserted."""
    import pathlib
    root = pathlib.Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, str(root / "tools" / "bench_import.py"), "--runs", "1",
                        "--warmup", "0", "--ref-src", str(root / "src")],   # this tree as its own ref
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    report = json.loads(p.stdout)
    assert set(report["cases"]) == {"baseline", "import", "open-mock", "cli-info",
                                    "ref-import", "ref-open-mock", "ref-cli-info"}
    assert report["cli_info_excess_vs_ref"] > 0
    for case in report["cases"].values():
        assert case["median_s"] > 0 and len(case["samples_s"]) == 1
        assert case["heavy_loaded"] == []
    assert "hapticbridge" in report["cases"]["cli-info"]["slowest_top_level_us"]   # parsed
    assert "cli-info" in p.stderr and "target" in p.stderr
