"""Can the environment execute the planned next state? (where a planner's score is lost: the plan or the action)

A planner acts by ``a = h(s_C, planned s_{C+1})``. This script draws ``--batch`` dataset states ``s_C`` with their
``C`` observed predecessors, puts the MuJoCo simulator in each state (``qpos = [0, obs[:nq-1]]``,
``qvel = obs[nq-1:]``: Gymnasium v5's default observation without the x position, which these dynamics do not
depend on), and steps it once with three actions:

- the dataset's action ``a_C``: ``data``, the sanity check (reproduces the dataset's ``s_{C+1}`` up to hopper's and
  walker's velocity clipping in the observation);
- ``h(s_C, s_{C+1})`` with the dataset's next state: ``inverse_dynamics``, the error of the inverse dynamics alone;
- ``h(s_C, plan's s_{C+1})`` for each planner: ``plan``, how far the state reached is from the planned one (an
  infeasible plan, or one the inverse dynamics cannot follow, shows here).

With ``--rollout-steps T`` each planner also acts in closed loop from the environment's reset (``--rollout-envs``
episodes, evaluation seed ``--rollout-seed``), and the same error is taken on the states it visits itself, step by
step until its first ``done``: ``rollout_plan_nmse``, the forward velocity and the pitch planned and reached
(``qpos[2]``, the torso's angle: past 90 degrees a cheetah lies on its back) at every step (the plot beside
the JSON file draws them). ``--return-condition reduce`` updates the planners' condition by the rewards received
there (for a teacher trained on the undiscounted return-to-go), as ``examples/evaluate.py planner.return_condition``.
``--rollout-from data`` starts the closed loop at step ``--data-start-step`` of the data's best episodes instead
(their state and observed history; the condition reduced by their rewards so far), and records the return the
planner collects beside the data's over the same steps: can the planner keep a gait going that it did not start?

Errors are mean squared, in normalised state units (the models' space), next to the dataset's own one-step change
``||s_{C+1} - s_C||^2`` as the scale to read them against; and the forward velocity (``qvel[0]``) that each plan
asks for beside the dataset's. Planners are given as ``dd:N:PATH`` (a teacher checkpoint) or ``cp:N:PATH`` (a student).

    python benchmarks/plan_feasibility.py --planners dd:20:runs/.../teacher/step9000.pt \\
        cp:2:runs/.../distill/step2000.pt --out benchmarks/results/plan_feasibility_halfcheetah.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import header, write_json  # noqa: E402


def parse_planner(spec: str) -> tuple[str, int, str]:
    """``"dd:20:path"`` -> ``("dd", 20, "path")``."""
    parts = spec.split(":", 2)
    if len(parts) != 3 or parts[0] not in ("dd", "cp") or not parts[1].isdigit():
        raise ValueError(f"--planners: {spec!r} is not 'dd:N:PATH' or 'cp:N:PATH'.")
    return parts[0], int(parts[1]), parts[2]


def sample_histories(data, history_length: int, batch: int, generator: torch.Generator) -> torch.Tensor:
    """Row indices ``[batch]`` of steps with at least ``history_length`` predecessors in their episode."""
    eligible = torch.nonzero(data.steps["step_count"] >= history_length).squeeze(-1)
    return eligible[torch.randint(len(eligible), (batch,), generator=generator)]


def squared_difference(normalizer, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``[..., D]``: the squared difference of ``[..., D]`` states, in normalised units."""
    return (normalizer.normalize(x) - normalizer.normalize(y)) ** 2


def squared_error(normalizer, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``[...]``: the mean squared difference of ``[..., D]`` states over D, in normalised units."""
    return squared_difference(normalizer, x, y).mean(-1)


class Simulator:
    """One Gymnasium MuJoCo env that can be put in the state an observation describes."""

    def __init__(self, gym_id: str, obs_dim: int, **gym_kwargs):
        import gymnasium as gym

        self.env = gym.make(gym_id, **gym_kwargs)
        self.env.reset(seed=0)
        model = self.env.unwrapped.model
        self.nq, self.nv = model.nq, model.nv
        if obs_dim != self.nq - 1 + self.nv:
            raise ValueError(
                f"{gym_id}: a {obs_dim}-d observation is not (qpos[1:], qvel) of nq={self.nq}, "
                f"nv={self.nv}; this check handles Gymnasium v5's default MuJoCo observations only."
            )

    def step_from(self, obs: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """The next observation, the reward and ``terminated`` of one step from the state ``obs`` describes."""
        qpos = np.concatenate([[0.0], obs[: self.nq - 1]])
        self.env.unwrapped.set_state(qpos, obs[self.nq - 1 :])
        next_obs, reward, terminated, *_ = self.env.step(action)
        return next_obs, float(reward), bool(terminated)

    def step_batch(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``[B, D]`` states and ``[B, A]`` actions -> next states ``[B, D]``, rewards ``[B]``, terminated ``[B]``."""
        out = [self.step_from(o.double().numpy(), a.double().numpy()) for o, a in zip(obs, actions)]
        next_obs, reward, terminated = zip(*out)
        return (
            torch.as_tensor(np.stack(next_obs), dtype=torch.float32),
            torch.tensor(reward),
            torch.tensor(terminated),
        )


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planners", nargs="+", required=True, help="dd:N:PATH or cp:N:PATH, one or more")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rollout-steps", type=int, default=0, help="closed-loop steps (0: none)")
    parser.add_argument(
        "--rollout-from",
        choices=("reset", "data"),
        default="reset",
        help="where the closed loop starts: the environment's reset, or step --data-start-step of the data's "
        "--rollout-envs best episodes (each planner then drives on from the data's own state and history)",
    )
    parser.add_argument(
        "--data-start-step", type=int, default=100, help="the episode step --rollout-from data starts at"
    )
    parser.add_argument("--rollout-envs", type=int, default=4)
    parser.add_argument("--rollout-seed", type=int, default=1000, help="the evaluation seed of the rollouts")
    parser.add_argument(
        "--return-condition",
        choices=("fixed", "reduce"),
        default="fixed",
        help="the closed loop's return condition (reduce: updated by the rewards, for a gamma = 1 teacher)",
    )
    parser.add_argument(
        "--guidance-scale", type=float, default=None, help="every planner's w (default: each checkpoint's)"
    )
    parser.add_argument(
        "--temperature", type=float, default=1.0, help="every planner's noise scale (DD's code samples at 0.5)"
    )
    parser.add_argument(
        "--episode-latent",
        action="store_true",
        help="every planner draws one initial latent per episode (TrajectoryPlanner's episode_latent)",
    )
    parser.add_argument("--out", required=True, help="results JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    specs = [parse_planner(s) for s in args.planners]

    from tensordict import TensorDict

    from torchrl_cplan.checkpoint import load_checkpoint
    from torchrl_cplan.data import load_checkpoint_dataset
    from torchrl_cplan.modules import TrajectoryPlanner

    # each file read once: its sections checked here (errors name the file), the planner built from the dictionary
    sections = ("dataset", "return_stats", "model", "normalizer", "inverse_dynamics")
    ckpts = [load_checkpoint(path, require=(*sections, "student" if m == "cp" else "teacher")) for m, _, path in specs]
    ds = ckpts[0]["dataset"]
    if ds.get("goal_key"):
        raise ValueError(
            f"{specs[0][2]}: its states are goal-augmented ({ds['id']}, goal_key={ds['goal_key']!r}); "
            "this check handles Gymnasium v5's MuJoCo locomotion observations only."
        )
    for (_, _, path), ckpt in zip(specs[1:], ckpts[1:]):
        other = ckpt["dataset"]["id"]
        if other != ds["id"]:
            raise ValueError(f"--planners: {path} was trained on {other}, {specs[0][2]} on {ds['id']}.")
    options = {"temperature": args.temperature, "episode_latent": args.episode_latent}
    if args.guidance_scale is not None:
        options["guidance_scale"] = args.guidance_scale
    planners = [
        TrajectoryPlanner.from_checkpoint(ckpt, method, num_steps=steps, return_plan=True, seed=args.seed, **options)
        for (method, steps, _), ckpt in zip(specs, ckpts)
    ]
    # the first checkpoint's inverse dynamics and normaliser (a student carries its teacher's)
    idm, normalizer, C = planners[0].inverse_dynamics, planners[0].normalizer, planners[0].history_length
    data = load_checkpoint_dataset(ds)
    gym_id = ds["env"]["gym_id"]
    sim = Simulator(gym_id, data.obs_dim, **ds["env"]["gym_kwargs"])

    generator = torch.Generator().manual_seed(args.seed)
    rows = sample_histories(data, C, args.batch, generator)
    obs = data.steps["observation"]
    history = torch.stack([obs[rows - C + k] for k in range(C + 1)], dim=1)  # [B, C + 1, D]
    current, action = history[:, -1], data.steps["action"][rows]
    true_next = data.steps["next", "observation"][rows]

    def nmse(x, y):
        return float(squared_error(normalizer, x, y).mean())

    def per_dim(x, y):
        return squared_difference(normalizer, x, y).mean(0).tolist()

    low, high = (torch.as_tensor(sim.env.action_space.low), torch.as_tensor(sim.env.action_space.high))
    with torch.no_grad():
        idm_action = idm(normalizer.normalize(current), normalizer.normalize(true_next)).clamp(low, high)
    reached_data = sim.step_batch(current, action)[0]
    reached_idm = sim.step_batch(current, idm_action)[0]
    vel = sim.nq - 1  # qvel[0], the forward velocity
    result = header(
        "cpu",
        seeds=[args.seed],
        task=ds["task"],
        dataset=ds["id"],
        gym_id=gym_id,
        batch=args.batch,
        history_length=C,
        one_step_change_nmse=nmse(true_next, current),
        data_action_nmse=nmse(reached_data, true_next),
        inverse_dynamics_nmse=nmse(reached_idm, true_next),
        inverse_dynamics_nmse_per_dim=per_dim(reached_idm, true_next),
        one_step_change_nmse_per_dim=per_dim(true_next, current),
        inverse_dynamics_action_mse=float(((idm_action - action) ** 2).mean()),
        data_forward_velocity=float(true_next[:, vel].mean()),
        planners=[],
    )
    print(
        f"{ds['task']}: one-step change {result['one_step_change_nmse']:.4f}, dataset action "
        f"{result['data_action_nmse']:.5f}, inverse dynamics on the true next state "
        f"{result['inverse_dynamics_nmse']:.4f}; dataset forward velocity {result['data_forward_velocity']:.2f}"
    )
    for (method, steps, path), planner, ckpt in zip(specs, planners, ckpts):
        td = TensorDict({"observation_history": history, "step_count": torch.full((args.batch, 1), C)}, [args.batch])
        with torch.no_grad():
            td = planner(td)
        planned_next = td["plan"][:, 1]
        reached = sim.step_batch(current, td["action"].clamp(low, high))[0]
        entry = {
            "planner": method,
            "steps": steps,
            "checkpoint": path,
            "guidance_scale": float(planner.guidance_scale),
            "temperature": float(planner.sampler.temperature),
            "episode_latent": planner.episode_latent,
            "plan_nmse": nmse(reached, planned_next),
            # per state dimension: which of them the planned next state misses (observation order)
            "plan_nmse_per_dim": per_dim(reached, planned_next),
            "plan_vs_data_nmse_per_dim": per_dim(planned_next, true_next),
            "plan_vs_data_nmse": nmse(planned_next, true_next),
            "planned_forward_velocity": float(planned_next[:, vel].mean()),
            "reached_forward_velocity": float(reached[:, vel].mean()),
        }
        if args.rollout_steps and args.rollout_from == "data":
            entry.update(closed_loop_from_data(planner, data, sim, args, normalizer, vel, ckpt["return_stats"]))
        elif args.rollout_steps:
            entry.update(closed_loop(planner, ds, args, normalizer, vel, ckpt["return_stats"]))
        result["planners"].append(entry)
        print(
            f"  {method} N={steps}: reached vs planned {entry['plan_nmse']:.4f}, planned vs dataset "
            f"{entry['plan_vs_data_nmse']:.4f}, forward velocity planned {entry['planned_forward_velocity']:.2f} "
            f"reached {entry['reached_forward_velocity']:.2f}"
            + (
                f"; closed loop: reached vs planned {entry['rollout_plan_nmse']:.4f}, forward velocity reached "
                f"{np.mean(entry['rollout_reached_forward_velocity']):.2f}"
                if args.rollout_steps
                else ""
            )
        )
    out = Path(args.out)
    write_json(out, result)
    if args.rollout_steps:
        plot(result, out.with_suffix(".png"))
    return result


PITCH = 1  # the observation's qpos[2] (rooty): hopper's, walker's and halfcheetah's torso angle


def closed_loop(planner, dataset: dict, args, normalizer, vel: int, return_stats: dict) -> dict:
    """The planner acting from reset: per-step error of the reached next state against the planned one, the
    forward velocity and the pitch planned and reached (means over the episodes still in their first
    episode), and each episode's largest pitch."""
    from torchrl_cplan.envs import eval_env, first_episode_mask

    condition = {"return_condition": args.return_condition, "return_stats": return_stats}
    with eval_env(dataset, planner, num_envs=args.rollout_envs, **condition) as env, torch.no_grad():
        env.set_seed(args.rollout_seed)
        rollout = env.rollout(args.rollout_steps, planner, break_when_any_done=False)
    rollout = rollout.unsqueeze(0) if rollout.ndim == 1 else rollout  # [E, T]
    alive = first_episode_mask(rollout).float()
    planned, reached = rollout["plan"][..., 1, :], rollout["next", "observation"]
    return {
        "rollout_envs": args.rollout_envs,
        "rollout_seed": args.rollout_seed,
        **per_step_curves(normalizer, planned, reached, alive, vel),
        "rollout_return_condition": args.return_condition,
    }


def per_step_curves(normalizer, planned: torch.Tensor, reached: torch.Tensor, alive: torch.Tensor, vel: int) -> dict:
    """The closed loop's curves from planned and reached next states ``[E, T, D]`` and the ``[E, T]`` float mask of
    the steps that count: the reached-vs-planned error, the forward velocity and the pitch, per step (means over
    the episodes that count there), each episode's largest pitch and its pitch and forward velocity at every step
    (``[E][T]``, ``None`` where it does not count), and how many episodes count at each step."""
    error = squared_error(normalizer, planned, reached)  # [E, T]
    count = alive.sum(0).clamp_min(1)

    def per_step(x: torch.Tensor) -> list[float]:
        return ((x * alive).sum(0) / count).tolist()

    def per_episode(x: torch.Tensor) -> list[list[float | None]]:
        return [[v if a else None for v, a in zip(xs, alives)] for xs, alives in zip(x.tolist(), alive.tolist())]

    return {
        "rollout_plan_nmse": float((error * alive).sum() / alive.sum()),
        "rollout_plan_nmse_per_step": per_step(error),
        "rollout_planned_forward_velocity": per_step(planned[..., vel]),
        "rollout_reached_forward_velocity": per_step(reached[..., vel]),
        "rollout_planned_pitch": per_step(planned[..., PITCH]),
        "rollout_reached_pitch": per_step(reached[..., PITCH]),
        "rollout_max_abs_pitch": (reached[..., PITCH].abs() * alive).amax(-1).tolist(),
        "rollout_reached_pitch_per_episode": per_episode(reached[..., PITCH]),
        "rollout_reached_forward_velocity_per_episode": per_episode(reached[..., vel]),
        "rollout_alive": alive.sum(0).tolist(),
    }


def closed_loop_from_data(planner, data, sim: Simulator, args, normalizer, vel: int, return_stats: dict) -> dict:
    """The planner driving on from the data's own states: each of the ``--rollout-envs`` highest-return episodes
    long enough is entered at step ``K = --data-start-step`` with its ``C`` observed predecessors, and the planner
    acts from there for ``--rollout-steps`` steps (the simulator put in each state it reaches). The return
    condition at ``K`` is the planner's target, reduced (``--return-condition reduce``) by the data's own rewards
    before ``K``, as if the planner had earned them. Besides the per-step curves of :func:`closed_loop`: the
    return the planner collects over those steps against the data's over the same steps of the same episodes."""
    from tensordict import TensorDict

    from torchrl_cplan.envs import reduced_return_condition

    C, K, T, E = planner.history_length, args.data_start_step, args.rollout_steps, args.rollout_envs
    if K < C:
        raise ValueError(f"--data-start-step {K} is before the planner's history of C = {C} states is observed.")
    episodes, reward = data.episodes, data.steps["next", "reward"].reshape(-1).double()
    returns = data.episode_returns()
    returns[episodes["length"] < K + T] = -float("inf")
    if int(torch.isfinite(returns).sum()) < E:
        raise ValueError(f"--rollout-envs {E}: fewer episodes than that last {K + T} steps (data-start-step + steps).")
    chosen = returns.argsort(descending=True)[:E]
    first = episodes["start"][chosen] + K  # the rows of step K
    obs = data.steps["observation"]
    history = torch.stack([obs[first - C + k] for k in range(C + 1)], dim=1)  # [E, C + 1, D]
    gamma, low, high = (float(return_stats[k]) for k in ("gamma", "min", "max"))
    condition = torch.full((E,), float(planner.target_return))
    if args.return_condition == "reduce":
        for k in range(K):
            condition = reduced_return_condition(condition, reward[first - K + k].float(), gamma, low, high)
    low_a, high_a = (torch.as_tensor(sim.env.action_space.low), torch.as_tensor(sim.env.action_space.high))
    planned, reached, rewards = [], [], []
    alive = torch.ones(T, E, dtype=torch.bool)
    ended = torch.zeros(E, dtype=torch.bool)
    for t in range(T):
        td = TensorDict(
            {
                "observation_history": history,
                "step_count": torch.full((E, 1), K + t),
                planner.target_return_key: condition[:, None],
            },
            [E],
        )
        with torch.no_grad():
            td = planner(td)
        next_obs, r, terminated = sim.step_batch(history[:, -1], td["action"].clamp(low_a, high_a))
        alive[t] = ~ended
        ended |= terminated
        planned.append(td["plan"][:, 1])
        reached.append(next_obs)
        rewards.append(r)
        history = torch.cat([history[:, 1:], next_obs[:, None]], dim=1)
        if args.return_condition == "reduce":
            condition = reduced_return_condition(condition, r.float(), gamma, low, high)
    planned, reached = torch.stack(planned, 1), torch.stack(reached, 1)  # [E, T, D]
    mask = alive.T.float()  # [E, T]
    return {
        "rollout_from": "data",
        "rollout_envs": E,
        "data_start_step": K,
        "data_episodes": episodes["episode"][chosen].tolist(),
        **per_step_curves(normalizer, planned, reached, mask, vel),
        "rollout_return_condition": args.return_condition,
        "rollout_return": (torch.stack(rewards, 1) * mask).sum(-1).tolist(),
        "data_return_same_steps": [float(reward[s : s + T].sum()) for s in first.tolist()],
    }


def plot(result: dict, path: Path) -> None:
    """Closed loop, per step: forward velocity planned (dashed) and reached (solid), the reached-vs-planned error,
    and the pitch planned (dashed) and reached (solid)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_v, ax_e, ax_p) = plt.subplots(1, 3, figsize=(16, 3.8))
    names = [f"{e['planner'].upper()} N={e['steps']}" for e in result["planners"]]
    stems = [Path(e["checkpoint"]).stem for e in result["planners"]]
    for k, entry in enumerate(result["planners"]):
        label, color = names[k], f"C{k}"
        if names.count(label) > 1:  # the same planner from two checkpoints: name the file (and its folder)
            ckpt = Path(entry["checkpoint"])
            name = ckpt.stem if stems.count(ckpt.stem) == 1 else f"{ckpt.parent.name}/{ckpt.stem}"
            label = f"{label} ({name})"
        ax_v.plot(entry["rollout_planned_forward_velocity"], ls="--", color=color, label=f"{label} planned")
        ax_v.plot(entry["rollout_reached_forward_velocity"], color=color, label=f"{label} reached")
        ax_e.plot(entry["rollout_plan_nmse_per_step"], color=color, label=label)
        if "rollout_planned_pitch" in entry:  # files written before the pitch was recorded lack it
            ax_p.plot(np.degrees(entry["rollout_planned_pitch"]), ls="--", color=color, label=f"{label} planned")
            ax_p.plot(np.degrees(entry["rollout_reached_pitch"]), color=color, label=f"{label} reached")
    ax_v.axhline(result["data_forward_velocity"], color="gray", ls=":", label="dataset mean")
    ax_e.axhline(result["one_step_change_nmse"], color="gray", ls=":", label="dataset one-step change")
    ax_e.axhline(result["inverse_dynamics_nmse"], color="gray", ls="-.", label="inverse dynamics, true next state")
    ax_v.set_xlabel("environment step")
    ax_v.set_ylabel("forward velocity (qvel[0])")
    ax_e.set_xlabel("environment step")
    ax_e.set_ylabel("MSE reached vs planned next state")
    ax_e.set_yscale("log")
    for sign in (-1, 1):
        ax_p.axhline(90 * sign, color="gray", ls=":")
    ax_p.set_xlabel("environment step")
    ax_p.set_ylabel("pitch (degrees; past 90: on its back)")
    ax_p.legend(fontsize=7)
    ax_v.legend(fontsize=7)
    ax_e.legend(fontsize=7)
    first = result["planners"][0]
    start = f"step {first['data_start_step']} of the data's" if first.get("rollout_from") == "data" else "reset,"
    fig.suptitle(f"{result['task']}: closed loop from {start} {first['rollout_envs']} episodes")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
