"""Generation of D4RL-style datasets on Gymnasium v5 MuJoCo and PointMaze, saved as local Minari datasets.

These are D4RL-style datasets generated here, not the D4RL files. See :mod:`.recipes` for names and ids.
"""

from torchrl_cplan.data.generation.policies import (
    POLICIES_ENV_VAR,
    BehaviorPolicy,
    PolicyFileError,
    load_behavior_policy,
    read_manifest,
    resolve_policies_dir,
)
from torchrl_cplan.data.generation.recipes import RECIPES, Recipe, get_recipe, make_dataset

__all__ = [
    "POLICIES_ENV_VAR",
    "RECIPES",
    "BehaviorPolicy",
    "PolicyFileError",
    "Recipe",
    "get_recipe",
    "load_behavior_policy",
    "make_dataset",
    "read_manifest",
    "resolve_policies_dir",
]
