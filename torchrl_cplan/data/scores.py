"""D4RL-style normalised scores, ``100 * (R - min) / (max - min)``.

The datasets of this project are D4RL-style datasets generated on Gymnasium v5 (MuJoCo) and Gymnasium-Robotics
PointMaze, not the D4RL files; a normalised score here is therefore not a published D4RL number.

- Locomotion: D4RL's reference returns (Fu et al. 2020), ``min`` = random policy, ``max`` = D4RL's expert.
- PointMaze: references measured here with the evaluation protocol of
  :mod:`torchrl_cplan.data.generation.maze` (``continuing_task=True, reset_target=False``, sparse reward, episodes of
  300 / 600 / 800 steps, 50 episodes with reset seeds 0..49): ``min`` = uniform random actions, ``max`` = the
  noiseless waypoint controller. Regenerate with ``cplan data references``.
- D4RL's maze2d references (``maze2d-umaze-v1`` 23.85 / 161.86, ``maze2d-medium-v1`` 13.13 / 277.39,
  ``maze2d-large-v1`` 6.7 / 273.99) are kept in :data:`D4RL_MAZE2D_REFERENCE_SCORES` as documentation only: they were
  measured on D4RL's own maze2d environments (other success radius, observation layout) and are not used.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "D4RL_MAZE2D_REFERENCE_SCORES",
    "REFERENCE_SCORES",
    "find_reference_scores",
    "normalized_score",
    "reference_scores",
    "reference_source",
    "resolve_task",
]

REFERENCE_SCORES: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
    # Measured here (module docstring), 50 episodes each: (uniform random, noiseless waypoint controller).
    # Controller success rate 1.0 on all three; with the dataset's action noise (std 0.5): 238.82 / 487.88 / 620.3.
    "pointmaze-umaze": (17.24, 243.62),
    "pointmaze-medium": (14.9, 496.5),
    "pointmaze-large": (13.66, 632.62),
}

D4RL_MAZE2D_REFERENCE_SCORES: dict[str, tuple[float, float]] = {
    "maze2d-umaze-v1": (23.85, 161.86),
    "maze2d-medium-v1": (13.13, 277.39),
    "maze2d-large-v1": (6.7, 273.99),
}


def resolve_task(task: str) -> str:
    """Map a task, recipe name or local dataset id to a key of :data:`REFERENCE_SCORES`.

    Accepts ``"hopper"``, ``"hopper-medium-expert"``, ``"cplan/hopper/medium-v0"``, ``"pointmaze-umaze"``,
    ``"cplan/pointmaze/umaze-v0"``.

    Raises:
        KeyError: for an unknown task, listing the known ones.

    Examples:
        >>> resolve_task("cplan/walker2d/medium-replay-v0"), resolve_task("cplan/pointmaze/large-v0")
        ('walker2d', 'pointmaze-large')
    """
    name = task.strip().lower()
    if "/" in name:
        parts = name.split("/")
        if len(parts) >= 3 and parts[-2] == "pointmaze":
            name = "pointmaze-" + parts[-1].split("-v")[0]
        else:
            name = parts[-2] if len(parts) >= 2 else parts[-1]
    if name in REFERENCE_SCORES:
        return name
    for key in REFERENCE_SCORES:
        if name.startswith(key + "-"):
            return key
    raise KeyError(f"no reference scores for task {task!r}; known tasks: {sorted(REFERENCE_SCORES)}")


def reference_scores(task: str) -> tuple[float, float]:
    """``(min, max)`` reference returns of a task (see :func:`resolve_task` for accepted names)."""
    return REFERENCE_SCORES[resolve_task(task)]


def find_reference_scores(task: str | None, references=None) -> tuple[float, float] | None:
    """``(min, max)`` for a task of any kind: ``references`` when given (an env yaml's ``reference_scores``), else
    the package's table (:data:`REFERENCE_SCORES`), else ``None`` (a task with no known references: report returns).

    Raises:
        ValueError: ``references`` is not two finite numbers with ``min < max``.

    Examples:
        >>> find_reference_scores("hopper-medium"), find_reference_scores("ant", [-60.0, 4000.0])
        ((-20.272305, 3234.3), (-60.0, 4000.0))
        >>> find_reference_scores("ant") is None and find_reference_scores(None) is None
        True
    """
    if references is not None:
        try:
            lo, hi = (float(v) for v in references)
        except (TypeError, ValueError):
            raise ValueError(f"reference_scores must be two numbers [min, max], found {references!r}.") from None
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ValueError(f"reference_scores must be finite with min < max, found [{lo}, {hi}].")
        return lo, hi
    if task is None:
        return None
    try:
        return reference_scores(str(task))
    except KeyError:
        return None


def reference_source(task: str) -> str:
    """Where the references of a task come from, in words."""
    key = resolve_task(task)
    if key.startswith("pointmaze"):
        return (
            "measured here: uniform random actions (min) and the noiseless waypoint controller (max), "
            "50 episodes, continuing_task=True, reset_target=False, sparse reward"
        )
    return "D4RL (Fu et al. 2020) reference returns"


def normalized_score(task: str, returns, references=None):
    """D4RL-style normalised score ``100 * (R - min) / (max - min)``.

    Args:
        task: task, recipe or dataset id (``"hopper"``, ``"hopper-medium"``, ``"cplan/pointmaze/umaze-v0"``).
        returns: undiscounted episode return(s), a float or an array of any shape.
        references: ``(min, max)`` to use instead of the package's table (a task of the user's own).

    Returns:
        The score(s), same shape as ``returns`` (a float for a scalar input).

    Raises:
        KeyError: unknown task.

    Examples:
        >>> round(normalized_score("hopper", 3234.3), 6)
        100.0
        >>> normalized_score("walker2d", [1.629008, 4592.3]).tolist()
        [0.0, 100.0]
    """
    lo, hi = reference_scores(task) if references is None else find_reference_scores(task, references)
    scores = 100.0 * (np.asarray(returns, dtype=np.float64) - lo) / (hi - lo)
    return float(scores) if scores.ndim == 0 else scores
