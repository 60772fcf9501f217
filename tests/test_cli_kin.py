"""`hapticbridge fk` and `hapticbridge ik`."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from hapticbridge import kinematics as kin
from hapticbridge.cli import main
from hapticbridge.model import TOUCH


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_fk_json_in_radians_and_degrees(capsys):
    code, out, _ = run(capsys, "fk", "0.1", "0.5", "0.9", "--json")
    assert code == 0
    rep = json.loads(out)
    assert np.allclose(rep["position_m"], kin.fk([0.1, 0.5, 0.9]))
    assert np.allclose(rep["position_mm"], kin.fk([0.1, 0.5, 0.9]) * 1000)
    assert rep["within_limits"] is True
    code, out, _ = run(capsys, "fk", "-10", "20", "45", "--deg", "--json")
    rep = json.loads(out)
    assert np.allclose(rep["q_rad"], np.radians([-10, 20, 45]))
    assert np.allclose(rep["position_m"], kin.fk(np.radians([-10, 20, 45])))


def test_fk_human_output(capsys):
    code, out, _ = run(capsys, "fk", "0", "0", "0")
    assert code == 0
    assert "x=+0.135000" in out and "z=+0.000000 m" in out and "OMNI" in out
    code, out, _ = run(capsys, "fk", "0", "1.5", "0")  # relative elbow −1.5 rad: outside
    assert "NO" in out


def test_ik_round_trip_json_and_mm(capsys):
    p = kin.fk([0.2, 0.4, 0.8])
    code, out, _ = run(capsys, "ik", *(f"{v * 1000:.9f}" for v in p), "--mm", "--json")
    assert code == 0
    rep = json.loads(out)
    assert np.allclose(rep["q_rad"], [0.2, 0.4, 0.8], atol=1e-9)
    assert rep["branch"] == "elbow_up" and rep["clamped"] is False
    code, out, _ = run(capsys, "ik", *(f"{v:.12f}" for v in p), "--branch", "elbow_down", "--json")
    rep = json.loads(out)
    assert math.cos(rep["q_rad"][2] - rep["q_rad"][1]) < 0
    assert np.allclose(kin.fk(rep["q_rad"]), p, atol=1e-9)


def test_ik_unreachable_exit_code_and_clamp(capsys):
    code, out, err = run(capsys, "ik", "0.5", "0", "0.135")
    assert code == 1 and "unreachable" in err and "0.27" in err
    code, out, _ = run(capsys, "ik", "0.5", "0", "0.135", "--json")
    assert code == 1 and json.loads(out)["error"] == "unreachable"
    code, out, _ = run(capsys, "ik", "0.5", "0", "0.135", "--clamp", "--json")
    rep = json.loads(out)
    assert code == 0 and rep["clamped"] is True
    assert np.allclose(rep["position_m"], [0.27, 0.0, 0.135], atol=1e-9)
    code, out, _ = run(capsys, "ik", "0.5", "0", "0.135", "--clamp")
    assert "projected" in out


def test_bad_numbers(capsys):
    code, _, err = run(capsys, "fk", "nan", "0", "0")
    assert code == 2 and "finite" in err
    code, _, err = run(capsys, "ik", "0.1", "inf", "0")
    assert code == 2 and "finite" in err
    with pytest.raises(SystemExit):
        main(["fk", "zero", "0", "0"])
    capsys.readouterr()


def test_model_option(capsys):
    code, out, _ = run(capsys, "fk", "0", "0", "0", "--model", "touch", "--json")
    assert json.loads(out)["model"] == TOUCH.name


@pytest.mark.slow
def test_the_module_entry_point_runs():
    res = subprocess.run([sys.executable, "-m", "hapticbridge", "ik", "0.15", "0.02", "0.05", "--json"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert np.allclose(kin.fk(json.loads(res.stdout)["q_rad"]), [0.15, 0.02, 0.05], atol=1e-9)


def test_vendor_inputs(capsys):
    """--vendor: OpenHaptics joint angles for fk, an HD position (mm) for ik."""
    code, out, _ = run(capsys, "fk", "0.1", "0.2", "0.3", "--vendor", "--json")
    rep = json.loads(out)
    assert code == 0 and np.allclose(rep["q_rad"], [-0.1, 0.2, 0.3])
    assert np.allclose(rep["vendor_joints_rad"], [0.1, 0.2, 0.3])
    assert np.allclose(rep["position_m"], kin.fk(kin.vendor_joints_to_model(0.1, 0.2, 0.3)))
    code, out, _ = run(capsys, "ik", *(f"{v:.9f}" for v in rep["vendor_position_mm"]), "--vendor", "--json")
    back = json.loads(out)
    assert code == 0 and np.allclose(back["vendor_joints_rad"], [0.1, 0.2, 0.3], atol=1e-9)
    code, out, _ = run(capsys, "ik", "0", "0", "0", "--vendor", "--json")  # the vendor origin: home
    assert np.allclose(json.loads(out)["q_rad"], [0.0, 0.0, 0.0], atol=1e-12)


def test_ik_limits_flag(capsys):
    p = kin.fk([1.3, 0.5, 0.9])  # reachable, but the waist is beyond its range
    code, out, _ = run(capsys, "ik", *(f"{v:.12f}" for v in p), "--json")
    assert code == 0 and json.loads(out)["within_limits"] is False
    code, _, err = run(capsys, "ik", *(f"{v:.12f}" for v in p), "--limits")
    assert code == 1 and "joint limits" in err and "waist" in err
