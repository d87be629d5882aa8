"""Scores side by side on datasets generated here (paper Tables 1 and 2, Figure 2), resumable across sessions.

For each task and training seed, in ``--work-dir/<task>/seed<k>/`` (every stage resumes or is skipped when done):

1. the dataset (``cplan data make``; Table 4's size unless ``--data-steps``);
2. the teacher with the cpu preset, in chunks of ``--eval-every`` steps up to ``--teacher-steps``; after each chunk
   the teacher's checkpoint is kept and scored (Decision Diffuser, N = 20, ``--curve-episodes`` episodes): the
   score against training steps and wall time;
3. the student distilled from the best teacher checkpoint (``--distill-steps``);
4. the evaluation: Decision Diffuser N = 20 and the consistency planner N = 1 and 2, ``--episodes`` episodes;
5. behaviour cloning (TorchRL's ``BCLoss``, an MLP) on the same data for as many steps as the best teacher.

Results are merged into ``benchmarks/results/scores.json`` as each (task, seed) finishes, with the command, the
machine, the versions and the seeds. These are D4RL-style datasets generated on Gymnasium v5 and PointMaze, NOT
the D4RL files: the paper's numbers are for reference only.

    nohup python benchmarks/scores.py > runs/scores.log 2>&1 &   # every task, seed 0 of each first; resumes
    python benchmarks/scores.py --tasks hopper-medium-expert --seeds 0
    python benchmarks/scores.py --tasks pointmaze-umaze --teacher-steps 2000 --eval-every 1000 --distill-steps 500
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "examples"))
from _common import header, write_json  # noqa: E402

TASKS = {  # task -> default training seeds (issue 6: 3 seeds on hopper-medium-expert, 1 on the others)
    "hopper-medium-expert": [0, 1, 2],
    "hopper-medium": [0],
    "walker2d-medium-expert": [0],
    "halfcheetah-medium-expert": [0],
    "hopper-medium-replay": [0],
    "pointmaze-umaze": [0],
}


def run(cmd: list[str], log: Path) -> None:
    with open(log, "a") as f:
        f.write(f"\n$ {' '.join(cmd)}\n")
        f.flush()
        subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, check=True)


def load_json(path: Path, default):
    return json.loads(path.read_text()) if path.is_file() else default


def step_of(checkpoint: Path) -> int:
    from torchrl_cplan.checkpoint import load_checkpoint

    return int(load_checkpoint(checkpoint, require=("training",))["training"]["step"]) if checkpoint.is_file() else 0


def evaluate(checkpoint: Path, out_dir: Path, args, cp_steps, dd_steps, episodes: int, log: Path) -> list[dict]:
    out = out_dir / "results.json"
    if not out.is_file():
        points = (["eval.compare=true", f"eval.cp_steps=[{','.join(map(str, cp_steps))}]",
                   f"eval.dd_steps=[{','.join(map(str, dd_steps))}]"] if cp_steps
                  else ["planner=dd", f"planner.num_steps={dd_steps[0]}"])
        run([sys.executable, "examples/evaluate.py", f"checkpoint={checkpoint}", f"run_dir={out_dir}", *points,
             f"eval.episodes={episodes}",
             f"eval.num_envs={min(episodes, 20)}", f"num_threads={args.threads}", "logger=csv",
             "logger.progress=false", "eval.draw_plans=false"], log)
    return json.loads(out.read_text())["results"]


def behaviour_cloning(task: str, seed: int, steps: int, checkpoint: Path, episodes: int, out: Path) -> dict:
    import numpy as np
    import torch
    from torchrl.envs.transforms import Compose

    import evaluate as evaluate_example
    import utils
    from bc import train_bc
    from torchrl_cplan.checkpoint import load_checkpoint
    from torchrl_cplan.data import Normalizer, normalized_score

    if out.is_file():
        return json.loads(out.read_text())
    torch.manual_seed(seed)
    ckpt = load_checkpoint(checkpoint, require=("dataset", "normalizer"))
    ds = ckpt["dataset"]
    data = utils.make_offline_data(ds["id"], ds.get("goal_key"), ds.get("datasets_root"))
    normalizer = Normalizer.from_state_dict(ckpt["normalizer"])
    obs_dim, action_dim = data.steps["observation"].shape[-1], data.steps["action"].shape[-1]
    policy = train_bc(data.transitions(batch_size=256, normalizer=normalizer,
                                       generator=torch.Generator().manual_seed(seed)),
                      normalizer, obs_dim, action_dim, steps=steps)

    class _Shim:  # what make_eval_env asks of a policy: the state size and the transforms it needs
        def __init__(self, dim):
            self.obs_dim = dim

        def make_env_transforms(self):
            return Compose()

    env = utils.make_eval_env(ds, _Shim(obs_dim), num_envs=min(episodes, 20))
    max_steps = int(evaluate_example._registered_max_steps(ds))
    returns, start, threads = [], time.perf_counter(), torch.get_num_threads()
    env.set_seed(seed)
    while len(returns) < episodes:
        with torch.no_grad():
            rollout = env.rollout(max_steps, policy, break_when_any_done=False)
        returns.extend(np.atleast_1d(evaluate_example.first_episode_returns(rollout)[0]).tolist())
    env.close()
    torch.set_num_threads(threads)  # TorchRL's batched env raises the thread count when it closes
    returns = np.asarray(returns[:episodes])
    scores = np.asarray(normalized_score(ds["task"], returns))
    result = {"normalized_score_mean": float(scores.mean()), "normalized_score_std": float(scores.std()),
              "return_mean": float(returns.mean()), "returns": returns.tolist(), "episodes": int(episodes),
              "steps_trained": int(steps), "wall_s": time.perf_counter() - start}
    out.write_text(json.dumps(result))
    return result


def run_task(task: str, seed: int, args) -> list[dict]:
    from torchrl_cplan.data import make_dataset
    from torchrl_cplan.data.generation.recipes import get_recipe

    work = Path(args.work_dir) / task / f"seed{seed}"
    work.mkdir(parents=True, exist_ok=True)
    log = work / "log.txt"
    root = Path(args.datasets_root).resolve()
    if not get_recipe(task).exists(str(root)):
        make_dataset(task, steps=args.data_steps, seed=0, policies_dir=args.policies, root=str(root), progress=True)
    data = [f"env={task}", f"env.datasets_root={root}"]
    common = [f"seed={seed}", f"num_threads={args.threads}", "logger=csv", "logger.progress=false"]

    # 2. the teacher, chunk by chunk, each chunk's checkpoint scored (score against training time)
    teacher = work / "teacher" / "checkpoint.pt"
    curve_file = work / "curve.json"
    curve = load_json(curve_file, [])
    for target in range(args.eval_every, args.teacher_steps + 1, args.eval_every):
        kept = work / "teacher" / f"step{target}.pt"
        if not kept.is_file():
            start = time.perf_counter()
            run([sys.executable, "examples/train_teacher.py", *data, *common, f"run_dir={work / 'teacher'}",
                 f"train.steps={target}", f"checkpoint.resume={str(teacher.is_file()).lower()}"], log)
            shutil.copyfile(teacher, kept)
            curve = [c for c in curve if c["step"] != target]
            curve.append({"step": target, "train_wall_s": time.perf_counter() - start})
        point = next(c for c in curve if c["step"] == target) if any(c["step"] == target for c in curve) else None
        if point is None:
            point = {"step": target, "train_wall_s": None}
            curve.append(point)
        if "normalized_score_mean" not in point:
            res = evaluate(kept, work / f"curve_step{target}", args, None, [20], args.curve_episodes, log)[0]
            point.update(normalized_score_mean=res["normalized_score_mean"],
                         normalized_score_std=res["normalized_score_std"], episodes=res["episodes"])
        curve.sort(key=lambda c: c["step"])
        curve_file.write_text(json.dumps(curve, indent=1))
    best = max(curve, key=lambda c: c["normalized_score_mean"])
    best_ckpt = work / "teacher" / f"step{best['step']}.pt"

    # 3. the student, from the best teacher checkpoint
    student = work / "distill" / "checkpoint.pt"
    if step_of(student) < args.distill_steps:
        run([sys.executable, "examples/distill.py", f"teacher_checkpoint={best_ckpt}", *common,
             f"run_dir={work / 'distill'}", f"train.steps={args.distill_steps}",
             f"checkpoint.resume={str(student.is_file()).lower()}"], log)

    # 4. both planners (every N of Figure 2 on --figure-task), 5. behaviour cloning
    cp_steps, dd_steps = (args.figure_cp_steps, args.figure_dd_steps) if task == args.figure_task else ([1, 2], [20])
    results = evaluate(student, work / "eval", args, cp_steps, dd_steps, args.episodes, log)
    bc = behaviour_cloning(task, seed, best["step"], best_ckpt, args.episodes, work / "bc.json")
    entries = [{
        "task": task, "planner": {"cp": "consistency", "dd": "decision_diffuser"}[r["method"]], "steps": r["num_steps"],
        "normalized_score_mean": r["normalized_score_mean"], "normalized_score_std": r["normalized_score_std"],
        "episodes": r["episodes"], "seeds": [seed], "ms_per_action": r["ms_per_action_median"],
        "return_mean": r["return_mean"], "guidance_scale": r["guidance_scale"],
        "teacher_steps": best["step"], "distill_steps": args.distill_steps,
    } for r in results]
    entries.append({"task": task, "planner": "behaviour_cloning", "steps": None, **{k: bc[k] for k in (
        "normalized_score_mean", "normalized_score_std", "episodes", "return_mean")}, "seeds": [seed],
        "ms_per_action": None, "teacher_steps": best["step"]})
    for e in entries:
        e["score_vs_teacher_steps"] = curve
    return entries


def plot_score_vs_steps(payload: dict, task: str, path: Path) -> None:
    """Normalised score against N for both planners on ``task`` (the paper's Figure 2), seeds pooled by mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    entries = [e for e in payload["entries"] if e["task"] == task and e["steps"] is not None]
    if not entries:
        return
    fig, (ax_score, ax_time) = plt.subplots(1, 2, figsize=(10, 3.8))
    names = {"decision_diffuser": "Decision Diffuser (Heun + CFG: 2N - 1 guided forwards)",
             "consistency": "consistency planner (N forwards)"}
    for planner, marker in (("decision_diffuser", "s"), ("consistency", "o")):
        steps = sorted({e["steps"] for e in entries if e["planner"] == planner})
        if not steps:
            continue
        rows = [[e for e in entries if e["planner"] == planner and e["steps"] == n] for n in steps]
        mean = [np.mean([e["normalized_score_mean"] for e in r]) for r in rows]
        std = [np.mean([e["normalized_score_std"] for e in r]) for r in rows]
        ax_score.errorbar(steps, mean, yerr=std, marker=marker, capsize=3, label=names[planner])
        ax_time.plot(steps, [np.median([e["ms_per_action"] for e in r]) for r in rows], marker=marker,
                     label=names[planner])
    bc = [e["normalized_score_mean"] for e in payload["entries"]
          if e["task"] == task and e["planner"] == "behaviour_cloning"]
    if bc:
        ax_score.axhline(np.mean(bc), color="gray", ls="--", label="behaviour cloning")
    seeds = sorted({s for e in entries for s in e["seeds"]})
    for ax in (ax_score, ax_time):
        ax.set_xscale("log")
        ax.set_xlabel("sampling steps N")
    ax_score.set_ylabel("normalised score")
    ax_score.set_title(f"{task} (D4RL-style data), seeds {seeds}")
    ax_time.set_ylabel("ms per action (batch of environments)")
    ax_time.set_yscale("log")
    ax_score.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_teacher_curves(payload: dict, path: Path) -> None:
    """Decision Diffuser N = 20 score of each kept teacher checkpoint against training steps, per task and seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = {}
    for e in payload["entries"]:
        if e.get("score_vs_teacher_steps"):
            curves[(e["task"], tuple(e["seeds"]))] = e["score_vs_teacher_steps"]
    if not curves:
        return
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for (task, seeds), curve in sorted(curves.items()):
        points = [c for c in curve if "normalized_score_mean" in c]
        ax.errorbar([c["step"] for c in points], [c["normalized_score_mean"] for c in points],
                    yerr=[c["normalized_score_std"] for c in points], marker="o", capsize=3,
                    label=f"{task} seed {','.join(map(str, seeds))}")
    ax.set_xlabel("teacher training steps (cpu preset, batch 256)")
    ax.set_ylabel("normalised score, DD N = 20")
    ax.set_title("score against training steps (D4RL-style data)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--seeds", nargs="+", type=int, default=None, help="training seeds (default: per task)")
    parser.add_argument("--teacher-steps", type=int, default=9000)
    parser.add_argument("--eval-every", type=int, default=3000)
    parser.add_argument("--distill-steps", type=int, default=2000)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--curve-episodes", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--figure-task", default="hopper-medium-expert", help="task evaluated over every N (Figure 2)")
    parser.add_argument("--figure-cp-steps", nargs="+", type=int, default=[1, 2, 4, 8])
    parser.add_argument("--figure-dd-steps", nargs="+", type=int, default=[1, 2, 5, 10, 20])
    parser.add_argument("--data-steps", type=int, default=None, help="dataset size (default: the paper's Table 4)")
    parser.add_argument("--policies", default=os.environ.get("TORCHRL_CPLAN_POLICIES", "../shared/behavior_policies"))
    parser.add_argument("--datasets-root", default=os.environ.get("MINARI_DATASETS_PATH",
                                                                  str(Path.home() / ".minari" / "datasets")))
    parser.add_argument("--work-dir", default=str(ROOT / "runs" / "scores"))
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "scores.json"))
    args = parser.parse_args(argv)
    out = Path(args.out)

    def seeds_of(task: str) -> list[int]:
        return args.seeds if args.seeds is not None else TASKS[task]

    # round by round: the first seed of every task, then the second, ...
    runs = sorted(((t, s) for t in args.tasks for s in seeds_of(t)), key=lambda r: seeds_of(r[0]).index(r[1]))
    for task, seed in runs:
        entries = run_task(task, seed, args)
        payload = load_json(out, None) or header("cpu", entries=[], note=(
            "D4RL-style datasets generated here on Gymnasium v5 and PointMaze, not the D4RL files; "
            "cpu preset, trained on this machine"))
        payload.update({k: v for k, v in header("cpu").items() if k in ("command", "date", "machine", "versions")})
        payload["entries"] = [e for e in payload["entries"] if not (e["task"] == task and e["seeds"] == [seed])]
        for e in entries:  # each task's own command: tasks may come from different invocations and sessions
            e["command"] = header("cpu")["command"]
        payload["entries"].extend(entries)
        payload["settings"] = {k: getattr(args, k) for k in (
            "teacher_steps", "eval_every", "distill_steps", "episodes", "curve_episodes", "data_steps",
            "figure_task", "figure_cp_steps", "figure_dd_steps")}
        payload["seeds"] = sorted({s for e in payload["entries"] for s in e["seeds"]})
        write_json(out, payload)
        plot_score_vs_steps(payload, args.figure_task, out.with_name("scores_vs_steps.png"))
        plot_teacher_curves(payload, out.with_name("scores_vs_teacher_steps.png"))
        print(f"{task} seed {seed}: " + ", ".join(
            f"{e['planner']} N={e['steps']}: {e['normalized_score_mean']:.1f}" for e in entries), flush=True)


if __name__ == "__main__":
    main()
