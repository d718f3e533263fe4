"""Every ``lapnav COMMAND --help`` is self-contained: it points at docs/interfaces.md (in the repository), never
at the development contract (CONTRACT.md / ../shared), which users do not have; the long commands document
--quiet for their progress bar."""

from __future__ import annotations

import contextlib
import io

import pytest

from lapnav_ros.cli.main import build_parser, command_table

COMMANDS = sorted(command_table())
QUIET = {"run-bag", "sim", "import-scared", "import-folder", "localize-bag", "eval-depth"}


def help_text(command: str) -> str:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), pytest.raises(SystemExit):
        build_parser(command).parse_args([command, "--help"])
    return buf.getvalue()


@pytest.mark.parametrize("command", COMMANDS)
def test_help_has_no_pointer_users_cannot_follow(command):
    text = help_text(command)
    assert text.strip()
    for bad in ("CONTRACT", "../shared"):
        assert bad not in text, f"lapnav {command} --help cites {bad}:\n{text}"
    if command in QUIET:
        assert "--quiet" in text


def test_top_level_help_points_at_the_interfaces_document():
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), pytest.raises(SystemExit):
        build_parser().parse_args(["--help"])
    assert "docs/interfaces.md" in buf.getvalue() and "CONTRACT" not in buf.getvalue()
    assert QUIET <= set(COMMANDS)
