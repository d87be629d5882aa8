"""What every benchmark results file records: the command, the machine, the versions, the date.

The helpers live in :mod:`torchrl_cplan.provenance` (``examples/evaluate.py`` records the same); ``header`` is the
benchmarks' name for :func:`~torchrl_cplan.provenance.results_header`.
"""

from __future__ import annotations

from torchrl_cplan.provenance import results_header as header
from torchrl_cplan.provenance import write_json

__all__ = ["header", "write_json"]
