"""Progress of long loops (training steps, evaluated images, predicted pairs), for a person watching.

On a terminal, :class:`ProgressDisplay` draws a live `tqdm <https://tqdm.github.io>`_ bar: done/total, the
chosen metrics, the rate and the time left. Anywhere else (a pipe, a file, a CI log) it prints plain
lines instead, one at the first update, then at most one every ``line_every_s`` seconds or each tenth of
the work, and one at the end, so that a long run is never silent. Under ``torchrun`` only rank 0 builds
an enabled one (the trainer and the commands pass ``enabled=is_main``).

Example:
    >>> import io
    >>> log = io.StringIO()
    >>> progress = ProgressDisplay(4, desc="train", stream=log, line_every_s=0)
    >>> for step in range(1, 5):
    ...     progress.update(step, {"loss": 1.0 / step})
    >>> progress.close()
    >>> log.getvalue().splitlines()[-1].startswith("train: 4/4 steps (100%), loss 0.25")
    True
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Mapping
from typing import Any, TextIO

from tqdm import tqdm

from .logging import plain_number


def format_duration(seconds: float) -> str:
    """``h:mm:ss`` (or ``m:ss`` under an hour) of a non-negative number of seconds; ``?`` if unknown."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    whole = round(seconds)
    hours, rest = divmod(whole, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


def _terminal_size(stream: TextIO) -> tuple[int, int]:
    """(columns, lines) of the terminal behind ``stream``; (0, 0) when it has none or reports none."""
    try:
        size = os.get_terminal_size(stream.fileno())
    except (AttributeError, OSError, ValueError):
        return 0, 0
    return size.columns, size.lines


def _metric_text(metrics: Mapping[str, Any], keys: tuple[str, ...], separator: str) -> str:
    parts = []
    names = [name for key in keys for name in (sorted(m for m in metrics if m.startswith(key[:-1]))
                                                if key.endswith("*") else [key])]
    for key in names:
        value = plain_number(metrics.get(key))
        if isinstance(value, int | float) and not isinstance(value, bool):
            parts.append(f"{key}{separator}{value:.4g}")
    return ", ".join(parts)


class ProgressDisplay:
    """A live bar on a terminal, plain periodic lines elsewhere, nothing when disabled.

    Args:
        total: units of work (steps, images, pairs).
        initial: units already done (a resumed run).
        desc: what is progressing, shown first (``train``, ``evaluate``...).
        unit: the unit's name (``step``, ``image``, ``pair``).
        keys: metric names shown when :meth:`update` passes them (missing ones are left out); a name
            ending in ``*`` shows every metric with that prefix (``epe*``: ``epe``, ``epe_fused``...).
        stream: where to write (default stderr); a stream whose ``isatty()`` is true gets the bar.
        enabled: False makes every call a no-op (e.g. ranks other than 0).
        line_every_s: off a terminal, the shortest time between two plain lines.
        plain_lines: False leaves the plain lines to the caller (e.g. one line per item of its own):
            then only a terminal gets anything.
    """

    def __init__(self, total: int, *, initial: int = 0, desc: str = "", unit: str = "step",
                 keys: tuple[str, ...] = ("loss", "epe"), stream: TextIO | None = None, enabled: bool = True,
                 line_every_s: float = 30.0, plain_lines: bool = True) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.total, self.initial, self.done = max(1, int(total)), int(initial), int(initial)
        self.desc, self.unit, self.keys, self.line_every_s = desc, unit, tuple(keys), line_every_s
        isatty = getattr(self.stream, "isatty", None)
        terminal = bool(callable(isatty) and isatty())
        self.mode = "off" if not enabled else ("bar" if terminal else ("lines" if plain_lines else "off"))
        self._started = time.monotonic()
        self._last_line = -math.inf
        self._last_tenth = self.initial * 10 // self.total
        self._bar = None
        if self.mode == "bar":
            sized = min(_terminal_size(self.stream)) > 0  # a terminal that reports 0x0 gets 100x20
            self._bar = tqdm(total=self.total, initial=self.initial, desc=desc or None, unit=unit,
                             file=self.stream, dynamic_ncols=sized, ncols=None if sized else 100,
                             nrows=None if sized else 20, mininterval=0.2, leave=True)

    def update(self, done: int, metrics: Mapping[str, Any] | None = None) -> None:
        """Record that ``done`` units (in all) are finished, with the latest ``metrics``."""
        self.done = int(done)
        metrics = metrics or {}
        if self._bar is not None:
            self._bar.n = self.done
            self._bar.set_postfix_str(_metric_text(metrics, self.keys, "="), refresh=False)
            self._bar.refresh()
        elif self.mode == "lines":
            now = time.monotonic()
            tenth = self.done * 10 // self.total
            if now - self._last_line >= self.line_every_s or tenth > self._last_tenth or self.done >= self.total:
                self._last_line, self._last_tenth = now, tenth
                self.stream.write(self.line(metrics, now - self._started) + "\n")
                self.stream.flush()

    def line(self, metrics: Mapping[str, Any], elapsed_s: float) -> str:
        """The plain line for the current state after ``elapsed_s`` seconds."""
        fraction = self.done / self.total
        parts = [f"{self.desc + ': ' if self.desc else ''}{self.done}/{self.total} {self.unit}s ({fraction:.0%})"]
        shown = _metric_text(metrics, self.keys, " ")
        if shown:
            parts.append(shown)
        finished = self.done - self.initial
        if finished > 0 and elapsed_s > 0:
            rate = finished / elapsed_s
            parts.append(f"{rate:.3g} {self.unit}/s" if rate >= 1 else f"{1 / rate:.3g} s/{self.unit}")
            parts.append(f"{format_duration((self.total - self.done) / rate)} left")
        return ", ".join(parts)

    def close(self) -> None:
        """Finish the bar's line (the plain lines need nothing)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
