"""PointMaze datasets (Gymnasium-Robotics) from the project's waypoint controller, D4RL maze2d style.

Controller: breadth-first search over the free cells of the maze grid gives, for the goal cell, the next cell on a
shortest path from every cell; the target is the centre of that next cell (the goal itself once in the goal cell), and
a PD law ``a = clip(kp (target - xy) - kd v, -1, 1)`` drives the point there. Gaussian noise (std ``noise_std``) is
added to the action for the dataset, as D4RL's noisy maze2d data did.

Stream: one *continuing* run (``continuing_task=True, reset_target=True``): the environment is reset once and draws
a new goal each time the point comes within 0.45 of the current one. The stream is cut into Minari episodes at each
goal reached (the last step of an episode is ``truncated=True`` and its final ``desired_goal`` is the goal just
reached; the next episode starts from the same state with the new goal) and, failing that, after
``max_segment_steps`` steps. ``terminations`` are always false. Rewards are sparse (1 within 0.45 of the goal).

Evaluation protocol (the reference returns in :mod:`torchrl_cplan.data.scores`): ``continuing_task=True,
reset_target=False, reward_type="sparse"`` with the registered episode lengths (U-Maze 300, Medium 600, Large 800
steps, as D4RL maze2d), a fresh ``reset(seed=seed + i)`` per episode; the return counts the steps spent within 0.45
of the goal. References: the mean return of uniform random actions and of the noiseless controller.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections import deque

import gymnasium as gym
import gymnasium_robotics
import numpy as np
from minari.data_collector.episode_buffer import EpisodeBuffer
from tqdm.auto import tqdm

from torchrl_cplan.data.generation._minari import AtomicDatasetWriter
from torchrl_cplan.data.generation.locomotion import DISCLAIMER, GENERATOR_VERSION
from torchrl_cplan.progress import progress_bar

__all__ = [
    "MAZE_ENVS",
    "WaypointController",
    "evaluate_maze_policy",
    "generate_maze",
    "make_maze_env",
    "private_maze_files",
]

gym.register_envs(gymnasium_robotics)

MAZE_ENVS = {"umaze": "PointMaze_UMaze-v3", "medium": "PointMaze_Medium-v3", "large": "PointMaze_Large-v3"}
_GOAL_RADIUS = 0.45


@contextlib.contextmanager
def private_maze_files():
    """Build PointMaze environments inside this context to leave no file behind.

    Gymnasium-Robotics' ``Maze.make_maze`` writes each maze's MuJoCo XML into the parent of a
    ``TemporaryDirectory`` (the system temp folder) and never deletes it. Inside this context that parent is a
    private folder, removed on exit; MuJoCo has read the XML by the time ``gym.make`` returns.
    """
    private, previous = tempfile.mkdtemp(prefix="torchrl_cplan-maze-"), tempfile.tempdir
    tempfile.tempdir = private
    try:
        yield
    finally:
        tempfile.tempdir = previous
        shutil.rmtree(private, ignore_errors=True)


def make_maze_env(maze: str, stream: bool = False, max_episode_steps: int | None = None) -> gym.Env:
    """A PointMaze environment with sparse reward.

    Args:
        maze: ``"umaze"``, ``"medium"`` or ``"large"``.
        stream: ``True`` for the data stream (``reset_target=True``, no time limit in practice), ``False`` for the
            evaluation protocol (``reset_target=False``, registered episode length).
        max_episode_steps: override of the time limit.
    """
    if maze not in MAZE_ENVS:
        raise KeyError(f"unknown maze {maze!r}; known: {sorted(MAZE_ENVS)}")
    kwargs = {"continuing_task": True, "reset_target": stream, "reward_type": "sparse"}
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    elif stream:
        kwargs["max_episode_steps"] = 2**62
    with private_maze_files():
        return gym.make(MAZE_ENVS[maze], **kwargs)


class WaypointController:
    """Shortest path over the maze grid, then PD control toward the next cell centre.

    Args:
        maze: the ``gymnasium_robotics`` ``Maze`` (``env.unwrapped.maze``).
        kp: proportional gain on the position error.
        kd: derivative gain on the velocity.

    Examples:
        >>> env = make_maze_env("umaze")
        >>> obs, _ = env.reset(seed=0)
        >>> controller = WaypointController(env.unwrapped.maze)
        >>> controller(obs).shape
        (2,)
    """

    def __init__(self, maze, kp: float = 10.0, kd: float = 1.0):
        self.maze = maze
        self.kp, self.kd = kp, kd
        self.free = np.array(maze.maze_map) != 1
        self._next_cell: dict[tuple[int, int], dict[tuple[int, int], tuple[int, int]]] = {}

    def _cell(self, xy: np.ndarray) -> tuple[int, int]:
        i, j = self.maze.cell_xy_to_rowcol(xy)
        rows, cols = self.free.shape
        return min(max(int(i), 0), rows - 1), min(max(int(j), 0), cols - 1)

    def next_cells(self, goal_cell: tuple[int, int]) -> dict[tuple[int, int], tuple[int, int]]:
        """For every free cell, the neighbour one step closer to ``goal_cell`` (BFS from the goal, cached)."""
        if goal_cell not in self._next_cell:
            parent = {goal_cell: goal_cell}
            queue = deque([goal_cell])
            while queue:
                i, j = queue.popleft()
                for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                    n = (i + di, j + dj)
                    if (
                        n not in parent
                        and 0 <= n[0] < self.free.shape[0]
                        and 0 <= n[1] < self.free.shape[1]
                        and self.free[n]
                    ):
                        parent[n] = (i, j)
                        queue.append(n)
            self._next_cell[goal_cell] = parent
        return self._next_cell[goal_cell]

    def waypoint(self, xy: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The current target point ``[2]``: the next cell centre on the path, or the goal in its own cell."""
        goal_cell, cell = self._cell(goal), self._cell(xy)
        nxt = self.next_cells(goal_cell).get(cell, goal_cell)
        if cell == goal_cell or nxt == goal_cell:
            return goal
        return self.maze.cell_rowcol_to_xy(np.array(nxt))

    def __call__(self, obs: dict) -> np.ndarray:
        """Noiseless action ``[2]`` in ``[-1, 1]`` from a PointMaze dict observation."""
        xy, vel = obs["observation"][:2], obs["observation"][2:4]
        target = self.waypoint(xy, obs["desired_goal"])
        return np.clip(self.kp * (target - xy) - self.kd * vel, -1.0, 1.0)


def _episode(buf: dict, episode_id: int, seed: int | None) -> EpisodeBuffer:
    return EpisodeBuffer(
        id=episode_id,
        seed=seed,
        observations={k: np.asarray(v) for k, v in buf["obs"].items()},
        actions=np.asarray(buf["actions"], dtype=np.float32),
        rewards=buf["rewards"],
        terminations=[False] * len(buf["rewards"]),
        truncations=buf["truncs"],
    )


def _new_buffer(obs: dict) -> dict:
    return {"obs": {k: [v.copy()] for k, v in obs.items()}, "actions": [], "rewards": [], "truncs": []}


def stream_episodes(
    maze: str,
    n_steps: int,
    seed: int,
    noise_std: float = 0.5,
    max_segment_steps: int = 1000,
    stats: dict | None = None,
    progress: tqdm | None = None,
):
    """The continuing controller stream cut into goal-reaching episodes (module docstring), ``n_steps`` in total.

    Args:
        maze: ``"umaze"``, ``"medium"`` or ``"large"``.
        n_steps: total number of transitions.
        seed: seeds the single reset (start and goal positions, later goals) and the action noise.
        noise_std: std of the Gaussian action noise.
        max_segment_steps: an episode that has not reached its goal after this many steps is truncated.
        stats: filled with ``goals_reached``, ``segments_timed_out``, ``steps_per_goal`` (list).
        progress: a tqdm bar updated per step.

    Yields:
        :class:`EpisodeBuffer` with dict observations (``observation [T + 1, 4]``, ``achieved_goal [T + 1, 2]``,
        ``desired_goal [T + 1, 2]``) and ``actions [T, 2]``.
    """
    env = make_maze_env(maze, stream=True)
    controller = WaypointController(env.unwrapped.maze)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    stats = {} if stats is None else stats
    stats.update(goals_reached=0, segments_timed_out=0, steps_per_goal=[])
    buf, episode_id = _new_buffer(obs), 0
    for step in range(n_steps):
        action = np.clip(controller(obs) + noise_std * rng.standard_normal(2), -1.0, 1.0).astype(np.float32)
        obs, reward, _, _, info = env.step(action)
        reached = bool(info["success"])
        timed_out = len(buf["rewards"]) + 1 >= max_segment_steps
        last = step == n_steps - 1
        for k, v in obs.items():  # the step's observation still carries the goal it was rewarded for
            buf["obs"][k].append(v.copy())
        buf["actions"].append(action)
        buf["rewards"].append(float(reward))
        buf["truncs"].append(reached or timed_out or last)
        if progress is not None:
            progress.update(1)
        if reached or timed_out or last:
            if reached:
                stats["goals_reached"] += 1
                stats["steps_per_goal"].append(len(buf["rewards"]))
            elif timed_out:
                stats["segments_timed_out"] += 1
            yield _episode(buf, episode_id, seed if episode_id == 0 else None)
            if reached:  # the environment has drawn the next goal: the next episode starts with it
                obs = {**obs, "desired_goal": env.unwrapped.goal.copy()}
            buf, episode_id = _new_buffer(obs), episode_id + 1


def evaluate_maze_policy(
    maze: str, policy: str = "controller", n_episodes: int = 50, seed: int = 0, noise_std: float = 0.0
) -> dict:
    """Mean undiscounted return under the evaluation protocol (module docstring).

    Args:
        maze: ``"umaze"``, ``"medium"`` or ``"large"``.
        policy: ``"controller"`` (the waypoint controller) or ``"random"`` (uniform actions).
        n_episodes: number of episodes, reset with seeds ``seed, seed + 1, ...``.
        seed: first seed.
        noise_std: action noise of the controller.

    Returns:
        ``{"mean_return", "std_return", "episodes", "episode_length", "success_rate"}``; success means the goal
        was reached at least once.

    Examples:
        >>> evaluate_maze_policy("umaze", "controller", n_episodes=2)["success_rate"]
        1.0
    """
    env = make_maze_env(maze)
    controller = WaypointController(env.unwrapped.maze)
    rng = np.random.default_rng(seed)
    returns, successes = [], []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        total, success, done = 0.0, False, False
        while not done:
            if policy == "random":
                action = rng.uniform(-1.0, 1.0, 2).astype(np.float32)
            elif policy == "controller":
                action = np.clip(controller(obs) + noise_std * rng.standard_normal(2), -1, 1).astype(np.float32)
            else:
                raise KeyError(f"unknown maze policy {policy!r}: 'controller' or 'random'")
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            success |= bool(info["success"])
            done = terminated or truncated
        returns.append(total)
        successes.append(success)
    return {
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "episodes": n_episodes,
        "episode_length": env.spec.max_episode_steps,
        "success_rate": float(np.mean(successes)),
    }


def generate_maze(
    maze: str,
    dataset_id: str,
    n_steps: int,
    seed: int = 0,
    noise_std: float = 0.5,
    root: str | os.PathLike | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> str:
    """Generate and atomically save one PointMaze dataset from the noisy waypoint-controller stream.

    Args:
        maze: ``"umaze"``, ``"medium"`` or ``"large"``.
        dataset_id: Minari id, e.g. ``"cplan/pointmaze/umaze-v0"``.
        n_steps: total number of transitions.
        seed: seed of the stream.
        noise_std: std of the Gaussian action noise.
        root: Minari datasets root (default Minari's).
        overwrite: replace an existing dataset.
        progress: show a tqdm progress bar.

    Returns:
        The dataset id.

    Examples:
        >>> generate_maze("umaze", "cplan/pointmaze/umaze-v0", 2000, root="/tmp/ds")  # doctest: +SKIP
        'cplan/pointmaze/umaze-v0'
    """
    from torchrl_cplan.data.scores import REFERENCE_SCORES, reference_source

    task = f"pointmaze-{maze}"
    env = make_maze_env(maze, stream=True)
    eval_env = make_maze_env(maze)
    stats: dict = {}
    with AtomicDatasetWriter(
        dataset_id, env.observation_space, env.action_space, env.spec, eval_env.spec, root=root, overwrite=overwrite
    ) as writer:
        bar = progress_bar(total=n_steps, desc=dataset_id, disable=not progress, unit="step")
        for episode in stream_episodes(maze, n_steps, seed, noise_std, stats=stats, progress=bar):
            writer.add_episode(episode)
        bar.close()
        steps_per_goal = stats.pop("steps_per_goal")
        attempts = stats["goals_reached"] + stats["segments_timed_out"]
        stats["success_rate"] = stats["goals_reached"] / max(attempts, 1)
        stats["mean_steps_per_goal"] = float(np.mean(steps_per_goal)) if steps_per_goal else None
        lo, hi = REFERENCE_SCORES[task]
        writer.update_metadata(
            {
                "algorithm_name": f"waypoint-controller (BFS + PD, noise std {noise_std})",
                "description": f"{task}: continuing goal-reaching stream. {DISCLAIMER}",
                "ref_min_score": lo,
                "ref_max_score": hi,
                "cplan": {
                    "recipe": task,
                    "kind": "waypoint-controller",
                    "env_id": MAZE_ENVS[maze],
                    "seed": seed,
                    "steps": n_steps,
                    "noise_std": noise_std,
                    "generator_version": GENERATOR_VERSION,
                    "controller": {"kp": 10.0, "kd": 1.0, "path": "BFS over grid cells"},
                    "stream": stats,
                    "reference_scores": {"min": lo, "max": hi, "source": reference_source(task)},
                    "evaluation_protocol": "continuing_task=True, reset_target=False, sparse reward, registered "
                    f"episode length {eval_env.spec.max_episode_steps} steps",
                    "note": DISCLAIMER,
                },
            }
        )
    return dataset_id
