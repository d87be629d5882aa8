"""The quickstart: generate PointMaze U-Maze data, train the teacher, distil the student, evaluate both planners.

One command, nothing from outside the repository (``examples/config/quickstart.yaml``)::

    python examples/quickstart.py                 # about 11 minutes on a 2-core CPU
    python examples/quickstart.py run_dir=/tmp/qs dataset.steps=50000

The dataset is generated with the project's waypoint controller (``cplan data make pointmaze-umaze``) into
``<run_dir>/datasets``; the goal (``desired_goal``) is appended to every state in the data and in the evaluation
environment, which makes the return-conditioned planners goal-conditioned without any goal-specific planner option.
Each stage is the example script of the same name, composed from its own config with the overrides listed in the
quickstart config; their checkpoints land in ``<run_dir>/{teacher,distill}/checkpoint.pt`` and a second run resumes
or reuses them (a finished stage is skipped).
"""

from __future__ import annotations

import time
from pathlib import Path

import distill
import hydra
import train_teacher
from hydra import compose
from omegaconf import DictConfig

from torchrl_cplan._io import atomic_write
from torchrl_cplan.checkpoint import load_checkpoint

import evaluate


def _stage_done(path: Path, steps: int) -> bool:
    if not path.is_file():
        return False
    try:
        return load_checkpoint(path, require=("training",))["training"]["step"] >= steps
    except ValueError:
        return False


def _compose(name: str, run_dir: Path, cfg: DictConfig, overrides) -> DictConfig:
    common = [
        f"run_dir={run_dir}",
        f"device={cfg.device}",
        f"num_threads={cfg.num_threads}",
        f"seed={cfg.seed}",
        f"logger={cfg.logger}",
    ]
    return compose(config_name=name, overrides=[*common, *overrides])


@hydra.main(config_path="config", config_name="quickstart", version_base=None)
def main(cfg: DictConfig) -> None:
    from torchrl_cplan.data import make_dataset
    from torchrl_cplan.data.generation.recipes import get_recipe

    start = time.perf_counter()
    run_dir = Path(cfg.run_dir).resolve()
    root = run_dir / "datasets"
    timings = {}

    recipe = get_recipe(cfg.dataset.name)
    if not recipe.exists(str(root)):
        t = time.perf_counter()
        make_dataset(cfg.dataset.name, steps=cfg.dataset.steps, seed=cfg.dataset.seed, root=str(root), progress=True)
        timings["data"] = time.perf_counter() - t
    data = [f"env.datasets_root={root}", f"env.cache_root={run_dir / 'cache'}", f"env={cfg.dataset.name}"]

    teacher_cfg = _compose("train_teacher", run_dir / "teacher", cfg, [*data, *cfg.teacher])
    teacher_path = Path(teacher_cfg.checkpoint.path)
    if not _stage_done(teacher_path, teacher_cfg.train.steps):
        t = time.perf_counter()
        resume = [f"checkpoint.resume={teacher_path.is_file()}"]
        train_teacher.train(_compose("train_teacher", run_dir / "teacher", cfg, [*data, *cfg.teacher, *resume]))
        timings["teacher"] = time.perf_counter() - t

    distill_cfg = _compose("distill", run_dir / "distill", cfg, [f"teacher_checkpoint={teacher_path}", *cfg.distill])
    student_path = Path(distill_cfg.checkpoint.path)
    if not _stage_done(student_path, distill_cfg.train.steps):
        t = time.perf_counter()
        resume = [f"checkpoint.resume={student_path.is_file()}"]
        distill.train(
            _compose("distill", run_dir / "distill", cfg, [f"teacher_checkpoint={teacher_path}", *cfg.distill, *resume])
        )
        timings["distill"] = time.perf_counter() - t

    t = time.perf_counter()
    summary = evaluate.run(
        _compose("evaluate", run_dir / "evaluate", cfg, [f"checkpoint={student_path}", *cfg.evaluate])
    )
    timings["evaluate"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - start

    table = evaluate.format_table(summary, goal=summary["goal_conditioned"])
    lines = [
        f"PointMaze U-Maze, {summary['results'][0]['episodes']} episodes per planner "
        f"(scores: 100 * (R - random) / (controller - random), data generated here, not D4RL)",
        table,
        "stage times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()),
        *(f"{name}: {path}" for name, path in summary["files"].items()),
    ]
    text = "\n".join(lines)
    atomic_write(run_dir / "quickstart.txt", lambda f: f.write(text + "\n"))
    print(text)


if __name__ == "__main__":
    main()
