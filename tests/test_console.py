"""Operator commands typed on the terminal: parsed into the runner's one command path."""

from __future__ import annotations

import pytest

from commander.console import ConsoleError, parse


@pytest.mark.parametrize(("line", "want"), [
    ("rejoin 2", ("rejoin", 2)), ("land 3\n", ("land", 3)), ("land", ("land_all", None)),
    ("  RTL ", ("rtl_all", None)), ("hold", ("hold_all", None)), ("start", ("start", None)), ("", None),
])
def test_parse(line, want):
    assert parse(line) == want


@pytest.mark.parametrize(("line", "says"), [
    ("rejoin", "needs a vehicle id"), ("rejoin 1 2", "one vehicle id"), ("land 1 2", "one vehicle id"),
    ("fly away", "unknown command 'fly away'"), ("hold 2", "unknown command"), ("help", "rejoin N"),
])
def test_bad_lines_say_what_would_do(line, says):
    with pytest.raises(ConsoleError, match=says):
        parse(line)
