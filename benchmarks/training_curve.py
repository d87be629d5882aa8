"""The teacher's score against its training samples: where a run stands (a plateau, or still rising, and by how much).

Reads the Decision Diffuser N = 20 points that ``benchmarks/scores.py`` records per teacher chunk (a run's
``curve.json`` in its work dir, or an entry's ``score_vs_teacher_steps`` in a results file) and gives, per curve,
each point's samples (steps x batch) as a share of the paper's (2e5 steps x batch 512), its score with the standard
error over episodes, the training denoising error where the point carries it, the rise from the point before (with
the standard error of the difference, episodes independent), and what ``scores.py --until-plateau``'s rule says of
the last two points. Writes the JSON (command, machine, versions) and a plot beside it (``.png``).

``--split SCORE``: also each point's episodes split at SCORE (how many score under it, the others' mean and s.e.),
read from the point's ``episode_scores`` or, for a ``curve.json``, from the evaluation beside it
(``curve_step<k>/results.json``): a mean that stays flat can hide episodes that run better and fewer that run at all.

    python benchmarks/training_curve.py \\
        --curve "seed 0" benchmarks/results/scores_long_times.json 0 \\
        --curve "seed 1" runs/long_plateau/hopper-medium-expert/seed1/curve.json \\
        --task hopper-medium-expert --line 90 "the issue's target" \\
        --out benchmarks/results/training_curve_hopper-medium-expert.json

``--curve LABEL PATH [SEED]``: a ``curve.json`` (its teacher's batch is the one its work dir's
``teacher/checkpoint.pt`` trained with, else ``--batch-size``), or a results file and the
training seed whose Decision Diffuser entry of ``--task`` holds the curve (its batch is the entry's), or, for a run
not finished yet, whose ``in_progress`` record does (its batch is the record's, where it has one, else
``--batch-size``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import header, write_json  # noqa: E402
from report import PAPER_SAMPLES, split  # noqa: E402
from scores import chunk_rise, episodes_of, plateaued, run_name, teacher_batch_size  # noqa: E402


def read_curve(path: Path, seed: int | None, task: str | None, batch_size: int) -> tuple[list[dict], int]:
    """The curve points and the teacher's batch size, from a ``curve.json`` (``seed`` None) or a results file."""
    try:
        payload = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not a readable JSON file ({err}).") from err
    if seed is None:
        if not isinstance(payload, list):
            raise ValueError(f"{path}: a curve.json holds a list of points; give a training seed for a results file.")
        teacher = path.parent / "teacher" / "checkpoint.pt"  # scores.py's work dir: the run's own batch
        return payload, teacher_batch_size(teacher) if teacher.is_file() else batch_size
    entries = [
        e
        for e in payload.get("entries", [])
        if e.get("planner") == "decision_diffuser"
        and e.get("seeds") == [seed]
        and (task is None or e.get("task") == task)
        and e.get("score_vs_teacher_steps")
    ]
    running = payload.get("in_progress", {}).get(run_name(task, seed), {})
    if not entries and running.get("score_vs_teacher_steps"):  # a run whose entries are not written yet
        return running["score_vs_teacher_steps"], running.get("teacher_batch_size", batch_size)
    if len(entries) != 1:
        raise ValueError(
            f"{path}: {len(entries)} Decision Diffuser entries with a teacher curve for training seed {seed}"
            f"{f' and task {task!r}' if task else ''}; expected one (pass --task)."
        )
    return entries[0]["score_vs_teacher_steps"], entries[0].get("teacher_batch_size", batch_size)


def episode_scores(point: dict, source: Path | None = None) -> list[float] | None:
    """A curve point's normalised score per episode: its own ``episode_scores``, else the evaluation's beside the
    ``curve.json`` ``source`` (``curve_step<k>/results.json``, when it holds the point's episode count); ``None``
    where neither is there."""
    if point.get("episode_scores"):
        return [float(x) for x in point["episode_scores"]]
    results = None if source is None else source.parent / f"curve_step{point['step']}" / "results.json"
    if results is None or not results.is_file():
        return None
    payload = json.loads(results.read_text())
    r = payload["results"][0]
    if len(r["returns"]) != point.get("episodes"):
        return None
    return episodes_of(payload["task"], r)["episode_scores"]


def summarise(points: list[dict], batch_size: int, threshold: float | None = None, source: Path | None = None) -> dict:
    """Each point's share of the paper's samples, score and s.e., and its rise over the point before; with
    ``threshold``, its episodes' :func:`split` where they are kept (:func:`episode_scores` of ``source``)."""
    scored = sorted((p for p in points if "normalized_score_mean" in p), key=lambda p: p["step"])
    if not scored:
        raise ValueError("the curve has no scored points (normalized_score_mean).")
    rows = []
    for k, p in enumerate(scored):
        se = p["normalized_score_std"] / math.sqrt(p["episodes"])
        row = {
            "step": p["step"],
            "samples": p["step"] * batch_size,
            "share_of_paper": p["step"] * batch_size / PAPER_SAMPLES,
            "score": p["normalized_score_mean"],
            "score_se": se,
            "episodes": p["episodes"],
            "eval_seed": p.get("eval_seed"),
            "guidance_scale": p.get("guidance_scale"),
        }
        if "denoising_mse" in p:
            row["denoising_mse"], row["denoising_mse_se"] = p["denoising_mse"], p["denoising_mse_se"]
        if k:
            row.update(chunk_rise(scored[k - 1], p))
        episodes = None if threshold is None else episode_scores(p, source)
        if episodes is not None:
            row["split"] = split(episodes, threshold)
        rows.append(row)
    return {"batch_size": batch_size, "points": rows, "plateau": plateaued(scored)}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--curve", nargs="+", action="append", required=True, metavar="LABEL PATH [SEED]")
    parser.add_argument("--task", default=None, help="the task of the results files' entries")
    parser.add_argument(
        "--batch-size", type=int, default=256, help="the teacher's batch where the curve does not say it"
    )
    parser.add_argument(
        "--line",
        nargs=2,
        action="append",
        default=[],
        metavar=("SCORE", "LABEL"),
        help="a reference score drawn across the plot (a target, behaviour cloning's score)",
    )
    parser.add_argument(
        "--split",
        type=float,
        default=None,
        metavar="SCORE",
        help="also each point's episodes under SCORE and the others' mean (where the curve keeps its episodes)",
    )
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "training_curve.json"))
    args = parser.parse_args(argv)
    lines = [(float(value), label) for value, label in args.line]
    curves = {}
    for spec in args.curve:
        if len(spec) not in (2, 3):
            parser.error(f"--curve takes LABEL PATH [SEED]; found {spec}.")
        label, path = spec[0], Path(spec[1])
        seed = int(spec[2]) if len(spec) == 3 else None
        points, batch = read_curve(path, seed, args.task, args.batch_size)
        try:
            curve = summarise(points, batch, args.split, path if seed is None else None)
            curves[label] = {"source": str(path), "training_seed": seed, **curve}
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from err
    settings = {"task": args.task, "paper_samples": PAPER_SAMPLES, "lines": lines, "split": args.split}
    result = header("cpu", seeds=[], settings=settings, curves=curves)
    out = Path(args.out)
    write_json(out, result)
    plot(result, out.with_suffix(".png"))
    for label, curve in curves.items():
        print(f"{label}: {'plateau' if curve['plateau'] else 'not a plateau'} by the --until-plateau rule")
        for r in curve["points"]:
            line = f"  {r['step']:>6d} steps ({100 * r['share_of_paper']:.1f}%)"
            line += f"  {r['score']:6.1f} ± {r['score_se']:4.1f}  ({r['episodes']} episodes)"
            if "rise" in r:
                line += f"  rise {r['rise']:+.1f} ± {r['rise_se']:.1f}"
            if "fit_fall" in r:
                line += f"  fit fell {r['fit_fall']:+.4f} ± {r['fit_fall_se']:.4f}"
            if "split" in r:
                part = r["split"]
                line += f"  {part['under']}/{part['episodes']} under {part['threshold']:g}"
                if part["others_mean"] is not None:
                    line += f", the others {part['others_mean']:.1f}"
                    line += f" ± {part['others_se']:.1f}" if part["others_se"] is not None else ""
            print(line)
    return result


def plot(result: dict, path: Path) -> None:
    """Score (± s.e.) and the training denoising error against the share of the paper's samples, a line per curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    threshold = result["settings"].get("split")
    splits = threshold is not None and any("split" in r for c in result["curves"].values() for r in c["points"])
    fig, axes = plt.subplots(1, 3 if splits else 2, figsize=(16.5 if splits else 11, 3.8))
    for k, (label, curve) in enumerate(result["curves"].items()):
        for ax, key in zip(axes, ("score", "denoising_mse")):
            rows = [r for r in curve["points"] if key in r]
            if rows:
                share = [100 * r["share_of_paper"] for r in rows]
                value, se = [r[key] for r in rows], [r[f"{key}_se"] for r in rows]
                ax.errorbar(share, value, yerr=se, marker="o", capsize=3, color=f"C{k}", label=label)
        rows = [r for r in curve["points"] if "split" in r]
        if splits and rows:
            share = [100 * r["share_of_paper"] for r in rows]
            over = [100 * (1 - r["split"]["under"] / r["split"]["episodes"]) for r in rows]
            axes[2].plot(share, over, marker="o", color=f"C{k}", label=label)
    axes[0].set_ylabel("DD N = 20 normalised score (± s.e.)")
    task = result["settings"]["task"]
    axes[0].set_title("teacher score against training samples" + (f" ({task})" if task else ""))
    for k, (value, label) in enumerate(result["settings"]["lines"]):
        axes[0].axhline(value, color="grey", ls=("--", ":", "-.")[k % 3], lw=1, label=label)
    axes[1].set_ylabel("training denoising MSE (± s.e.)")
    axes[1].set_title("training fit")
    if splits:
        axes[2].set_ylabel(f"episodes scoring {threshold:g} or more (%)")
        axes[2].set_title(f"episodes at {threshold:g} or over")
        axes[2].set_ylim(0, 100)
    for ax in axes:
        ax.set_xlabel("training samples, % of the paper's (2e5 x 512)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
