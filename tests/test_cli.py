"""The `stepsight` command line: discovery of subcommands and a broken plug-in's isolation."""

from importlib.metadata import EntryPoint

import pytest

from perception import cli


def test_every_subcommand_is_registered():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert {"estimate", "bench", "eval", "make-dataset", "stream", "view", "simulate", "controller"} <= set(sub.choices)


def test_a_broken_entry_point_is_reported_on_use_not_at_startup(monkeypatch, capsys):
    broken = EntryPoint(name="broken", value="control.does_not_exist:register_cli", group="stepsight.commands")
    monkeypatch.setattr(cli, "entry_points", lambda group: [broken])
    parser = cli.build_parser()  # still builds: the other commands keep working
    sub = next(a for a in parser._actions if a.dest == "command")
    assert "estimate" in sub.choices and "broken" in sub.choices
    assert cli.main(["broken", "--anything"]) == 2
    err = capsys.readouterr().err
    assert "unavailable" in err and "control.does_not_exist" in err and "ModuleNotFoundError" in err


def test_no_command_prints_help_and_fails(capsys):
    assert cli.main([]) == 2
    assert "usage: stepsight" in capsys.readouterr().out


def test_unknown_command_is_an_argparse_error():
    with pytest.raises(SystemExit) as e:
        cli.main(["no-such-command"])
    assert e.value.code == 2
