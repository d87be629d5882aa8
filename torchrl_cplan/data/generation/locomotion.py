"""D4RL-style MuJoCo datasets on Gymnasium v5: ``random``, ``medium``, ``expert``, ``medium-expert``.

The D4RL recipe (Fu et al. 2020) re-run here with the shared rl-baselines3-zoo actors: episodes of at most 1000 steps,
the environment reset after each termination or time-limit truncation, actions *sampled* from the behavior policy
(not its mean), ``random`` with uniform actions, ``medium-expert`` the ``medium`` and ``expert`` streams concatenated
(half of the steps each). These are D4RL-style datasets generated on Gymnasium v5, not the D4RL files: scores on them
are not comparable with published D4RL numbers.

One environment, one ``numpy.random.Generator`` for the action noise, ``env.reset(seed=seed)`` once and unseeded
resets afterwards: a run is reproducible bit for bit given its seed. The last episode of a stream is cut at the step
budget and marked truncated.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from minari.data_collector.episode_buffer import EpisodeBuffer
from tqdm.auto import tqdm

from torchrl_cplan.data.generation._minari import AtomicDatasetWriter
from torchrl_cplan.data.generation.policies import BehaviorPolicy, load_behavior_policy
from torchrl_cplan.data.scores import REFERENCE_SCORES, normalized_score
from torchrl_cplan.progress import progress_bar

__all__ = [
    "GENERATOR_VERSION",
    "LOCOMOTION_ENVS",
    "LOCOMOTION_POLICIES",
    "RolloutStats",
    "generate_locomotion",
    "rollout_episodes",
]

GENERATOR_VERSION = "torchrl_cplan-generation-0.1"
DISCLAIMER = (
    "D4RL-style dataset generated locally on Gymnasium v5 / PointMaze by torchrl_cplan, not the D4RL files, "
    "scores on it are not comparable with published D4RL numbers."
)
LOCOMOTION_ENVS = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5"}
# expert = tqc; medium = the actor at roughly a third to two thirds of expert (behavior_policies/README.md).
LOCOMOTION_POLICIES = {
    "hopper": {"expert": "tqc_Hopper.npz", "medium": "sac_Hopper.npz"},
    "halfcheetah": {"expert": "tqc_HalfCheetah.npz", "medium": "ppo_HalfCheetah.npz"},
    "walker2d": {"expert": "tqc_Walker2d.npz", "medium": "trpo_Walker2d.npz"},
}


@dataclass
class RolloutStats:
    """Undiscounted returns and lengths of the *complete* episodes of a stream (the cut last one excluded)."""

    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)

    def summary(self, task: str | None = None) -> dict:
        """JSON-ready means; with ``task``, the D4RL-style normalised score of the mean return."""
        out = {"complete_episodes": len(self.returns)}
        if self.returns:
            out["mean_return"] = float(np.mean(self.returns))
            out["std_return"] = float(np.std(self.returns))
            out["mean_length"] = float(np.mean(self.lengths))
            if task is not None:
                out["normalized_score"] = float(normalized_score(task, out["mean_return"]))
        return out


def rollout_episodes(
    env: gym.Env,
    n_steps: int,
    seed: int,
    policy: BehaviorPolicy | None = None,
    stats: RolloutStats | None = None,
    progress: tqdm | None = None,
) -> Iterator[EpisodeBuffer]:
    """Roll a policy (or uniform random actions) for exactly ``n_steps`` steps, yielding Minari episodes.

    Args:
        env: a Gymnasium environment with a flat ``Box`` observation.
        n_steps: total number of transitions.
        seed: seeds the first reset and the action noise.
        policy: behavior policy with sampled actions; ``None`` for uniform actions in the action space.
        stats: filled with the returns and lengths of the complete episodes.
        progress: a tqdm bar updated per step.

    Yields:
        :class:`EpisodeBuffer` with ``observations [T + 1, obs_dim]`` (float64), ``actions [T, act_dim]``
        (float32), ``rewards``, ``terminations``, ``truncations`` ``[T]``.

    Examples:
        >>> env = gym.make("Hopper-v5")
        >>> episodes = list(rollout_episodes(env, 50, seed=0))
        >>> sum(len(e.rewards) for e in episodes), episodes[-1].truncations[-1]
        (50, True)
    """
    obs_dim = env.observation_space.shape[0]
    if policy is not None:
        policy.check_observation_size(obs_dim)
    low, high = env.action_space.low, env.action_space.high
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    done_steps, episode_id = 0, 0
    while done_steps < n_steps:
        observations, actions, rewards, terms, truncs = [obs], [], [], [], []
        t = 0
        while True:
            if policy is None:
                action = rng.uniform(low, high).astype(np.float32)
            else:
                noise = rng.standard_normal((1, policy.action_dim))
                action = policy.act(obs[None], np.array([t]), noise)[0]
            obs, reward, terminated, truncated, _ = env.step(action)
            t += 1
            done_steps += 1
            observations.append(obs)
            actions.append(action)
            rewards.append(float(reward))
            terms.append(bool(terminated))
            cut = done_steps >= n_steps and not (terminated or truncated)
            truncs.append(bool(truncated or cut))
            if progress is not None:
                progress.update(1)
            if terminated or truncated or cut:
                break
        if stats is not None and not cut:
            stats.returns.append(float(np.sum(rewards)))
            stats.lengths.append(t)
        yield EpisodeBuffer(
            id=episode_id,
            seed=seed if episode_id == 0 else None,
            observations=np.asarray(observations),
            actions=np.asarray(actions, dtype=np.float32),
            rewards=rewards,
            terminations=terms,
            truncations=truncs,
        )
        episode_id += 1
        if not cut:
            obs, _ = env.reset()


def generate_locomotion(
    task: str,
    kind: str,
    dataset_id: str,
    n_steps: int,
    seed: int = 0,
    policies_dir: str | os.PathLike | None = None,
    root: str | os.PathLike | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> str:
    """Generate and atomically save one locomotion dataset.

    Args:
        task: ``"hopper"``, ``"halfcheetah"`` or ``"walker2d"``.
        kind: ``"random"``, ``"medium"``, ``"expert"`` or ``"medium-expert"`` (medium then expert, half each).
        dataset_id: Minari id to write, e.g. ``"cplan/hopper/medium-v0"``.
        n_steps: total number of transitions.
        seed: base seed (the expert half of ``medium-expert`` uses ``seed + 1``).
        policies_dir: behavior-policy directory (default ``$TORCHRL_CPLAN_POLICIES``); unused for ``random``.
        root: Minari datasets root (default Minari's).
        overwrite: replace an existing dataset.
        progress: show a tqdm progress bar.

    Returns:
        The dataset id.

    Examples:
        >>> generate_locomotion("hopper", "random", "cplan/hopper/random-v0", 2000, root="/tmp/ds")  # doctest: +SKIP
        'cplan/hopper/random-v0'
    """
    if task not in LOCOMOTION_ENVS:
        raise KeyError(f"unknown locomotion task {task!r}; known: {sorted(LOCOMOTION_ENVS)}")
    if kind == "random":
        parts = [(None, n_steps)]
    elif kind in ("medium", "expert"):
        parts = [(kind, n_steps)]
    elif kind == "medium-expert":
        parts = [("medium", n_steps // 2), ("expert", n_steps - n_steps // 2)]
    else:
        raise KeyError(f"unknown locomotion dataset kind {kind!r}")
    policies = [
        (None if p is None else load_behavior_policy(LOCOMOTION_POLICIES[task][p], policies_dir), s) for p, s in parts
    ]
    env = gym.make(LOCOMOTION_ENVS[task])
    for policy, _ in policies:
        if policy is not None:
            policy.check_observation_size(env.observation_space.shape[0])
    lo, hi = REFERENCE_SCORES[task]
    parts_meta = []
    with AtomicDatasetWriter(
        dataset_id, env.observation_space, env.action_space, env.spec, root=root, overwrite=overwrite
    ) as writer:
        bar = progress_bar(total=n_steps, desc=dataset_id, disable=not progress, unit="step")
        for i, (policy, steps) in enumerate(policies):
            stats = RolloutStats()
            first = writer.total_episodes
            for episode in rollout_episodes(env, steps, seed + i, policy, stats, bar):
                writer.add_episode(dataclasses.replace(episode, id=writer.total_episodes))
            parts_meta.append(
                {
                    "role": parts[i][0] or "random",
                    "policy_file": None if policy is None else policy.file,
                    "policy_sha256": None if policy is None else policy.sha256,
                    "policy_algorithm": None if policy is None else policy.manifest_entry["algorithm"],
                    "actions": "uniform" if policy is None else "sampled",
                    "seed": seed + i,
                    "steps": steps,
                    "episodes": [first, writer.total_episodes],
                    **stats.summary(task),
                }
            )
        bar.close()
        algorithm = "+".join(p["policy_file"] or "uniform-random" for p in parts_meta)
        writer.update_metadata(
            {
                "algorithm_name": f"{kind} ({algorithm})",
                "description": f"{task} {kind}: {DISCLAIMER}",
                "ref_min_score": lo,
                "ref_max_score": hi,
                "cplan": {
                    "recipe": f"{task}-{kind}",
                    "kind": kind,
                    "env_id": LOCOMOTION_ENVS[task],
                    "seed": seed,
                    "steps": n_steps,
                    "generator_version": GENERATOR_VERSION,
                    "parts": parts_meta,
                    "reference_scores": {"min": lo, "max": hi, "source": "D4RL (Fu et al. 2020)"},
                    "note": DISCLAIMER,
                },
            }
        )
    return dataset_id
