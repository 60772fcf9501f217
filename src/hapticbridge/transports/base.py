"""The Transport ABC and the registry of URL schemes.

A transport turns bytes or vendor calls into RawSamples and MotorCommands,
in vendor units; nothing above it knows about wires. One class a scheme,
found by name in ``REGISTRY`` (module paths, imported lazily so optional
dependencies are only needed by the schemes that use them).

Clocks (``Transport.clock``):
- ``"host"``: the servo loop owns the clock; ``read`` returns at once with
  the newest sample.
- ``"virtual"``: lock-step; the loop runs as fast as the CPU allows, each
  ``read`` advances the device by exactly one servo period.
- ``"device"``: the device streams and owns the clock; ``read`` blocks until
  the next fresh sample (or ``timeout``) and the loop ticks on each one.
- ``"callback"``: a vendor scheduler calls us; the loop hands ``tick`` to
  ``start_clock`` and the transport calls it once per frame from its thread.
"""
from __future__ import annotations

import importlib
import re
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Callable, ClassVar, Optional
from urllib.parse import parse_qsl

from ..errors import URLError
from ..model import DeviceModel, OMNI
from ..types import (DeviceInfo, JOINT_COUNTS, MotorCommand, RawSample,
                     TORQUE_MODEL_NM)
from .options import MODEL, Option, parse_query

__all__ = ["Transport", "DeviceURL", "parse_url", "REGISTRY", "register",
           "transport_class", "known_schemes", "Clock", "CLOCKS", "Option"]



class Clock(str, Enum):
    """What clocks the servo loop (``Transport.clock``, ``Device.clock``, ``stats()["clock"]``).

    A ``str``: ``Clock.HOST == "host"``, and JSON, ``str()`` and f-strings give the value."""

    HOST = "host"
    VIRTUAL = "virtual"
    DEVICE = "device"
    CALLBACK = "callback"

    def __str__(self) -> str:
        return str.__str__(self)

    def __format__(self, format_spec: str) -> str:
        return str.__format__(self, format_spec)


#: every clock, in the order of the module docstring
CLOCKS = tuple(Clock)
_QUERY = re.compile(r"^[A-Za-z_][A-Za-z0-9_.-]*=[^&]*(&[A-Za-z_][A-Za-z0-9_.-]*=[^&]*)*$|^$")


@dataclass(frozen=True)
class DeviceURL:
    """A parsed device URL: ``scheme:path?key=value&…``.

    ``mock://`` → scheme "mock", path ""; ``serial:/dev/ttyACM0?baud=2000000``
    → scheme "serial", path "/dev/ttyACM0", params {"baud": "2000000"}.
    """

    text: str
    scheme: str
    path: str
    params: dict[str, str] = field(default_factory=dict)

    def get(self, key: str, default: Any = None, type: Callable[[str], Any] = str) -> Any:
        """A query parameter converted with ``type`` as an :class:`Option` converts it (a
        transport reads its declared ones from ``Transport.opts``); URLError if it does not."""
        if key not in self.params:
            return default
        return Option(key, type, default, "").parse(self.params[key], self.text)


def parse_url(url: str) -> DeviceURL:
    """Split a device URL into scheme, path and query parameters.

    The query is the part after the LAST '?' when it reads ``key=value&…``
    with name-like keys (values may hold '/', e.g. ``?lib=/opt/libHD.so``);
    pyserial URLs such as ``serial:socket://host:4000`` keep their own form.
    """
    if not isinstance(url, str) or not url.strip():
        raise URLError(f"device URL must be a non-empty string, got {url!r}; "
                       f"known schemes: {', '.join(known_schemes())}")
    text = url.strip()
    scheme, sep, rest = text.partition(":")
    scheme = scheme.lower()
    if not sep or not scheme or not scheme.replace("+", "").replace("-", "").isalnum():
        raise URLError(f"malformed device URL {url!r}: expected SCHEME:… "
                       f"(known schemes: {', '.join(known_schemes())})")
    if scheme not in REGISTRY:
        raise URLError(f"unknown scheme {scheme!r} in {url!r}; known schemes: "
                       f"{', '.join(known_schemes())}")
    path, params = rest, {}
    q = rest.rfind("?")
    if q >= 0 and _QUERY.match(rest[q + 1:]):
        path, query = rest[:q], rest[q + 1:]
        try:
            params = dict(parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)))
        except ValueError:
            raise URLError(f"malformed query {query!r} in {url!r}: expected key=value&…") from None
    if path.startswith("//") and scheme in ("mock",):
        path = path[2:]
    return DeviceURL(text=text, scheme=scheme, path=path, params=params)


#: scheme → "module:Class" (lazily imported)
REGISTRY: dict[str, str] = {
    "mock": "hapticbridge.transports.mock:MockTransport",
    "serial": "hapticbridge.transports.serial:SerialTransport",
    "can": "hapticbridge.transports.can:CanTransport",
    "openhaptics": "hapticbridge.transports.openhaptics:OpenHapticsTransport",
    "replay": "hapticbridge.transports.replay:ReplayTransport",
}


def known_schemes() -> list[str]:
    return sorted(REGISTRY)


def register(scheme: str, target: str) -> None:
    """Register (or replace) a transport: ``register("myboard", "pkg.mod:Cls")``."""
    REGISTRY[scheme.lower()] = target


def transport_class(scheme: str) -> type["Transport"]:
    """The Transport class for a scheme, importing its module on first use."""
    try:
        target = REGISTRY[scheme.lower()]
    except KeyError:
        raise URLError(f"unknown scheme {scheme!r}; known schemes: {', '.join(known_schemes())}") from None
    mod_name, _, cls_name = target.partition(":")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise URLError(f"the {scheme!r} transport could not be loaded: {exc}") from exc
    return getattr(mod, cls_name)


class Transport(ABC):
    """One device link. Subclasses set the class attributes and implement the I/O.

    Units at this edge are the vendor's (see ``joint_units``, ``gimbal_units``,
    ``torque_units``); calibration converts them to SI model units.
    """

    scheme: ClassVar[str] = ""
    #: a Clock (or its value); a transport whose clock its URL picks sets it per instance (mock://)
    clock: str = Clock.HOST
    joint_units: ClassVar[str] = JOINT_COUNTS
    gimbal_units: ClassVar[str] = "counts"
    torque_units: ClassVar[str] = TORQUE_MODEL_NM
    #: the servo rate (Hz) the URL itself names (``openhaptics:?rate=500``); None: 1000 Hz
    #: unless ``hb.open(url, rate_hz=...)`` says otherwise
    url_rate_hz: Optional[float] = None
    #: what clocks the servo loop when the URL names its rate (said when rate_hz disagrees)
    rate_clock: ClassVar[str] = "the device"
    #: the URL query options this transport takes (name, type, default, doc): ``__init__``
    #: refuses others and ill-typed values (URLError) and puts the values in ``opts``;
    #: ``hapticbridge info --options URL`` and the README's URL-options table list them
    options: ClassVar[tuple[Option, ...]] = (MODEL,)

    def __init__(self, url: DeviceURL, model: DeviceModel = OMNI) -> None:
        self.url = url
        #: every declared option's value (the URL's, typed and checked, else the default)
        self.opts: dict[str, Any] = self.parse_options(url)
        self.model = model
        self.period = 0.001
        self.is_open = False
        #: set by the device: called with an exception when the transport detects a
        #: device-side fault on its own (e.g. in a vendor callback); latches a fault
        self.on_fault: Optional[Callable[[BaseException], None]] = None

    @classmethod
    def query(cls, url: DeviceURL) -> dict[str, str]:
        """The URL's query options as text (a transport whose URLs hold a query of their
        own form overrides it)."""
        return url.params

    @classmethod
    def parse_options(cls, url: DeviceURL) -> dict[str, Any]:
        """Every declared option's value for ``url``; URLError for an unknown or ill-typed
        one. Nothing is opened: ``hapticbridge info --options`` checks a URL with it."""
        return parse_query(cls.options, cls.query(url), url.text, cls.scheme or url.scheme)

    def report_fault(self, exc: BaseException) -> None:
        """Tell the device about a fault found outside ``read``/``write`` (any thread)."""
        hook = self.on_fault
        if hook is not None:
            hook(exc)

    def configure(self, rate_hz: float) -> None:
        """Tell the transport the servo rate before ``open`` (default 1000 Hz); a rate the
        URL names (``url_rate_hz``) must agree, since ``rate_clock`` clocks the loop."""
        if self.url_rate_hz is not None and abs(self.url_rate_hz - float(rate_hz)) > 1e-9:
            raise URLError(f"{self.url.text!r}: ?rate={self.url_rate_hz:g} differs from the servo rate "
                           f"{float(rate_hz):g} Hz; {self.rate_clock} clocks the servo loop, so give "
                           f"one of them (or the same rate to both)")
        self.period = 1.0 / float(rate_hz)

    @abstractmethod
    def open(self) -> None:
        """Connect to the device. Raises TransportError with a clear reason."""

    @abstractmethod
    def close(self) -> None:
        """Zero the motors if still possible, then disconnect. Idempotent."""

    @abstractmethod
    def read(self, sample: RawSample, timeout: Optional[float] = None) -> bool:
        """Fill ``sample`` with the newest reading; True if it is fresh.

        Host/virtual clocks return at once; device clocks block up to
        ``timeout`` seconds for the next frame and return False on timeout.
        """

    @abstractmethod
    def write(self, cmd: MotorCommand) -> None:
        """Send one motor command (vendor units, already clamped by safety)."""

    def between_ticks(self) -> None:
        """Host clock: called by the servo loop after each tick, outside the timed
        tick, while it waits for the next deadline. A simulated device advances
        its physics here, as a real device's time passes between ticks, so the
        next ``read`` only hands over the sample. Default: nothing (not called)."""

    def works_between_ticks(self) -> bool:
        """Whether this transport does anything in ``between_ticks`` (host clock only)."""
        return self.clock == "host" and type(self).between_ticks is not Transport.between_ticks

    def clear_fault(self) -> None:
        """The application cleared a latched fault (``Device.clear_fault``): re-arm
        whatever the transport or its device switched off. Default: nothing."""

    def info(self) -> DeviceInfo:
        """What the transport knows of the device's identity."""
        return DeviceInfo(url=self.url.text, transport=self.scheme, model=self.model.name,
                          clock=self.clock)

    def calibration_defaults(self) -> dict:
        """Per-transport calibration defaults (offsets, signs, scales) for calibration.py."""
        return {}

    # -- callback clocks only -------------------------------------------------
    def start_clock(self, tick: Callable[[RawSample, MotorCommand], None]) -> None:
        """Callback clocks: call ``tick(sample, cmd)`` once per frame from the
        transport's thread; the transport reads into ``sample`` before and
        writes ``cmd`` after each call."""
        raise NotImplementedError(f"{type(self).__name__} has no callback clock")

    def stop_clock(self) -> None:
        raise NotImplementedError(f"{type(self).__name__} has no callback clock")

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url.text!r} open={self.is_open}>"
