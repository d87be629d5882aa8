"""Deprecated: the samplers moved to :mod:`torchrl_cplan.modules.sampling`."""

import warnings

from torchrl_cplan.modules.sampling import (  # noqa: F401
    consistency_sampler,
    consistency_times,
    guided_denoise,
    heun_sampler,
    inpaint_history,
)

warnings.warn(
    "torchrl_cplan.modules.samplers is deprecated: import from torchrl_cplan.modules.sampling.",
    DeprecationWarning,
    stacklevel=2,
)
