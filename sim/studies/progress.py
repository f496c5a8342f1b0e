"""Progress of the bench's long steps: tqdm on a terminal, plain lines in a log.

On a terminal (stderr is a tty) this is tqdm, as before. Otherwise (a log file, a pipe,
CI) a bar would be silent (tqdm's ``disable=None``) or a mess of carriage returns, so
each bar writes plain lines to stderr instead: one per step for coarse steps
(``every_s=0``), and for fine ones (poses) one when ``every_s`` seconds have passed
since the last line, and always one when the bar completes, each with the elapsed time.
In a worker process (a sweep's process pool) nothing is written: the sweep reports its
tasks itself, and hundreds of workers' phase lines would bury that. Nor inside
:func:`silenced` (a sweep's tasks run in its own process).
"""

from __future__ import annotations

import multiprocessing
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

from tqdm import tqdm


class LineProgress:
    """The part of tqdm's interface the studies use, written as lines.

    Args:
        total: Number of steps.
        desc: What is counted (the line's prefix).
        unit: Name of one step ("pose", "step").
        every_s: Least time between two lines before the last step [s]; 0 for a line per step.
        file: Where the lines go (default ``sys.stderr``, read when writing).
    """

    def __init__(self, total: int, desc: str, unit: str, every_s: float = 10.0, file=None):
        self.total, self.desc, self.unit, self.every_s = int(total), desc, unit, float(every_s)
        self.file = file
        self.n = 0
        self.start = self._last = time.perf_counter()
        self._done = False

    def _write(self, what: str | None) -> None:
        if multiprocessing.parent_process() is not None or _silenced:
            return
        elapsed = time.perf_counter() - self.start
        detail = f": {what}" if what else ""
        plural = "" if self.total == 1 else "s"
        print(f"{self.desc}: {min(self.n, self.total)}/{self.total} {self.unit}{plural}{detail} ({elapsed:.1f} s)",
              file=self.file or sys.stderr, flush=True)
        self._last = time.perf_counter()

    def update(self, n: int = 1, what: str | None = None) -> None:
        """Count ``n`` more steps; ``what`` names the step just finished (shown in the line)."""
        self.n += n
        finished = self.n >= self.total
        if finished and self._done:
            return
        if finished or time.perf_counter() - self._last >= self.every_s:
            self._done = finished
            self._write(what)

    def close(self) -> None:
        """Nothing to clear: every line stays in the log."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Bar:
    """tqdm with ``update(n, what)``: ``what`` becomes the bar's postfix."""

    def __init__(self, bar: tqdm):
        self.bar = bar

    def update(self, n: int = 1, what: str | None = None) -> None:
        if what:
            self.bar.set_postfix_str(what, refresh=False)
        self.bar.update(n)

    def close(self) -> None:
        self.bar.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_silenced = 0  # depth of silenced() blocks


@contextmanager
def silenced() -> Iterator[None]:
    """Bars opened inside write nothing, as in a sweep's workers: its in-process tasks printed
    their worlds' phase lines, three of them before a one-line error (audit G)."""
    global _silenced
    _silenced += 1
    try:
        yield
    finally:
        _silenced -= 1


def progress(total: int, desc: str, unit: str = "pose", every_s: float = 10.0, file=None):
    """A progress bar on a terminal, :class:`LineProgress` otherwise (see the module)."""
    stream = file or sys.stderr
    isatty = getattr(stream, "isatty", None)
    if isatty is not None and isatty() and not _silenced:
        return _Bar(tqdm(total=total, desc=desc, unit=unit, leave=False, file=stream))
    return LineProgress(total, desc, unit, every_s, file)
