"""Reading and validating calibration files (JSON or TOML) into checked parameter tables.

A file is refused with a ``CalibrationError`` naming the file and the key (or
the line and column) before anything hostile costs time or memory: more than
MAX_FILE_BYTES, nesting deeper than MAX_DEPTH, integers past Python's
conversion limit, duplicate keys, unknown keys, values out of range.
"""
from __future__ import annotations

import json
import math
import numbers
import os
import re
import reprlib
import sys
from math import pi
from typing import Any, Mapping, Optional, Sequence, Union

from ..errors import CalibrationError, HapticBridgeError

__all__ = ["load_calibration_file", "MAX_FILE_BYTES", "MAX_DEPTH"]

_SECTION_KEYS = {
    "joints": ("signs", "offsets", "scales", "angle_offsets", "counts_per_rev"),
    "gimbal": ("signs", "offsets", "scales", "angle_offsets"),
    "torque": ("signs", "scales", "limits"),
}
_TOP_KEYS = ("joints", "gimbal", "torque", "joint_units", "gimbal_units", "torque_units",
             "device", "serial", "notes")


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
    header: Optional[list] = None   # the keys of a [header] being read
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
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - Python 3.10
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
