"""Fuzz: the calibration reader on mutated files.

Valid calibration files (JSON and TOML) are mutated — byte flips, truncations,
huge numbers, deep nesting, wrong types, NaN/inf, missing and unknown keys —
and loaded through the public path (``Calibration.for_transport``). After any
input the result is either a usable Calibration (finite maps that invert) or
a CalibrationError whose message names the file and, when the mutation hit a
known key, that key; never another exception.
"""
from __future__ import annotations

import json
import math
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hapticbridge.calibration import Calibration, CalibrationError
from test_calibration import UnitsOnly

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# declares counts units and a motor scale; no I/O
TRANSPORT = UnitsOnly("counts", "counts", "counts", {"torque": {"scales": [1000.0, 1000.0, 1000.0]}})
DIR = ""


@pytest.fixture(scope="module", autouse=True)
def _files_dir(tmp_path_factory):
    """The mutated files go to pytest's temporary directory (one per module)."""
    global DIR
    DIR = str(tmp_path_factory.mktemp("calfuzz"))


def triple(elements):
    return st.lists(elements, min_size=3, max_size=3)


valid_files = st.fixed_dictionaries({
    "joints": st.fixed_dictionaries({}, optional={
        "signs": triple(st.sampled_from([1, -1])),
        "offsets": triple(st.integers(-100_000, 100_000)),
        "angle_offsets": triple(st.floats(-10, 10)),
        "counts_per_rev": triple(st.integers(1000, 1 << 20)),
    }),
    "gimbal": st.fixed_dictionaries({}, optional={
        "offsets": triple(st.integers(0, 4095)),
        "scales": triple(st.floats(1e-4, 1e-2)),
    }),
    "torque": st.fixed_dictionaries({}, optional={
        "scales": triple(st.floats(10, 1e5)),
        "limits": triple(st.floats(1, 1e5) | st.just(math.inf)),
    }),
}, optional={"device": st.text(max_size=20), "notes": st.text(max_size=20)})


def toml_string(s):
    """A TOML basic string (json.dumps would write surrogate pairs, which TOML refuses)."""
    return '"' + "".join(f"\\u{ord(c):04x}" if c in '"\\' or ord(c) < 0x20 or ord(c) == 0x7F else c
                         for c in s) + '"'


def toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v) if not isinstance(v, float) or math.isfinite(v) else ("nan" if v != v else
                                                                              ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{toml_string(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    return str(v)          # a raw fragment (huge integers, deep nesting)


class Raw(str):
    """A value written verbatim into either format (e.g. a 5000-digit integer)."""


def to_toml(data):
    lines, tables = [], []
    for k, v in data.items():
        if isinstance(v, dict) and k in ("joints", "gimbal", "torque"):
            tables.append((k, v))
        else:
            lines.append(f"{toml_string(k)} = {raw_or(v, toml_value)}")
    for k, v in tables:
        lines.append(f"[{k}]")
        lines.extend(f"{toml_string(kk)} = {raw_or(vv, toml_value)}" for kk, vv in v.items())
    return "\n".join(lines) + "\n"


def to_json(v):
    if isinstance(v, Raw):
        return str(v)
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)}: {to_json(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(to_json(x) for x in v) + "]"
    if isinstance(v, float) and not math.isfinite(v):
        return "NaN" if v != v else ("Infinity" if v > 0 else "-Infinity")
    return json.dumps(v)


def raw_or(v, fmt):
    return str(v) if isinstance(v, Raw) else fmt(v)


def render(data, fmt):
    return to_json(data) if fmt == "json" else to_toml(data)


def load(text_or_bytes, fmt, name="cal"):
    path = os.path.join(DIR, f"{name}.{fmt}" if fmt else name)
    with open(path, "wb") as f:
        f.write(text_or_bytes.encode("utf-8") if isinstance(text_or_bytes, str) else text_or_bytes)
    try:
        return path, Calibration.for_transport(TRANSPORT, path)
    except CalibrationError as exc:
        assert path in str(exc), str(exc)
        assert len(str(exc)) < 600 + len(path), "the message echoes a huge value"
        return path, exc


def assert_usable(cal):
    """A loaded calibration maps finitely and inverts."""
    for raw in ([0, 0, 0], [12345, -777, 40000]):
        q = cal.joints_to_q(raw)
        assert all(math.isfinite(v) for v in q)
        back = cal.q_to_joints(*q)
        assert back == pytest.approx(raw, rel=1e-9, abs=1e-6)
        g = cal.gimbal_to_angles(raw)
        assert all(math.isfinite(v) for v in g)
    out = [0, 0, 0]
    cal.torque_to_motor(0.1, -0.2, 0.3, out)
    assert all(isinstance(v, int) for v in out)


FORMATS = st.sampled_from(["json", "toml"])



def assert_loaded_or_named(result, fmt: str, key: str) -> None:
    """A file with a bad value at ``key``: a usable Calibration (only a value really valid
    there may load, e.g. limits = inf, signs = -1) or an error naming ``key`` (a TOML
    syntax error has a line and column instead)."""
    if isinstance(result, Calibration):
        assert_usable(result)
        return
    msg = str(result)
    if fmt == "toml" and "not valid TOML" in msg:
        return
    assert key in msg, msg

@SETTINGS
@given(valid_files, FORMATS)
def test_valid_files_load(data, fmt):
    _, cal = load(render(data, fmt), fmt)
    assert isinstance(cal, Calibration), cal
    assert_usable(cal)
    for section, values in data.items():
        if section in ("joints", "gimbal", "torque"):
            for key, vals in values.items():
                key = "scales" if key == "counts_per_rev" else key
                expect = [2 * math.pi / v for v in vals] if key == "scales" and section == "joints" else vals
                assert cal.params[section][key] == pytest.approx(expect)


@SETTINGS
@given(valid_files, st.sampled_from(["json", "toml", ""]), st.data())
def test_byte_flips_and_truncations_never_escape_as_another_exception(data, fmt, draw):
    blob = bytearray(render(data, fmt or "json").encode("utf-8"))
    for _ in range(draw.draw(st.integers(1, 4), label="flips")):
        i = draw.draw(st.integers(0, len(blob) - 1), label="at")
        blob[i] = draw.draw(st.integers(0, 255), label="byte")
    if draw.draw(st.booleans(), label="truncate"):
        blob = blob[:draw.draw(st.integers(0, len(blob)), label="cut")]
    _, result = load(bytes(blob), fmt)
    if isinstance(result, Calibration):
        assert_usable(result)


# a mutation at a known key: the value written there, and whether the file can still be valid
BAD_VALUES = st.sampled_from([
    Raw("1" + "0" * 400),                  # OverflowError in float()
    Raw("-" + "9" * 5000),                 # beyond int(str)'s 4300 digits
    Raw("[" * 2000 + "]" * 2000),          # deep nesting
    Raw("[" * 100_000 + "]" * 100_000),    # 100 000 brackets
    Raw("1e999"), math.nan, math.inf, -math.inf, 1e300, 5e-324, -1.0, 0, 2,
    "text", True, None, [], [1, 2], [1, 2, 3, 4], {"a": 1}, [[1], 2, 3], ["1", 2, 3],
])


@SETTINGS
@given(valid_files, FORMATS, st.sampled_from([("joints", "offsets"), ("joints", "signs"),
                                              ("joints", "counts_per_rev"), ("joints", "angle_offsets"),
                                              ("gimbal", "scales"), ("torque", "limits"),
                                              ("torque", "scales")]),
       BAD_VALUES, st.integers(0, 3))
def test_a_bad_value_at_a_key_names_that_key(data, fmt, where, bad, index):
    section, key = where
    if fmt == "toml" and bad is None:
        bad = Raw("nil")                      # TOML has no null: an invalid bare value
    values = data.setdefault(section, {})
    values[key] = list(values.get(key, [1, 1, 1]))
    if index < 3:
        values[key][index] = bad              # one bad element
    else:
        values[key] = bad                     # the whole value replaced
    path, result = load(render(data, fmt), fmt)
    assert_loaded_or_named(result, fmt, f"{section}.{key}")


@SETTINGS
@given(valid_files, FORMATS, st.sampled_from(["joints", "gimbal", "torque", "device", "notes",
                                              "joint_units", "torque_units"]), BAD_VALUES)
def test_wrong_types_and_hostile_values_of_top_level_keys(data, fmt, key, bad):
    if fmt == "toml" and bad is None:
        bad = Raw("nil")
    data[key] = bad
    _, result = load(render(data, fmt), fmt)
    assert_loaded_or_named(result, fmt, key)


@SETTINGS
@given(valid_files, FORMATS, st.text(min_size=1, max_size=30), st.booleans())
def test_unknown_and_missing_keys(data, fmt, extra, in_section):
    missing = {s: dict(v) for s, v in data.items() if isinstance(v, dict)}
    for values in missing.values():
        values.pop(next(iter(values), None), None)         # a missing key: the defaults fill it
    _, cal = load(render(missing, fmt), fmt, "missing")
    assert isinstance(cal, Calibration), cal
    assert_usable(cal)
    target = data.setdefault("joints", {}) if in_section else data
    known = ("signs", "offsets", "scales", "angle_offsets", "counts_per_rev") if in_section else \
        ("joints", "gimbal", "torque", "joint_units", "gimbal_units", "torque_units", "device", "serial", "notes")
    if extra in known or extra in target:
        return
    target[extra] = 1
    _, result = load(render(data, fmt), fmt)
    assert isinstance(result, CalibrationError), result
    assert "unknown key" in str(result) or "not valid" in str(result), str(result)


# -- dotted keys: counted in parts, not fooled by dots in quotes ---------------
_BARE = st.text("abcxyz_-09", min_size=1, max_size=4)
_QUOTED = st.text("ab. #[]{}=,'", max_size=6).map(lambda s: '"' + s + '"')
_QUOTED_LITERAL = st.text('ab. #[]{}=,"', max_size=6).map(lambda s: "'" + s + "'")
_PART = _BARE | _QUOTED | _QUOTED_LITERAL


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 40).flatmap(lambda n: st.lists(_PART, min_size=n, max_size=n)), st.sampled_from(["key", "header", "array", "inline"]),
       st.sampled_from([".", " . ", ". ", " ."]), st.text("a.#[]'\" ", max_size=30))
def test_dotted_keys_are_counted_in_parts(parts, where, dot, comment):
    """Up to MAX_DEPTH parts, a dotted key reads as tomllib reads it; beyond, a CalibrationError
    naming the file and the line and column (dots in quoted parts and comments do not count)."""
    from hapticbridge.calibration import MAX_DEPTH, load_calibration_file
    tomllib = pytest.importorskip("tomllib")
    key = dot.join(parts)
    comment = " # " + comment.replace("\n", " ")
    text = {"key": f"{key} = 1{comment}\n", "header": f"[{key}]{comment}\nv = 1\n",
            "array": f"[[{key}]]{comment}\n", "inline": f"t = {{ x = 1, {key} = 1 }}{comment}\n"}[where]
    path = os.path.join(DIR, "dotted.toml")
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
    try:
        expected = tomllib.loads(text)
    except tomllib.TOMLDecodeError:                 # e.g. a quoted part ending a bare one without a dot
        expected = None
    if len(parts) > MAX_DEPTH:
        with pytest.raises(CalibrationError, match=f"a dotted key of more than {MAX_DEPTH} parts") as err:
            load_calibration_file(path)
        assert path in str(err.value) and "line 1, column " in str(err.value)
    elif expected is None:
        with pytest.raises(CalibrationError):
            load_calibration_file(path)
    else:
        assert load_calibration_file(path) == expected
