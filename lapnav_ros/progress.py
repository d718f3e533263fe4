"""Progress of the long commands (run-bag, sim, import-*, localize-bag, eval-depth, train-*): tqdm on stderr,
with count, rate and ETA.

On a terminal the bar is redrawn in place (at most every 0.1 s). When stderr is not a terminal (a log file, CI,
``make demo``'s logs, a pipe) the same text is written as plain lines — one when the bar starts, then at most one
every ``LOG_INTERVAL_S`` seconds, and the final one — with no carriage returns, so logs stay readable.
``quiet=True`` (the commands' ``--quiet``) or ``TQDM_DISABLE=1`` turns it off. Messages printed while a bar is
shown go through ``echo`` so they do not tear the bar."""

from __future__ import annotations

import shutil
import sys

from tqdm import tqdm

LOG_INTERVAL_S = 30.0


class _Lines:
    """A stream for tqdm off a terminal: every refresh becomes one whole line (no ``\\r``); repeats dropped."""

    def __init__(self, stream):
        self.stream = stream
        self._last = ""

    def write(self, s: str) -> None:
        for part in s.replace("\r", "\n").split("\n"):
            part = part.rstrip()
            if part and part != self._last:
                self.stream.write(part + "\n")
                self._last = part

    def flush(self) -> None:
        self.stream.flush()


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def bar(total: int | None = None, desc: str = "", unit: str = "frame", quiet: bool = False, stream=None, **kw) -> tqdm:
    """A tqdm progress bar on ``stream`` (default stderr). Use as a context manager or close() it."""
    stream = sys.stderr if stream is None else stream
    opts = {"total": total, "desc": desc, "unit": unit, "leave": True, "smoothing": 0.1}
    if quiet:
        opts["disable"] = True
    if _isatty(stream):
        size = shutil.get_terminal_size((100, 24))  # a terminal of unknown size (0 x 0) hides tqdm's bar
        opts.update(
            file=stream, ncols=size.columns if size.columns > 0 else 100, nrows=size.lines if size.lines > 0 else 24
        )
    else:
        opts.update(file=_Lines(stream), mininterval=LOG_INTERVAL_S, ncols=100, ascii=True)
    opts.update(kw)
    return tqdm(**opts)


def echo(msg: str, file=None) -> None:
    """print() that clears and redraws a bar shown on the terminal (stdout by default), flushed."""
    file = sys.stdout if file is None else file
    tqdm.write(msg, file=file)
    file.flush()
