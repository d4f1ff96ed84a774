"""Every `snapseg` line of the README is a valid command line of today's CLI (the walkthrough's lines are
also run, end to end: tests/e2e/test_readme_walkthrough.py)."""

import pytest

from helpers.readme import WALKTHROUGH, snapseg_commands
from snapseg.app.cli import COMMANDS, build_parser

LINES = snapseg_commands()


def test_readme_has_the_walkthrough_and_other_commands():
    assert len(snapseg_commands(WALKTHROUGH)) >= 10
    assert len(LINES) > len(snapseg_commands(WALKTHROUGH))


@pytest.mark.parametrize("argv", LINES, ids=[" ".join(a)[:60] for a in LINES])
def test_readme_line_parses(argv):
    assert argv[0] in COMMANDS, f"unknown subcommand {argv[0]!r}"
    build_parser(argv[0]).parse_args(argv)  # argparse exits 2 on an unknown flag or a bad value
