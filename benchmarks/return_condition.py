"""What the return condition asks for at each step of an episode: the data's normalised return-to-go by episode step.

The planners condition on a normalised discounted return-to-go (``torchrl_cplan.data.windows``: min-max over all
steps of the dataset, so 1.0 is the best of any state) and are asked for ``target_return = 1.0`` (the paper's) at
every step, the first included. This script measures how far that is from what the data hold at the same episode
step: the mean, quantiles and maximum of the return-to-go over the states at step ``k`` (``step_count == k``) for
each ``k`` of ``--steps``, and over all states, per dataset. A target far above every state at reset is a condition
the teacher never saw there.

    python benchmarks/return_condition.py --datasets cplan/hopper/medium-expert-v0 \\
        --out benchmarks/results/return_condition.json

Writes the JSON (command, machine, versions) and a plot beside it (``.png``).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import header, write_json  # noqa: E402

QUANTILES = (0.5, 0.9, 0.99)


def summary(values: torch.Tensor) -> dict:
    """Count, mean, max and :data:`QUANTILES` of a 1-D tensor (``None`` values where it is empty)."""
    if values.numel() == 0:
        return {"states": 0, "mean": None, "max": None, **{f"q{q:g}": None for q in QUANTILES}}
    values = values.double()
    quantiles = torch.quantile(values, torch.tensor(QUANTILES, dtype=torch.float64))
    return {
        "states": int(values.numel()),
        "mean": float(values.mean()),
        "max": float(values.max()),
        **{f"q{q:g}": float(v) for q, v in zip(QUANTILES, quantiles)},
    }


def by_step(dataset_id: str, steps: list[int], gamma: float, truncation: str) -> dict:
    """The normalised return-to-go of ``dataset_id`` summarised at each episode step of ``steps`` and overall."""
    from torchrl_cplan.data import load_dataset
    from torchrl_cplan.data.windows import return_to_go

    data = load_dataset(dataset_id)
    rtg, stats = return_to_go(data, gamma=gamma, truncation=truncation)
    rtg, step_count = rtg.reshape(-1), data.steps["step_count"].reshape(-1)
    return {
        "dataset": dataset_id,
        "episodes": int(data.num_episodes),
        "return_to_go": stats,
        "all_states": summary(rtg),
        "by_step": [{"step": k, **summary(rtg[step_count == k])} for k in steps],
    }


def plot(payload: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for entry in payload["entries"]:
        rows = [r for r in entry["by_step"] if r["states"]]
        steps = [max(r["step"], 0.5) for r in rows]  # step 0 drawn at 0.5 on the log axis
        (line,) = ax.plot(steps, [r["max"] for r in rows], marker="o", label=f"{entry['dataset']}: max")
        ax.plot(steps, [r["q0.5"] for r in rows], ls="--", color=line.get_color(), label="median")
    ax.axhline(payload["settings"]["target_return"], color="k", lw=0.8, ls=":", label="planner's target")
    ax.set_xscale("log")
    ax.set_xlabel("episode step k (0 drawn at 0.5)")
    ax.set_ylabel("normalised return-to-go")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--datasets", nargs="+", required=True, help="local Minari dataset ids")
    parser.add_argument("--steps", nargs="+", type=int, default=[0, 1, 5, 10, 20, 50, 100, 300, 900])
    parser.add_argument("--gamma", type=float, default=0.99, help="the presets' discount")
    parser.add_argument("--truncation", default="bootstrap", choices=["bootstrap", "ignore"])
    parser.add_argument("--target-return", type=float, default=1.0, help="the planners' condition (drawn)")
    parser.add_argument("--datasets-root", default=None)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "return_condition.json"))
    args = parser.parse_args(argv)
    if args.datasets_root:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(args.datasets_root).resolve())
    entries = [by_step(d, args.steps, args.gamma, args.truncation) for d in args.datasets]
    settings = {k: getattr(args, k) for k in ("steps", "gamma", "truncation", "target_return")}
    payload = header("cpu", settings=settings, entries=entries)
    out = Path(args.out)
    write_json(out, payload)
    plot(payload, out.with_suffix(".png"))
    for e in entries:
        first = e["by_step"][0]
        print(f"{e['dataset']}: step {first['step']} max {first['max']}, all states q0.99 {e['all_states']['q0.99']}")


if __name__ == "__main__":
    main()
