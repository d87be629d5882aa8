"""``medium-replay``: the replay buffer of a real TorchRL SAC run, stopped at medium level (D4RL recipe).

D4RL's medium-replay is every transition a SAC agent stored until its policy reached the medium level. Here:
TorchRL's :class:`~torchrl.objectives.SACLoss` (two Q-networks, learned temperature, soft target updates), a sync
:class:`~torchrl.collectors.Collector` on a Gymnasium v5 ``GymEnv`` (1000-step episodes), a
:class:`~torchrl.data.TensorDictReplayBuffer` holding the whole run; every ``eval_every`` frames the deterministic
policy is evaluated on a separate environment and training stops once the mean evaluation return reaches the medium
behavior policy's return (its manifest D4RL score, sampled actions) or after ``max_steps`` frames. The buffer, in
collection order, becomes the dataset; the number of environment steps and the final evaluation are recorded in its
metadata. Observations pass through ``DoubleToFloat``: stored float32 values, widened to the float64 space.

The run checkpoints itself (networks, optimiser, target networks, the transitions so far, counters, RNG state) after
every evaluation, atomically, beside the dataset; an interrupted run resumes from there. The episode that was cut
by the interruption ends as truncated in the data, and collection restarts with a fresh episode.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
from minari.data_collector.episode_buffer import EpisodeBuffer
from tensordict import TensorDict
from tensordict.nn import InteractionType, NormalParamExtractor, TensorDictModule
from torch import nn

from torchrl_cplan.progress import progress_bar

__all__ = ["SACReplayConfig", "episodes_from_transitions", "run_sac_until"]


@dataclass
class SACReplayConfig:
    """Hyper-parameters of the SAC run (TorchRL's sota-implementations/sac defaults, one environment).

    Attributes:
        hidden: width of the two hidden layers of actor and critics.
        lr: Adam learning rate of actor, critics and temperature.
        gamma: discount.
        tau_polyak: target network Polyak coefficient (``SoftUpdate(eps=...)``).
        batch_size: replay batch size.
        frames_per_batch: collector batch, also the granularity of the stop check.
        utd_ratio: gradient updates per collected frame.
        init_random_frames: uniform random actions before the policy acts (capped at half of ``max_steps``).
        eval_every: frames between evaluations.
        eval_episodes: episodes per evaluation (deterministic actions).
    """

    hidden: int = 256
    lr: float = 3e-4
    gamma: float = 0.99
    tau_polyak: float = 0.995
    batch_size: int = 256
    frames_per_batch: int = 1000
    utd_ratio: float = 1.0
    init_random_frames: int = 25_000
    eval_every: int = 5000
    eval_episodes: int = 5


def _make_env(env_id: str, seed: int):
    from torchrl.envs import Compose, DoubleToFloat, StepCounter, TransformedEnv
    from torchrl.envs.libs.gym import GymEnv

    env = TransformedEnv(GymEnv(env_id, device="cpu"), Compose(StepCounter(1000), DoubleToFloat()))
    env.set_seed(seed)
    return env


def _make_agent(env, hidden: int):
    from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
    from torchrl.modules.distributions import TanhNormal

    action_spec = env.action_spec_unbatched
    act_dim = action_spec.shape[-1]
    actor_net = nn.Sequential(
        MLP(num_cells=[hidden, hidden], out_features=2 * act_dim, activation_class=nn.ReLU),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high, "tanh_loc": False},
        default_interaction_type=InteractionType.RANDOM,
        return_log_prob=False,
    )
    qvalue = ValueOperator(
        MLP(num_cells=[hidden, hidden], out_features=1, activation_class=nn.ReLU), in_keys=["action", "observation"]
    )
    with torch.no_grad():
        td = env.fake_tensordict()
        actor(td)
        qvalue(td)
    return actor, qvalue


def _evaluate(env, actor, episodes: int) -> float:
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    returns = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(1000, actor, break_when_any_done=True)
            returns.append(rollout["next", "reward"].sum().item())
    return float(np.mean(returns))


def run_sac_until(
    env_id: str,
    target_return: float,
    max_steps: int,
    seed: int = 0,
    config: SACReplayConfig | None = None,
    progress: bool = False,
    checkpoint_path: str | os.PathLike | None = None,
) -> tuple[TensorDict, dict]:
    """Train SAC until the evaluation return reaches ``target_return`` or ``max_steps`` frames are collected.

    Args:
        env_id: Gymnasium id, e.g. ``"Hopper-v5"``.
        target_return: stop when the mean deterministic evaluation return is at least this.
        max_steps: frame budget (also the replay buffer capacity).
        seed: seeds torch, the collector environment and the evaluation environment (``seed + 1``).
        config: :class:`SACReplayConfig`.
        progress: show a tqdm bar over frames.
        checkpoint_path: where to checkpoint after every evaluation and resume from if the file exists.

    Returns:
        ``(transitions, info)``: the replay buffer content in collection order, a TensorDict of shape ``[N]`` with
        ``observation``, ``action``, ``("next", "observation" | "reward" | "terminated" | "truncated" | "done")``;
        ``info`` with ``env_steps``, ``final_eval_return``, ``reached_target``, ``evaluations`` (list of
        ``[frames, return]``), ``gradient_steps``.

    Examples:
        >>> data, info = run_sac_until("Hopper-v5", 1e9, 400, config=SACReplayConfig(  # doctest: +SKIP
        ...     init_random_frames=200, frames_per_batch=100, eval_every=200, eval_episodes=1))
        >>> data.shape, info["env_steps"]  # doctest: +SKIP
        (torch.Size([400]), 400)
    """
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.objectives import SACLoss, SoftUpdate

    cfg = config or SACReplayConfig()
    torch.manual_seed(seed)
    env, eval_env = _make_env(env_id, seed), _make_env(env_id, seed + 1)
    actor, qvalue = _make_agent(env, cfg.hidden)
    loss = SACLoss(
        actor_network=actor,
        qvalue_network=qvalue,
        num_qvalue_nets=2,
        loss_function="l2",
        delay_actor=False,
        delay_qvalue=True,
        alpha_init=1.0,
    )
    loss.make_value_estimator(gamma=cfg.gamma)
    target_updater = SoftUpdate(loss, eps=cfg.tau_polyak)
    optimiser = torch.optim.Adam(loss.parameters(), lr=cfg.lr)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(max_steps), batch_size=cfg.batch_size)
    frames, grad_steps, evaluations, next_eval, resumes = 0, 0, [], cfg.eval_every, 0
    if checkpoint_path is not None and os.path.exists(checkpoint_path):
        state = torch.load(checkpoint_path, weights_only=False)
        loss.load_state_dict(state["loss"])
        optimiser.load_state_dict(state["optimiser"])
        transitions = state["transitions"]
        # The episode running at the interruption ends here (truncated); collection restarts with a new one.
        transitions["next", "truncated"][-1] = True
        transitions["next", "done"][-1] = True
        buffer.extend(transitions)
        frames, grad_steps, evaluations = state["frames"], state["grad_steps"], state["evaluations"]
        next_eval, resumes = state["next_eval"], state["resumes"] + 1
        torch.set_rng_state(state["torch_rng"])
        env.set_seed(seed + 1000 * resumes)
    random_frames = max(0, min(cfg.init_random_frames, max_steps // 2) - frames)
    collector = Collector(
        env,
        actor,
        frames_per_batch=min(cfg.frames_per_batch, max_steps),
        total_frames=max(max_steps - frames, 1),
        init_random_frames=random_frames,
        reset_at_each_iter=False,
        auto_register_policy_transforms=False,
    )
    collector.set_seed(seed + 1000 * resumes)
    final_return, reached = (evaluations[-1][1] if evaluations else float("nan")), False
    bar = progress_bar(total=max_steps, initial=frames, desc=f"SAC {env_id}", disable=not progress, unit="step")
    for batch in collector:
        batch = batch.reshape(-1)
        batch = batch[: max_steps - frames]
        buffer.extend(batch)
        frames += batch.numel()
        bar.update(batch.numel())
        if frames >= min(cfg.init_random_frames, max_steps // 2):
            for _ in range(int(batch.numel() * cfg.utd_ratio)):
                losses = loss(buffer.sample())
                total = losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]
                optimiser.zero_grad()
                total.backward()
                optimiser.step()
                target_updater.step()
                grad_steps += 1
            collector.update_policy_weights_()
        if frames >= next_eval or frames >= max_steps:
            next_eval += cfg.eval_every
            final_return = _evaluate(eval_env, actor, cfg.eval_episodes)
            evaluations.append([frames, final_return])
            bar.set_postfix(eval_return=f"{final_return:.0f}")
            if final_return >= target_return:
                reached = True
                break
            if checkpoint_path is not None:
                from torchrl_cplan.checkpoint import atomic_torch_save

                atomic_torch_save(
                    checkpoint_path,
                    {
                        "loss": loss.state_dict(),
                        "optimiser": optimiser.state_dict(),
                        "transitions": buffer[:frames],
                        "frames": frames,
                        "grad_steps": grad_steps,
                        "evaluations": evaluations,
                        "next_eval": next_eval,
                        "resumes": resumes,
                        "torch_rng": torch.get_rng_state(),
                    },
                )
        if frames >= max_steps:
            break
    bar.close()
    collector.shutdown()
    info = {
        "env_steps": frames,
        "final_eval_return": final_return,
        "reached_target": reached,
        "target_return": float(target_return),
        "evaluations": evaluations,
        "gradient_steps": grad_steps,
        "resumes": resumes,
        "config": cfg.__dict__.copy(),
    }
    return buffer[:frames], info


def episodes_from_transitions(data: TensorDict) -> list[EpisodeBuffer]:
    """Split a sequential single-environment transition stream into Minari episodes.

    An episode ends where ``("next", "done")`` is set; an unfinished last episode is marked truncated.

    Args:
        data: TensorDict of shape ``[N]`` as returned by :func:`run_sac_until`.

    Returns:
        Episodes with ``observations [T + 1, obs_dim]`` (float64) and ``actions [T, act_dim]`` (float32).
    """
    obs = data["observation"].double().numpy()
    next_obs = data["next", "observation"].double().numpy()
    actions = data["action"].float().numpy()
    rewards = data["next", "reward"].reshape(-1).double().numpy()
    terms = data["next", "terminated"].reshape(-1).numpy()
    truncs = data["next", "truncated"].reshape(-1).numpy().copy()
    done = data["next", "done"].reshape(-1).numpy()
    truncs[-1] = truncs[-1] or not terms[-1]
    ends = np.flatnonzero(done | (np.arange(len(done)) == len(done) - 1))
    episodes, start = [], 0
    for i, end in enumerate(ends):
        sl = slice(start, end + 1)
        episodes.append(
            EpisodeBuffer(
                id=i,
                observations=np.concatenate([obs[sl], next_obs[end : end + 1]]),
                actions=actions[sl],
                rewards=rewards[sl].tolist(),
                terminations=terms[sl].astype(bool).tolist(),
                truncations=truncs[sl].astype(bool).tolist(),
            )
        )
        start = end + 1
    return episodes


def generate_medium_replay(
    task: str,
    dataset_id: str,
    n_steps: int,
    seed: int = 0,
    policies_dir: str | os.PathLike | None = None,
    root: str | os.PathLike | None = None,
    overwrite: bool = False,
    progress: bool = False,
    target_score: float | None = None,
    config: SACReplayConfig | None = None,
) -> str:
    """Run SAC until medium level (or ``n_steps`` frames) and save its replay buffer atomically.

    Args:
        task: ``"hopper"``, ``"halfcheetah"`` or ``"walker2d"``.
        dataset_id: Minari id, e.g. ``"cplan/hopper/medium-replay-v0"``.
        n_steps: frame budget of the SAC run.
        seed: seed of the run.
        policies_dir: behavior-policy directory; the target is the medium policy's manifest D4RL score.
        root: Minari datasets root (default Minari's).
        overwrite: replace an existing dataset.
        progress: show a tqdm progress bar.
        target_score: D4RL-style normalised stop score overriding the manifest's (the policy files are then unused).
        config: :class:`SACReplayConfig`.

    Returns:
        The dataset id.
    """
    from torchrl_cplan.data.generation._minari import AtomicDatasetWriter, dataset_path
    from torchrl_cplan.data.generation.locomotion import (
        DISCLAIMER,
        GENERATOR_VERSION,
        LOCOMOTION_ENVS,
        LOCOMOTION_POLICIES,
    )
    from torchrl_cplan.data.generation.policies import read_manifest
    from torchrl_cplan.data.scores import REFERENCE_SCORES

    if task not in LOCOMOTION_ENVS:
        raise KeyError(f"unknown locomotion task {task!r}; known: {sorted(LOCOMOTION_ENVS)}")
    if dataset_path(dataset_id, root).exists() and not overwrite:
        raise FileExistsError(f"dataset {dataset_id} already exists; pass overwrite=True (CLI: --overwrite)")
    medium_file = LOCOMOTION_POLICIES[task]["medium"]
    if target_score is None:
        entry = read_manifest(policies_dir)["policies"][medium_file]
        target_score = float(entry["measured_on_v5_10_episodes"]["stochastic_d4rl_score"])
        target_source = f"manifest.json stochastic_d4rl_score of {medium_file}"
    else:
        target_source = "given explicitly"
    lo, hi = REFERENCE_SCORES[task]
    target_return = lo + target_score / 100.0 * (hi - lo)
    env_id = LOCOMOTION_ENVS[task]
    final = dataset_path(dataset_id, root)
    checkpoint = final.parent / f".{final.name}.sac-checkpoint-seed{seed}.pt"
    data, info = run_sac_until(env_id, target_return, n_steps, seed, config, progress, checkpoint_path=checkpoint)
    info["final_eval_score"] = 100.0 * (info["final_eval_return"] - lo) / (hi - lo)
    import gymnasium as gym

    env = gym.make(env_id)
    with AtomicDatasetWriter(
        dataset_id, env.observation_space, env.action_space, env.spec, root=root, overwrite=overwrite
    ) as writer:
        for episode in episodes_from_transitions(data):
            writer.add_episode(episode)
        writer.update_metadata(
            {
                "algorithm_name": "torchrl SACLoss replay buffer (medium-replay)",
                "description": f"{task} medium-replay: {DISCLAIMER}",
                "ref_min_score": lo,
                "ref_max_score": hi,
                "cplan": {
                    "recipe": f"{task}-medium-replay",
                    "kind": "medium-replay",
                    "env_id": env_id,
                    "seed": seed,
                    "steps": info["env_steps"],
                    "max_steps": n_steps,
                    "generator_version": GENERATOR_VERSION,
                    "target_score": target_score,
                    "target_source": target_source,
                    "sac": info,
                    "reference_scores": {"min": lo, "max": hi, "source": "D4RL (Fu et al. 2020)"},
                    "note": DISCLAIMER,
                },
            }
        )
    if checkpoint.exists():
        checkpoint.unlink()
    return dataset_id
