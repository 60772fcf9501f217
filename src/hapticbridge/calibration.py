"""Calibration: a transport's raw units ↔ model joint angles, gimbal angles and torques.

Every map is affine per joint, with a sign, an offset in raw units, a scale
and an offset in model units:

    joints:  θi   = sign_i · (raw_i − offset_i) · scale_i + angle_offset_i      (rad)
    gimbal:  γi   = sign_i · (raw_i − offset_i) · scale_i + angle_offset_i      (rad)
    torque:  out_i = sign_i · τi · scale_i   (clamped to ±limit_i, integers for "counts")

Raw joint units (``Transport.joint_units``):
- ``"counts"``: encoder counts; scale = 2π / counts_per_rev (rad/count);
- ``"vendor_rad"``: OpenHaptics joint angles j0..j2: θ1 = −j0, θ2 = j1, θ3 = j2;
- ``"model_rad"``: already model angles (identity).
Gimbal units: ``"counts"`` (potentiometers; ``default_gimbal_count_map``),
``"vendor_rad"`` (γi = sign_i·g_i + offset_i with the model's ``gimbal_signs``
and ``gimbal_offsets``: yaw = g0 + 2π, pitch = g1, roll = g2 by default, see
stylus.py), ``"model_rad"``.
Torque units: ``"model_Nm"`` (identity), ``"vendor_mNm"`` ((−τ1, τ2, τ3)·1000),
``"counts"`` (integer motor units: ``scales`` in counts per N·m, required).

Parameters come, later overriding earlier, from the unit's defaults, the
transport's ``calibration_defaults()`` and an optional JSON or TOML file of
the same shape::

    # omni-lab3.toml
    [joints]
    offsets = [12, -7, 3]            # raw units (counts here)
    signs = [1, 1, -1]
    angle_offsets = [0.0, 0.0, 0.0]  # rad
    counts_per_rev = [15000, 15000, 15000]
    [gimbal]
    offsets = [2048, 2048, 2048]
    [torque]
    scales = [1000, 1000, 1000]      # counts per N·m ("counts" torque units)
    limits = [900, 900, 900]         # motor units

The hot-path methods (``read_sample``, ``joints_to_q``, ``gimbal_to_angles``,
``torque_to_motor``) are plain floats and allocate nothing beyond a tuple.
"""
from __future__ import annotations

import json
import math
import numbers
import os
import re
import reprlib
from math import floor, pi
from typing import Any, Mapping, MutableSequence, Optional, Sequence, Union

from .errors import CalibrationError, HapticBridgeError
from .model import OMNI, DeviceModel
from .types import (JOINT_COUNTS, JOINT_MODEL_RAD, JOINT_VENDOR_RAD, TORQUE_COUNTS,
                    TORQUE_MODEL_NM, TORQUE_VENDOR_MNM)

__all__ = ["Calibration", "CalibrationError", "load_calibration_file",
           "default_gimbal_count_map", "JOINT_UNITS", "GIMBAL_UNITS", "TORQUE_UNITS"]

JOINT_UNITS = (JOINT_COUNTS, JOINT_VENDOR_RAD, JOINT_MODEL_RAD)
GIMBAL_UNITS = ("counts", "vendor_rad", "model_rad")
TORQUE_UNITS = (TORQUE_MODEL_NM, TORQUE_VENDOR_MNM, TORQUE_COUNTS)

_SECTION_KEYS = {
    "joints": ("signs", "offsets", "scales", "angle_offsets", "counts_per_rev"),
    "gimbal": ("signs", "offsets", "scales", "angle_offsets"),
    "torque": ("signs", "scales", "limits"),
}
_TOP_KEYS = ("joints", "gimbal", "torque", "joint_units", "gimbal_units", "torque_units",
             "device", "serial", "notes")


def default_gimbal_count_map(model: DeviceModel = OMNI) -> dict:
    """Potentiometer counts ↔ model gimbal angles when nothing better is known.

    ``model.gimbal_center_count`` reads vendor zero; one count is
    ``model.gimbal_rad_per_count``; then the model's vendor map (``gimbal_signs``,
    ``gimbal_offsets``; stylus.py). The simulated device encodes its gimbal with
    exactly this map.
    """
    c = float(model.gimbal_center_count)
    s = float(model.gimbal_rad_per_count)
    return {"signs": [float(v) for v in model.gimbal_signs], "offsets": [c, c, c],
            "scales": [s, s, s], "angle_offsets": [float(v) for v in model.gimbal_offsets]}


def _unit_defaults(model: DeviceModel, joint_units: str, gimbal_units: str, torque_units: str) -> dict:
    one, zero = [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]
    if joint_units == JOINT_COUNTS:
        rpc = 2.0 * pi / model.counts_per_rev
        joints = {"signs": one, "offsets": zero, "scales": [rpc] * 3, "angle_offsets": zero}
    elif joint_units == JOINT_VENDOR_RAD:      # θ1 = −j0, θ2 = j1, θ3 = j2
        joints = {"signs": [-1.0, 1.0, 1.0], "offsets": zero, "scales": one, "angle_offsets": zero}
    elif joint_units == JOINT_MODEL_RAD:
        joints = {"signs": one, "offsets": zero, "scales": one, "angle_offsets": zero}
    else:
        raise CalibrationError(f"unknown joint units {joint_units!r}; known: {', '.join(JOINT_UNITS)}")
    if gimbal_units == "counts":
        gimbal = default_gimbal_count_map(model)
    elif gimbal_units == "vendor_rad":          # γ = sign·g + offset, the model's map (stylus.py)
        gimbal = {"signs": [float(v) for v in model.gimbal_signs], "offsets": zero, "scales": one,
                  "angle_offsets": [float(v) for v in model.gimbal_offsets]}
    elif gimbal_units == "model_rad":
        gimbal = {"signs": one, "offsets": zero, "scales": one, "angle_offsets": zero}
    else:
        raise CalibrationError(f"unknown gimbal units {gimbal_units!r}; known: {', '.join(GIMBAL_UNITS)}")
    inf3 = [math.inf] * 3
    if torque_units == TORQUE_MODEL_NM:
        torque = {"signs": one, "scales": one, "limits": inf3}
    elif torque_units == TORQUE_VENDOR_MNM:     # τ_vendor = (−τ1, τ2, τ3)·1000
        torque = {"signs": [-1.0, 1.0, 1.0], "scales": [1000.0] * 3, "limits": inf3}
    elif torque_units == TORQUE_COUNTS:
        torque = {"signs": one, "scales": None, "limits": inf3}
    else:
        raise CalibrationError(f"unknown torque units {torque_units!r}; known: {', '.join(TORQUE_UNITS)}")
    return {"joints": dict(joints), "gimbal": dict(gimbal), "torque": dict(torque)}


# -- reading and validating files --------------------------------------------------------
MAX_FILE_BYTES = 1 << 20
"""A calibration file larger than this (bytes) is refused unread (they are a few hundred bytes)."""
MAX_DEPTH = 32
"""Arrays/tables nested deeper than this are refused before parsing (a calibration is 2 deep)."""
_MAX_INT_DIGITS = 4300     # Python's own limit for int(str) (sys.get_int_max_str_digits default)

# per key: (lowest value, highest magnitude) allowed; None = no lower bound
_RANGES = {
    "offsets": (None, 1e12),          # raw units
    "angle_offsets": (None, 1e3),     # rad
    "scales": (1e-12, 1e12),          # model units per raw unit (torque: motor units per N·m)
    "counts_per_rev": (1.0, 1e12),    # counts
}


class _HugeInt:
    """A JSON integer too long to convert (stands in for it until validation names its key)."""

    __slots__ = ("digits",)

    def __init__(self, digits: int) -> None:
        self.digits = digits

    def __repr__(self) -> str:
        return f"<integer of {self.digits} digits>"


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict = 2, 4, 4, 4
_REPR.maxstring, _REPR.maxother, _REPR.maxlong = 40, 40, 24


def _short(value: Any) -> str:
    """A bounded repr for error messages (a file may hold megabytes in one value)."""
    try:
        return _REPR.repr(value)
    except Exception:                        # e.g. an int beyond the str-conversion limit
        return f"<{type(value).__name__}>"


def _name(key: Any) -> str:
    return key[:60] if isinstance(key, str) else _short(key)


def _number(v: Any, where: str) -> float:
    if isinstance(v, _HugeInt):
        raise CalibrationError(f"{where}: an integer of {v.digits} digits is out of range")
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise CalibrationError(f"{where}: expected a number, got {_short(v)}")
    try:
        return float(v)
    except (OverflowError, ValueError, TypeError):
        if isinstance(v, numbers.Integral):
            digits = len(str(abs(int(v)))) if int(v).bit_length() < 14000 else int(int(v).bit_length() * 0.30103)
            raise CalibrationError(f"{where}: an integer of {digits} digits is out of range") from None
        raise CalibrationError(f"{where}: {_short(v)} is out of range") from None


def _triple(value: Any, where: str) -> list[float]:
    if (isinstance(value, (str, bytes, bytearray, Mapping, set, frozenset))
            or not hasattr(value, "__len__") or not hasattr(value, "__iter__") or len(value) != 3):
        raise CalibrationError(f"{where}: expected a list of 3 numbers, got {_short(value)}")
    return [_number(v, f"{where}[{i}]") for i, v in enumerate(value)]


def _check_values(key: str, vals: list[float], where: str) -> None:
    for i, v in enumerate(vals):
        at = f"{where}[{i}]"
        if key == "signs":
            if v not in (1.0, -1.0):
                raise CalibrationError(f"{at}: signs must be +1 or -1, got {v!r}")
        elif key == "limits":
            if not v > 0.0:
                raise CalibrationError(f"{at}: must be positive (inf for none), got {v!r}")
        else:
            if not math.isfinite(v):
                raise CalibrationError(f"{at}: must be finite, got {v!r}")
            low, high = _RANGES[key]
            if low is not None and not v >= low:
                raise CalibrationError(f"{at}: must be positive and at least {low:g}, got {v!r}")
            if abs(v) > high:
                raise CalibrationError(f"{at}: must be within ±{high:g}, got {v!r}")


def _check_section(name: str, params: Mapping, source: str) -> dict:
    if not isinstance(params, Mapping):
        raise CalibrationError(f"{source}: {name}: expected a table/object of parameters, got {_short(params)}")
    out = {}
    for key, value in params.items():
        where = f"{source}: {name}.{_name(key)}"
        if key not in _SECTION_KEYS[name]:
            raise CalibrationError(f"{where}: unknown key; {name} takes {', '.join(_SECTION_KEYS[name])}")
        vals = _triple(value, where)
        _check_values(key, vals, where)
        if key == "counts_per_rev":
            key, vals = "scales", [2.0 * pi / v for v in vals]
            if "scales" in params:
                raise CalibrationError(f"{source}: {name}: give either scales or counts_per_rev, not both")
        out[key] = vals
    return out


def _check_params(params: Mapping, source: str, units: Mapping[str, str]) -> dict:
    if not isinstance(params, Mapping):
        raise CalibrationError(f"{source}: expected a table/object at the top level, got {type(params).__name__}")
    out = {}
    for key, value in params.items():
        if key not in _TOP_KEYS:
            raise CalibrationError(f"{source}: {_name(key)}: unknown key; expected {', '.join(_TOP_KEYS)}")
        if key in _SECTION_KEYS:
            out[key] = _check_section(key, value, source)
        elif key.endswith("_units"):
            if not isinstance(value, str):
                raise CalibrationError(f"{source}: {key}: expected a unit name, got {_short(value)}")
            if value != units[key]:
                raise CalibrationError(f"{source}: {key}: the file is for {_short(value)} but the transport "
                                       f"delivers {units[key]!r}")
        elif key == "notes":
            if not (isinstance(value, str) or (isinstance(value, list)
                                               and all(isinstance(v, str) for v in value))):
                raise CalibrationError(f"{source}: notes: expected a string or a list of strings, "
                                       f"got {_short(value)}")
        elif key == "serial":
            if isinstance(value, bool) or not isinstance(value, (str, int)):
                raise CalibrationError(f"{source}: serial: expected a string or an integer, got {_short(value)}")
        elif not isinstance(value, str):      # device
            raise CalibrationError(f"{source}: {key}: expected a string, got {_short(value)}")
    return out


def load_calibration_file(path: Union[str, os.PathLike]) -> dict:
    """Read a JSON (.json) or TOML (.toml) calibration file into a plain dict (its values are
    checked by ``Calibration``). A malformed file raises CalibrationError naming the file
    and, where there is one, the key (else the line and column); no other exception escapes."""
    p = os.fspath(path)
    try:
        with open(p, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise CalibrationError(f"cannot read calibration file {p}: {exc.strerror or exc}") from None
    if len(data) > MAX_FILE_BYTES:
        raise CalibrationError(f"{p}: larger than {MAX_FILE_BYTES} bytes; not a calibration file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CalibrationError(f"{p}: not UTF-8 text: {exc}") from None
    ext = os.path.splitext(p)[1].lower()
    if ext == ".toml":
        return _parse_toml(text, p)
    if ext == ".json" or text.lstrip().startswith("{"):
        return _parse_json(text, p)
    try:
        return _parse_json(text, p)
    except CalibrationError:
        return _parse_toml(text, p)


def _where(text: str, pos: int) -> str:
    line = text.count("\n", 0, pos) + 1
    return f"line {line}, column {pos - text.rfind(chr(10), 0, pos)}"


def _path_text(parts: Sequence[Any]) -> str:
    out = ""
    for n, part in enumerate(parts):
        if n >= 6:
            return out + "…"
        if isinstance(part, int):
            out += f"[{part}]"
        elif part is not None:
            part = part[:60]
            out += f".{part}" if out else part
    return out


def _too_deep(path: str, at: str, text: str, pos: int) -> CalibrationError:
    return CalibrationError(f"{path}: {at + ': ' if at else ''}nested more than {MAX_DEPTH} levels deep "
                            f"({_where(text, pos)})")


# Every alternative matches in one left-to-right pass and none can fail part-way: an unterminated
# string runs to the end (the parser then rejects it). A string that could fail after scanning
# to the end would be rescanned from each of its quotes: quadratic ('"\\"\\"\\…' took minutes).
_JSON_TOKENS = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"?|[\[\]{}:,]', re.DOTALL)


def _json_depth_check(text: str, path: str) -> None:
    """Refuse nesting deeper than MAX_DEPTH before the (recursive) parser sees it."""
    stack: list = []          # per open container: [kind, key or index]
    last = None
    for m in _JSON_TOKENS.finditer(text):
        tok = m.group()
        if tok[0] == '"':
            last = tok
        elif tok in "[{":
            if len(stack) >= MAX_DEPTH:
                raise _too_deep(path, _path_text([e[1] for e in stack]), text, m.start())
            stack.append(["[", 0] if tok == "[" else ["{", None])
        elif tok in "]}":
            if stack:
                stack.pop()
        elif tok == ":" and stack and stack[-1][0] == "{" and last is not None:
            try:
                stack[-1][1] = str(json.loads(last))
            except ValueError:
                stack[-1][1] = last[1:-1]
        elif tok == "," and stack and stack[-1][0] == "[":
            stack[-1][1] += 1


class _DuplicateKey(HapticBridgeError):
    """A key twice in one JSON object (caught and named as a CalibrationError)."""


def _no_duplicates(pairs: list) -> dict:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set = set()
        for k, _ in pairs:
            if k in seen:
                raise _DuplicateKey(k)
            seen.add(k)
    return out


def _json_int(s: str) -> Any:
    digits = len(s) - (s[0] == "-")
    return _HugeInt(digits) if digits > _MAX_INT_DIGITS else int(s)


def _parse_json(text: str, path: str) -> dict:
    _json_depth_check(text, path)
    try:
        return json.loads(text, parse_int=_json_int, object_pairs_hook=_no_duplicates)
    except _DuplicateKey as exc:
        raise CalibrationError(f"{path}: {_name(exc.args[0])}: the key appears twice in one object") from None
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{path}: not valid JSON: {exc}") from None
    except (ValueError, RecursionError, OverflowError) as exc:     # a backstop; the checks above name more
        raise CalibrationError(f"{path}: not a readable JSON calibration: {type(exc).__name__}: "
                               f"{str(exc)[:200]}") from None


_TOML_TOKENS = re.compile(       # linear, as _JSON_TOKENS: an unterminated string runs to its end
    r'"""[^"\\]*(?:(?:\\.|"(?!""))[^"\\]*)*(?:"""|\\?\Z)'   # multi-line basic string
    r"|'''[^']*(?:'(?!'')[^']*)*(?:'''|\Z)"                   # multi-line literal string
    r'|"[^"\\\n]*(?:\\.[^"\\\n]*)*"?'                         # basic string
    r"|'[^'\n]*'?"                                               # literal string
    r"|#[^\n]*"                     # comment
    r"|[\[\]{}=,\n]"
    r"|[A-Za-z0-9_+\-:.]+",         # bare keys, numbers, dates, booleans
    re.DOTALL)
_TOML_DECIMAL_INT = re.compile(r"[+-]?[0-9][0-9_]*")


def _toml_key_parts(tok: str) -> list:
    if tok[0] in "\"'":
        return [tok[1:-1]]
    return [p for p in tok.split(".") if p]


def _toml_check(text: str, path: str, *, long_ints: bool) -> None:
    """Refuse nesting deeper than MAX_DEPTH and dotted keys (of a key/value, a [table] or
    [[array]] header, or in an inline table) of more than MAX_DEPTH parts (tomllib takes
    time and memory quadratic in the parts: 30 000 parts took 16 s and 3.5 GB), and, with
    ``long_ints``, locate a decimal integer beyond Python's conversion limit; the error names
    the key and the line and column."""
    table: list = []          # the current [table] header's keys
    key: list = []            # the key being assigned at the top level
    pending: list = []        # key parts read since the last '=', ',' or newline
    stack: list = []          # open arrays/inline tables: [kind, key or index]
    header = None             # the keys of a [header] being read
    in_value = False          # after '=' (or inside an array)
    line_start = True

    def here() -> str:
        return _path_text(table + key + [e[1] for e in stack])

    def add_parts(parts: list, tok: str, pos: int) -> None:
        parts.extend(_toml_key_parts(tok))
        if len(parts) > MAX_DEPTH:
            raise CalibrationError(f"{path}: {_path_text(parts)}: a dotted key of more than {MAX_DEPTH} "
                                   f"parts ({_where(text, pos)})")

    for m in _TOML_TOKENS.finditer(text):
        tok = m.group()
        if tok[0] == "#":
            continue
        if tok == "\n":
            if not stack:
                pending, in_value, line_start = [], False, True
            continue
        if header is not None:
            if tok == "]":
                table, key, header = header, [], None
            elif tok != "[":
                add_parts(header, tok, m.start())
            continue
        if tok == "[" and not stack and line_start:
            header = []
            line_start = False
            continue
        line_start = False
        if tok in ("[", "{"):
            if len(stack) >= MAX_DEPTH:
                raise _too_deep(path, here(), text, m.start())
            stack.append(["[", 0] if tok == "[" else ["{", None])
            in_value = tok == "["
        elif tok in ("]", "}"):
            if stack:
                stack.pop()
            in_value = bool(stack) and stack[-1][0] == "["
        elif tok == "=":
            if stack and stack[-1][0] == "{":
                stack[-1][1] = ".".join(pending) or None
            elif not stack:
                key = pending
            pending, in_value = [], True
        elif tok == ",":
            if stack and stack[-1][0] == "[":
                stack[-1][1] += 1
            else:
                in_value = False
            pending = []
        elif in_value:
            digits = sum(c.isdigit() for c in tok)
            if long_ints and digits > _MAX_INT_DIGITS and _TOML_DECIMAL_INT.fullmatch(tok):
                at = here()
                raise CalibrationError(f"{path}: {at + ': ' if at else ''}an integer of {digits} digits "
                                       f"is out of range ({_where(text, m.start())})")
        else:
            add_parts(pending, tok, m.start())


def _parse_toml(text: str, path: str) -> dict:
    try:
        import tomllib  # Python ≥ 3.11
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        try:
            import tomli as tomllib
        except ModuleNotFoundError:
            raise CalibrationError(f"{path}: reading TOML needs Python ≥ 3.11 or the 'tomli' "
                                   f"package; use a .json file instead") from None
    _toml_check(text, path, long_ints=False)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{path}: not valid TOML: {exc}") from None
    except (ValueError, RecursionError, OverflowError) as exc:
        _toml_check(text, path, long_ints=True)            # names the key of a too-long integer
        raise CalibrationError(f"{path}: not a readable TOML calibration: {type(exc).__name__}: "
                               f"{str(exc)[:200]}") from None


class Calibration:
    """Raw transport units ↔ model units for one device (see the module docstring).

    Build it with ``Calibration.for_transport(transport, path)`` or directly
    from the three unit names and optional parameter overrides (``params`` is
    a dict shaped like the calibration file).
    """

    def __init__(self, joint_units: str = JOINT_MODEL_RAD, gimbal_units: str = "model_rad",
                 torque_units: str = TORQUE_MODEL_NM, model: DeviceModel = OMNI,
                 params: Optional[Mapping] = None, *, source: str = "calibration parameters",
                 layers: Sequence[tuple[str, Mapping]] = ()) -> None:
        self.joint_units, self.gimbal_units, self.torque_units = joint_units, gimbal_units, torque_units
        self.model = model
        units = {"joint_units": joint_units, "gimbal_units": gimbal_units, "torque_units": torque_units}
        merged = _unit_defaults(model, joint_units, gimbal_units, torque_units)
        self.sources = []
        all_layers = list(layers) + ([(source, params)] if params else [])
        for src, layer in all_layers:
            for section, values in _check_params(layer, src, units).items():
                merged[section].update(values)
            self.sources.append(src)
        if merged["torque"]["scales"] is None:
            raise CalibrationError(
                "torque units 'counts' need torque.scales (motor counts per N·m) from the transport's "
                "calibration_defaults() or a calibration file")
        self.params = merged
        self._compile()

    @classmethod
    def for_transport(cls, transport, path: Union[None, str, os.PathLike] = None) -> "Calibration":
        """The calibration of an (open or not) transport: its units, its
        ``calibration_defaults()`` and, if given, a JSON/TOML file on top."""
        layers = []
        defaults = transport.calibration_defaults()
        if defaults:
            layers.append((f"calibration_defaults() of {type(transport).__name__}", defaults))
        if path is not None:
            layers.append((os.fspath(path), load_calibration_file(path)))
        return cls(transport.joint_units, transport.gimbal_units, transport.torque_units,
                   getattr(transport, "model", OMNI), layers=layers)

    @classmethod
    def from_file(cls, path: Union[str, os.PathLike], joint_units: str, gimbal_units: str,
                  torque_units: str, model: DeviceModel = OMNI) -> "Calibration":
        """A calibration for the given units from one JSON/TOML file."""
        return cls(joint_units, gimbal_units, torque_units, model,
                   layers=[(os.fspath(path), load_calibration_file(path))])

    def to_dict(self) -> dict:
        """The effective parameters, shaped like a calibration file (JSON-ready)."""
        out: dict = {"joint_units": self.joint_units, "gimbal_units": self.gimbal_units,
                     "torque_units": self.torque_units}
        for section, values in self.params.items():
            sec = {}
            for key, vals in values.items():
                if key == "limits" and all(math.isinf(v) for v in vals):
                    continue
                sec[key] = list(vals)
            out[section] = sec
        return out

    def save(self, path: Union[str, os.PathLike]) -> None:
        """Write the effective parameters as a JSON calibration file."""
        with open(os.fspath(path), "w", encoding="utf-8") as f:
            json.dump(self.to_dict(), f, indent=2)
            f.write("\n")

    def _compile(self) -> None:
        j, g, t = self.params["joints"], self.params["gimbal"], self.params["torque"]
        # joints: θ = a·raw + c with a = sign·scale, c = angle_offset − a·offset
        ja = [s * k for s, k in zip(j["signs"], j["scales"])]
        jc = [ao - a * o for a, o, ao in zip(ja, j["offsets"], j["angle_offsets"])]
        self._ja1, self._ja2, self._ja3 = ja
        self._jc1, self._jc2, self._jc3 = jc
        ga = [s * k for s, k in zip(g["signs"], g["scales"])]
        gc = [ao - a * o for a, o, ao in zip(ga, g["offsets"], g["angle_offsets"])]
        self._ga1, self._ga2, self._ga3 = ga
        self._gc1, self._gc2, self._gc3 = gc
        ta = [s * k for s, k in zip(t["signs"], t["scales"])]
        self._ta1, self._ta2, self._ta3 = ta
        self._tl1, self._tl2, self._tl3 = t["limits"]
        self._integer_torque = self.torque_units == TORQUE_COUNTS

    # -- hot path (plain floats) ----------------------------------------------
    def read_sample(self, sample, raw: MutableSequence, gimbal_out: MutableSequence) -> tuple[float, float, float]:
        """The pipeline's input stage: copy the raw joint readings of ``sample`` (a
        RawSample) into ``raw``, write its gimbal angles (rad) into ``gimbal_out``
        and return the model joint angles (θ1, θ2, θ3) (rad)."""
        j, g = sample.joints, sample.gimbal
        a, b, c = j[0], j[1], j[2]
        raw[0], raw[1], raw[2] = a, b, c
        gimbal_out[0] = self._ga1 * g[0] + self._gc1
        gimbal_out[1] = self._ga2 * g[1] + self._gc2
        gimbal_out[2] = self._ga3 * g[2] + self._gc3
        return (self._ja1 * a + self._jc1, self._ja2 * b + self._jc2, self._ja3 * c + self._jc3)

    def joints_to_q(self, joints: Sequence[float]) -> tuple[float, float, float]:
        """Raw joint readings → model joint angles (θ1, θ2, θ3) (rad, θ3 absolute)."""
        return (self._ja1 * joints[0] + self._jc1,
                self._ja2 * joints[1] + self._jc2,
                self._ja3 * joints[2] + self._jc3)

    def gimbal_to_angles(self, gimbal: Sequence[float]) -> tuple[float, float, float]:
        """Raw gimbal readings → model gimbal angles (yaw, pitch, roll) (rad)."""
        return (self._ga1 * gimbal[0] + self._gc1,
                self._ga2 * gimbal[1] + self._gc2,
                self._ga3 * gimbal[2] + self._gc3)

    def torque_to_motor(self, t1: float, t2: float, t3: float, out: MutableSequence) -> None:
        """Model joint torques (N·m) → motor units, written into ``out[0:3]``
        (clamped to the limits; rounded to int for "counts")."""
        x1, x2, x3 = self._ta1 * t1, self._ta2 * t2, self._ta3 * t3
        l1, l2, l3 = self._tl1, self._tl2, self._tl3
        x1 = l1 if x1 > l1 else (-l1 if x1 < -l1 else x1)
        x2 = l2 if x2 > l2 else (-l2 if x2 < -l2 else x2)
        x3 = l3 if x3 > l3 else (-l3 if x3 < -l3 else x3)
        if self._integer_torque:
            out[0], out[1], out[2] = floor(x1 + 0.5), floor(x2 + 0.5), floor(x3 + 0.5)
        else:
            out[0], out[1], out[2] = x1, x2, x3

    # -- inverses (simulators, emulators, tests) --------------------------------
    def q_to_joints(self, q1: float, q2: float, q3: float) -> tuple[float, float, float]:
        """Model joint angles (rad) → raw joint units (floats; round them for an encoder)."""
        return ((q1 - self._jc1) / self._ja1, (q2 - self._jc2) / self._ja2, (q3 - self._jc3) / self._ja3)

    def angles_to_gimbal(self, yaw: float, pitch: float, roll: float) -> tuple[float, float, float]:
        """Model gimbal angles (rad) → raw gimbal units (floats)."""
        return ((yaw - self._gc1) / self._ga1, (pitch - self._gc2) / self._ga2, (roll - self._gc3) / self._ga3)

    def motor_to_torque(self, values: Sequence[float]) -> tuple[float, float, float]:
        """Motor units → model joint torques (N·m)."""
        return (values[0] / self._ta1, values[1] / self._ta2, values[2] / self._ta3)

    def __repr__(self) -> str:
        src = f" from {', '.join(self.sources)}" if self.sources else ""
        return (f"<Calibration joints={self.joint_units} gimbal={self.gimbal_units} "
                f"torque={self.torque_units}{src}>")
