"""Progress bars that suit where the output goes.

On a terminal, ``tqdm`` as usual. When stderr is a file or a pipe (``nohup ... &``, CI,
a job scheduler), a plain line every ``LINE_SECONDS`` (and at the end) instead of a
flood of carriage returns, so a log stays readable with ``tail``.
"""

from __future__ import annotations

import sys

LINE_SECONDS = 30.0


class _Lines:
    """A file-like object that turns tqdm's carriage-return updates into lines."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, s: str) -> None:
        for part in s.replace("\r", "\n").split("\n"):
            part = part.strip()
            if part:
                self.stream.write(part + "\n")

    def flush(self) -> None:
        self.stream.flush()


def _interactive(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def tqdm(iterable=None, *args, **kw):
    """``tqdm.auto.tqdm`` on a terminal; periodic plain lines anywhere else."""
    from tqdm.auto import tqdm as _tqdm

    stream = kw.get("file") or sys.stderr
    if kw.get("disable") or _interactive(stream):
        return _tqdm(iterable, *args, **kw)
    kw.update(
        file=_Lines(stream),
        mininterval=max(float(kw.get("mininterval") or 0.0), LINE_SECONDS),
        ascii=True,
        dynamic_ncols=False,
        ncols=kw.get("ncols") or 100,
    )
    bar = _tqdm(iterable, *args, **kw)
    # tqdm redraws on every set_postfix / set_description; in a log that is a line per
    # iteration. Let the update interval alone decide when a line is written.
    for name in ("set_postfix", "set_description"):
        setattr(bar, name, _no_refresh(getattr(bar, name)))
    return bar


def _no_refresh(method):
    def call(*args, **kw):
        kw["refresh"] = False
        return method(*args, **kw)

    return call
