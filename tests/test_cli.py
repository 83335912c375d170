"""The command line: every command has --help, and the top level lists them all."""

import subprocess
import sys

import pytest

from edge.cli import COMMANDS, build_parser


def test_top_level_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "edge.cli", "--help"], capture_output=True, text=True, check=True).stdout
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_has_help(name, capsys):
    parser = build_parser(only=name)
    with pytest.raises(SystemExit) as exc:
        parser.parse_args([name, "--help"])
    assert exc.value.code == 0
    assert "usage: roughlog " + name in capsys.readouterr().out


def test_unknown_command_is_refused():
    proc = subprocess.run([sys.executable, "-m", "edge.cli", "no-such-command"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "invalid choice" in proc.stderr
