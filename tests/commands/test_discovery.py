"""A command is one module: `ofmpnet.commands.command_modules` finds every module with the protocol, and one
more module in the package's path is one more `ofmpnet` subcommand, with nothing else changed."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

import ofmpnet.commands
from ofmpnet.cli import main
from ofmpnet.commands import command_modules

PACKAGE = Path(ofmpnet.commands.__file__).parent


def test_every_module_but_the_shared_options_is_a_command():
    modules = {path.stem for path in PACKAGE.glob("*.py")} - {"__init__", "options"}
    assert set(command_modules()) == modules
    assert list(command_modules()) == sorted(modules)


def test_a_new_module_is_a_new_command(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture[str]):
    (tmp_path / "hello.py").write_text(
        '"""`ofmpnet hello`."""\n'
        "from ofmpnet.commands.options import positive_int\n"
        'HELP = "say hello"\n'
        "def add_arguments(parser):\n"
        '    parser.add_argument("--times", type=positive_int, default=1)\n'
        "def run(args):\n"
        '    print("hello " * args.times)\n'
        "    return 0\n")
    monkeypatch.setattr(ofmpnet.commands, "__path__", [*ofmpnet.commands.__path__, str(tmp_path)])
    monkeypatch.delitem(sys.modules, "ofmpnet.commands.hello", raising=False)
    assert main(["hello", "--times", "2"]) == 0
    assert capsys.readouterr().out.strip() == "hello hello"
    with pytest.raises(SystemExit):
        main(["hello", "--times", "0"])  # the shared argparse types come with it
    assert "must be at least 1" in capsys.readouterr().err
    sys.modules.pop("ofmpnet.commands.hello", None)
