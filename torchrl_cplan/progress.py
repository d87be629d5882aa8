"""Progress bars for long work that stay readable in a log file.

On a terminal, :func:`progress_bar` is a plain ``tqdm`` bar. When its stream is not a terminal (``nohup``, a CI log, a
file), tqdm would write a line at every refresh (a 200 KB log for one quickstart); there the bar refreshes at most
every ``log_interval`` seconds (default 60, ``$TORCHRL_CPLAN_PROGRESS_INTERVAL``), and always on close.
"""

from __future__ import annotations

import os
import sys

from tqdm.auto import tqdm

__all__ = ["progress_bar"]


def progress_bar(*args, log_interval: float | None = None, **kwargs) -> tqdm:
    """``tqdm(*args, **kwargs)``, refreshing at most every ``log_interval`` seconds when the stream is not a TTY.

    Examples:
        >>> import io
        >>> log = io.StringIO()
        >>> with progress_bar(total=10_000, file=log, log_interval=3600) as bar:
        ...     for _ in range(10_000):
        ...         _ = bar.update(1)
        >>> log.getvalue().count("\\r") <= 3  # the start and the close, not 10,000 refreshes
        True
    """
    stream = kwargs.get("file") or sys.stderr
    if not (hasattr(stream, "isatty") and stream.isatty()):
        if log_interval is None:
            log_interval = float(os.environ.get("TORCHRL_CPLAN_PROGRESS_INTERVAL", 60))
        kwargs.setdefault("mininterval", log_interval)
        kwargs.setdefault("maxinterval", max(log_interval, 10.0))
        kwargs.setdefault("miniters", 1)
        kwargs.setdefault("dynamic_ncols", False)
        kwargs.setdefault("ncols", 100)
    return tqdm(*args, **kwargs)
