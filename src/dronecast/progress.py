"""Progress bars that suit where they are read: tqdm's redrawn line on a terminal; in a log file or a
pipe (the stream is not a terminal), whole plain lines, at most one every :data:`LOG_INTERVAL_S`
seconds and the last one when the bar ends (also for bars a terminal clears), so that a redirected
log stays readable."""

from __future__ import annotations

import sys
import time

from tqdm import tqdm

LOG_INTERVAL_S = 10.0


class _Lines:
    """A stream for tqdm that turns its carriage-return redraws into whole lines."""

    def __init__(self, stream) -> None:
        self.stream = stream

    def write(self, text: str) -> None:
        line = text.replace("\r", "").strip()
        if line:  # tqdm also writes blanks to clear its line, and a bare newline when it ends
            self.stream.write(line + "\n")

    def flush(self) -> None:
        self.stream.flush()


class _LogBar(tqdm):
    """tqdm whose refreshes (also those asked for by ``set_postfix``) print at most one line every
    :data:`LOG_INTERVAL_S`; the final state is printed when the bar closes."""

    _last_line_s = -float("inf")

    def refresh(self, nolock: bool = False, lock_args=None) -> bool:
        now = time.monotonic()
        if now - self._last_line_s < LOG_INTERVAL_S:
            return False
        self._last_line_s = now
        return super().refresh(nolock=nolock, lock_args=lock_args)


def progress_bar(iterable=None, **kwargs) -> tqdm:
    """``tqdm(iterable, **kwargs)`` on a terminal; plain lines (see the module) on any other stream
    (``file``, default stderr)."""
    stream = kwargs.pop("file", None) or sys.stderr
    isatty = getattr(stream, "isatty", None)
    if isatty is not None and isatty():
        return tqdm(iterable, file=stream, **kwargs)
    kwargs.setdefault("mininterval", LOG_INTERVAL_S)
    kwargs["leave"] = True  # a log keeps every bar's final state (a terminal may clear transient ones)
    return _LogBar(iterable, file=_Lines(stream), ascii=True, ncols=100, dynamic_ncols=False, **kwargs)
