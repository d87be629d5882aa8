"""The registry of dataset recipes: names, local Minari ids, default sizes, and :func:`make_dataset`.

Names are ``<task>-<kind>`` (``hopper-medium-expert``, ``walker2d-medium-replay``, ``pointmaze-umaze``); ids are
local Minari ids ``cplan/<task>/<kind>-v0`` and ``cplan/pointmaze/<maze>-v0``, stored under Minari's datasets root
(``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``). Default sizes follow the paper's Table 4 (random and expert:
1M). All are D4RL-style datasets generated on Gymnasium v5 / PointMaze, not the D4RL files.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from torchrl_cplan.data.generation._minari import dataset_path

__all__ = ["RECIPES", "Recipe", "get_recipe", "make_dataset"]


@dataclass(frozen=True)
class Recipe:
    """One generatable dataset.

    Attributes:
        name: CLI name, e.g. ``"hopper-medium-expert"``.
        dataset_id: local Minari id, e.g. ``"cplan/hopper/medium-expert-v0"``.
        task: ``"hopper"``, ``"halfcheetah"``, ``"walker2d"`` or ``"pointmaze-<maze>"``.
        kind: ``"random"``, ``"medium"``, ``"expert"``, ``"medium-expert"``, ``"medium-replay"`` or ``"maze"``.
        default_steps: size by default (for ``medium-replay``, the frame budget of the SAC run).
        needs_policies: whether the behavior-policy directory is read.
    """

    name: str
    dataset_id: str
    task: str
    kind: str
    default_steps: int
    needs_policies: bool

    def exists(self, root: str | os.PathLike | None = None) -> bool:
        """Whether the dataset is present under the datasets root."""
        return (dataset_path(self.dataset_id, root) / "data" / "metadata.json").is_file()


_TABLE4 = {  # paper Table 4 sizes
    ("hopper", "medium-expert"): 2_000_000,
    ("hopper", "medium"): 1_000_000,
    ("hopper", "medium-replay"): 402_000,
    ("halfcheetah", "medium-expert"): 2_000_000,
    ("halfcheetah", "medium"): 1_000_000,
    ("halfcheetah", "medium-replay"): 202_000,
    ("walker2d", "medium-expert"): 2_000_000,
    ("walker2d", "medium"): 1_000_000,
    ("walker2d", "medium-replay"): 302_000,
}
_MAZE_STEPS = {"umaze": 1_000_000, "medium": 2_000_000, "large": 4_000_000}


def _build() -> dict[str, Recipe]:
    recipes = {}
    for task in ("hopper", "halfcheetah", "walker2d"):
        for kind in ("random", "medium", "expert", "medium-expert", "medium-replay"):
            recipes[f"{task}-{kind}"] = Recipe(
                f"{task}-{kind}",
                f"cplan/{task}/{kind}-v0",
                task,
                kind,
                _TABLE4.get((task, kind), 1_000_000),
                kind != "random",
            )
    for maze, steps in _MAZE_STEPS.items():
        recipes[f"pointmaze-{maze}"] = Recipe(
            f"pointmaze-{maze}", f"cplan/pointmaze/{maze}-v0", f"pointmaze-{maze}", "maze", steps, False
        )
    return recipes


RECIPES: dict[str, Recipe] = _build()


def get_recipe(name: str) -> Recipe:
    """The recipe called ``name`` (a recipe name or its dataset id).

    Raises:
        KeyError: unknown name, listing the known ones.

    Examples:
        >>> get_recipe("hopper-medium-expert").dataset_id
        'cplan/hopper/medium-expert-v0'
        >>> get_recipe("cplan/pointmaze/umaze-v0").default_steps
        1000000
    """
    if name in RECIPES:
        return RECIPES[name]
    for recipe in RECIPES.values():
        if recipe.dataset_id == name:
            return recipe
    raise KeyError(f"unknown dataset {name!r}; known: {', '.join(RECIPES)}")


def make_dataset(
    name: str,
    steps: int | None = None,
    seed: int = 0,
    policies_dir: str | os.PathLike | None = None,
    root: str | os.PathLike | None = None,
    overwrite: bool = False,
    progress: bool = False,
    **kwargs,
) -> str:
    """Generate one dataset of the registry and save it atomically as a local Minari dataset.

    Args:
        name: recipe name (``"hopper-medium"``) or dataset id (``"cplan/hopper/medium-v0"``).
        steps: number of transitions (default: the recipe's Table 4 size; a frame budget for ``medium-replay``).
        seed: generation seed; the same seed reproduces the dataset bit for bit.
        policies_dir: behavior-policy directory (default ``$TORCHRL_CPLAN_POLICIES``).
        root: Minari datasets root (default Minari's).
        overwrite: replace an existing dataset (atomically); otherwise an existing one raises ``FileExistsError``.
        progress: show a tqdm progress bar.
        **kwargs: recipe-specific options (``noise_std`` for mazes; ``config``, ``target_score`` for replay).

    Returns:
        The dataset id, loadable with ``minari.load_dataset`` (with ``MINARI_DATASETS_PATH`` set to ``root``).

    Examples:
        >>> make_dataset("pointmaze-umaze", steps=2000, root="/tmp/cplan-ds", overwrite=True)  # doctest: +SKIP
        'cplan/pointmaze/umaze-v0'
    """
    recipe = get_recipe(name)
    if recipe.exists(root) and not overwrite:
        raise FileExistsError(
            f"dataset {recipe.dataset_id} already exists at {dataset_path(recipe.dataset_id, root)};"
            " pass overwrite=True (CLI: --overwrite) to replace it"
        )
    n_steps = int(steps if steps is not None else recipe.default_steps)
    if n_steps < 2:
        raise ValueError(f"steps must be at least 2, got {n_steps}")
    common = dict(seed=seed, root=root, overwrite=overwrite, progress=progress)
    if recipe.kind == "maze":
        from torchrl_cplan.data.generation.maze import generate_maze

        return generate_maze(recipe.task.split("-", 1)[1], recipe.dataset_id, n_steps, **common, **kwargs)
    if recipe.kind == "medium-replay":
        from torchrl_cplan.data.generation.replay import generate_medium_replay

        return generate_medium_replay(
            recipe.task, recipe.dataset_id, n_steps, policies_dir=policies_dir, **common, **kwargs
        )
    from torchrl_cplan.data.generation.locomotion import generate_locomotion

    return generate_locomotion(
        recipe.task, recipe.kind, recipe.dataset_id, n_steps, policies_dir=policies_dir, **common, **kwargs
    )
