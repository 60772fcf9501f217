"""Every transport declares its URL query options once (``Transport.options``); the same
declarations parse the query, refuse unknown or ill-typed options with URLError before
anything opens, list the options for ``hapticbridge info --options URL``, and make the
README's URL-options table."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

import hapticbridge as hb
from hapticbridge.cli import main
from hapticbridge.errors import URLError
from hapticbridge.transports.base import known_schemes, parse_url, transport_class

README = Path(__file__).resolve().parents[1] / "README.md"
#: the README's order of the schemes
SCHEMES = ["mock", "serial", "can", "openhaptics", "replay"]
#: a URL of each scheme with a path, to which options are added (constructing opens nothing)
BASE = {"mock": "mock://", "serial": "serial:/dev/does-not-exist-hb", "can": "can:virtual:hb_options",
        "openhaptics": "openhaptics:Device2", "replay": None}


def build(url: str):
    u = parse_url(url)
    return transport_class(u.scheme)(u)


def test_the_readme_lists_the_schemes_this_test_knows():
    assert sorted(SCHEMES) == known_schemes()


# -- unknown and ill-typed options: one error, before anything opens -------------------------
@pytest.mark.parametrize("url", ["serial:loop://?foo=1", "can:virtual:x?bar=2",
                                 "serial:/dev/does-not-exist-hb?baud=9600&colour=red",
                                 "can:virtual:x?node=2&baud=9600"])   # baud is serial's, not can's
def test_unknown_options_of_the_firmware_links_are_refused(url):
    with pytest.raises(URLError, match="unknown option") as ei:
        build(url)
    assert "link_timeout" in str(ei.value)          # the message names the known ones


def test_an_unknown_option_is_refused_before_the_port_opens():
    # loop:// would open and wait connect_timeout for a HELLO that never comes
    with pytest.raises(URLError, match="foo"):
        hb.open("serial:loop://?foo=1&connect_timeout=5")


@pytest.mark.parametrize("url", [
    "serial:/dev/ttyACM0?connect_timeout=nan", "serial:/dev/ttyACM0?watchdog_ms=nan",
    "serial:/dev/ttyACM0?link_timeout=inf", "serial:/dev/ttyACM0?link_timeout=0",
    "serial:/dev/ttyACM0?rate=0", "serial:/dev/ttyACM0?rate=fast", "serial:/dev/ttyACM0?scale=0",
    "serial:/dev/ttyACM0?connect_timeout=-1", "serial:/dev/ttyACM0?baud=0",
    "can:virtual:x?node=16", "can:virtual:x?node=one", "can:virtual:x?bitrate=0",
    "can:virtual:x?scale=128", "serial:", "can:virtual",
    "mock://?tremor=nan", "mock://?seed=1.5", "mock://?realtime=2", "mock://?model=banana",
    "openhaptics:?priority=70000", "openhaptics:?cpr=0", "openhaptics:?joints=both",
])
def test_ill_typed_or_out_of_range_options_are_a_url_error(url):
    with pytest.raises(URLError):
        build(url)


def test_process_mode_refuses_a_bad_option_before_its_process_starts(monkeypatch):
    import hapticbridge.process_device as pd

    def no_process(*args, **kwargs):
        raise AssertionError("the servo process was started for a bad URL")
    monkeypatch.setattr(pd, "ProcessDevice", no_process)
    with pytest.raises(URLError, match="colour"):
        hb.open("mock://?realtime=0&colour=red", process=True)


def test_a_bad_model_in_the_url_is_a_url_error_at_open():
    with pytest.raises(URLError, match="banana"):
        hb.open("mock://?realtime=0&model=banana")


# -- the schema: what each transport takes ----------------------------------------------------
@pytest.mark.parametrize("scheme", [s for s in SCHEMES if BASE[s]])
def test_every_declared_option_is_taken_at_its_default(scheme):
    cls = transport_class(scheme)
    for o in cls.options:
        if o.default is None:
            continue
        base = BASE[scheme]
        url = f"{base}{'&' if '?' in base else '?'}{o.name}={o.default_str}"
        assert cls.parse_options(parse_url(url))[o.name] == o.default, url


def test_the_parsed_values_are_typed():
    t = build("serial:/dev/ttyACM0?rate=500&watchdog_ms=2.5&link_timeout=0.1&scale=25&baud=115200")
    assert (t.rate_hz, t.watchdog_us, t.link_timeout, t.scale, t.baud) == (500, 2500, 0.1, 25, 115200)
    t = build("can:virtual:x?node=3&bitrate=500000")
    assert (t.node, t.bitrate, t.scale) == (3, 500000, 20)
    t = build("mock://?realtime=off&hand=Circle&q0=0.1,0.4,0.5")
    assert t.clock == "virtual" and t.hand_name == "circle" and t.opts["q0"] == (0.1, 0.4, 0.5)


# -- hapticbridge info --options ----------------------------------------------------------------
@pytest.mark.parametrize("scheme", SCHEMES)
def test_info_options_lists_a_bare_schemes_options_without_opening(scheme, capsys):
    assert main(["info", "--options", f"{scheme}:"]) == 0
    out = capsys.readouterr().out
    cls = transport_class(scheme)
    rows = {ln.split()[0]: ln for ln in out.splitlines()[2:]}
    assert list(rows) == [o.name for o in cls.options]
    for o in cls.options:
        assert o.type_name in rows[o.name] and o.default_str in rows[o.name] and o.doc in rows[o.name]


def test_info_options_as_json_and_with_the_urls_own(capsys):
    assert main(["info", "--options", "--json", "serial:/dev/does-not-exist-hb?rate=500"]) == 0
    out = json.loads(capsys.readouterr().out)
    names = [o["name"] for o in out["options"]]
    assert names == [o.name for o in transport_class("serial").options]
    assert out["given"] == {"rate": 500}
    scale = next(o for o in out["options"] if o["name"] == "scale")
    assert (scale["type"], scale["default"], scale["range"]) == ("int", 20, "1..127")


def test_info_options_refuses_a_bad_option(capsys):
    assert main(["info", "--options", "can:virtual:x?bar=2"]) == 1
    assert "unknown option(s) bar" in capsys.readouterr().err


# -- the README's table -------------------------------------------------------------------------
def test_the_readme_url_options_table_is_the_declared_options():
    from hapticbridge.transports.options import options_markdown
    text = README.read_text(encoding="utf-8")
    m = re.search(r"<!-- url-options:.*?-->\n(.*?)\n<!-- /url-options -->", text, re.S)
    assert m, "README: the URL-options table's markers are missing"
    assert m.group(1) == options_markdown(SCHEMES), (
        "README's URL-options table differs from the transports' declared options; paste "
        "hapticbridge.transports.options.options_markdown(SCHEMES) between its markers")


def test_the_model_option_names_every_model():
    from hapticbridge.model import MODELS
    from hapticbridge.transports.options import MODEL
    assert MODEL.choices == tuple(MODELS)
    assert all(MODEL in transport_class(s).options for s in SCHEMES)
