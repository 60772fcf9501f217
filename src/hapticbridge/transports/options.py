"""The URL query options a transport declares, and their one parser.

Each Transport class lists its options (``Transport.options``: name, type,
default, a one-line doc, and the allowed words or range); :func:`parse_query`
turns a URL's ``?key=value&…`` into typed values with them, and refuses an
unknown or ill-typed option with a URLError before anything opens. The same
declarations feed ``hapticbridge info --options URL`` (:func:`options_text`)
and the README's URL-options table (:func:`options_markdown`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Mapping, Optional, Sequence

from ..errors import URLError
from ..model import MODELS

if TYPE_CHECKING:
    from .base import Transport

__all__ = ["Option", "parse_query", "floats", "options_text", "options_markdown", "MODEL",
           "MODEL_NAMES", "ZENOH_OPTIONS"]


def floats(n: int) -> Callable[[str], tuple[float, ...]]:
    """A parser of ``n`` comma-separated finite numbers (``q0=0,0.35,0.35``)."""

    def parse(text: str) -> tuple[float, ...]:
        values = tuple(float(v) for v in text.split(","))
        if len(values) != n or not all(math.isfinite(v) for v in values):
            raise ValueError(text)
        return values

    parse.__name__ = ",".join(["float"] * n)
    return parse


@dataclass(frozen=True)
class Option:
    """One URL query option of a transport: ``?name=value``.

    ``type`` converts the text: ``bool`` (1/0, true/false, yes/no, on/off),
    ``int``, ``float`` (finite), ``str``, or a parser raising ValueError
    (e.g. :func:`floats`). ``choices``: the words a str option allows (matched
    without case). ``low``/``high``: the inclusive bounds of a number
    (``low_exclusive``: ``low`` itself is refused). ``default`` is the value when the
    option is absent; ``default_text`` says it in words when it is not a
    constant (a None default that means "the servo rate").
    """

    name: str
    type: Callable[[str], Any]
    default: Any
    doc: str
    choices: tuple[str, ...] = ()
    low: Optional[float] = None
    high: Optional[float] = None
    low_exclusive: bool = False
    default_text: str = ""

    @property
    def type_name(self) -> str:
        """``int``, ``float``, ``bool``, ``str``, ``a|b|c`` for choices, or the parser's name."""
        if self.choices:
            return "|".join(self.choices)
        return getattr(self.type, "__name__", str(self.type))

    @property
    def default_str(self) -> str:
        """The default as it would be written in a URL (``1`` for True), or in words."""
        if self.default_text:
            return self.default_text
        return _url_form(self.default)

    @property
    def range_str(self) -> str:
        """The allowed range of a number in words ("1..127", "> 0", "≥ 0"), or ""."""
        lo, hi = self.low, self.high
        if lo is not None and hi is not None:
            return f"({_url_form(lo)}, {_url_form(hi)}]" if self.low_exclusive else \
                f"{_url_form(lo)}..{_url_form(hi)}"
        if lo is not None:
            return f"> {_url_form(lo)}" if self.low_exclusive else f"≥ {_url_form(lo)}"
        if hi is not None:
            return f"≤ {_url_form(hi)}"
        return ""

    @property
    def meaning(self) -> str:
        """The doc and the range: what ``info --options`` and the README say of it."""
        return self.doc + (f"; {self.range_str}" if self.range_str else "")

    def parse(self, raw: str, url_text: str) -> Any:
        """The typed value of ``?name=raw``; URLError naming the URL, option and expectation."""
        conv = self.type
        try:
            if conv is bool:
                low = raw.strip().lower()
                if low in ("1", "true", "yes", "on"):
                    return True
                if low in ("0", "false", "no", "off"):
                    return False
                raise ValueError(raw)
            value = conv(raw.strip()) if conv in (int, float) else conv(raw)
            if conv is float and not math.isfinite(value):
                raise ValueError(raw)
        except (TypeError, ValueError):
            raise URLError(f"{url_text!r}: {self.name}={raw!r} is not a valid {self.type_name}"
                           + (f" ({self.doc})" if self.doc else "")) from None
        if self.choices:
            word = str(value).strip().lower()
            if word not in self.choices:
                raise URLError(f"{url_text!r}: {self.name}={raw!r}; choose one of "
                               f"{', '.join(self.choices)}")
            return word
        lo, hi = self.low, self.high
        if (lo is not None and (value < lo or (self.low_exclusive and value == lo))) or \
                (hi is not None and value > hi):
            raise URLError(f"{url_text!r}: {self.name}={raw!r} is out of range: {self.name} must be "
                           f"{self.range_str}" + (f" ({self.doc})" if self.doc else ""))
        return value


def _url_form(value: Any) -> str:
    if value is True:
        return "1"
    if value is False:
        return "0"
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple):
        return ",".join(_url_form(v) for v in value)
    return str(value)


#: the device model presets ``?model=`` names (``hb.open`` resolves them)
MODEL_NAMES = tuple(MODELS)
#: ``model=``: every transport takes it
MODEL = Option("model", str, "omni", "the device model preset (hb.open resolves it)",
               choices=MODEL_NAMES)

#: ``zenoh:/NAMESPACE?…``: a device served by another process over Zenoh (net/remote.py's
#: RemoteDevice; not a transport, so not in the transports' table): its options
ZENOH_OPTIONS: tuple[Option, ...] = (
    Option("connect", str, "", "Zenoh endpoint(s) of the serving process, comma-separated (tcp/HOST:PORT, "
           "tls/HOST:PORT)"),
    Option("listen", str, "", "Zenoh endpoint(s) to listen on instead, comma-separated (the server connects)"),
    Option("domain", int, None, "the ROS 2 domain id", low=0, high=232, default_text="$ROS_DOMAIN_ID, else 0"),
    Option("mode", str, "peer", "the Zenoh session's mode", choices=("peer", "client", "router")),
    Option("tls-ca", str, None, "CA certificate (PEM) for mutual TLS (with tls-cert and tls-key)"),
    Option("tls-cert", str, None, "this side's certificate (PEM) for mutual TLS"),
    Option("tls-key", str, None, "this side's private key (PEM, unencrypted) for mutual TLS"),
    Option("zenoh-config", str, None, "a Zenoh JSON5 config file, applied first (the other options override it)"),
    Option("insecure", bool, False, "allow a link off this machine that is not mutual TLS (a logged warning)"),
    Option("timeout", float, 5.0, "seconds for the first state and each query; a stream silent this long is a "
           "lost device (DeviceLost)", low=0.0, high=3600.0, low_exclusive=True),
    Option("keepalive", float, 200.0, "Hz at which the active servo command is re-published, so the server's "
           "command watchdog only fires when this process or the link is gone (0: never)", low=0.0, high=10000.0),
)


def parse_query(options: Sequence[Option], params: Mapping[str, str], url_text: str,
                scheme: str) -> dict[str, Any]:
    """Every declared option's value: the URL's, typed and checked, else its default.

    Raises URLError for an option the schema does not declare (naming the
    known ones) or one whose value does not convert or lies out of range.
    """
    known = {o.name: o for o in options}
    unknown = sorted(set(params) - set(known))
    if unknown:
        raise URLError(f"{url_text!r}: unknown option(s) {', '.join(unknown)} for {scheme}: "
                       f"(known: {', '.join(known) or 'none'})")
    return {name: (o.parse(params[name], url_text) if name in params else o.default)
            for name, o in known.items()}


def options_text(cls: "type[Transport]") -> str:
    """The options of a transport class as aligned plain-text lines (``info --options``)."""
    rows = [("option", "type", "default", "meaning")] + [
        (o.name, o.type_name, o.default_str, o.meaning) for o in cls.options]
    widths = [max(len(r[k]) for r in rows) for k in range(3)]
    return "\n".join(f"  {r[0]:<{widths[0]}}  {r[1]:<{widths[1]}}  {r[2]:<{widths[2]}}  {r[3]}".rstrip()
                     for r in rows)


def options_markdown(schemes: Sequence[str]) -> str:
    """The README's URL-options table: one row per option, the schemes that declare the
    same option in one row ("every scheme" for those all of them take), in ``schemes`` order."""
    from .base import transport_class
    where: dict[Option, list[str]] = {}
    for scheme in schemes:
        for o in transport_class(scheme).options:
            where.setdefault(o, []).append(scheme)
    rows = sorted(where.items(), key=lambda kv: len(kv[1]) == len(schemes))   # stable: "every" last
    lines = ["| scheme | option | type | default | meaning |", "|---|---|---|---|---|"]
    for o, found in rows:
        names = "every scheme" if len(found) == len(schemes) else " ".join(f"`{s}:`" for s in found)
        cells = (names, f"`{o.name}`", o.type_name, o.default_str, o.meaning)
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines)
