"""Scores side by side on datasets generated here (paper Tables 1 and 2, Figure 2), resumable across sessions.

For each task and training seed, in ``--work-dir/<task>/seed<k>/`` (every stage resumes or is skipped when done):

1. the dataset (``cplan data make``; Table 4's size unless ``--data-steps``);
2. the teacher with the cpu preset (or ``--preset long``), in chunks of ``--eval-every`` steps up to
   ``--teacher-steps``; each chunk's checkpoint is kept and scored (Decision Diffuser N = 20, ``--curve-episodes``
   episodes on ``--curve-seed``): the score against training steps and wall time. With ``--until-plateau`` the
   stage stops at the first chunk whose score rose by no more than the standard error of the rise and whose
   training denoising error (the csv log's, over the chunk's last 1,000 steps) fell by no more than its own (the
   step count is then a cap), and step 3 at the first chunk whose score did not rise;
3. the student distilled from the best teacher checkpoint (distance ``--distill-distance``, pseudo-Huber by
   default), in chunks of ``--distill-eval-every`` up to ``--distill-steps``, each chunk scored the same way with
   the consistency planner at N = 2 on ``--student-curve-episodes`` episodes;
4. each planner's guidance scale (and its start: the consistency times, ``--cp-times``, and Decision Diffuser's
   first noise level, ``--dd-sigma-max``) picked on ``--curve-seed``: DD N = 20,
   CP N = 2, CP N = 1 on its own (from each schedule's first time), the teacher's guided denoiser scored at CP
   N = 2's pick (``--teacher-denoiser``); whichever of CP N = 1 and 2 scored higher there is the pick at two calls
   or fewer (``calls_pick``). Then the evaluation on seed 0 (not the seed that picked the checkpoints): Decision
   Diffuser N = 20 from the best teacher and the consistency planner N = 1 and 2 from the best student at their
   picks, ``--episodes`` episodes (on ``--figure-task``, every N of ``--figure-cp-steps`` / ``--figure-dd-steps``:
   the paper's Figure 2);
5. behaviour cloning (TorchRL's ``BCLoss``, an MLP) on the same data for as many steps as the best teacher,
   scored on the planners' episodes of seed 0.

Results are merged into ``benchmarks/results/scores.json`` as each (task, seed) finishes, with the command, the
machine, the versions and the seeds; every entry keeps its episodes' scores (``episode_scores``, ``eval_seeds``), so
that the planners' episodes can still be paired when the run folder is gone. These are D4RL-style datasets
generated on Gymnasium v5 and PointMaze, NOT the D4RL files: the paper's numbers are for reference only.
A run folder moves to another machine as one tar (``benchmarks/run_archive.py``: the evaluations, the logs, the
latest and the best checkpoints), and a lost one can be trained again with ``--recorded`` (its scored chunks kept
where the retrained fit matches).

    nohup python benchmarks/scores.py > runs/scores.log 2>&1 &   # every task, seed 0 of each first; resumes
    python benchmarks/scores.py --tasks hopper-medium-expert --seeds 0
    python benchmarks/scores.py --tasks hopper-medium-expert --seeds 0 --preset long \
        --until-plateau --teacher-steps 40000 --eval-every 10000 --curve-episodes 10 \
        --distill-steps 8000 --episodes 50 --eval-envs 50 --work-dir runs/long \
        --out benchmarks/results/scores_long.json                       # the long preset, to a plateau
    python benchmarks/scores.py --tasks pointmaze-umaze --teacher-steps 2000 --eval-every 1000 \
        --distill-steps 500 --distill-eval-every 0                      # a short run, one student chunk
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import header, write_json  # noqa: E402

TASKS = {  # task -> default training seeds: 3 on hopper-medium-expert (the paper's Table 5 task), 1 on the others
    "hopper-medium-expert": [0, 1, 2],
    "hopper-medium": [0],
    "walker2d-medium-expert": [0],
    "halfcheetah-medium-expert": [0],
    "hopper-medium-replay": [0],
    "pointmaze-umaze": [0],
}


def planner_of(result: dict) -> str:
    """The results file's planner name of one ``evaluate.py`` result (the teacher's ODE in the student's place is
    its own planner)."""
    if result["method"] == "dd":
        return "decision_diffuser"
    return "consistency" if result.get("consistency_function") is None else "teacher_denoiser"


# evaluate.py's overrides that call the teacher's guided denoiser once per consistency time (no distillation)
DENOISER_OVERRIDES = ("planner.consistency_function=[ode,ode]", "planner.ode_steps=1")


def selection_of(result: dict, single_call_selection: bool) -> str:
    """The key of the selection that picked a final evaluation's w and times ("dd", "cp", "cp1" or
    "teacher_denoiser"), in the ``guidance_selection`` of :func:`run_task`."""
    if planner_of(result) == "teacher_denoiser":
        return "teacher_denoiser"
    if result["method"] == "cp" and result["num_steps"] == 1 and single_call_selection:
        return "cp1"
    return result["method"]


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


def evaluate(
    checkpoint: Path,
    out_dir: Path,
    args,
    cp_steps,
    dd_steps,
    episodes: int,
    log: Path,
    seed: int = 0,
    guidance_scale: float | None = None,
    times: list[float] | None = None,
    overrides: tuple[str, ...] = (),
    sigma_max: float | None = None,
) -> list[dict]:
    """Both planners over ``cp_steps`` / ``dd_steps`` (either may be empty) with ``examples/evaluate.py``, at the
    guidance scale ``guidance_scale`` (``None``: the planner config's), in ``out_dir`` (``out_dir_w<w>`` for a w other
    than 1, see :func:`guidance_dir`), cached (a cached file with another episode count is evaluated again).
    ``times``: the consistency planner's explicit times (one CP point, ``cp_steps == [len(times)]``), in
    ``out_dir..._t<times>``. ``sigma_max``: Decision Diffuser's first noise level (``None``: the teacher's T), in
    ``out_dir..._from<sigma_max>``. ``overrides``: further hydra overrides of ``evaluate.py`` (``out_dir`` must tell
    them apart: the cache does not)."""
    if guidance_scale is not None:
        out_dir = guidance_dir(out_dir, guidance_scale)
    if times is not None:
        if list(cp_steps) != [len(times)] or dd_steps:
            raise ValueError(f"explicit times {times} are for one CP point with N = {len(times)}, not {cp_steps}")
        out_dir = out_dir.with_name(f"{out_dir.name}_t{'-'.join(f'{t:g}' for t in times)}")
    if sigma_max is not None:
        if cp_steps:
            raise ValueError(f"sigma_max {sigma_max} starts Decision Diffuser only, not CP N = {cp_steps}")
        out_dir = out_dir.with_name(f"{out_dir.name}_from{sigma_max:g}")
        overrides = (*overrides, "planner=dd", f"planner.sigma_max={sigma_max:g}")  # with eval.compare: DD's own
    out = out_dir / "results.json"
    payload = load_json(out, {})
    cached = payload.get("results")
    wanted = {("cp", n) for n in cp_steps} | {("dd", n) for n in dd_steps}
    extra = list(getattr(args, "eval_args", []))
    if (
        cached
        and evaluated_with(payload, extra)
        and all(r["episodes"] == episodes for r in cached)
        and {(r["method"], r["num_steps"]) for r in cached} == wanted
    ):
        return cached  # the same points over the same episodes (each folder has one seed and one w)
    run(
        [
            sys.executable,
            "examples/evaluate.py",
            f"checkpoint={checkpoint}",
            f"run_dir={out_dir}",
            "eval.compare=true",
            f"eval.cp_steps=[{','.join(map(str, cp_steps))}]",
            f"eval.dd_steps=[{','.join(map(str, dd_steps))}]",
            f"eval.episodes={episodes}",
            f"eval.seeds=[{seed}]",
            f"eval.num_envs={min(episodes, args.eval_envs)}",
            f"eval.max_episode_steps={args.max_episode_steps or 'null'}",
            f"num_threads={args.threads}",
            "logger=csv",
            "logger.progress=false",
            "eval.draw_plans=false",
            *([] if guidance_scale is None else [f"planner.guidance_scale={guidance_scale}"]),
            *([] if times is None else [f"planner.times=[{','.join(f'{t:g}' for t in times)}]"]),
            *extra,
            *overrides,
        ],
        log,
    )
    return json.loads(out.read_text())["results"]


def evaluated_with(summary: dict, overrides) -> bool:
    """Whether an ``evaluate.py`` results file's command holds every one of ``overrides`` (the ``--eval-args`` a
    cached evaluation must have been run with to be reused)."""
    return all(o in summary.get("command", "") for o in overrides)


def teacher_batch_size(checkpoint: Path) -> int:
    """The batch a teacher checkpoint trained with (its resolved config's ``replay_buffer.batch_size``)."""
    from torchrl_cplan.checkpoint import load_checkpoint

    return int(load_checkpoint(checkpoint, require=("config",))["config"]["replay_buffer"]["batch_size"])


def guidance_dir(prefix: Path, w: float) -> Path:
    """``prefix`` for the default w = 1 (the layout before guidance selection), ``prefix_w<w>`` otherwise."""
    return prefix if w == 1.0 else prefix.with_name(f"{prefix.name}_w{w:g}")


def select_guidance(
    checkpoint: Path,
    prefix: Path,
    method: str,
    scales: list[float],
    args,
    log: Path,
    schedules: list = (None,),
    num_steps: int = 2,
):
    """The guidance scale of ``method`` ("cp": N = ``num_steps``, "dd": N = 20) and its schedule among ``schedules``
    (for "cp" the consistency times, each of ``num_steps`` times; for "dd" the first noise level ``sigma_max``;
    ``None``: the default, T) that score best together on the curve seed over ``args.cp_guidance_episodes`` /
    ``args.guidance_episodes`` episodes, and every pair's score: ``(w, schedule, points)``. One scale and one
    schedule are returned as they are, unscored."""
    schedules = list(schedules)
    if len(scales) == 1 and len(schedules) == 1:
        return float(scales[0]), schedules[0], []
    n = num_steps if method == "cp" else 20
    steps = ([n], []) if method == "cp" else ([], [n])
    episodes = args.cp_guidance_episodes if method == "cp" else args.guidance_episodes
    points = []
    for schedule in schedules:
        start = {"times": schedule} if method == "cp" else {"sigma_max": schedule}
        for w in scales:
            results = evaluate(checkpoint, prefix, args, *steps, episodes, log, args.curve_seed, w, **start)
            points.append(selection_point(results, args.curve_seed, w, n=n, **start))
    best = max(points, key=lambda p: p["normalized_score_mean"])
    return best["guidance_scale"], best["times"] if method == "cp" else best.get("sigma_max"), points


def single_call_starts(schedules: list[list[float] | None]) -> list[list[float] | None]:
    """The N = 1 candidates of the N = 2 schedules: each one's first time (``None``, the default times, starts at
    ``sigma_max``), in order, once each."""
    starts = []
    for times in schedules:
        start = None if times is None else list(times[:1])
        if start not in starts:
            starts.append(start)
    return starts


def calls_pick(one: list[dict], two: list[dict]) -> int | None:
    """The consistency planner's N at two network calls or fewer: 1 or 2, whichever selection (N = 1's points
    ``one``, N = 2's ``two``, each scored on the curve seed) holds the higher score; ``None`` unless both are
    scored. A tie goes to N = 1, the cheaper."""
    if not one or not two:
        return None
    best = {n: max(p["normalized_score_mean"] for p in points) for n, points in ((1, one), (2, two))}
    return 1 if best[1] >= best[2] else 2


def student_evaluations(
    step: int, cp_steps: list[int], w: float, times: list[float] | None, one: tuple | None = None
) -> list[tuple]:
    """The student's evaluations on the table's seed, ``(folder, Ns, w, times, overrides)`` for :func:`evaluate`:
    N = 2 at its pick (``w``, ``times``; on the default times, ``None``, every N of ``cp_steps`` with it); N = 1 at
    its own pick ``one = (w, times)`` where given, else at N = 2's w from its first time; with explicit times every
    other N on the Karras grid from their first time (evaluate.py's ``planner.sigma_max``)."""
    evaluations = []
    if one is not None:
        cp_steps = [n for n in cp_steps if n != 1]
        evaluations.append((f"eval_cp1_step{step}", [1], one[0], one[1], ()))
    if times is None:
        return evaluations + ([(f"eval_cp_step{step}", cp_steps, w, None, ())] if cp_steps else [])
    evaluations.append((f"eval_cp_step{step}", [2], w, times, ()))
    if 1 in cp_steps:
        evaluations.append((f"eval_cp_step{step}", [1], w, times[:1], ()))
    others = [n for n in cp_steps if n not in (1, 2)]
    if others:
        grid = (f"planner.sigma_max={times[0]}",)
        evaluations.append((f"eval_cp_step{step}_from{times[0]:g}", others, w, None, grid))
    return evaluations


def chunk_rise(a: dict, b: dict) -> dict:
    """From curve point ``a`` to the next one ``b``: the score's ``rise`` with ``rise_se``, the standard error of the
    difference (each point's ``std / sqrt(episodes)``, episodes independent), and where both points carry the
    training fit (:func:`training_fit`), its ``fit_fall`` with ``fit_fall_se``."""
    rise = {
        "rise": b["normalized_score_mean"] - a["normalized_score_mean"],
        "rise_se": math.sqrt(sum(p["normalized_score_std"] ** 2 / p["episodes"] for p in (a, b))),
    }
    if all("denoising_mse" in p for p in (a, b)):
        rise["fit_fall"] = a["denoising_mse"] - b["denoising_mse"]
        rise["fit_fall_se"] = math.hypot(a["denoising_mse_se"], b["denoising_mse_se"])
    return rise


def plateaued(curve: list[dict]) -> bool:
    """The stopping rule of ``--until-plateau``: the last scored chunk rose over the one before it by no more than
    the standard error of their difference and, where both points carry the training fit, its denoising error fell
    by no more than the standard error of that difference (:func:`chunk_rise`): a flat score over a network that
    still fits better is not a plateau."""
    points = [c for c in curve if "normalized_score_mean" in c]
    if len(points) < 2:
        return False
    rise = chunk_rise(*points[-2:])
    if rise["rise"] > rise["rise_se"]:
        return False
    return "fit_fall" not in rise or rise["fit_fall"] <= rise["fit_fall_se"]


def training_fit(run_dir: Path, step: int, window: int, stage: str = "teacher") -> dict:
    """The fit a run's csv log records at ``step``: the mean and standard error of ``train/denoising_mse`` (the
    unweighted EDM error, raw weights, one training batch per logged row) over the rows in ``(step - window, step]``;
    ``{}`` where fewer than two rows are there (another logger)."""
    from torchrl_cplan.training import read_csv_scalar

    logged = read_csv_scalar(str(run_dir / "logs" / stage), "train/denoising_mse")
    rows = [value for k, value in logged if step - window < k <= step]
    if len(rows) < 2:
        return {}
    se = statistics.stdev(rows) / math.sqrt(len(rows))
    return {"denoising_mse": statistics.fmean(rows), "denoising_mse_se": se, "denoising_mse_rows": len(rows)}


def training_time(run_dir: Path, start: int, end: int, stage: str = "teacher") -> dict:
    """The training time a run's csv log records over the steps ``(start, end]``: ``{"train_s"}``, the sum over the
    logged rows of ``time/steps_per_second`` of the steps since the row before over that row's rate (each rate is
    measured over its own logging interval), so a chunk trained across resumes counts every part, without start-up
    and evaluation (a resume from a checkpoint between two rows counts at most one interval twice); ``{}`` where the
    rows do not reach ``end`` (another logger)."""
    from torchrl_cplan.training import read_csv_scalar

    logged = read_csv_scalar(str(run_dir / "logs" / stage), "time/steps_per_second")
    previous, seconds = start, 0.0
    for step, rate in logged:
        if start < step <= end and rate > 0:
            seconds += (step - previous) / rate
            previous = step
    return {"train_s": seconds} if previous == end > start else {}


def same_fit(point: dict, recorded: dict, rtol: float = 1e-9) -> bool:
    """Whether a retrained chunk reproduces a recorded one: the same logged training fit (:func:`training_fit`, the
    mean over 20 batches of the unweighted denoising error) to ``rtol``. A resumed run continues bit for bit on one
    machine and thread count (``torchrl_cplan.training.state``), so equal fits mean equal weights; a run on other
    hardware, data or code differs from the first batches on and is scored again."""
    if not all(k in point and k in recorded for k in ("denoising_mse", "denoising_mse_rows")):
        return False
    if point["denoising_mse_rows"] != recorded["denoising_mse_rows"]:
        return False
    return math.isclose(point["denoising_mse"], recorded["denoising_mse"], rel_tol=rtol, abs_tol=0.0)


def recorded_curve(path: str | None, task: str, seed: int) -> list[dict]:
    """The teacher curve (``score_vs_teacher_steps``) that the results file ``path`` holds for ``task`` and ``seed``,
    finished or in progress; ``[]`` without ``path``."""
    if path is None:
        return []
    payload = load_json(Path(path), None)
    if payload is None:
        raise FileNotFoundError(f"--recorded: {path} does not exist")
    progress = payload.get("in_progress", {}).get(run_name(task, seed), {})
    finished = [e for e in payload.get("entries", []) if e["task"] == task and e["seeds"] == [seed]]
    return progress.get("score_vs_teacher_steps") or (finished[0]["score_vs_teacher_steps"] if finished else [])


def train_in_chunks(
    name: str,
    cmd: list[str],
    checkpoint: Path,
    every: int,
    total: int,
    curve_file: Path,
    score,
    episodes: int,
    log: Path,
    until_plateau: bool = False,
    fit=None,
    start: int = 0,
    on_point=None,
    recorded: list[dict] = (),
    scored_as: dict | None = None,
) -> list[dict]:
    """Train up to each multiple of ``every`` (``train.steps`` / ``checkpoint.resume`` appended to ``cmd``), keep
    each chunk's checkpoint as ``step<k>.pt`` beside ``checkpoint``, score it with ``score(kept, k) -> dict`` on
    ``episodes`` episodes (a point scored on another count is scored again). With ``until_plateau``, stop after
    the first chunk that :func:`plateaued` (``total`` is then the cap). ``fit(k) -> dict``, where given, adds the
    run's training fit at step ``k`` to its point (:func:`training_fit`), which the rule then reads too, and the
    chunk's training time (:func:`training_time`).
    ``start``: a run that already stands at that step (copied from elsewhere, or resumed under another setting):
    the chunks are ``start, start + every, ...``, the first one its checkpoint at ``start``, scored as the others.
    ``on_point(curve)``, where given, is called with the curve so far after each point is scored (the pipeline puts
    it in the results file at once: a run folder can be lost with its machine before the stage ends).
    ``recorded``: the curve an earlier run of the same command recorded (its folder lost): a point whose training
    fit the retrained run reproduces (:func:`same_fit`: the same weights) takes the recorded score unscored.
    ``scored_as``: the settings a point is scored with (e.g. ``{"times": [2.5, 0.6]}``, its planner), written into
    each point it scores (those not ``None``); a point that differs (or lacks one that is not ``None``) is scored
    again, and a recorded point is taken only where it holds them too.

    A chunk scored in ``curve_file`` whose ``step<k>.pt`` is gone while the run stands at or past it (a run folder
    restored by ``benchmarks/run_archive.py``, which keeps the best chunk only) keeps its point and is not trained
    again.

    Returns the curve ``[{"step", "train_wall_s", "normalized_score_mean", ...}]`` (also written to ``curve_file``);
    ``train_wall_s`` is the wall time of the run that finished the chunk (a resumed chunk counts its last part; the
    whole chunk's training time is ``fit``'s to give, :func:`training_time`).
    """
    if not 0 <= start < total:
        raise ValueError(f"{name}: the run's start step {start} must be in [0, {total}) (the step cap)")

    def as_scored(point: dict) -> bool:
        return all(point.get(k) == v for k, v in (scored_as or {}).items())

    def on_grid(point: dict) -> bool:
        return point["step"] >= start and (point["step"] - start) % every == 0

    curve = load_json(curve_file, [])
    for target in range(start or every, total + 1, every):
        kept = checkpoint.with_name(f"step{target}.pt")
        point = next((c for c in curve if c["step"] == target), None)
        done = None if kept.is_file() else step_of(checkpoint)
        if done is not None and done >= target and point is not None and point.get("episodes") == episodes:
            if done == target:  # the weights the point was scored on
                shutil.copyfile(checkpoint, kept)
        elif done is not None:
            if target == start and done != start:
                raise FileNotFoundError(
                    f"{name}: the run should stand at step {start} (its start) but {kept} does not exist and "
                    f"{checkpoint} is at step {done}"
                )
            if done > target:
                raise RuntimeError(
                    f"{checkpoint} ({name}) is at step {done}, past the chunk boundary {target} with "
                    f"no {kept.name}: rerun with the chunk size that wrote it, or a new --work-dir"
                )
            began = time.perf_counter()
            if done < target:
                run([*cmd, f"train.steps={target}", f"checkpoint.resume={str(checkpoint.is_file()).lower()}"], log)
            shutil.copyfile(checkpoint, kept)
            point = {"step": target, "train_wall_s": time.perf_counter() - began if done < target else None}
            curve = [c for c in curve if c["step"] != target] + [point]
        elif point is None:
            point = {"step": target, "train_wall_s": None}
            curve.append(point)
        if fit is not None and not {"denoising_mse", "train_s"} & point.keys():
            point.update(fit(target))
        if point.get("episodes") != episodes or not as_scored(point):
            earlier = next(
                (c for c in recorded if c["step"] == target and c.get("episodes") == episodes and as_scored(c)), None
            )
            if earlier is not None and same_fit(point, earlier):
                timing = {k: point.get(k) for k in ("train_wall_s", "train_s")}  # this run's, not the lost one's
                point.update({**earlier, **timing, "score_recorded": True})
            else:
                point.update(score(kept, target))
                for key, value in (scored_as or {}).items():  # the settings it was scored with, none stale
                    if value is None:
                        point.pop(key, None)
                    else:
                        point[key] = value
        curve.sort(key=lambda c: c["step"])
        write_json(curve_file, curve)
        done_curve = [c for c in curve if c["step"] <= target and on_grid(c)]
        if on_point is not None:
            on_point(done_curve)
        if until_plateau and plateaued(done_curve):
            return done_curve
    return [c for c in curve if c["step"] <= total and on_grid(c)]


def kept_chunk(path: Path) -> Path:
    """``path``, the kept checkpoint of a curve's best chunk, which the next stage reads: an error naming it where it
    is gone (a run folder restored from an archive packed before that chunk was the best)."""
    if not path.is_file():
        raise FileNotFoundError(
            f"the best chunk's checkpoint {path} does not exist (its score is in the curve): retrain that stage in a "
            "new --work-dir, or restore the run folder it was packed from"
        )
    return path


def student_root(work: Path, teacher_checkpoint: Path, teacher_step: int) -> Path:
    """Where the student of ``teacher_checkpoint`` (and its curve and evaluations) lives: ``work/from_teacher_step<k>``,
    so that a longer teacher run whose best checkpoint moves distils a new student instead of resuming the old one;
    ``work`` itself for a run laid out before that, when its student came from the same teacher."""
    from torchrl_cplan.checkpoint import load_checkpoint

    legacy = work / "distill" / "checkpoint.pt"
    if legacy.is_file():
        source = load_checkpoint(legacy, require=("dataset",))["dataset"].get("teacher_checkpoint")
        if source is not None and Path(source).resolve() == teacher_checkpoint.resolve():
            return work
    return work / f"from_teacher_step{teacher_step}"


def episodes_of(task: str, r: dict) -> dict:
    """An evaluation's episodes, kept beside its mean: ``episode_scores`` (the normalised score of every episode, in
    the evaluation's order) and ``eval_seeds``, so that two planners' episodes can be paired after the run folder is
    gone (:func:`report.seed_gap`)."""
    import numpy as np

    from torchrl_cplan.data import normalized_score

    scores = normalized_score(task, r["returns"], r.get("reference_scores"))
    return {"episode_scores": [round(float(x), 3) for x in np.atleast_1d(scores)], "eval_seeds": r["seeds"]}


def _finished(task: str, r: dict) -> dict:
    """One final evaluation's row, as :func:`record_progress` keeps it."""
    keys = ("num_steps", "guidance_scale", "times", "normalized_score_mean", "normalized_score_std", "episodes")
    return {"planner": planner_of(r), **{k: r.get(k) for k in keys}, **episodes_of(task, r)}


def _score(results: list[dict], seed: int, task: str | None = None) -> dict:
    """A curve or selection point from the first evaluation of ``results``; with ``task``, its episodes too
    (:func:`episodes_of`: the results file keeps how a chunk's score splits once the run folder is gone)."""
    r = results[0]
    return {
        "normalized_score_mean": r["normalized_score_mean"],
        "normalized_score_std": r["normalized_score_std"],
        "episodes": r["episodes"],
        "eval_seed": seed,
        "guidance_scale": r["guidance_scale"],
        **({} if task is None else episodes_of(task, r)),
    }


def selection_point(
    results: list[dict], seed: int, w: float, times: list[float] | None = None, n: int = 2, sigma_max=None
) -> dict:
    """One point of a selection on the curve seed: its w, times (or DD's first level ``sigma_max`` where one was
    picked) and N beside its score (:func:`_score`)."""
    start = {} if sigma_max is None else {"sigma_max": float(sigma_max)}
    return {"guidance_scale": float(w), "times": times, **start, "steps": n, **_score(results, seed)}


def behaviour_cloning(
    task: str,
    seed: int,
    steps: int,
    checkpoint: Path,
    episodes: int,
    out: Path,
    max_episode_steps: int | None = None,
    num_envs: int = 20,
    eval_seed: int = 0,
) -> dict:
    """Behaviour cloning trained with ``seed`` for ``steps`` steps on the checkpoint's dataset, scored on ``episodes``
    episodes of ``eval_seed`` (the planners' evaluation seed: episode i starts from the reset theirs does), cached in
    ``out``."""
    import numpy as np
    import torch

    from torchrl_cplan.checkpoint import load_checkpoint
    from torchrl_cplan.data import Normalizer, load_checkpoint_dataset, normalized_score
    from torchrl_cplan.envs import eval_env, first_episode_returns
    from torchrl_cplan.envs import max_episode_steps as registered_max_steps

    from bc import train_bc

    cached = json.loads(out.read_text()) if out.is_file() else None
    if (
        cached is not None
        and cached.get("eval_seeds", [seed]) == [eval_seed]  # (files before eval_seeds: scored on the training seed)
        and cached.get("steps_trained") == steps
        and cached.get("episodes") == episodes
    ):
        return cached  # (trained for as many steps as the best teacher: a new best trains it again)
    torch.manual_seed(seed)
    ckpt = load_checkpoint(checkpoint, require=("dataset", "normalizer"))
    ds = ckpt["dataset"]
    data = load_checkpoint_dataset(ds)
    normalizer = Normalizer.from_state_dict(ckpt["normalizer"])
    obs_dim, action_dim = data.obs_dim, data.action_dim
    policy = train_bc(
        data.transitions(batch_size=256, normalizer=normalizer, generator=torch.Generator().manual_seed(seed)),
        normalizer,
        obs_dim,
        action_dim,
        steps=steps,
        progress=sys.stderr.isatty(),
    )
    max_steps = int(max_episode_steps or registered_max_steps(ds))
    returns, start = [], time.perf_counter()
    num_envs = min(episodes, num_envs)
    with eval_env(ds, num_envs=num_envs, max_episode_steps=max_episode_steps) as env:
        env.set_seed(eval_seed)
        while len(returns) < episodes:
            with torch.no_grad():
                rollout = env.rollout(max_steps, policy, break_when_any_done=False)
            returns.extend(np.atleast_1d(first_episode_returns(rollout)[0]).tolist())
    returns = np.asarray(returns[:episodes])
    scores = np.asarray(normalized_score(ds["task"], returns))
    result = {
        "normalized_score_mean": float(scores.mean()),
        "normalized_score_std": float(scores.std()),
        "return_mean": float(returns.mean()),
        "returns": returns.tolist(),
        "episodes": int(episodes),
        "eval_seeds": [int(eval_seed)],
        "steps_trained": int(steps),
        "wall_s": time.perf_counter() - start,
    }
    write_json(out, result)
    return result


def new_payload() -> dict:
    """An empty results file: the header and its note."""
    return header(
        "cpu",
        entries=[],
        note=(
            "D4RL-style datasets generated here on Gymnasium v5 and PointMaze, not the D4RL files; "
            "trained on this machine (each entry's settings name its preset)"
        ),
    )


def run_name(task: str, seed: int) -> str:
    return f"{task} seed {seed}"


def record_progress(out: Path, task: str, seed: int, **stages) -> None:
    """Add ``stages`` (each finished stage of a run whose entries are not written yet) to the results file's
    ``in_progress[<task> seed <k>]``, so that a pipeline cut off mid-way has its finished stages in the file to commit;
    :func:`main` drops the record when the run's entries are written."""
    payload = load_json(out, None) or new_payload()
    now = header("cpu")  # the file's own header is the run that wrote it first, maybe on another machine
    record = payload.setdefault("in_progress", {}).setdefault(run_name(task, seed), {})
    record.update(stages, machine=now["machine"], date=now["date"])
    write_json(out, payload)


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

    # 2. the teacher, chunk by chunk, each chunk scored with DD N = 20 (score against training time)
    teacher = work / "teacher" / "checkpoint.pt"
    out = Path(args.out)
    curve = train_in_chunks(
        "teacher",
        [*stage_command("train_teacher", args.preset), *data, *common, f"run_dir={teacher.parent}", *args.teacher_args],
        teacher,
        args.eval_every,
        args.teacher_steps,
        work / "curve.json",
        lambda kept, k: _score(
            evaluate(
                kept,
                work / f"curve_step{k}",
                args,
                [],
                [20],
                args.curve_episodes,
                log,
                args.curve_seed,
                sigma_max=args.curve_sigma_max,
            ),
            args.curve_seed,
            task,
        ),
        args.curve_episodes,
        log,
        args.until_plateau,
        fit=lambda k: {
            **training_fit(teacher.parent, k, min(1000, args.eval_every)),
            **training_time(teacher.parent, k - args.eval_every, k),
        },
        start=args.teacher_from,
        on_point=lambda points: record_progress(out, task, seed, score_vs_teacher_steps=points),
        recorded=recorded_curve(args.recorded, task, seed),
        scored_as={"sigma_max": args.curve_sigma_max},
    )
    best = max(curve, key=lambda c: c["normalized_score_mean"])
    best_ckpt = kept_chunk(work / "teacher" / f"step{best['step']}.pt")
    teacher_batch = teacher_batch_size(best_ckpt)
    record_progress(
        out, task, seed, score_vs_teacher_steps=curve, teacher_steps=best["step"], teacher_batch_size=teacher_batch
    )

    # 3. the student from the best teacher checkpoint, chunk by chunk, each chunk scored with CP N = 2
    root = student_root(work, best_ckpt, best["step"])
    student = root / "distill" / "checkpoint.pt"
    distill_every = args.distill_eval_every or args.distill_steps
    distill_curve = train_in_chunks(
        "student",
        [
            *stage_command("distill", args.preset),
            f"teacher_checkpoint={best_ckpt}",
            *common,
            f"run_dir={student.parent}",
            f"loss.distance={args.distill_distance}",
            *args.distill_args,
        ],
        student,
        distill_every,
        args.distill_steps,
        root / "distill_curve.json",
        lambda kept, k: _score(
            evaluate(
                kept,
                root / f"distill_curve_step{k}",
                args,
                [2],
                [],
                args.student_curve_episodes,
                log,
                args.curve_seed,
                args.curve_guidance_scale,
                args.student_curve_times,
            ),
            args.curve_seed,
            task,
        ),
        args.student_curve_episodes,
        log,
        args.until_plateau,
        fit=lambda k: training_time(student.parent, k - distill_every, k, "distill"),
        on_point=lambda points: record_progress(out, task, seed, score_vs_distill_steps=points),
        scored_as={"times": args.student_curve_times},
    )
    best_student = max(distill_curve, key=lambda c: c["normalized_score_mean"])
    student_ckpt = kept_chunk(root / "distill" / f"step{best_student['step']}.pt")
    record_progress(out, task, seed, score_vs_distill_steps=distill_curve, distill_steps=best_student["step"])

    # 4. each planner's guidance scale picked on the curve seed, then both planners on the evaluation seed (every N
    # of Figure 2 on --figure-task), 5. behaviour cloning
    w_dd, start_dd, dd_selection = select_guidance(
        best_ckpt, work / f"guidance_dd_step{best['step']}", "dd", args.dd_guidance_scales, args, log, args.dd_sigma_max
    )
    k = best_student["step"]
    schedules = [None, *args.cp_times] if args.cp_default_times else args.cp_times
    cp_steps, dd_steps = (args.figure_cp_steps, args.figure_dd_steps) if task == args.figure_task else ([1, 2], [20])
    single = args.cp_single_call_selection and 1 in cp_steps
    w_cp, times, cp_selection = select_guidance(
        student_ckpt, root / f"guidance_cp_step{k}", "cp", args.cp_guidance_scales, args, log, schedules
    )
    selection = {"dd": dd_selection, "cp": cp_selection}
    if single:  # N = 1's own w and first time, from the N = 2 schedules' first times
        w_one, start, selection["cp1"] = select_guidance(
            student_ckpt,
            root / f"guidance_cp1_step{k}",
            "cp",
            args.cp_guidance_scales,
            args,
            log,
            single_call_starts(schedules),
            num_steps=1,
        )
    picked_calls = calls_pick(selection.get("cp1", []), cp_selection)
    if args.teacher_denoiser:  # the teacher's denoiser at the student's pick on the same seed: the baseline there
        denoiser = evaluate(
            student_ckpt,
            root / f"guidance_teacher_denoiser_step{k}",
            args,
            [2],
            [],
            args.cp_guidance_episodes,
            log,
            args.curve_seed,
            w_cp,
            times,
            overrides=DENOISER_OVERRIDES,
        )
        selection["teacher_denoiser"] = [selection_point(denoiser, args.curve_seed, w_cp, times, 2)]
    record_progress(out, task, seed, guidance_selection=selection)
    finals = [(best_ckpt, work / f"eval_dd_step{best['step']}", [], dd_steps, w_dd, None, (), start_dd)]
    for name, cps, w, t, extra in student_evaluations(k, cp_steps, w_cp, times, (w_one, start) if single else None):
        finals.append((student_ckpt, root / name, cps, [], w, t, extra, None))
    results = []
    for checkpoint, out_dir, cps, dds, w, t, extra, s in finals:
        kwargs = {"guidance_scale": w, "times": t, "overrides": extra, "sigma_max": s}
        results += evaluate(checkpoint, out_dir, args, cps, dds, args.episodes, log, **kwargs)
        record_progress(out, task, seed, evaluations=[_finished(task, r) for r in results])
    if args.teacher_denoiser:  # the teacher's guided denoiser in the student's place, at the student's w and times
        results += evaluate(
            student_ckpt,
            root / f"eval_teacher_denoiser_step{k}",
            args,
            [2],
            [],
            args.episodes,
            log,
            guidance_scale=w_cp,
            times=times,
            overrides=DENOISER_OVERRIDES,
        )
        record_progress(out, task, seed, evaluations=[_finished(task, r) for r in results])
    bc = behaviour_cloning(
        task, seed, best["step"], best_ckpt, args.episodes, work / "bc.json", args.max_episode_steps, args.eval_envs
    )
    bc_episodes = episodes_of(task, {"returns": bc["returns"], "seeds": bc.get("eval_seeds", [seed])})
    keys = ("normalized_score_mean", "normalized_score_std", "episodes")
    record_progress(out, task, seed, behaviour_cloning={**{k: bc[k] for k in keys}, **bc_episodes})
    stops = {
        stage: ("plateau" if args.until_plateau and plateaued(c) else "cap")
        for stage, c in (("teacher", curve), ("student", distill_curve))
    }
    entries = [
        {
            "task": task,
            "planner": planner_of(r),
            "steps": r["num_steps"],
            "normalized_score_mean": r["normalized_score_mean"],
            "normalized_score_std": r["normalized_score_std"],
            "episodes": r["episodes"],
            "seeds": [seed],
            "ms_per_action": r["ms_per_action_median"],
            "return_mean": r["return_mean"],
            "guidance_scale": r["guidance_scale"],
            **({"times": r["times"]} if r.get("times") is not None else {}),
            **({"sigma_max": r["sigma_max"]} if r.get("sigma_max") is not None else {}),
            **({"consistency_times": r["consistency_times"]} if r.get("consistency_times") else {}),
            "teacher_steps": best["step"],
            "distill_steps": best_student["step"] if planner_of(r) == "consistency" else None,
            "teacher_batch_size": teacher_batch,
            "stopped": stops,
            # the teacher's denoiser takes the student's pick (w and times) as it is: its one point on that seed
            "guidance_selection": selection.get(selection_of(r, single), []),
            **({"calls_pick": True} if planner_of(r) == "consistency" and r["num_steps"] == picked_calls else {}),
            **episodes_of(task, r),
        }
        for r in results
    ]
    entries.append(
        {
            "task": task,
            "planner": "behaviour_cloning",
            "steps": None,
            **{k: bc[k] for k in ("normalized_score_mean", "normalized_score_std", "episodes", "return_mean")},
            "seeds": [seed],
            "ms_per_action": None,
            "teacher_steps": best["step"],
            **bc_episodes,
        }
    )
    for e in entries:
        e["score_vs_teacher_steps"] = curve
        e["score_vs_distill_steps"] = distill_curve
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
    fig, (ax_score, ax_time) = plt.subplots(1, 2, figsize=(10, 4.4))
    names = {
        "decision_diffuser": "Decision Diffuser (Heun + CFG: 2N - 1 guided forwards)",
        "consistency": "consistency planner (N forwards)",
    }
    for planner, marker in (("decision_diffuser", "s"), ("consistency", "o")):
        steps = sorted({e["steps"] for e in entries if e["planner"] == planner})
        if not steps:
            continue
        rows = [[e for e in entries if e["planner"] == planner and e["steps"] == n] for n in steps]
        mean = [np.mean([e["normalized_score_mean"] for e in r]) for r in rows]
        std = [np.mean([e["normalized_score_std"] for e in r]) for r in rows]
        ax_score.errorbar(steps, mean, yerr=std, marker=marker, capsize=3, label=names[planner])
        ax_time.plot(
            steps, [np.median([e["ms_per_action"] for e in r]) for r in rows], marker=marker, label=names[planner]
        )
    bc = [
        e["normalized_score_mean"]
        for e in payload["entries"]
        if e["task"] == task and e["planner"] == "behaviour_cloning"
    ]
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
    fig.legend(*ax_score.get_legend_handles_labels(), loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def stage_command(script: str, preset: str) -> list[str]:
    """The command of one example stage with the flat config of ``preset`` (``examples/config/<script>[_<preset>]``)."""
    name = script if preset == "cpu" else f"{script}_{preset}"
    return [sys.executable, f"examples/{script}.py", "--config-name", name]


def split_preset(overrides: list[str]) -> tuple[str | None, list[str]]:
    """``preset=X`` among hydra overrides (how presets were chosen before each got its own config file) and the rest."""
    presets = [o.split("=", 1)[1] for o in overrides if o.startswith("preset=")]
    return (presets[-1] if presets else None), [o for o in overrides if not o.startswith("preset=")]


def preset_of(entry: dict) -> str:
    """The preset an entry's teacher was trained with (``settings.preset``, else ``preset=`` in its teacher
    arguments as older entries recorded it, else ``cpu``)."""
    settings = entry.get("settings", {})
    if settings.get("preset"):
        return settings["preset"]
    return split_preset(settings.get("teacher_args", []))[0] or "cpu"


def plot_training_curves(payload: dict, path: Path) -> None:
    """Score against training steps, per task and seed: the teacher's DD N = 20 and the student's CP N = 2."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (
        ("score_vs_teacher_steps", "teacher training steps", "teacher: Decision Diffuser N = 20"),
        ("score_vs_distill_steps", "distillation steps", "student: consistency planner N = 2"),
    )
    curves = {key: {} for key, _, _ in panels}
    for e in payload["entries"]:
        for key in curves:
            if e.get(key):
                curves[key][(e["task"], tuple(e["seeds"]))] = e[key]
    if not any(curves.values()):
        return
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, (key, xlabel, title) in zip(axes, panels):
        for (task, seeds), curve in sorted(curves[key].items()):
            points = [c for c in curve if "normalized_score_mean" in c]
            ax.errorbar(
                [c["step"] for c in points],
                [c["normalized_score_mean"] for c in points],
                yerr=[c["normalized_score_std"] for c in points],
                marker="o",
                capsize=3,
                label=f"{task} seed {','.join(map(str, seeds))}",
            )
        ax.set_xlabel(f"{xlabel} ({'/'.join(sorted({preset_of(e) for e in payload['entries']}))} preset)")
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("normalised score (separate evaluation seed)")
    fig.suptitle("score against training steps, D4RL-style data", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_all(payload: dict, out: Path, figure_task: str) -> None:
    """Every figure of the results file ``out``, beside it, named after it (``scores.json``: ``scores_vs_steps.png``
    and ``scores_vs_training_steps.png``)."""
    plot_score_vs_steps(payload, figure_task, out.with_name(f"{out.stem}_vs_steps.png"))
    plot_training_curves(payload, out.with_name(f"{out.stem}_vs_training_steps.png"))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--seeds", nargs="+", type=int, default=None, help="training seeds (default: per task)")
    parser.add_argument("--teacher-steps", type=int, default=9000)
    parser.add_argument("--eval-every", type=int, default=3000)
    parser.add_argument(
        "--teacher-from",
        type=int,
        default=0,
        metavar="STEP",
        help="the teacher run in --work-dir already stands at STEP (copied from another run, or resumed under "
        "another setting, e.g. optim.ema_decay): its chunks are STEP, STEP + --eval-every, ... up to "
        "--teacher-steps, the first one its checkpoint at STEP (teacher/step<STEP>.pt or checkpoint.pt)",
    )
    parser.add_argument(
        "--recorded",
        default=None,
        metavar="FILE",
        help="a results file with this command's teacher curve from a lost run folder: a retrained chunk whose "
        "training fit matches the recorded one (the same weights) keeps its recorded score instead of another "
        "evaluation",
    )
    parser.add_argument("--distill-steps", type=int, default=6000)
    parser.add_argument(
        "--until-plateau",
        action="store_true",
        help="stop each stage once its chunk score stops rising (within the standard error of the "
        "difference); --teacher-steps / --distill-steps are then the caps",
    )
    parser.add_argument("--distill-eval-every", type=int, default=2000, help="student chunk (0: one chunk)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--curve-episodes", type=int, default=5, help="episodes per teacher chunk score (DD N=20)")
    parser.add_argument(
        "--student-curve-episodes",
        type=int,
        default=20,
        help="episodes per student chunk score (CP N=2 is cheap; 5 were too few to pick a chunk)",
    )
    parser.add_argument(
        "--curve-sigma-max",
        type=float,
        default=None,
        metavar="SIGMA",
        help="Decision Diffuser's first noise level for the teacher's chunk scores (default: the teacher's T), e.g. "
        "the start a deterministic plan is deployed from (2.5), so that the stopping rule scores that planner",
    )
    parser.add_argument(
        "--student-curve-times",
        default=None,
        metavar="T1,T2",
        help="the consistency times of the student's chunk scores (CP N = 2 on --curve-seed; default: the planner "
        "config's), e.g. the start a zero-start student is distilled for (2.5,0.6), so that the stopping rule "
        "scores the planner that is deployed",
    )
    parser.add_argument(
        "--curve-seed",
        type=int,
        default=1000,
        help="evaluation seed of the chunk scores that pick the checkpoints (the table uses seed 0)",
    )
    parser.add_argument(
        "--eval-envs",
        type=int,
        default=20,
        help="environments stepped together in an evaluation (a batch of planner calls)",
    )
    parser.add_argument("--max-episode-steps", type=int, default=None, help="episode cap (default: the env's)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--figure-task", default="hopper-medium-expert", help="task evaluated over every N (Figure 2)")
    parser.add_argument("--figure-cp-steps", nargs="+", type=int, default=[1, 2, 4, 8])
    parser.add_argument("--figure-dd-steps", nargs="+", type=int, default=[1, 2, 5, 10, 20])
    parser.add_argument(
        "--preset",
        default="cpu",
        choices=["cpu", "long", "paper"],
        help="the stages' configs (examples/config/<stage>[_<preset>].yaml)",
    )
    parser.add_argument("--teacher-args", nargs="*", default=[], help="extra hydra overrides of train_teacher.py")
    parser.add_argument(
        "--distill-distance",
        default="pseudo_huber",
        choices=["l2", "pseudo_huber"],
        help="the distillation distance d (pseudo-Huber scored above the paper's squared L2 on "
        "hopper-medium-expert: benchmarks/results/distillation_variants.json)",
    )
    parser.add_argument("--distill-args", nargs="*", default=[], help="extra hydra overrides of distill.py")
    parser.add_argument(
        "--eval-args",
        nargs="*",
        default=[],
        help="extra hydra overrides of every evaluate.py call (curves, selection, table), e.g. "
        "planner.return_condition=reduce for a teacher trained with --teacher-args replay_buffer.gamma=1.0 "
        "replay_buffer.truncation=ignore (a cached evaluation is reused only when its command holds them)",
    )
    parser.add_argument(
        "--cp-guidance-scales",
        nargs="+",
        type=float,
        default=[1.0],
        help="guidance scales w tried for the consistency planner (N = 2, and N = 1 on its own) on --curve-seed; "
        "the best is evaluated on seed 0 (one value: no selection). Keep them inside the distilled range "
        "(loss.guidance_scale_max)",
    )
    parser.add_argument(
        "--dd-guidance-scales",
        nargs="+",
        type=float,
        default=[1.0],
        help="the same for Decision Diffuser (N = 20)",
    )
    parser.add_argument(
        "--dd-sigma-max",
        nargs="+",
        default=["T"],
        metavar="SIGMA",
        help="candidate first noise levels for Decision Diffuser N = 20 (planner.sigma_max; T: the teacher's own), "
        "picked with its guidance scale on --curve-seed, e.g. T 2.5 (docs/results.md: where the planners start)",
    )
    parser.add_argument(
        "--curve-guidance-scale",
        type=float,
        default=1.0,
        help="the guidance scale of the student's chunk scores (CP N = 2 on --curve-seed)",
    )
    parser.add_argument("--guidance-episodes", type=int, default=20, help="episodes per guidance scale on --curve-seed")
    parser.add_argument(
        "--cp-guidance-episodes",
        type=int,
        default=None,
        help="the same for the consistency planner (default: --guidance-episodes; CP is cheap, and 20 episodes of "
        "one seed's noise stream were 15 points off the 50-episode score: docs/results.md)",
    )
    parser.add_argument(
        "--cp-times",
        nargs="*",
        default=[],
        metavar="T1,T2",
        help="candidate consistency times for CP N = 2 (e.g. 5,0.63), picked with its guidance scale on --curve-seed "
        "against the default times (80, 2.24); the table's N = 1 then starts from the picked T1, and the "
        "--figure-task's other N run on the Karras grid from it (docs/results.md: where the planners start)",
    )
    parser.add_argument(
        "--cp-default-times",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="keep the default times among the --cp-times candidates (--no-cp-default-times: pick among --cp-times "
        "only, e.g. a schedule picked on another seed and held fixed)",
    )
    parser.add_argument(
        "--cp-single-call-selection",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="pick the consistency planner's N = 1 on --curve-seed on its own (every --cp-guidance-scales w, from "
        "each schedule's first time) and mark whichever of N = 1 and N = 2 scored higher there as the pick at two "
        "calls or fewer (calls_pick); --no-cp-single-call-selection: N = 1 at N = 2's w from its first time",
    )
    parser.add_argument(
        "--teacher-denoiser",
        action="store_true",
        help="also evaluate the teacher's guided denoiser called at the student's picked w and times (N = 2, no "
        "distillation: the baseline of docs/results.md, where the planners start)",
    )
    parser.add_argument("--data-steps", type=int, default=None, help="dataset size (default: the paper's Table 4)")
    parser.add_argument("--policies", default=os.environ.get("TORCHRL_CPLAN_POLICIES", "../shared/behavior_policies"))
    parser.add_argument(
        "--datasets-root", default=os.environ.get("MINARI_DATASETS_PATH", str(Path.home() / ".minari" / "datasets"))
    )
    parser.add_argument("--work-dir", default=str(ROOT / "runs" / "scores"))
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "scores.json"))
    parser.add_argument("--replot", action="store_true", help="only redraw the figures from the results file")
    args = parser.parse_args(argv)
    if args.cp_guidance_episodes is None:
        args.cp_guidance_episodes = args.guidance_episodes

    def schedule(flag: str, spec: str) -> list[float]:
        """``T1,T2`` as two decreasing positive times, or the parser's error naming ``flag``."""
        try:
            times = [float(t) for t in spec.split(",")]
        except ValueError:
            parser.error(f"{flag} takes comma-separated times (T1,T2), found {spec!r}")
        if len(times) != 2 or not times[0] > times[1] > 0:
            parser.error(f"{flag}: each schedule is two decreasing positive times T1,T2, found {times}")
        return times

    args.cp_times = [schedule("--cp-times", spec) for spec in args.cp_times]
    if args.student_curve_times is not None:
        args.student_curve_times = schedule("--student-curve-times", args.student_curve_times)
    if args.curve_sigma_max is not None and not args.curve_sigma_max > 0:
        parser.error(f"--curve-sigma-max must be positive, found {args.curve_sigma_max}")
    try:
        args.dd_sigma_max = [None if s == "T" else float(s) for s in args.dd_sigma_max]
    except ValueError:
        parser.error(f"--dd-sigma-max takes noise levels or T (the teacher's), found {args.dd_sigma_max}")
    if any(s is not None and not s > 0 for s in args.dd_sigma_max):
        parser.error(f"--dd-sigma-max: each level must be positive, found {args.dd_sigma_max}")
    if not args.cp_default_times and not args.cp_times:
        parser.error("--no-cp-default-times needs at least one --cp-times schedule")
    for name in ("teacher_args", "distill_args"):  # ``preset=X`` (the old way) means --preset X
        preset, rest = split_preset(getattr(args, name))
        if preset is not None and preset != args.preset:
            if args.preset != "cpu":
                parser.error(f"--preset {args.preset} and {preset!r} in --{name.replace('_', '-')} disagree")
            args.preset = preset
        setattr(args, name, rest)
    out = Path(args.out)
    if args.recorded is not None and Path(args.recorded).resolve() == out.resolve():
        parser.error(
            f"--recorded {args.recorded} is also --out, which the run rewrites as its chunks finish: record from a "
            "copy (e.g. git show <commit>:<file> > copy.json)"
        )
    if args.replot:
        if not out.is_file():
            raise FileNotFoundError(f"--replot: {out} does not exist; run benchmarks/scores.py first")
        plot_all(load_json(out, None), out, args.figure_task)
        return

    def seeds_of(task: str) -> list[int]:
        return args.seeds if args.seeds is not None else TASKS[task]

    # round by round: the first seed of every task, then the second, ...
    runs = sorted(((t, s) for t in args.tasks for s in seeds_of(t)), key=lambda r: seeds_of(r[0]).index(r[1]))
    for task, seed in runs:
        entries = run_task(task, seed, args)
        payload = load_json(out, None) or new_payload()
        progress = payload.pop("in_progress", {})
        progress.pop(run_name(task, seed), None)  # its entries replace the run's finished stages
        if progress:
            payload["in_progress"] = progress
        now = header("cpu")
        payload.update({k: v for k, v in now.items() if k in ("command", "date", "machine", "versions")})
        payload["entries"] = [e for e in payload["entries"] if not (e["task"] == task and e["seeds"] == [seed])]
        settings = {
            k: getattr(args, k)
            for k in (
                "preset",
                "teacher_steps",
                "eval_every",
                "teacher_from",
                "recorded",
                "distill_steps",
                "until_plateau",
                "distill_eval_every",
                "episodes",
                "curve_episodes",
                "student_curve_episodes",
                "student_curve_times",
                "curve_sigma_max",
                "curve_seed",
                "eval_envs",
                "max_episode_steps",
                "data_steps",
                "teacher_args",
                "distill_distance",
                "distill_args",
                "eval_args",
                "cp_guidance_scales",
                "curve_guidance_scale",
                "dd_guidance_scales",
                "dd_sigma_max",
                "guidance_episodes",
                "cp_guidance_episodes",
                "cp_times",
                "cp_default_times",
                "cp_single_call_selection",
                "teacher_denoiser",
                "figure_task",
                "figure_cp_steps",
                "figure_dd_steps",
            )
        }
        for e in entries:  # each task's own command and settings: tasks may come from different invocations
            e["command"], e["settings"], e["versions"] = now["command"], settings, now["versions"]
            e["machine"] = now["machine"]  # the file's header is its last writer's; an entry keeps its own
        payload["entries"].extend(entries)
        payload["settings"] = settings  # the latest invocation's; each entry keeps its own
        payload["seeds"] = sorted({s for e in payload["entries"] for s in e["seeds"]})
        write_json(out, payload)
        plot_all(payload, out, args.figure_task)
        print(
            f"{task} seed {seed}: "
            + ", ".join(f"{e['planner']} N={e['steps']}: {e['normalized_score_mean']:.1f}" for e in entries),
            flush=True,
        )


if __name__ == "__main__":
    main()
