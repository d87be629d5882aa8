"""Offline data: Minari datasets in TorchRL replay buffers, trajectory windows, generation and scores."""

from torchrl_cplan.data.dataset import OfflineDataset, load_dataset
from torchrl_cplan.data.generation import RECIPES, get_recipe, make_dataset
from torchrl_cplan.data.normalizer import Normalizer
from torchrl_cplan.data.scores import REFERENCE_SCORES, find_reference_scores, normalized_score, reference_scores
from torchrl_cplan.data.windows import make_transition_buffer, make_window_buffer, return_to_go

__all__ = [
    "Normalizer",
    "OfflineDataset",
    "REFERENCE_SCORES",
    "RECIPES",
    "find_reference_scores",
    "get_recipe",
    "load_dataset",
    "make_dataset",
    "make_transition_buffer",
    "make_window_buffer",
    "normalized_score",
    "reference_scores",
    "return_to_go",
]
