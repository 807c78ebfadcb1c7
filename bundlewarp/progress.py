"""What long stages say on stderr: one tqdm bar per stage (rate, time left) and one-line stage
announcements, the same way everywhere.

    from bundlewarp.progress import progress, say
    say("[data] collecting 16 worlds x 300 steps")
    with progress(300, "collect quadrotor", unit="step") as bar:
        for t in range(300):
            ...
            bar.update()                      # one step done
            bar.set_postfix(loss=f"{x:.3g}")  # optional figures beside the bar

Bars are drawn only when stderr is a terminal (a log file gets no carriage-return clutter).
:func:`set_quiet` silences bars, announcements and Warp's start-up banner and "Module ... load"
lines for the whole process (``--quiet`` on the command line does it); warnings and errors still
go to stderr. :func:`warp_to_stderr` sends Warp's informational lines to stderr instead of
stdout (the command line always does: its stdout carries only results).
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from collections.abc import Iterator

__all__ = ["progress", "say", "set_quiet", "is_quiet", "warp_to_stderr", "Bar"]

_quiet = False


def set_quiet(quiet: bool = True) -> None:
    """Silence (``True``) or restore (``False``) every progress bar and stage announcement of this
    process, and Warp's informational output (``warp.config.log_level`` to ``LOG_WARNING``, back
    to ``LOG_INFO``): its start-up banner and "Module ... load" lines."""
    if not isinstance(quiet, bool):
        raise ValueError(f"quiet: got {quiet!r}; accepted: True or False")
    import warp as wp

    global _quiet
    _quiet = quiet
    wp.config.log_level = wp.LOG_WARNING if quiet else wp.LOG_INFO


def is_quiet() -> bool:
    """Whether :func:`set_quiet` silenced bars and announcements."""
    return _quiet


class _StderrLogger:
    """A Warp logger that writes debug and info lines to stderr and hands warnings and errors to
    the logger it replaced (Warp's default one sends those to stderr already)."""

    def __init__(self, previous):
        self._previous = previous

    def debug(self, message: str) -> None:
        _write(message)

    info = debug

    def warning(self, message: str, category=None, stacklevel: int = 1) -> None:
        self._previous.warning(message, category=category, stacklevel=stacklevel + 1)

    def error(self, message: str) -> None:
        self._previous.error(message)


def warp_to_stderr() -> None:
    """Route Warp's start-up banner and "Module ... load" lines to stderr (``warp.set_logger``)."""
    import warp as wp

    if not isinstance(wp.get_logger(), _StderrLogger):
        wp.set_logger(_StderrLogger(wp.get_logger()))


def say(message: str) -> None:
    """A one-line stage announcement on stderr (kept in logs; silent after ``set_quiet()``)."""
    if not _quiet:
        _write(message)


def _write(line: str) -> None:
    """One line on stderr, above any bar being drawn (the bar is redrawn below it)."""
    from tqdm import tqdm

    tqdm.write(line, file=sys.stderr)
    sys.stderr.flush()


class Bar:
    """The handle :func:`progress` yields: ``update(n)`` after ``n`` more units of work,
    ``set_postfix(**figures)`` to show figures beside the bar. Does nothing when no bar is drawn."""

    def __init__(self, bar=None):
        self._bar = bar

    @property
    def drawn(self) -> bool:
        """Whether a bar is on the terminal."""
        return self._bar is not None

    def update(self, n: int = 1) -> None:
        if self._bar is not None and n:
            self._bar.update(n)

    def set_postfix(self, **figures) -> None:
        if self._bar is not None:
            self._bar.set_postfix(figures, refresh=False)


@contextmanager
def progress(total: int | None, desc: str, unit: str = "it", initial: int = 0, enabled: bool = True) -> Iterator[Bar]:
    """A progress bar on stderr for ``total`` units of work (``None``: unknown), starting at
    ``initial`` (a resumed stage), labelled ``desc``. Drawn only when ``enabled`` (a caller's own
    switch), stderr is a terminal and :func:`set_quiet` has not been called; closed when the block
    ends (also on an exception)."""
    if total is not None and (not isinstance(total, int) or total < 0):
        raise ValueError(f"total: got {total!r}; accepted: None or an int >= 0")
    stream = sys.stderr
    if _quiet or not enabled or not getattr(stream, "isatty", lambda: False)():
        yield Bar()
        return
    from tqdm import tqdm

    bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, file=stream, dynamic_ncols=True, leave=True)
    try:
        yield Bar(bar)
    finally:
        bar.close()
