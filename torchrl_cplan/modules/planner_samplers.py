"""Deprecated: the plan samplers moved to :mod:`torchrl_cplan.modules.sampling`."""

import warnings

from torchrl_cplan.modules.sampling import ConsistencyPlanSampler, HeunPlanSampler  # noqa: F401

warnings.warn(
    "torchrl_cplan.modules.planner_samplers is deprecated: import from torchrl_cplan.modules.sampling.",
    DeprecationWarning,
    stacklevel=2,
)
