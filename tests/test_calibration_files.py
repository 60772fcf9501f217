"""Calibration files (hapticbridge.calibration.files): JSON and TOML read the same, layer over the
defaults, and every malformed or hostile file is a CalibrationError naming the file and the key."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from hapticbridge import calibration
from hapticbridge.calibration import Calibration, CalibrationError, load_calibration_file
from hapticbridge.model import OMNI
from test_calibration import UnitsOnly

RES = 2 * math.pi / OMNI.counts_per_rev

# -- files ----------------------------------------------------------------------------------
TOML = """
device = "lab omni 3"
[joints]
offsets = [12, -7, 3]
signs = [1, 1, -1]
angle_offsets = [0.0, 0.01, 0.0]
[gimbal]
offsets = [2000, 2100, 2048]
[torque]
scales = [1500, 1500, 1500]
limits = [900, 900, 900]
"""


def test_json_and_toml_files_give_the_same_calibration(tmp_path):
    t = tmp_path / "omni.toml"
    t.write_text(TOML)
    data = load_calibration_file(t)
    j = tmp_path / "omni.json"
    j.write_text(json.dumps(data))
    tr = UnitsOnly("counts", "counts", "counts")
    a, b = Calibration.for_transport(tr, t), Calibration.for_transport(tr, j)
    assert a.params == b.params
    assert a.joints_to_q([12, -7, 3]) == pytest.approx((0.0, 0.01, 0.0))
    assert a.joints_to_q([13, -6, 4]) == pytest.approx((RES, 0.01 + RES, -RES))
    out = [0, 0, 0]
    a.torque_to_motor(1.0, 0.0, -0.01, out)
    assert out == [900, 0, -15]
    # the effective parameters save and load back unchanged
    saved = tmp_path / "saved.json"
    a.save(saved)
    c = Calibration.for_transport(tr, saved)
    assert c.params == a.params


def test_file_overrides_transport_defaults_which_override_unit_defaults(tmp_path):
    f = tmp_path / "cal.json"
    f.write_text(json.dumps({"joints": {"signs": [1, -1, 1]}}))
    tr = UnitsOnly("counts", "counts", "model_Nm", {"joints": {"signs": [-1, -1, -1], "offsets": [5, 5, 5]}})
    cal = Calibration.for_transport(tr, f)
    assert cal.params["joints"]["signs"] == [1.0, -1.0, 1.0]       # file
    assert cal.params["joints"]["offsets"] == [5.0, 5.0, 5.0]      # transport defaults
    assert cal.params["joints"]["scales"] == pytest.approx([RES] * 3)  # unit defaults


@pytest.mark.parametrize("content, key", [
    ('{"joints": {"sign": [1, 1, 1]}}', "joints.sign"),
    ('{"joints": {"signs": [1, 2, 1]}}', "joints.signs"),
    ('{"joints": {"offsets": [1, 2]}}', "joints.offsets"),
    ('{"joints": {"offsets": [1, "a", 2]}}', "joints.offsets"),
    ('{"torque": {"scales": [1, 0, 1]}}', "torque.scales"),
    ('{"gimbal": {"scales": [1, -1, 1]}}', "gimbal.scales"),
    ('{"joints": {"counts_per_rev": [15000, 15000, 0]}}', "joints.counts_per_rev"),
    ('{"joint": {}}', "joint"),
    ('{"joints": [1, 2, 3]}', "joints"),
    ('{"joint_units": "vendor_rad"}', "joint_units"),
])
def test_bad_files_name_the_file_and_the_key(tmp_path, content, key):
    f = tmp_path / "bad.json"
    f.write_text(content)
    with pytest.raises(CalibrationError) as err:
        Calibration.for_transport(UnitsOnly("counts", "counts", "model_Nm"), f)
    msg = str(err.value)
    assert str(f) in msg and key in msg


def test_unreadable_and_malformed_files_are_clear_errors(tmp_path):
    tr = UnitsOnly("counts", "counts", "model_Nm")
    with pytest.raises(CalibrationError, match="cannot read"):
        Calibration.for_transport(tr, tmp_path / "missing.toml")
    bad_json = tmp_path / "x.json"
    bad_json.write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        Calibration.for_transport(tr, bad_json)
    bad_toml = tmp_path / "x.toml"
    bad_toml.write_text("[joints\nsigns = [1, 1, 1]")
    with pytest.raises(CalibrationError, match="not valid TOML"):
        Calibration.for_transport(tr, bad_toml)


# -- hostile files: every malformed value is a CalibrationError naming the file and the key ------
BIG = "1" + "0" * 400            # beyond float range: float() raises OverflowError
HUGE = "1" + "0" * 5000          # beyond Python's int(str) limit (4300 digits): a bare ValueError
DEEP = "[" * 100_000 + "]" * 100_000   # RecursionError in either parser


@pytest.mark.parametrize("name, content, where", [
    ("big.json", '{"joints": {"offsets": [%s, 0, 0]}}' % BIG, "joints.offsets[0]"),
    ("big.toml", "[joints]\noffsets = [%s, 0, 0]\n" % BIG, "joints.offsets[0]"),
    ("bigscale.json", '{"torque": {"scales": [1, 1, -%s]}}' % BIG, "torque.scales[2]"),
    ("huge.json", '{"joints": {"offsets": [0, %s, 0]}}' % HUGE, "joints.offsets[1]"),
    ("huge.toml", "[joints]\noffsets = [0, 0,\n  %s]\n" % HUGE, "joints.offsets[2]"),
    ("huge_inline.toml", "gimbal = {scales = [%s, 1, 1]}\n" % HUGE, "gimbal.scales[0]"),
    ("hex.toml", "joints.offsets = [0x%s, 0, 0]\n" % ("f" * 5000), "joints.offsets[0]"),
    ("deep.json", DEEP, "line 1, column 33"),
    ("deep_key.json", '{"notes": %s}' % DEEP, "notes[0][0]"),
    ("deep.toml", "[joints]\noffsets = %s\n" % DEEP, "joints.offsets[0]"),
    ("deep_table.toml", "notes = " + "{a = " * 100_000 + "1" + "}" * 100_000, "notes.a.a"),
    ("dict.json", '{"joints": {"offsets": {"a": 1, "b": 2, "c": 3}}}', "joints.offsets"),
    ("twice.json", '{"joints": {"offsets": [1, 2, 3], "offsets": [4, 5, 6]}}', "offsets"),
    ("float.json", '{"joints": {"angle_offsets": [0, 1e300, 0]}}', "joints.angle_offsets[1]"),
    ("tiny.json", '{"gimbal": {"scales": [1, 5e-324, 1]}}', "gimbal.scales[1]"),
    ("inf.toml", "[joints]\noffsets = [0, -inf, 0]\n", "joints.offsets[1]"),
    ("nan.toml", "[torque]\nlimits = [1, 1, nan]\n", "torque.limits[2]"),
    ("bool.json", '{"joints": {"signs": [1, true, 1]}}', "joints.signs[1]"),
    ("units.json", '{"joint_units": ["counts"]}', "joint_units"),
    ("device.json", '{"device": {"name": 5}}', "device"),
    ("notes.toml", "notes = [1, 2]\n", "notes"),
])
def test_hostile_values_name_the_file_and_the_key(tmp_path, name, content, where):
    f = tmp_path / name
    f.write_text(content)
    with pytest.raises(CalibrationError) as err:
        Calibration.for_transport(UnitsOnly("counts", "counts", "model_Nm"), f)
    msg = str(err.value)
    assert str(f) in msg and where in msg, msg
    assert len(msg) < 400 + len(str(f))           # a megabyte value is not echoed back


def test_a_file_too_large_or_not_utf8_is_refused_unparsed(tmp_path):
    tr = UnitsOnly("counts", "counts", "model_Nm")
    big = tmp_path / "big.json"
    big.write_text('{"notes": "%s"}' % ("x" * (2 << 20)))
    with pytest.raises(CalibrationError, match="larger than"):
        Calibration.for_transport(tr, big)
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b'notes = "\xe9"\n')
    with pytest.raises(CalibrationError, match="UTF-8") as err:
        Calibration.for_transport(tr, latin)
    assert str(latin) in str(err.value)


def test_brackets_inside_strings_and_comments_are_not_nesting(tmp_path):
    tr = UnitsOnly("counts", "counts", "model_Nm")
    t = tmp_path / "ok.toml"
    t.write_text('notes = """%s"""\n[joints]  # %s\nsigns = [1, -1, 1]  # %s\n' % ("[" * 100, "{" * 100, "[" * 50))
    assert Calibration.for_transport(tr, t).params["joints"]["signs"] == [1.0, -1.0, 1.0]
    j = tmp_path / "ok.json"
    j.write_text('{"notes": "%s\\" [[", "joints": {"signs": [1, -1, 1]}}' % ("[" * 100))
    assert Calibration.for_transport(tr, j).params["joints"]["signs"] == [1.0, -1.0, 1.0]
    # metadata of the documented kinds is still accepted
    m = tmp_path / "meta.toml"
    m.write_text('device = "lab omni 3"\nserial = 12345\nnotes = ["zeroed in the inkwell"]\n')
    Calibration.for_transport(tr, m)


def test_only_sequences_are_triples():
    """A mapping or a set is no list of 3 numbers, even with 3 entries (a dict of int keys
    would otherwise give its keys, a set an arbitrary order)."""
    for bad in ({0: 5, 1: 6, 2: 7}, {5.0, 6.0, 7.0}, "567", b"567"):
        with pytest.raises(CalibrationError, match=r"joints\.offsets: expected a list of 3 numbers"):
            Calibration("counts", "counts", "model_Nm", params={"joints": {"offsets": bad}})
    cal = Calibration("counts", "counts", "model_Nm", params={"joints": {"offsets": (5, 6, np.float64(7))}})
    assert cal.params["joints"]["offsets"] == [5.0, 6.0, 7.0]


@pytest.mark.parametrize("name, content", [("deep.json", DEEP), ("deep.toml", "x = " + DEEP)])
def test_the_parsers_recursion_is_caught_even_past_the_depth_check(tmp_path, monkeypatch, name, content):
    from hapticbridge.calibration import files
    monkeypatch.setattr(files, "MAX_DEPTH", 10**9)            # the pre-check lets it through
    f = tmp_path / name
    f.write_text(content)
    with pytest.raises(CalibrationError) as err:
        Calibration.for_transport(UnitsOnly("counts", "counts", "model_Nm"), f)
    assert str(f) in str(err.value) and "RecursionError" in str(err.value)


# -- hostile shapes that cost time or memory -----------------------------------------------
# Each load runs in a child process with its address space capped (RLIMIT_AS) and a hang guard,
# so a regression fails the test instead of exhausting the test machine.
_CHILD = r'''
import resource, sys
resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))
from hapticbridge.calibration import CalibrationError, load_calibration_file
try:
    load_calibration_file(sys.argv[1])
    print("loaded")
except CalibrationError as exc:
    print("CalibrationError: " + str(exc))
'''
_PARTS = 100_000          # 200 KB of key, under the 1 MiB cap; tomllib needed > 3.5 GB for 30 000


def _load_in_child(path) -> str:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    try:
        r = subprocess.run([sys.executable, "-c", _CHILD, str(path)], capture_output=True, text=True,
                           timeout=60, env=env)
    except subprocess.TimeoutExpired:
        pytest.fail("loading the file hung (> 60 s)")
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout.strip()


@pytest.mark.slow
@pytest.mark.parametrize("name, content, where", [
    ("key.toml", "joints" + ".a" * _PARTS + " = 1\n", "line 1, column 1"),
    ("spaced.toml", "\n\njoints" + " . a" * _PARTS + " = 1\n", "line 3, column "),
    ("quoted.toml", "joints" + '."a"' * _PARTS + " = 1\n", "line 1, column "),
    ("header.toml", "[joints]\nsigns = [1, 1, 1]\n[joints" + ".a" * _PARTS + "]\n", "line 3, column "),
    ("array.toml", "[[joints" + ".a" * _PARTS + "]]\n", "line 1, column "),
    ("inline.toml", "joints = {offsets = [1, 2, 3], " + "a." * _PARTS + "a = 1}\n", "line 1, column 32"),
])
def test_a_dotted_key_of_100000_parts_is_refused_before_parsing(tmp_path, name, content, where):
    f = tmp_path / name
    f.write_text(content)
    out = _load_in_child(f)
    assert out.startswith("CalibrationError: ") and str(f) in out, out[:500]
    assert f"a dotted key of more than {calibration.MAX_DEPTH} parts" in out and where in out, out[:500]
    assert len(out) < 400 + len(str(f))


@pytest.mark.slow
@pytest.mark.parametrize("name, content", [
    # every quote opens a string that never closes: the pre-check tokenizer rescanned the rest
    # of the file from each quote (quadratic: minutes for 200 KB)
    ("escapes.json", '{"notes": ' + '"\\' * _PARTS),
    ("escapes.toml", "notes = " + '"\\' * _PARTS + "\n"),
    ("multiline.toml", 'notes = """' + '\n\\"""' * _PARTS),
    ("literal.toml", "notes = '''" + "\n'" * _PARTS),
])
def test_unterminated_strings_are_read_in_linear_time(tmp_path, name, content):
    f = tmp_path / name
    f.write_text(content)
    out = _load_in_child(f)
    assert out.startswith("CalibrationError: ") and str(f) in out, out[:500]


def test_dots_in_quoted_keys_strings_and_comments_are_not_key_parts(tmp_path):
    tomllib = pytest.importorskip("tomllib")
    tr = UnitsOnly("counts", "counts", "model_Nm")
    dots = "." * 1000
    f = tmp_path / "ok.toml"
    f.write_text(f'notes = ["{dots}", \'{dots}\', """{dots}\n{dots}""", \'\'\'{dots}\'\'\']  # {dots}\n'
                 f'joints.offsets = [1, 2, 3]\n"joints"."signs" = [1, -1, 1]  # a{dots}b\n'
                 f'gimbal = {{ "offsets" = [1, 2, 3], scales = [1, 1, 1] }}\n'
                 f'[ torque ]  # {dots}\nlimits = [1, 2, 3]\n')
    cal = Calibration.for_transport(tr, f)
    assert cal.params["joints"]["offsets"] == [1.0, 2.0, 3.0]
    assert cal.params["joints"]["signs"] == [1.0, -1.0, 1.0]
    assert cal.params["gimbal"]["offsets"] == [1.0, 2.0, 3.0]
    assert cal.params["torque"]["limits"] == [1.0, 2.0, 3.0]
    q = tmp_path / "quoted_key.toml"            # one quoted part full of dots is one part
    q.write_text(f'"a{dots}b" = 1\n[["c{dots}"]]\n')
    assert load_calibration_file(q) == {f"a{dots}b": 1, f"c{dots}": [{}]}
    n = calibration.MAX_DEPTH                   # exactly the limit is read (then judged by key)
    k = tmp_path / "limit.toml"
    k.write_text("x" + ".x" * (n - 1) + " = 1\n")
    assert load_calibration_file(k) == tomllib.loads(k.read_text())
    k.write_text("x" + ".x" * n + " = 1\n")
    with pytest.raises(CalibrationError, match=f"x.x.x.x.x.x…: a dotted key of more than {n} parts"):
        load_calibration_file(k)

