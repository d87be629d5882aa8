"""Offline data: Minari datasets in TorchRL replay buffers, trajectory windows, generation and scores.

The dataset generators (:mod:`torchrl_cplan.data.generation`, which loads gymnasium, MuJoCo and minari) are
imported on first use of ``RECIPES``, ``get_recipe`` or ``make_dataset``, so that reading data stays light.
"""

from torchrl_cplan.data.dataset import OfflineDataset, goal_augmented, load_checkpoint_dataset, load_dataset
from torchrl_cplan.data.normalizer import Normalizer
from torchrl_cplan.data.scores import REFERENCE_SCORES, find_reference_scores, normalized_score, reference_scores
from torchrl_cplan.data.windows import make_transition_buffer, make_window_buffer, return_to_go

_GENERATION = ("RECIPES", "get_recipe", "make_dataset")


def __getattr__(name: str):
    if name in _GENERATION:
        from torchrl_cplan.data import generation

        return getattr(generation, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "Normalizer",
    "OfflineDataset",
    "REFERENCE_SCORES",
    "RECIPES",
    "find_reference_scores",
    "get_recipe",
    "goal_augmented",
    "load_checkpoint_dataset",
    "load_dataset",
    "make_dataset",
    "make_transition_buffer",
    "make_window_buffer",
    "normalized_score",
    "reference_scores",
    "return_to_go",
]
