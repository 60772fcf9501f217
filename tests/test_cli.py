"""The command line as a whole: one handler naming rule, one duration flag, every group registered."""
from __future__ import annotations

import argparse

import pytest

from hapticbridge import cli, record
from hapticbridge.cli import build_parser, main


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(command path, its parser) of every command and subcommand."""
    for action in parser._actions:  # noqa: SLF001 - argparse keeps its subparsers here
        if isinstance(action, argparse._SubParsersAction):  # noqa: SLF001
            for name, sub in action.choices.items():
                yield path + (name,), sub
                yield from _commands(sub, path + (name,))


def test_every_handler_is_named_cmd_and_its_command_path():
    found = {}
    for path, sub in _commands(build_parser()):
        func = sub.get_default("func")
        assert func is not None, path
        found[path] = func.__name__
    assert ("teleop", "leader") in found and ("emulate",) in found
    wrong = {" ".join(p): name for p, name in found.items() if name != "cmd_" + "_".join(p)}
    assert not wrong, f"handlers not named cmd_<command>: {wrong}"


@pytest.mark.slow
def test_record_takes_seconds_as_every_command_does(tmp_path, capsys):
    out = tmp_path / "r.mcap"
    assert main(["record", "mock://?realtime=0", "-o", str(out), "--seconds", "0.03", "--quiet"]) == 0
    assert len(record.load(out)) == 30
    # the old name still works, and help shows only --seconds
    assert main(["record", "mock://?realtime=0", "-o", str(out), "--duration", "0.02", "--quiet"]) == 0
    assert len(record.load(out)) == 20
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["record", "--help"])
    helptext = capsys.readouterr().out
    assert "--seconds" in helptext and "--duration" not in helptext
    for path, sub in _commands(build_parser()):
        assert "--duration" not in sub.format_help(), path


def test_a_command_group_that_cannot_be_imported_is_an_error_not_a_missing_command(monkeypatch):
    monkeypatch.setattr(cli, "COMMAND_MODULES", [*cli.COMMAND_MODULES, "hapticbridge.cli.no_such_group"])
    with pytest.raises(ModuleNotFoundError, match="no_such_group"):
        build_parser()
