"""How consistent is a distilled student with its teacher's ODE? (the property Algorithm 1 trains for)

A consistency model maps every point ``x_t`` of a probability-flow ODE trajectory to the trajectory's end. This
script integrates the teacher's guided ODE (EDM Heun on the distillation grid ``t_N = T > ... > t_1 = eps``, with
the history rows inpainted, as in the distillation loss) from ``--batch`` noises, conditioned on histories drawn from
the checkpoint's dataset, and reports, for each grid time ``t_k``, the mean squared error (normalised states, plan
rows only; and the next-state row alone, the one the inverse dynamics reads) between ``f(x_{t_k}, t_k)`` and the
trajectory's end, for each student checkpoint and for the student's initialisation (the teacher's denoiser in the
consistency parametrisation). The scale to read it against: the same error between the ends of two trajectories
from different noises (two independent plans for the same history).

    python benchmarks/consistency_check.py --teacher runs/.../teacher/step9000.pt \\
        --students runs/.../distill/step2000.pt runs/.../distill/step4000.pt
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import header, write_json  # noqa: E402


@torch.no_grad()
def teacher_trajectory(teacher, known, sigmas, noise, return_to_go, w):
    """The guided Heun trajectory ``[x_{t_N}, ..., x_{t_1}]`` over the descending ``sigmas``, history inpainted."""
    from torchrl_cplan.modules.sampling import guided_denoise, inpaint_history

    batch = noise.shape[0]
    x = inpaint_history(sigmas[0] * noise, known)
    trajectory = [x]
    for t_cur, t_next in zip(sigmas[:-1], sigmas[1:]):
        d = (x - guided_denoise(teacher, x, t_cur.expand(batch), return_to_go, w)) / t_cur
        y = inpaint_history(x + (t_next - t_cur) * d, known)
        d_next = (y - guided_denoise(teacher, y, t_next.expand(batch), return_to_go, w)) / t_next
        x = inpaint_history(x + (t_next - t_cur) * (d + d_next) / 2, known)
        trajectory.append(x)
    return trajectory


def row_mse(x, y, rows: dict[str, slice]) -> dict[str, float]:
    """``mean ||x - y||^2`` over each named set of rows of ``[B, L, D]`` plans."""
    return {key: float(((x - y)[:, r] ** 2).mean()) for key, r in rows.items()}


@torch.no_grad()
def consistency_errors(student, trajectory, sigmas, return_to_go, w, rows: dict[str, slice]) -> dict[str, list[float]]:
    """``mean ||f(x_{t_k}, t_k) - x_{t_1}||^2`` over each named set of rows, for every grid time ``t_k`` (one
    student call per time)."""
    end = trajectory[-1]
    batch = end.shape[0]
    errors = {key: [] for key in rows}
    for x, t in zip(trajectory, sigmas):
        out = student(x, t.expand(batch), return_to_go=return_to_go, guidance_scale=w)
        for key, e in row_mse(out, end, rows).items():
            errors[key].append(e)
    return errors


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--teacher", required=True, help="a teacher checkpoint (train_teacher.py)")
    parser.add_argument("--students", nargs="*", default=[], help="student checkpoints (distill.py)")
    parser.add_argument("--labels", nargs="*", default=None, help="one name per student (default: from the path)")
    parser.add_argument("--num-scales", type=int, default=40, help="the distillation grid's N")
    parser.add_argument("--guidance-scale", type=float, default=1.0)
    parser.add_argument("--target-return", type=float, default=1.0)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "consistency_check.json"))
    args = parser.parse_args(argv)
    if args.labels is not None and len(args.labels) != len(args.students):
        raise ValueError(f"--labels: {len(args.labels)} names for {len(args.students)} students.")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    from torchrl_cplan.checkpoint import build_student, build_teacher, load_checkpoint, load_state
    from torchrl_cplan.data import load_checkpoint_dataset
    from torchrl_cplan.modules import ConsistencyPrecond, karras_sigmas

    ckpt = load_checkpoint(args.teacher, require=("model", "teacher", "normalizer", "dataset", "return_stats"))
    model = ckpt["model"]
    teacher = build_teacher(model)
    load_state(teacher, ckpt["teacher"], "teacher", args.teacher)
    teacher.eval()
    data = load_checkpoint_dataset(ckpt["dataset"])
    generator = torch.Generator().manual_seed(args.seed)
    windows = data.checkpoint_windows(ckpt, batch_size=args.batch, generator=generator, device="cpu")
    C = model["history_length"]
    known = windows.sample()["observation"][:, : C + 1]
    batch, length, dim = known.shape[0], C + model["horizon"], known.shape[-1]
    return_to_go = torch.full((batch, 1), args.target_return)
    w = torch.full((batch,), args.guidance_scale)
    sigmas = karras_sigmas(args.num_scales, teacher.sigma_min, teacher.sigma_max).float().flip(0)
    noise = torch.randn(batch, length, dim, generator=generator)
    trajectory = teacher_trajectory(teacher, known, sigmas, noise, return_to_go, w)
    other = teacher_trajectory(
        teacher, known, sigmas, torch.randn(batch, length, dim, generator=generator), return_to_go, w
    )[-1]
    # the plan, and the row the inverse dynamics reads: a_C = h(s_C, s_{C+1})
    rows = {"plan": slice(C + 1, length), "next_state": slice(C + 1, C + 2)}
    independent = row_mse(other, trajectory[-1], rows)

    students = {"initialisation (teacher denoiser)": ConsistencyPrecond.from_teacher(teacher).eval()}
    for k, path in enumerate(args.students):
        s_ckpt = load_checkpoint(path, require=("model", "student", "training"))
        student = build_student(s_ckpt["model"])
        load_state(student, s_ckpt["student"], "student", path)
        name = args.labels[k] if args.labels else f"{path} (step {s_ckpt['training']['step']})"
        if name in students:
            raise ValueError(f"--labels: {name!r} names two students.")
        students[name] = student.eval()
    errors = {name: consistency_errors(s, trajectory, sigmas, return_to_go, w, rows) for name, s in students.items()}
    curves = {name: e["plan"] for name, e in errors.items()}
    result = header(
        "cpu",
        seeds=[args.seed],
        teacher=str(args.teacher),
        students=list(args.students),
        settings={k: getattr(args, k) for k in ("num_scales", "guidance_scale", "target_return", "batch")},
        times=sigmas.tolist(),
        independent_plans_mse=independent["plan"],
        consistency_mse=curves,
        independent_plans_next_state_mse=independent["next_state"],
        next_state_consistency_mse={name: e["next_state"] for name, e in errors.items()},
    )
    out = Path(args.out)
    write_json(out, result)
    plot(result, out.with_suffix(".png"))
    for name, errors in curves.items():
        print(
            f"{name:50s} t=T: {errors[0]:.4f}  "
            f"t~1: {errors[min(range(len(sigmas)), key=lambda k: abs(sigmas[k] - 1))]:.4f}"
            f"  (independent plans: {independent['plan']:.4f})"
        )
    return result


def plot(result: dict, path: Path) -> None:
    """The per-t error of every student: over the plan, and over the next-state row alone."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("consistency_mse", "independent_plans_mse", "the plan")]
    if "next_state_consistency_mse" in result:
        panels.append(("next_state_consistency_mse", "independent_plans_next_state_mse", "the next state"))
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 3.8), squeeze=False)
    for ax, (key, reference, what) in zip(axes[0], panels):
        for name, errors in result[key].items():
            ax.plot(result["times"][:-1], errors[:-1], marker=".", label=name)
        ax.axhline(result[reference], color="gray", ls="--", label="two independent teacher plans")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("t on the distillation grid")
        ax.set_ylabel("MSE of f(x_t, t) to the ODE end")
        ax.set_title(f"consistency with the teacher's guided ODE: {what}")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
