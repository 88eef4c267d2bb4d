"""A progress line on the terminal for commands that take more than a few seconds (stdlib only).

It draws on stderr only when stderr is a terminal and the command prints no JSON; otherwise it
says nothing, so logs and piped output stay as they are. With a total it is a bar
(`[#######.........] 3/8 eval synthetic-2  12 s`), without one a counter of steps and seconds.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

WIDTH = 24


class Progress:
    """Args:
    label: what is being done (e.g. "eval").
    total: the number of steps, or None when unknown.
    enabled: draw at all (default: stderr is a terminal).
    stream: where to draw (default sys.stderr).
    """

    def __init__(
        self,
        label: str,
        total: int | None = None,
        enabled: bool | None = None,
        stream: TextIO | None = None,
    ):
        self.label, self.total, self.done = label, total, 0
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.t0 = time.perf_counter()
        self._drawn = False

    def line(self, note: str = "") -> str:
        """The text of the progress line as it stands."""
        seconds = f"{time.perf_counter() - self.t0:.0f} s"
        if self.total:
            filled = round(WIDTH * min(self.done, self.total) / self.total)
            head = f"[{'#' * filled}{'.' * (WIDTH - filled)}] {self.done}/{self.total}"
        else:
            head = f"[{self.done}]"
        return " ".join(p for p in (head, self.label, note, seconds) if p)

    def update(self, step: int = 1, note: str = "") -> None:
        """Advance by `step` and redraw with a short note."""
        self.done += step
        self.draw(note)

    def draw(self, note: str = "") -> None:
        if self.enabled:
            self.stream.write("\r\033[K" + self.line(note))
            self.stream.flush()
            self._drawn = True

    def print(self, message: str) -> None:
        """Print a message above the progress line (to stdout) and redraw the line."""
        self.clear()
        print(message)
        self.draw()

    def clear(self) -> None:
        if self._drawn:
            self.stream.write("\r\033[K")
            self.stream.flush()
            self._drawn = False

    def __enter__(self) -> Progress:
        self.draw()
        return self

    def __exit__(self, *exc) -> None:
        self.clear()


def progress_log(
    progress: Progress,
    quiet: bool,
    advance_on: tuple[str, ...] | None = None,
    notes: bool = True,
):
    """A `log(message)` callback for functions that report as they go.

    A message that starts with one of `advance_on` (any message, when it is None) advances the
    progress line and becomes its note; the others are printed above it. Where the line is not
    drawn every message is printed as before: to stderr when `quiet` (JSON on stdout), else to
    stdout. `notes=False` draws the line without the messages (when they only count steps).
    """

    def log(message: str) -> None:
        text = message.strip()
        if not progress.enabled:
            print(message, file=sys.stderr if quiet else sys.stdout)
        elif advance_on is None or text.startswith(advance_on):
            progress.update(1, text.splitlines()[0][:60] if text and notes else "")
        else:
            progress.print(message)

    return log
