"""How well has a teacher learned to denoise? Data-space error at fixed noise levels, the same for every teacher.

The EDM training loss weights the error by ``lambda(sigma)``, which depends on ``sigma_data``, so two teachers with
different ``sigma_data`` cannot be compared by their losses. This script measures what both are trained for in the
data's own units: ``mean ||D(x0 + sigma n; sigma, c) - x0||^2`` over the planned rows (rows ``C+1..``, the history
rows written back as in training), at each ``sigma`` of a fixed grid, for the return-conditioned and the
unconditional (dropped) denoiser. Every teacher sees the same windows and the same noise, so the differences against
the first teacher are paired (their standard errors are over windows). A last column draws one ``sigma`` per window
from the first teacher's training distribution (``ln sigma ~ N(P_mean, P_std^2)``): the unweighted training error.
The inverse dynamics model the checkpoint carries is measured beside it: ``mean ||h(s, s') - a||^2`` (env action
units, averaged over action dimensions) on ``--transitions`` dataset transitions, the same for every checkpoint.

    python benchmarks/denoising_error.py --teachers runs/a/teacher/step10000.pt runs/b/teacher/step10000.pt \\
        --labels "sigma_data 0.5" "sigma_data 1.0" --out benchmarks/results/denoising_error.json

The teachers must share the dataset and the normaliser (errors in different units do not compare). Writes the JSON
(command, machine, versions, seed) and a plot beside it (``.png``).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import header, write_json  # noqa: E402

DEFAULT_SIGMAS = (0.01, 0.03, 0.1, 0.2, 0.5, 1.0, 2.5, 5.0, 10.0, 40.0)


@torch.no_grad()
def denoising_errors(denoiser, x0, mask, return_to_go, sigmas, noise, history_length, goal_conditioned=False):
    """Per-window data-space denoising error at each noise level.

    Args:
        denoiser: an :class:`~torchrl_cplan.modules.EDMPrecond` (``D(x, sigma, return_to_go=, drop_mask=)``).
        x0: clean normalised windows ``[B, L, D]``; mask: rows that carry the error ``[B, L]`` (bool).
        return_to_go: ``[B, 1]``; sigmas: ``[S]`` noise levels, or ``[S, B]`` one level per window.
        noise: ``[S, B, L, D]`` standard normal draws, one set per level.

    Returns:
        ``{"conditional": [S, B], "unconditional": [S, B]}``: the masked mean of the squared error per window.
    """
    from torchrl_cplan.objectives._inputs import masked_mean, write_known

    batch = x0.shape[0]
    out = {"conditional": [], "unconditional": []}
    for k in range(noise.shape[0]):
        sigma = sigmas[k].expand(batch) if sigmas.ndim == 1 else sigmas[k]
        x = write_known(x0 + sigma[:, None, None] * noise[k], x0, history_length, goal_conditioned)
        for key, dropped in (("conditional", False), ("unconditional", True)):
            drop = torch.full((batch,), dropped, dtype=torch.bool)
            denoised = denoiser(x, sigma, return_to_go=return_to_go, drop_mask=drop)
            out[key].append(masked_mean((denoised - x0) ** 2, mask))
    return {key: torch.stack(v) for key, v in out.items()}


def _mean_se(values: torch.Tensor) -> tuple[list[float], list[float]]:
    """Mean and standard error over the last dimension of ``[S, B]``."""
    n = values.shape[-1]
    return values.mean(-1).tolist(), (values.std(-1) / math.sqrt(n)).tolist()


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--teachers", nargs="+", required=True, help="teacher checkpoints (train_teacher.py)")
    parser.add_argument("--labels", nargs="*", default=None, help="one name per teacher (default: the path)")
    parser.add_argument("--sigmas", nargs="+", type=float, default=list(DEFAULT_SIGMAS))
    parser.add_argument("--windows", type=int, default=2048, help="windows drawn from the dataset")
    parser.add_argument("--transitions", type=int, default=8192, help="(s, a, s') drawn for the inverse dynamics")
    parser.add_argument("--batch", type=int, default=256, help="windows per network call")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "denoising_error.json"))
    args = parser.parse_args(argv)
    labels = args.labels if args.labels else list(args.teachers)
    if len(labels) != len(args.teachers):
        raise ValueError(f"--labels: {len(labels)} names for {len(args.teachers)} teachers.")
    if len(set(labels)) != len(labels):
        raise ValueError(f"--labels: a name is given twice in {labels}.")
    if any(s <= 0 for s in args.sigmas):
        raise ValueError(f"--sigmas must be positive, found {args.sigmas}.")
    if args.windows < 2 or args.batch < 1:
        raise ValueError(f"--windows must be >= 2 and --batch >= 1, found {args.windows} and {args.batch}.")
    torch.set_num_threads(args.threads)

    from torchrl_cplan.checkpoint import build_inverse_dynamics, build_teacher, load_checkpoint, load_state
    from torchrl_cplan.data import Normalizer, load_checkpoint_dataset
    from torchrl_cplan.objectives._inputs import planned_rows

    require = ("model", "teacher", "inverse_dynamics", "normalizer", "dataset", "return_stats", "config")
    ckpts = [load_checkpoint(path, require=require) for path in args.teachers]
    first = ckpts[0]
    for path, ckpt in zip(args.teachers[1:], ckpts[1:]):
        for key in ("dataset", "return_stats", "normalizer"):
            if _comparable(ckpt[key]) != _comparable(first[key]):
                raise ValueError(f"{path}: its {key!r} differs from {args.teachers[0]}'s; errors would not compare.")
        for key in ("history_length", "horizon", "obs_dim"):
            if ckpt["model"][key] != first["model"][key]:
                raise ValueError(f"{path}: model {key!r} {ckpt['model'][key]} differs from {first['model'][key]}.")

    model, loss_cfg = first["model"], first["config"]["loss"]
    C, goal_conditioned = model["history_length"], bool(loss_cfg.get("goal_conditioned", False))
    data = load_checkpoint_dataset(first["dataset"])
    generator = torch.Generator().manual_seed(args.seed)
    normalizer = Normalizer.from_state_dict(first["normalizer"])
    windows = data.checkpoint_windows(first, batch_size=args.windows, generator=generator, device="cpu").sample()
    transitions = data.transitions(
        batch_size=args.transitions, normalizer=normalizer, generator=generator, device="cpu"
    ).sample()
    x0, return_to_go = windows["observation"].float(), windows["return_to_go"].float()
    mask = windows["mask"].bool() & planned_rows(x0.shape[-2], C, goal_conditioned)
    sigmas = torch.tensor(args.sigmas)
    noise = torch.randn(len(sigmas), *x0.shape, generator=generator)
    p_mean, p_std = float(loss_cfg.get("P_mean", -1.2)), float(loss_cfg.get("P_std", 1.2))
    train_sigma = (torch.randn(1, x0.shape[0], generator=generator) * p_std + p_mean).exp()
    train_noise = torch.randn(1, *x0.shape, generator=generator)

    errors = {}
    for label, path, ckpt in zip(labels, args.teachers, ckpts):
        teacher = build_teacher(ckpt["model"])
        load_state(teacher, ckpt["teacher"], "teacher", path)
        teacher.eval()
        parts = {"conditional": [], "unconditional": [], "training": []}
        for start in range(0, x0.shape[0], args.batch):
            b = slice(start, start + args.batch)
            grid = denoising_errors(teacher, x0[b], mask[b], return_to_go[b], sigmas, noise[:, b], C, goal_conditioned)
            trained = denoising_errors(
                teacher, x0[b], mask[b], return_to_go[b], train_sigma[:, b], train_noise[:, b], C, goal_conditioned
            )
            parts["conditional"].append(grid["conditional"])
            parts["unconditional"].append(grid["unconditional"])
            parts["training"].append(trained["conditional"])
        errors[label] = {key: torch.cat(v, dim=-1) for key, v in parts.items()}
        h = build_inverse_dynamics(ckpt["model"])
        load_state(h, ckpt["inverse_dynamics"], "inverse_dynamics", path)
        with torch.no_grad():
            action = h.eval()(transitions["observation"].float(), transitions["next", "observation"].float())
        errors[label]["inverse_dynamics"] = ((action - transitions["action"].float()) ** 2).mean(-1)[None]
        print(f"{label}: sigma_data {ckpt['model']['edm']['sigma_data']}, step {ckpt['training']['step']}")

    base = labels[0]
    teachers = {}
    for label, path, ckpt in zip(labels, args.teachers, ckpts):
        entry = {
            "checkpoint": str(path),
            "step": int(ckpt["training"]["step"]),
            "sigma_data": float(ckpt["model"]["edm"]["sigma_data"]),
        }
        for key, values in errors[label].items():
            entry[f"{key}_mse"], entry[f"{key}_se"] = _mean_se(values)
            if label != base:
                diff = values - errors[base][key]
                entry[f"{key}_minus_baseline"], entry[f"{key}_minus_baseline_se"] = _mean_se(diff)
        teachers[label] = entry
    result = header(
        "cpu",
        seeds=[args.seed],
        settings={
            "windows": args.windows,
            "transitions": args.transitions,
            "dataset": first["dataset"]["id"],
            "history_length": C,
            "horizon": model["horizon"],
            "training_sigma": {"P_mean": p_mean, "P_std": p_std},
        },
        sigmas=args.sigmas,
        baseline=base,
        teachers=teachers,
    )
    out = Path(args.out)
    write_json(out, result)
    plot(result, out.with_suffix(".png"))
    for label, entry in teachers.items():
        grid = "  ".join(f"{s:g}: {m:.4f}" for s, m in zip(args.sigmas, entry["conditional_mse"]))
        print(f"{label:30s} conditional MSE by sigma  {grid}")
        for key, name in (("training", "training-distribution MSE"), ("inverse_dynamics", "inverse dynamics MSE")):
            line = f"{name} {entry[f'{key}_mse'][0]:.4f} ± {entry[f'{key}_se'][0]:.4f}"
            if label != base:
                d, se = entry[f"{key}_minus_baseline"][0], entry[f"{key}_minus_baseline_se"][0]
                line += f" ({d:+.4f} ± {se:.4f} against {base}, paired)"
            print(f"{'':30s} {line}")
    return result


def _comparable(value):
    """A dict with its tensors as lists, so that two checkpoints' entries compare with ``==``."""
    if isinstance(value, dict):
        return {k: _comparable(v) for k, v in value.items()}
    if isinstance(value, torch.Tensor):
        return value.tolist()
    return value


def plot(result: dict, path: Path) -> None:
    """Conditional and unconditional error against sigma, one line per teacher, with standard-error bands, and the
    conditional error as a ratio to the baseline teacher's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 3.8))
    sigmas, base = result["sigmas"], result["teachers"][result["baseline"]]
    colours = {label: f"C{k}" for k, label in enumerate(result["teachers"])}
    for ax, key in zip(axes, ("conditional", "unconditional")):
        for label, entry in result["teachers"].items():
            m, se, c = entry[f"{key}_mse"], entry[f"{key}_se"], colours[label]
            ax.plot(sigmas, m, marker=".", color=c, label=f"{label} (sigma_data {entry['sigma_data']:g})")
            lo, hi = [a - b for a, b in zip(m, se)], [a + b for a, b in zip(m, se)]
            ax.fill_between(sigmas, lo, hi, color=c, alpha=0.2)
        ax.set_yscale("log")
        ax.set_ylabel("MSE of D(x0 + sigma n) to x0")
        ax.set_title(f"{key} denoiser, planned rows")
    for label, entry in result["teachers"].items():
        if label == result["baseline"]:
            continue
        d, se = entry["conditional_minus_baseline"], entry["conditional_minus_baseline_se"]
        ratio = [1 + a / b for a, b in zip(d, base["conditional_mse"])]
        band = [e / b for e, b in zip(se, base["conditional_mse"])]
        axes[2].errorbar(sigmas, ratio, yerr=band, marker=".", capsize=2, color=colours[label], label=label)
    axes[2].axhline(1.0, color=colours[result["baseline"]], ls="--", label=result["baseline"])
    axes[2].set_ylabel("conditional MSE / baseline's (paired s.e.)")
    axes[2].set_title("against the baseline teacher")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_xlabel("sigma (normalised state units)")
    axes[0].legend(fontsize=7)
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
