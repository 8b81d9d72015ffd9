"""Progress display of a sweep: a bar with rate and ETA on stderr.

On a terminal the bar is redrawn in place (carriage return); when stderr is
not a terminal (a log file, CI) plain lines are written, at most one every
``interval_s`` seconds, and one at the end.  The display is switched off with
``enabled=False`` (``optikit sweep --no-progress``); it is the only output of
the library that is not a result, and it never goes to stdout.

The rate counts only the points done by this run (not those found already done
by ``--resume``), so the ETA is the time the remaining points will take at the
pace seen so far.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["Progress", "format_duration"]


def format_duration(seconds: float) -> str:
    """``h:mm:ss`` (or ``m:ss`` under an hour); ``--:--`` when unknown."""
    if seconds is None or not seconds == seconds or seconds < 0 or seconds == float("inf"):
        return "--:--"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """A progress bar for ``total`` points.

    Parameters
    ----------
    total
        Number of points of the sweep.
    done
        Points already done before this run (``--resume``).
    label
        Text before the bar (the sweep's name).
    stream
        Where to draw; default ``sys.stderr``.
    enabled
        False draws nothing.
    interval_s
        Least time between two plain lines when the stream is not a terminal. [s]
    width
        Width of the bar in characters.
    """

    def __init__(self, total: int, done: int = 0, label: str = "sweep", stream: TextIO | None = None,
                 enabled: bool = True, interval_s: float = 5.0, width: int = 28):
        self.total = int(total)
        self.start_done = int(done)
        self.done = int(done)
        self.errors = 0
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.interval_s = float(interval_s)
        self.width = int(width)
        self.t0 = time.perf_counter()
        self._last_line = -1e9
        self._width_drawn = 0
        self._closed = False
        try:
            self.tty = bool(self.stream.isatty())
        except (AttributeError, ValueError):
            self.tty = False

    # ------------------------------------------------------------------
    @property
    def elapsed_s(self) -> float:
        """Time since the display started. [s]"""
        return time.perf_counter() - self.t0

    @property
    def rate_points_s(self) -> float:
        """Points done by this run per second. [1/s]"""
        new = self.done - self.start_done
        el = self.elapsed_s
        return new / el if el > 0 and new > 0 else 0.0

    @property
    def eta_s(self) -> float:
        """Estimated time to finish at the current rate. [s]"""
        r = self.rate_points_s
        return (self.total - self.done) / r if r > 0 else float("inf")

    def text(self) -> str:
        """The current line (without carriage return)."""
        frac = self.done / self.total if self.total else 1.0
        fill = int(round(frac * self.width))
        bar = "#" * fill + "-" * (self.width - fill)
        err = f"  {self.errors} failed" if self.errors else ""
        return (f"{self.label} [{bar}] {self.done}/{self.total} {100 * frac:5.1f}%  "
                f"{self.rate_points_s:.2f} pt/s  elapsed {format_duration(self.elapsed_s)}  "
                f"ETA {format_duration(self.eta_s if self.done < self.total else 0.0)}{err}")

    # ------------------------------------------------------------------
    def start(self) -> "Progress":
        """Draw the initial state."""
        self._draw(force=True)
        return self

    def update(self, n: int = 1, errors: int = 0) -> None:
        """``n`` more points are done, ``errors`` of them failed."""
        self.done += int(n)
        self.errors += int(errors)
        self._draw(force=False)

    def close(self, message: str | None = None) -> None:
        """Draw the final state and end the line."""
        if self._closed:
            return
        self._closed = True
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\r" + self._padded() + "\n")
        else:
            self.stream.write(self.text() + "\n")
        if message:
            self.stream.write(message + "\n")
        self.stream.flush()

    def _draw(self, force: bool) -> None:
        if not self.enabled or self._closed:
            return
        if self.tty:
            self.stream.write("\r" + self._padded())
            self.stream.flush()
            return
        now = time.perf_counter()
        if force or now - self._last_line >= self.interval_s:
            self._last_line = now
            self.stream.write(self.text() + "\n")
            self.stream.flush()

    def _padded(self) -> str:
        """The line, padded to cover a longer previous one on a terminal."""
        text = self.text()
        out = text.ljust(self._width_drawn)
        self._width_drawn = len(text)
        return out

    def __enter__(self) -> "Progress":
        return self.start()

    def __exit__(self, *exc) -> bool:
        self.close()
        return False
