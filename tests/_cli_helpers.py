"""Shared checks of the ``dualshield`` command line's output in tests."""

from __future__ import annotations

import pytest


def one_line_error(capsys: pytest.CaptureFixture[str], prog: str) -> str:
    """The single stderr line of a refused command (stdout empty); returns its message."""
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1 and captured.err.endswith("\n"), captured.err
    assert lines[0].startswith(f"{prog}: error: "), lines[0]
    return lines[0][len(f"{prog}: error: "):]
