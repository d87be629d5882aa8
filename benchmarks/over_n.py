"""The paper's Figure 2 (score against N) and Table 5 (time per action) from evaluations of one teacher and its
student, each run with its own guidance scale and times.

``examples/evaluate.py`` scores one guidance scale per run; a planner's best scale differs between the teacher and
the student (``benchmarks/scores.py`` picks each on the curve seed), so the figure is put together from several
results files. Rows are keyed by (planner, N): a later file's row replaces an earlier one's (the picked times of a
pipeline's N = 2 over a grid's). Every row must come from the same evaluation seeds and episode count; each gets
its paired difference to ``--reference`` (per-episode scores from the same resets). Behaviour cloning
(``benchmarks/bc.py``'s or ``benchmarks/scores.py``'s ``bc.json``) is drawn as a line.

    python benchmarks/over_n.py --results runs/over_n/cp/results.json runs/seed1/eval_cp/results.json \\
        runs/seed1/eval_dd/results.json --bc runs/seed1/bc.json --reference cp:2 \\
        --out benchmarks/results/over_n_long_ema_seed1.json
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import header, paired_stderr, write_json  # noqa: E402

NAMES = {"cp": "consistency planner (N forwards)", "dd": "Decision Diffuser (Heun + CFG: 2N - 1 guided forwards)"}


def summary(task: str | None, returns: list[float], reference: list[float]) -> dict:
    """Every episode's normalised score (:func:`torchrl_cplan.data.normalized_score` against ``reference``) and their
    mean, std and standard error."""
    import numpy as np

    from torchrl_cplan.data import normalized_score

    scores = [float(x) for x in np.atleast_1d(normalized_score(task, returns, reference))]
    return {
        "normalized_score_mean": statistics.fmean(scores),
        "normalized_score_std": statistics.pstdev(scores),
        "standard_error": statistics.pstdev(scores) / math.sqrt(len(scores)),
        "episodes": len(scores),
        "episode_scores": scores,
    }


def load_rows(paths: list[Path]) -> list[dict]:
    """The rows of every results file, keyed by (method, N), later files replacing earlier ones."""
    rows: dict[tuple[str, int], dict] = {}
    for path in paths:
        payload = json.loads(path.read_text())
        if "results" not in payload:
            raise ValueError(f"{path}: no 'results' list (not an examples/evaluate.py results file)")
        for r in payload["results"]:
            missing = [k for k in ("method", "num_steps", "returns", "reference_scores", "seeds") if k not in r]
            if missing:
                raise ValueError(f"{path}: a result without {missing} (rerun examples/evaluate.py to record them)")
            key = (r["method"], r["num_steps"])
            if key in rows:
                print(f"{path}: {key[0]} N = {key[1]} replaces the row of {rows[key]['file']}")
            rows[key] = {
                "planner": r["method"],
                "steps": r["num_steps"],
                "network_calls_per_action": r.get("network_calls_per_action"),
                "guidance_scale": r["guidance_scale"],
                "times": r.get("times"),  # None: the Karras grid from sigma_max (None: T)
                "sigma_max": r.get("sigma_max"),
                "consistency_times": r.get("consistency_times"),  # as run (recorded by evaluate.py since 2026-12-23)
                "temperature": r.get("temperature"),
                **summary(payload.get("task"), r["returns"], r["reference_scores"]),
                "reference_scores": r["reference_scores"],
                "eval_seeds": r["seeds"],
                "ms_per_action": r["ms_per_action_median"],
                "num_envs": r.get("num_envs"),
                "checkpoint": payload.get("checkpoint"),
                "checkpoint_training": payload.get("checkpoint_training"),
                "task": payload.get("task"),
                "dataset": payload.get("dataset"),
                "file": str(path),
                "date": payload.get("date"),  # times compare within one session (one machine, nothing else run)
                "processor": payload.get("machine", {}).get("processor"),
            }
    resets = {(tuple(r["eval_seeds"]), r["episodes"]) for r in rows.values()}
    if len(resets) > 1:
        raise ValueError(f"the results come from different evaluation seeds or episode counts: {sorted(resets)}")
    return sorted(rows.values(), key=lambda r: (r["planner"], r["steps"]))


def behaviour_cloning(path: Path, planners: dict) -> dict:
    """Behaviour cloning's row from its results file, checked against the resets of the planners' row ``planners``
    and scored against its references."""
    bc = json.loads(path.read_text())
    seeds, episodes = planners["eval_seeds"], planners["episodes"]
    if bc.get("eval_seeds", seeds) != seeds or len(bc["returns"]) != episodes:
        raise ValueError(f"{path}: behaviour cloning ran on seeds {bc.get('eval_seeds')} x {len(bc['returns'])}")
    return {
        "planner": "behaviour_cloning",
        **summary(planners["task"], bc["returns"], planners["reference_scores"]),
        "steps_trained": bc.get("steps_trained"),
        "file": str(path),
    }


def add_paired_gaps(rows: list[dict], reference: str) -> None:
    """``gap_to_reference``: each row's mean minus the reference row's, with the paired standard error."""
    method, _, n = reference.partition(":")
    base = next((r for r in rows if r.get("planner") == method and r.get("steps") == int(n)), None)
    if base is None:
        raise ValueError(f"--reference {reference}: no such row among {[(r['planner'], r['steps']) for r in rows]}")
    for r in rows:
        r["gap_to_reference"] = {
            "reference": reference,
            "mean": r["normalized_score_mean"] - base["normalized_score_mean"],
            "paired_stderr": paired_stderr(r["episode_scores"], base["episode_scores"]),
        }


def plot(payload: dict, path: Path) -> None:
    """Score (± s.e.) and ms per action against N for both planners, behaviour cloning as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_score, ax_time) = plt.subplots(1, 2, figsize=(10, 4.4))
    for method, marker in (("dd", "s"), ("cp", "o")):
        rows = [r for r in payload["rows"] if r["planner"] == method]
        if not rows:
            continue
        n = [r["steps"] for r in rows]
        scales = "/".join(sorted({f"{r['guidance_scale']:g}" for r in rows}))
        ax_score.errorbar(
            n,
            [r["normalized_score_mean"] for r in rows],
            yerr=[r["standard_error"] for r in rows],
            marker=marker,
            capsize=3,
            label=f"{NAMES[method]}, w = {scales}",
        )
        ax_time.plot(n, [r["ms_per_action"] for r in rows], marker=marker, label=NAMES[method])
    if payload.get("behaviour_cloning"):
        ax_score.axhline(payload["behaviour_cloning"]["normalized_score_mean"], color="gray", ls="--", label="BC")
    steps = sorted({r["steps"] for r in payload["rows"]})
    for ax in (ax_score, ax_time):
        ax.set_xscale("log", base=2)
        ax.set_xticks(steps, [str(n) for n in steps])
        ax.set_xlabel("sampling steps N")
    row = payload["rows"][0]
    ax_score.set_ylabel(f"normalised score (± s.e., {row['episodes']} episodes of seeds {row['eval_seeds']})")
    ax_score.set_title(f"{row['dataset'] or row['task']} (D4RL-style data)", fontsize=10)
    ax_time.set_ylabel(f"ms per batched call ({row['num_envs']} environments)")
    ax_time.set_yscale("log")
    fig.legend(*ax_score.get_legend_handles_labels(), loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", nargs="+", type=Path, required=True, help="examples/evaluate.py results files")
    parser.add_argument("--bc", type=Path, default=None, help="behaviour cloning's results file (bc.json)")
    parser.add_argument("--reference", default="cp:2", help="the row every gap is to, as planner:N")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)

    rows = load_rows(args.results)
    bc = behaviour_cloning(args.bc, rows[0]) if args.bc is not None else None
    every = rows + ([bc] if bc else [])
    add_paired_gaps(every, args.reference)
    payload = header(rows=rows, behaviour_cloning=bc)
    write_json(args.out, payload)
    plot(payload, args.out.with_suffix(".png"))
    for r in every:
        gap = r["gap_to_reference"]
        print(
            f"{r['planner']:17s} N = {str(r.get('steps', '-')):>3s} {r['normalized_score_mean']:6.1f} ± "
            f"{r['standard_error']:4.1f}  {r.get('ms_per_action') or float('nan'):8.1f} ms  "
            f"{gap['mean']:+6.1f} ± {gap['paired_stderr']:.1f} vs {args.reference}"
        )
    return payload


if __name__ == "__main__":
    main()
