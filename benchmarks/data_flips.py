"""How often the data's own episodes flip over: the pitch (torso angle) of a locomotion dataset, per source policy.

A planner whose plans tip the body past 90 degrees (a cheetah on its back) plans from states where running forward
is out of reach; ``benchmarks/plan_feasibility.py`` measures that in closed loop. This script measures what the data
hold of it: for each part of a generated dataset (its ``cplan.parts`` metadata: the medium and the expert policy's
episodes; the whole dataset for any other), the episodes whose pitch (observation column 1, ``qpos[2]``) passes
``--threshold`` degrees at some step, the step where each first does, the share of steps spent past it, and the
returns of the flipped and the upright episodes (mean and standard error), beside the pitch by episode step and the
share of episodes past the threshold by then.

    python benchmarks/data_flips.py --datasets cplan/halfcheetah/medium-expert-v0 \\
        --out benchmarks/results/data_flips.json

Writes the JSON (command, machine, versions).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import header, write_json  # noqa: E402

PITCH = 1  # observation column of qpos[2] (rooty) in Gymnasium v5's hopper, walker2d and halfcheetah


def mean_se(x: torch.Tensor) -> tuple[float | None, float | None]:
    """Mean and standard error (``std / sqrt(n)``) of a 1-D tensor; ``None`` where it is empty."""
    if x.numel() == 0:
        return None, None
    x = x.double()
    se = float(x.std() / x.numel() ** 0.5) if x.numel() > 1 else None
    return float(x.mean()), se


def past_threshold(pitch: torch.Tensor, threshold: float) -> torch.Tensor:
    """Where ``|pitch|`` (radians, ``[E, T]``) is past ``threshold`` degrees; NaN (past an episode's end) is not."""
    return pitch.abs() > torch.deg2rad(torch.tensor(threshold, dtype=pitch.dtype))


def flips(pitch: torch.Tensor, returns: torch.Tensor, lengths: torch.Tensor, threshold: float) -> dict:
    """Flip statistics of episodes given their padded pitch ``[E, T]`` (radians, NaN past each episode's end),
    returns ``[E]`` and lengths ``[E]``."""
    past = past_threshold(pitch, threshold)
    flipped = past.any(-1)
    first = torch.where(past, torch.arange(pitch.shape[-1]), pitch.shape[-1]).amin(-1)[flipped]
    ret_flipped, se_flipped = mean_se(returns[flipped])
    ret_upright, se_upright = mean_se(returns[~flipped])
    return {
        "episodes": int(pitch.shape[0]),
        "flipped_episodes": int(flipped.sum()),
        "flipped_share": float(flipped.double().mean()),
        "first_flip_step_median": float(first.double().median()) if first.numel() else None,
        "steps_flipped_share": float(past.sum() / lengths.sum()),
        "return_flipped_mean": ret_flipped,
        "return_flipped_se": se_flipped,
        "return_upright_mean": ret_upright,
        "return_upright_se": se_upright,
    }


def passed_by_step(pitch: torch.Tensor, threshold: float, steps: list[int]) -> list[float]:
    """The share of episodes (padded pitch ``[E, T]``, radians) past ``threshold`` degrees at or before each step
    (an episode ended by then counts as it ended)."""
    passed = past_threshold(pitch, threshold).cumsum(-1) > 0
    return [float(passed[:, min(k, pitch.shape[-1] - 1)].double().mean()) for k in steps]


def analyse(dataset_id: str, threshold: float, steps: list[int]) -> dict:
    """:func:`flips` for each part of ``dataset_id`` (and the whole), and the pitch (degrees) by episode step."""
    from torchrl_cplan.data import load_dataset

    data = load_dataset(dataset_id)
    obs = data.steps["observation"]
    if obs.ndim != 2 or obs.shape[-1] <= PITCH:
        raise ValueError(f"{dataset_id}: observation {tuple(obs.shape)} has no pitch column {PITCH}.")
    starts, lengths = data.episodes["start"], data.episodes["length"]
    T = int(lengths.max())
    index = starts[:, None] + torch.arange(T)
    inside = torch.arange(T) < lengths[:, None]
    pitch = torch.where(inside, obs[index.clamp_max(len(obs) - 1), PITCH].double(), torch.nan)  # [E, T]
    returns = data.episode_returns()
    parts = (data.metadata.get("cplan") or {}).get("parts") or []
    ranges = [(p.get("role", f"part{k}"), *p["episodes"]) for k, p in enumerate(parts) if "episodes" in p]
    result = {
        "dataset": dataset_id,
        "threshold_degrees": threshold,
        "all": flips(pitch, returns, lengths, threshold),
        "parts": {role: flips(pitch[a:b], returns[a:b], lengths[a:b], threshold) for role, a, b in ranges},
        "pitch_by_step": [],
    }
    for k, share in zip(steps, passed_by_step(pitch, threshold, steps)):
        at = torch.rad2deg(pitch[:, k][inside[:, k]]) if k < T else torch.empty(0)
        mean, std = (float(at.mean()) if at.numel() else None), (float(at.std()) if at.numel() > 1 else None)
        result["pitch_by_step"].append(
            {"step": k, "states": int(at.numel()), "mean": mean, "std": std, "passed_threshold_share": share}
        )
    return result


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--datasets", nargs="+", required=True)
    parser.add_argument("--threshold", type=float, default=90.0, help="degrees of pitch that count as flipped")
    parser.add_argument("--steps", type=int, nargs="+", default=[0, 10, 20, 50, 100, 150, 200, 500, 999])
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    result = header("cpu", seeds=[], datasets=[analyse(d, args.threshold, args.steps) for d in args.datasets])
    write_json(Path(args.out), result)
    for d in result["datasets"]:
        for role, s in {"all": d["all"], **d["parts"]}.items():
            print(
                f"{d['dataset']} {role}: {s['flipped_episodes']}/{s['episodes']} episodes past "
                f"{args.threshold:g} deg (first at step {s['first_flip_step_median']}), returns flipped "
                f"{s['return_flipped_mean']} vs upright {s['return_upright_mean']}"
            )
    return result


if __name__ == "__main__":
    main()
