"""A table of distillation variants from their evaluations: one script, not a hand-assembled file.

Each ``--variant LABEL RESULTS CHECKPOINT`` names an ``examples/evaluate.py`` results file of a student and the
student's checkpoint (given explicitly: a run folder may have been moved since it was evaluated, so the path the
results file records may hold another student now); the script reads the consistency-planner rows and, from the
checkpoint, the distillation's settings (distance, weighting, learning rate, steps, teacher). ``--teacher-eval``
adds the Decision Diffuser rows of one evaluation as the reference. Every variant must be scored on the same
episodes (evaluation seeds and count), or the script stops.

    python benchmarks/variants.py --teacher-eval runs/scores/hopper-medium-expert/seed0/eval_dd_step9000/results.json \\
        --variant "l2, lr 3e-4" runs/scores_l2/.../eval_cp_step2000/results.json runs/scores_l2/.../step2000.pt \\
        --variant "pseudo-Huber, lr 1e-4" runs/probe/lr1e-4_eval2000/results.json runs/probe/lr1e-4/step2000.pt \\
        --out benchmarks/results/distillation_variants.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import header, write_json  # noqa: E402

SCORE_KEYS = ("normalized_score_mean", "normalized_score_std", "episodes", "seeds")


def read_results(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such evaluate.py results file")
    summary = json.loads(path.read_text())
    if "results" not in summary or "checkpoint" not in summary:
        raise ValueError(f"{path} is not an evaluate.py results file (no 'results' or 'checkpoint' key)")
    return summary


def distillation_settings(checkpoint: str | Path, summary: dict) -> dict:
    """What the student's checkpoint says about how it was distilled (checked against the evaluation's record)."""
    from torchrl_cplan.checkpoint import load_checkpoint

    payload = load_checkpoint(checkpoint, require=("config", "training"))
    cfg = payload["config"]
    if payload["training"].get("stage") != "distill":
        raise ValueError(f"{checkpoint} was written by the {payload['training'].get('stage')!r} stage, not distill")
    recorded = (summary.get("checkpoint_training") or {}).get("step")
    if recorded is not None and recorded != payload["training"]["step"]:
        raise ValueError(
            f"{checkpoint} is at step {payload['training']['step']}, but the evaluation scored a "
            f"checkpoint at step {recorded} ({summary['checkpoint']})"
        )
    return {
        "distill_steps": int(payload["training"]["step"]),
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


def rows(summary: dict, method: str) -> list[dict]:
    return [
        {
            "planner": {"cp": "consistency", "dd": "decision_diffuser"}[r["method"]],
            "steps": r["num_steps"],
            **{k: r[k] for k in SCORE_KEYS},
            "normalized_score_stderr": r["normalized_score_std"] / r["episodes"] ** 0.5,
            **({"times": r["times"]} if r.get("times") is not None else {}),
            **({"guidance_scale": r["guidance_scale"]} if r.get("guidance_scale") is not None else {}),
        }
        for r in summary["results"]
        if r["method"] == method
    ]


def collect(variants: list[tuple[str, str, str]], teacher_eval: str | None) -> dict:
    entries, episodes = [], set()
    for label, path, checkpoint in variants:
        summary = read_results(path)
        settings = distillation_settings(checkpoint, summary)
        found = rows(summary, "cp")
        if not found:
            raise ValueError(f"--variant {label!r}: {path} holds no consistency-planner rows")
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
    teachers = sorted({e["teacher_checkpoint"] for e in entries})
    return {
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
        help="a label, the evaluate.py results.json of a student, its checkpoint (repeat)",
    )
    parser.add_argument("--teacher-eval", default=None, help="an evaluate.py results.json with the teacher's DD rows")
    parser.add_argument("--note", default="", help="a sentence stored with the table")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "distillation_variants.json"))
    args = parser.parse_args(argv)
    payload = header("cpu", **collect(args.variant, args.teacher_eval), note=args.note)
    write_json(args.out, payload)
    for e in payload["entries"]:
        print(
            f"{e['variant']:60s} {e['distill_steps']:6d} CP N={e['steps']}: "
            f"{e['normalized_score_mean']:5.1f} ± {e['normalized_score_stderr']:4.1f} (s.e.)"
        )
    return payload


if __name__ == "__main__":
    main()
