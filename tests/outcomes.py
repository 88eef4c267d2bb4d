"""What a case of the bad-input corpus expects, and how a command's outcome is checked: shared by
test_bad_input.py and test_bad_recordings.py."""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pointocc.cli import main


@dataclass
class Error:
    """Exit code 2 and a one-line message matching `pattern` (a regex), no traceback."""

    pattern: str


@dataclass
class Valid:
    """Exit code 0; `check(tmp)` asserts the documented output."""

    check: Callable[[Path], None]


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    err = capsys.readouterr().err
    return code, err


def assert_outcome(expect, code: int, err: str, tmp: Path) -> None:
    assert "Traceback" not in err, err
    if isinstance(expect, Error):
        assert code == 2, (code, err)
        last = err.strip().splitlines()[-1] if err.strip() else ""
        assert "error:" in last or "error:" in err, err
        assert re.search(expect.pattern, err), f"{expect.pattern!r} not in {err!r}"
    else:
        assert code == 0, err
        expect.check(tmp)
