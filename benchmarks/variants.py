"""A table of training variants from their evaluations: one script, not a hand-assembled file.

Each ``--variant LABEL RESULTS CHECKPOINT`` names an ``examples/evaluate.py`` results file and the checkpoint it
scored (given explicitly: a run folder may have been moved since it was evaluated, so the path the results file
records may hold another run now). For a student the script reads the consistency-planner rows and, from the
checkpoint, the distillation's settings (distance, weighting, learning rate, steps, teacher); for a teacher the
Decision Diffuser rows and the teacher's settings (steps, learning rate and its schedule, EMA, batch, seed).
``--teacher-eval`` adds the Decision Diffuser rows of one evaluation as the students' reference. Every variant must
be of one stage and scored on the same episodes (evaluation seeds and count), or the script stops; each row after
the first variant's carries its difference to that variant's row of the same planner and N, with its standard
error: over the per-episode differences where both evaluations kept their returns (episode i of both starts from
the same reset), else of independent episodes.

    python benchmarks/variants.py --teacher-eval runs/scores/hopper-medium-expert/seed0/eval_dd_step9000/results.json \\
        --variant "l2, lr 3e-4" runs/scores_l2/.../eval_cp_step2000/results.json runs/scores_l2/.../step2000.pt \\
        --variant "pseudo-Huber, lr 1e-4" runs/probe/lr1e-4_eval2000/results.json runs/probe/lr1e-4/step2000.pt \\
        --out benchmarks/results/distillation_variants.json
    python benchmarks/variants.py --variant "constant lr" runs/a_eval/results.json runs/a/step10000.pt \\
        --variant "cosine lr" runs/b_eval/results.json runs/b/step10000.pt --out benchmarks/results/teacher_lr.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import header, paired_stderr, write_json  # noqa: E402

SCORE_KEYS = ("normalized_score_mean", "normalized_score_std", "episodes", "seeds")


def read_results(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such evaluate.py results file")
    summary = json.loads(path.read_text())
    if "results" not in summary or "checkpoint" not in summary:
        raise ValueError(f"{path} is not an evaluate.py results file (no 'results' or 'checkpoint' key)")
    return summary


def training_settings(checkpoint: str | Path, summary: dict) -> dict:
    """What the checkpoint says about how it was trained (its step checked against the evaluation's record):
    :func:`distillation_settings` for a student, :func:`teacher_settings` for a teacher, with ``stage``."""
    from torchrl_cplan.checkpoint import load_checkpoint

    payload = load_checkpoint(checkpoint, require=("config", "training"))
    stage = payload["training"].get("stage")
    if stage not in ("teacher", "distill"):
        raise ValueError(f"{checkpoint} was written by the {stage!r} stage, not teacher or distill")
    recorded = (summary.get("checkpoint_training") or {}).get("step")
    if recorded is not None and recorded != payload["training"]["step"]:
        raise ValueError(
            f"{checkpoint} is at step {payload['training']['step']}, but the evaluation scored a "
            f"checkpoint at step {recorded} ({summary['checkpoint']})"
        )
    read = distillation_settings if stage == "distill" else teacher_settings
    return {"stage": stage, **read(payload["config"], int(payload["training"]["step"]))}


def teacher_settings(cfg: dict, step: int) -> dict:
    """A teacher's training settings from its checkpoint's config."""
    optim, buffer = cfg["optim"], cfg["replay_buffer"]
    return {
        "teacher_steps": step,
        "lr": float(optim["lr"]),
        "decay_steps": optim.get("decay_steps"),
        "min_lr": float(optim.get("min_lr", 0.0)),
        "ema_decay": float(optim["ema_decay"]),
        "batch_size": int(buffer["batch_size"]),
        "horizon": int(buffer["horizon"]),
        "sigma_data": float(cfg["network"]["sigma_data"]),
        "seed": cfg.get("seed"),
    }


def distillation_settings(cfg: dict, step: int) -> dict:
    """A student's distillation settings from its checkpoint's config."""
    return {
        "distill_steps": step,
        "distance": cfg["loss"].get("distance", "l2"),
        "weighting": cfg["loss"].get("weighting", "uniform"),
        "lr": float(cfg["optim"]["lr"]),
        "num_scales": int(cfg["loss"]["num_scales"]),
        "target_ema": float(cfg["loss"].get("target_ema", 0.95)),
        "next_state_weight": float(cfg["loss"].get("next_state_weight", 1.0)),
        "teacher_checkpoint": _display(cfg["teacher_checkpoint"]),
    }


def _display(path: str | Path) -> str:
    """The path relative to the repository when it lies inside it (one teacher, one spelling)."""
    path = Path(path).resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def episode_scores(r: dict) -> list[float] | None:
    """Every episode's normalised score, in the evaluation's order, where the results row kept its returns and the
    references it normalised with (``evaluate.py`` since it records ``reference_scores``)."""
    from torchrl_cplan.data import normalized_score

    if not r.get("returns") or r.get("reference_scores") is None:
        return None
    return [round(float(x), 3) for x in normalized_score(None, r["returns"], r["reference_scores"])]


def rows(summary: dict, method: str) -> list[dict]:
    found = []
    for r in summary["results"]:
        if r["method"] != method:
            continue
        row = {
            "planner": {"cp": "consistency", "dd": "decision_diffuser"}[r["method"]],
            "steps": r["num_steps"],
            **{k: r[k] for k in SCORE_KEYS},
            "normalized_score_stderr": r["normalized_score_std"] / r["episodes"] ** 0.5,
        }
        optional = {
            "times": r.get("times"),
            "guidance_scale": r.get("guidance_scale"),
            "episode_scores": episode_scores(r),
        }
        found.append({**row, **{k: v for k, v in optional.items() if v is not None}})
    return found


def difference_stderr(e: dict, ref: dict) -> tuple[float, bool]:
    """The standard error of ``e``'s mean minus ``ref``'s, and whether it is paired: over the per-episode
    differences where both kept their episodes (the variants share the evaluation seeds, so episode i of both
    started from the same reset), else from the episodes as independent."""
    se = paired_stderr(e.get("episode_scores"), ref.get("episode_scores"))
    if se is not None:
        return se, True
    return math.hypot(e["normalized_score_stderr"], ref["normalized_score_stderr"]), False


def collect(variants: list[tuple[str, str, str]], teacher_eval: str | None) -> dict:
    entries, episodes, stages = [], set(), set()
    for label, path, checkpoint in variants:
        summary = read_results(path)
        settings = training_settings(checkpoint, summary)
        stages.add(settings["stage"])
        method = "cp" if settings["stage"] == "distill" else "dd"
        found = rows(summary, method)
        if not found:
            planner = {"cp": "consistency", "dd": "Decision Diffuser"}[method]
            raise ValueError(f"--variant {label!r}: {path} holds no {planner} rows")
        for r in found:
            episodes.add((r["episodes"], tuple(r["seeds"])))
            entries.append(
                {
                    "variant": label,
                    **settings,
                    **r,
                    "checkpoint": str(checkpoint),
                    "eval_results": str(path),
                    "eval_command": summary.get("command"),
                }
            )
    reference = []
    if teacher_eval is not None:
        reference = rows(read_results(teacher_eval), "dd")
        episodes |= {(r["episodes"], tuple(r["seeds"])) for r in reference}
    if len(episodes) > 1:
        raise ValueError(f"the evaluations were not run on the same episodes (episodes, seeds): {sorted(episodes)}")
    if len(stages) > 1:
        raise ValueError("the variants mix teachers and students: compare one stage at a time")
    if teacher_eval is not None and stages != {"distill"}:
        raise ValueError("--teacher-eval is the students' reference; these variants are teachers")
    first = {(e["planner"], e["steps"]): e for e in entries if e["variant"] == variants[0][0]}
    for e in entries:
        ref = first.get((e["planner"], e["steps"]))
        if ref is not None and e is not ref:
            e["minus_first"] = e["normalized_score_mean"] - ref["normalized_score_mean"]
            e["minus_first_stderr"], e["minus_first_paired"] = difference_stderr(e, ref)
    teachers = sorted({e.get("teacher_checkpoint", e["checkpoint"]) for e in entries})
    return {
        "stage": stages.pop(),
        "teachers": teachers,
        "seeds": sorted({s for e in entries for s in e["seeds"]}),
        "entries": entries,
        "teacher_reference": reference,
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--variant",
        nargs=3,
        action="append",
        metavar=("LABEL", "RESULTS", "CHECKPOINT"),
        required=True,
        help="a label, the evaluate.py results.json of a student or a teacher, its checkpoint (repeat)",
    )
    parser.add_argument("--teacher-eval", default=None, help="an evaluate.py results.json with the teacher's DD rows")
    parser.add_argument("--note", default="", help="a sentence stored with the table")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "distillation_variants.json"))
    args = parser.parse_args(argv)
    payload = header("cpu", **collect(args.variant, args.teacher_eval), note=args.note)
    write_json(args.out, payload)
    for e in payload["entries"]:
        steps = e.get("distill_steps", e.get("teacher_steps"))
        planner = "CP" if e["planner"] == "consistency" else "DD"
        paired = " paired" if e.get("minus_first_paired") else ""
        diff = f", {e['minus_first']:+.1f} ± {e['minus_first_stderr']:.1f}{paired}" if "minus_first" in e else ""
        print(
            f"{e['variant']:60s} {steps:6d} {planner} N={e['steps']}: "
            f"{e['normalized_score_mean']:5.1f} ± {e['normalized_score_stderr']:4.1f} (s.e.){diff}"
        )
    return payload


if __name__ == "__main__":
    main()
