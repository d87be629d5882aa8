"""What every benchmark results file records (the command, the machine, the versions, the date), and the paired
standard error two evaluations' kept episodes give.

The provenance helpers live in :mod:`torchrl_cplan.provenance` (``examples/evaluate.py`` records the same);
``header`` is the benchmarks' name for :func:`~torchrl_cplan.provenance.results_header`.
"""

from __future__ import annotations

import math
import statistics

from torchrl_cplan.provenance import results_header as header
from torchrl_cplan.provenance import write_json

__all__ = ["header", "paired_stderr", "write_json"]


def paired_stderr(a: list[float] | None, b: list[float] | None) -> float | None:
    """The standard error of ``mean(a) - mean(b)`` over the per-episode differences (their std / sqrt(episodes)),
    for two evaluations whose episode i started from the same reset; ``None`` where either kept no episodes or
    their counts differ (the caller falls back to independent episodes)."""
    if not a or not b or len(a) != len(b):
        return None
    diffs = [x - y for x, y in zip(a, b)]
    return statistics.pstdev(diffs) / math.sqrt(len(diffs))
