"""User-facing output for commands: messages on stderr and a progress bar.

The progress bar is drawn only when stderr is a terminal and ``--quiet`` was not given, so
logs and CI output stay clean. Results (summaries, JSON) go to stdout; everything else to
stderr.
"""

import sys
import time
from typing import Optional, TextIO


class _NoProgress:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


class _Progress:
    """A one-line bar: percentage, count, rate; redrawn at most 10 times a second."""

    def __init__(self, stream: TextIO, total: Optional[int], unit: str):
        self.stream, self.total, self.unit = stream, total, unit
        self.n = 0
        self.t0 = time.monotonic()
        self._last = 0.0

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self._last >= 0.1:
            self._last = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        rate = self.n / max(now - self.t0, 1e-9)
        if self.total:
            frac = min(self.n / self.total, 1.0)
            bar = "#" * int(frac * 30)
            text = f"\r[{bar:<30}] {100 * frac:5.1f}% {_si(self.n)}{self.unit} {_si(rate)}{self.unit}/s"
        else:
            text = f"\r{_si(self.n)}{self.unit} {_si(rate)}{self.unit}/s"
        self.stream.write(text)
        self.stream.flush()

    def close(self) -> None:
        self._draw(time.monotonic())
        self.stream.write("\n")
        self.stream.flush()


def _si(x: float) -> str:
    for div, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= div:
            return f"{x / div:.2f} {prefix}"
    return f"{x:.0f} "


class UI:
    """Messages and progress for one command run."""

    def __init__(self, quiet: bool = False, verbose: bool = False,
                 stream: Optional[TextIO] = None, out: Optional[TextIO] = None):
        self.quiet, self.is_verbose = quiet, verbose
        self.stream = stream if stream is not None else sys.stderr
        self.out = out if out is not None else sys.stdout

    def info(self, msg: str) -> None:
        """A normal progress message (stderr), hidden by --quiet."""
        if not self.quiet:
            print(msg, file=self.stream)

    def verbose(self, msg: str) -> None:
        """Detail shown only with --verbose."""
        if self.is_verbose:
            print(msg, file=self.stream)

    def warn(self, msg: str) -> None:
        """A warning, always shown (stderr)."""
        print(f"warning: {msg}", file=self.stream)

    def result(self, text: str) -> None:
        """A result (summary, JSON) on stdout."""
        print(text, file=self.out)

    def progress(self, total: Optional[int] = None, unit: str = "S"):
        """A progress bar on stderr if it is a terminal and not --quiet; else a no-op."""
        isatty = getattr(self.stream, "isatty", lambda: False)()
        if self.quiet or not isatty:
            return _NoProgress()
        return _Progress(self.stream, total, unit)
