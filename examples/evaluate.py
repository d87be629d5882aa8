"""Evaluate the consistency planner (student, N steps) and the Decision Diffuser baseline (teacher, Heun, N steps).

One checkpoint builds each planner (:meth:`torchrl_cplan.TrajectoryPlanner.from_checkpoint`); ``eval.num_envs``
environments are stepped together (``SerialEnv`` or ``ParallelEnv``), one batched planner call per step, for
``eval.episodes`` episodes per seed in ``eval.seeds``. A result reports the normalised score (mean and standard
deviation over all episodes and seeds), the raw returns, the success rate (mazes only: the goal reached at least
once; ``None`` elsewhere) and the mean steps to the goal of the episodes that reach it, the median milliseconds per
planner call (each environment's action latency: one call plans for all of them) and the environment steps per
second. Results go to ``output`` (JSON) next to a plot of score and ms per action against N for both planners (the
paper's Figure 2) and, for mazes, the plans of the first episode drawn over the maze.

Examples:
    python examples/evaluate.py checkpoint=runs/distill/X/checkpoint.pt
    python examples/evaluate.py checkpoint=... planner=dd planner.num_steps=10 eval.episodes=50 eval.seeds=[0,1,2]
    python examples/evaluate.py checkpoint=... eval.compare=true
"""

from __future__ import annotations

import math
import statistics
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig

from torchrl_cplan import TrajectoryPlanner
from torchrl_cplan.checkpoint import load_checkpoint
from torchrl_cplan.data import find_reference_scores, normalized_score
from torchrl_cplan.data.generation.maze import private_maze_files
from torchrl_cplan.envs import eval_env, first_episode_returns, first_success_steps, max_episode_steps
from torchrl_cplan.modules.sampling import ODEConsistencySampler
from torchrl_cplan.progress import progress_bar
from torchrl_cplan.provenance import results_header, write_json

import utils


class TimedPolicy:
    """Calls the planner under ``no_grad`` and records the wall time of every call (seconds)."""

    def __init__(self, planner):
        self.planner, self.times = planner, []

    def __call__(self, tensordict):
        start = time.perf_counter()
        with torch.no_grad():
            out = self.planner(tensordict)
        self.times.append(time.perf_counter() - start)
        return out


def evaluate_planner(cfg: DictConfig, checkpoint: dict, method: str, num_steps: int, device) -> dict:
    """One (method, N) point over all seeds and episodes."""
    ev = cfg.eval
    # the first noise level (null: the network's T): for the configured planner only (with eval.compare, the other
    # planner keeps its default)
    own = cfg.planner.get("sigma_max") if cfg.planner.method == method else None
    sigma_max = {} if own is None else {"sigma_max": float(own)}
    if method == "dd":
        sampler_options = {"S_churn": float(cfg.planner.get("S_churn", 0.0)), **sigma_max}
    elif cfg.planner.get("times") is None:
        sampler_options = sigma_max
    else:
        times = [float(t) for t in cfg.planner.times]
        if len(times) != int(num_steps):
            raise ValueError(f"planner.times holds {len(times)} times for N = {num_steps} steps: {times}.")
        sampler_options = {"times": times}
    sampler_options["temperature"] = float(cfg.planner.get("temperature", 1.0))  # both planners with eval.compare
    episode_latent = bool(cfg.planner.get("episode_latent", False))  # both planners with eval.compare
    planner = TrajectoryPlanner.from_checkpoint(
        cfg.checkpoint,
        method=method,
        num_steps=int(num_steps),
        device=device,
        guidance_scale=float(cfg.planner.guidance_scale),
        target_return=float(cfg.planner.target_return),
        return_plan=bool(ev.draw_plans),
        compile=cfg.planner.get("compile", False),  # true, or a dict of torch.compile kwargs
        episode_latent=episode_latent,
        **sampler_options,
    )
    functions = cfg.planner.get("consistency_function") if method == "cp" else None
    if functions is not None:  # the diagnostic: the teacher's ODE as the consistency function at chosen steps
        teacher = TrajectoryPlanner.from_checkpoint(checkpoint, method="dd", device=device).denoiser
        planner.sampler = ODEConsistencySampler(
            teacher,
            planner.sampler.times,
            [str(f) for f in functions],
            ode_steps=int(cfg.planner.ode_steps),
            sigma_min=planner.sampler.sigma_min,
            temperature=planner.sampler.temperature,
        )
        sampler_options.update(consistency_function=planner.sampler.functions, ode_steps=planner.sampler.ode_steps)
    return_condition = str(cfg.planner.get("return_condition", "fixed"))
    num_envs = max(1, min(int(ev.num_envs), int(ev.episodes)))
    max_steps = int(ev.max_episode_steps or max_episode_steps(checkpoint["dataset"]))
    policy = TimedPolicy(planner)
    returns, successes, to_goal, plans, env_steps, env_time = [], [], [], None, 0, 0.0
    rounds = math.ceil(int(ev.episodes) / num_envs)
    with (
        eval_env(
            checkpoint["dataset"],
            planner,
            num_envs=num_envs,
            parallel=ev.parallel,
            max_episode_steps=ev.max_episode_steps,
            return_condition=return_condition,
            return_stats=checkpoint.get("return_stats"),
            device=device,
        ) as env,
        progress_bar(
            total=len(ev.seeds) * rounds * max_steps,
            desc=f"{method} N={num_steps}",
            unit="step",
            disable=not cfg.logger.progress,
            dynamic_ncols=True,
            leave=False,
        ) as bar,
    ):
        for seed in ev.seeds:
            env.set_seed(int(seed))
            planner.set_seed(int(seed))
            for r in range(rounds):
                start = time.perf_counter()
                rollout = env.rollout(max_steps, policy, break_when_any_done=False, callback=lambda *_: bar.update(1))
                env_time += time.perf_counter() - start
                env_steps += rollout.numel()
                on_cpu = rollout.cpu()
                keep = min(num_envs, int(ev.episodes) - r * num_envs)  # the last round may run spare envs
                ret, succ = first_episode_returns(on_cpu)
                returns.extend(np.atleast_1d(ret).tolist()[:keep])  # a single (unbatched) env gives 0-d arrays
                successes.extend(np.atleast_1d(succ).tolist()[:keep])
                to_goal.extend(np.atleast_1d(first_success_steps(on_cpu)).tolist()[:keep])
                if plans is None and ev.draw_plans and "plan" in rollout.keys():
                    plans = {
                        "plan": rollout["plan"][0].cpu().numpy(),
                        "observation": rollout["observation"][0].cpu().numpy(),
                    }
    returns, to_goal = np.asarray(returns), np.asarray(to_goal)
    reached = to_goal[~np.isnan(to_goal)]
    task, goal = checkpoint["dataset"].get("task"), bool(checkpoint["dataset"].get("goal_key"))
    references = find_reference_scores(task, checkpoint["dataset"].get("reference_scores"))
    scores = None if references is None else np.asarray(normalized_score(task, returns, references))
    return {
        "method": method,
        "num_steps": int(num_steps),
        "guidance_scale": float(cfg.planner.guidance_scale),
        "target_return": float(cfg.planner.target_return),
        "return_condition": return_condition,
        "network_calls_per_action": planner.network_calls,
        **sampler_options,
        # the times the consistency planner ran at, explicit or taken from the grid (from sigma_max or T)
        **({"consistency_times": [float(t) for t in planner.sampler.times]} if method == "cp" else {}),
        "episode_latent": episode_latent,
        "episodes": int(len(returns)),
        "seeds": [int(s) for s in ev.seeds],
        "reference_scores": None if references is None else list(references),
        "normalized_score_mean": None if scores is None else float(scores.mean()),
        "normalized_score_std": None if scores is None else float(scores.std()),
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "returns": returns.tolist(),
        # a goal (a maze's sparse reward) only: any positive reward is no success on a locomotion task
        "success_rate": float(np.mean(successes)) if goal else None,
        "steps_to_goal_mean": float(reached.mean()) if goal and reached.size else None,
        "ms_per_action_median": 1000.0 * statistics.median(policy.times),
        "num_envs": num_envs,
        "env_steps_per_second": env_steps / max(env_time, 1e-9),
        "_plans": plans,
    }


def points(cfg: DictConfig, checkpoint: dict) -> list[tuple[str, int]]:
    """The (method, N) points to evaluate: one (``planner``) or both planners' lists (``eval.compare``)."""
    if not cfg.eval.compare:
        return [(cfg.planner.method, int(cfg.planner.num_steps))]
    out = []
    if "student" in checkpoint:
        out += [("cp", int(n)) for n in cfg.eval.cp_steps]
    out += [("dd", int(n)) for n in cfg.eval.dd_steps]
    return out


def plot(results: list[dict], path: Path, task: str) -> None:
    """Score and ms per action against N for each planner (the paper's Figure 2)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_score, ax_time) = plt.subplots(1, 2, figsize=(10, 3.8))
    names = {"cp": "consistency planner (student)", "dd": "Decision Diffuser (teacher, Heun)"}
    normalised = all(r["normalized_score_mean"] is not None for r in results)
    score_key = "normalized_score" if normalised else "return"
    for method, marker in (("cp", "o"), ("dd", "s")):
        rows = sorted((r for r in results if r["method"] == method), key=lambda r: r["num_steps"])
        if not rows:
            continue
        n = [r["num_steps"] for r in rows]
        ax_score.errorbar(
            n,
            [r[f"{score_key}_mean"] for r in rows],
            yerr=[r[f"{score_key}_std"] for r in rows],
            marker=marker,
            capsize=3,
            label=names[method],
        )
        ax_time.plot(n, [r["ms_per_action_median"] for r in rows], marker=marker, label=names[method])
    for ax, label in ((ax_score, "normalised score" if normalised else "return"), (ax_time, "ms per action (median)")):
        ax.set_xscale("log", base=2)
        ax.set_xlabel("N (sampling steps)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    ax_time.set_yscale("log")
    ax_score.legend(fontsize=8)
    fig.suptitle(f"{task}: score and latency against N")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def draw_maze_plans(result: dict, dataset: dict, path: Path, every: int = 20) -> None:
    """The first episode's path and every ``every``-th plan (xy) drawn over the maze walls."""
    import gymnasium as gym
    import gymnasium_robotics
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gym.register_envs(gymnasium_robotics)
    with private_maze_files():
        env = gym.make(dataset["env"]["gym_id"])
    maze = env.unwrapped.maze
    plans = result["_plans"]
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    grid = np.array(maze.maze_map)
    s = maze.maze_size_scaling
    for i, j in zip(*np.nonzero(grid == 1)):
        x, y = maze.cell_rowcol_to_xy(np.array([i, j]))
        ax.add_patch(plt.Rectangle((x - s / 2, y - s / 2), s, s, color="0.3"))
    obs, plan = plans["observation"], plans["plan"]
    ax.plot(obs[:, 0], obs[:, 1], color="k", lw=1.5, label="executed")
    cmap = plt.get_cmap("viridis")
    for k in range(0, len(plan), every):
        ax.plot(plan[k, :, 0], plan[k, :, 1], color=cmap(k / len(plan)), lw=1, alpha=0.9)
    if obs.shape[-1] >= 6:
        ax.scatter(obs[0, 4], obs[0, 5], marker="*", s=200, color="red", label="goal", zorder=5)
    ax.scatter(obs[0, 0], obs[0, 1], marker="o", s=40, color="blue", label="start", zorder=5)
    ax.set_aspect("equal")
    ax.autoscale()
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(f"{result['method']} N={result['num_steps']}: plans every {every} steps")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    env.close()


def run(cfg: DictConfig) -> dict:
    """Evaluates every point and writes the JSON, the plot and (mazes) the plans; returns the JSON content."""
    ctx = utils.setup(cfg)
    checkpoint = load_checkpoint(cfg.checkpoint, require=("model", "normalizer", "inverse_dynamics", "dataset"))
    todo = points(cfg, checkpoint)
    for method, _ in todo:
        needed = "student" if method == "cp" else "teacher"
        if needed not in checkpoint:
            raise ValueError(
                f"planner.method={method!r} needs the {needed!r} weights, which {cfg.checkpoint!r} lacks"
                f" (run examples/distill.py first for the consistency planner)."
            )
    logger = utils.make_logger(cfg, ctx)
    results = []
    for method, n in todo:
        result = evaluate_planner(cfg, checkpoint, method, n, ctx.device)
        results.append(result)
        prefix = "eval" if not cfg.eval.compare else f"eval/{method}"
        scored = (
            {}
            if result["normalized_score_mean"] is None
            else {f"{prefix}/normalized_score": result["normalized_score_mean"]}
        )
        utils.log_metrics(
            logger,
            {
                **scored,
                f"{prefix}/return": result["return_mean"],
                **({} if result["success_rate"] is None else {f"{prefix}/success_rate": result["success_rate"]}),
                ("time" if not cfg.eval.compare else f"time/{method}") + "/ms_per_action": result[
                    "ms_per_action_median"
                ],
                f"{prefix}/env_steps_per_second": result["env_steps_per_second"],
            },
            step=n,
        )
    out = Path(cfg.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    task = checkpoint["dataset"].get("task") or checkpoint["dataset"]["id"]
    scores_note = (
        f"normalised with reference returns {results[0]['reference_scores']}"
        if results[0]["reference_scores"] is not None
        else f"no reference scores are known for task {task!r}: returns only (set env.reference_scores: "
        f"[min, max] in the env yaml before training to normalise)"
    )
    files = {}
    if cfg.eval.plot:
        files["plot"] = str(out.with_name(out.stem + "_vs_N.png"))
        plot(results, Path(files["plot"]), task)
        if str(task).startswith("pointmaze") and cfg.eval.draw_plans:
            drawn = {todo[0], *[("dd", max(cfg.eval.dd_steps))] * bool(cfg.eval.compare and cfg.eval.dd_steps)}
            drawn |= {("cp", 2)} if cfg.eval.compare else set()
            for r in results:
                if r["_plans"] is not None and (r["method"], r["num_steps"]) in drawn:
                    name = f"plans_{r['method']}_N{r['num_steps']}"
                    files[name] = str(out.with_name(f"{out.stem}_{name}.png"))
                    draw_maze_plans(r, checkpoint["dataset"], Path(files[name]))
    summary = {
        **results_header(ctx.device),
        "checkpoint": str(cfg.checkpoint),
        "checkpoint_training": {k: checkpoint.get("training", {}).get(k) for k in ("stage", "step")},
        "task": task,
        "dataset": checkpoint["dataset"]["id"],
        "goal_conditioned": bool(checkpoint["dataset"].get("goal_key")),
        "note": "Scores on locally generated D4RL-style data; not published D4RL numbers.",
        "scores": scores_note,
        "device": str(ctx.device),
        "files": files,
        "results": [{k: v for k, v in r.items() if not k.startswith("_")} for r in results],
    }
    write_json(out, summary)
    ctx.close()
    return summary


def format_table(summary: dict, goal: bool = False) -> str:
    """The results as a plain-text table: planner, N, ms per action, the normalised score's mean ± its standard
    error over the episodes, and with ``goal`` (a maze) the success rate and the mean steps to the goal of the
    episodes that reach it."""
    names = {"cp": "consistency (CP)", "dd": "Decision Diffuser (DD)"}
    normalised = all(r["normalized_score_mean"] is not None for r in summary["results"])
    key, head = ("normalized_score", "score ± s.e.") if normalised else ("return", "return ± s.e.")
    lines = [
        f"{'planner':24s} {'N':>3s} {'ms/action':>10s} {head:>15s}"
        + (f" {'success':>8s} {'to goal':>8s}" if goal else "")
    ]
    for r in summary["results"]:
        se = r[key + "_std"] / math.sqrt(r["episodes"])
        line = f"{names[r['method']]:24s} {r['num_steps']:3d} {r['ms_per_action_median']:10.1f} "
        line += f"{r[key + '_mean']:8.1f} ± {se:4.1f}"
        if goal:
            steps = r.get("steps_to_goal_mean")
            line += f" {100 * r['success_rate']:7.0f}% {'-' if steps is None else f'{steps:.0f}':>8s}"
        lines.append(line)
    if summary["results"]:
        lines.append(f"({summary['results'][0]['episodes']} episodes each; s.e. = std / sqrt(episodes))")
    if not normalised:
        lines.append(summary["scores"])
    return "\n".join(lines)


@hydra.main(config_path="config", config_name="evaluate", version_base=None)
def main(cfg: DictConfig) -> None:
    summary = run(cfg)
    print(format_table(summary, goal=summary["goal_conditioned"]))
    print(f"results: {cfg.output}")


if __name__ == "__main__":
    main()
