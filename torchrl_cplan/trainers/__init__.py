"""Deprecated: renamed :mod:`torchrl_cplan.training` (it holds the training loop and its helpers)."""

import warnings

from torchrl_cplan.training import *  # noqa: F401,F403
from torchrl_cplan.training import __all__  # noqa: F401

warnings.warn(
    "torchrl_cplan.trainers is deprecated: import from torchrl_cplan.training.",
    DeprecationWarning,
    stacklevel=2,
)
