"""Where should a planner start? Both planners over explicit sampling schedules, on the same episodes.

Each ``--point`` is one ``examples/evaluate.py`` run of ``--checkpoint`` (a distilled checkpoint: it holds the
teacher and the student), at one guidance scale, on ``--episodes`` episodes of ``--seed``:

* ``cp:T1,T2,...``: the consistency planner (the student) at the consistency times ``T1 > T2 > ...`` (Algorithm 2;
  the paper's N = 2 default is ``cp:80,2.2448``);
* ``cp:T1,...:F1,...:K``: the same times with ``F = student | ode`` per step, ``ode`` being the teacher's guided
  ODE over ``K`` Heun levels from that time (``K = 1``: the teacher's one-step guided denoiser), see
  :class:`torchrl_cplan.modules.ODEConsistencySampler`: what a perfect student (or no distillation) would score;
* ``dd:N@S``: the Decision Diffuser baseline, Heun over ``N`` Karras levels from ``sigma_max = S`` (the teacher's
  T is 80).

``--eval-args`` go on every point's command (e.g. ``planner.return_condition=reduce planner.temperature=0.0`` for
halfcheetah's recipe). Every point is cached in ``--work-dir`` (rerun the same command to resume; a cached point is
reused only where its command holds the ``--eval-args``). Writes a JSON with every point's score
and standard error, network calls and latency, and a plot of score against the first noise level.

    python benchmarks/schedules.py --checkpoint runs/.../distill/step2000.pt --guidance-scale 3 --seed 1000 \\
        --point cp:80,2.2448 cp:5 cp:5,1.38 cp:5:ode:1 dd:10@80 dd:2@5 --work-dir runs/schedules \\
        --out benchmarks/results/schedules.json
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import header, write_json  # noqa: E402
from scores import episodes_of, evaluated_with, run  # noqa: E402  (run: the command, appended to its log, then run from the root)


def parse_point(spec: str) -> dict:
    """``cp:times[:functions:ode_steps]`` or ``dd:N@sigma_max`` -> the point's settings (errors name the spec)."""
    method, _, rest = spec.partition(":")
    try:
        if method == "cp":
            parts = rest.split(":")
            if len(parts) not in (1, 3):
                raise ValueError("expected cp:TIMES or cp:TIMES:FUNCTIONS:ODE_STEPS")
            times = [float(t) for t in parts[0].split(",")]
            if any(a <= b for a, b in zip(times, times[1:])) or min(times) <= 0:
                raise ValueError(f"times must be positive and strictly decreasing, found {times}")
            point = {"method": "cp", "num_steps": len(times), "times": times}
            if len(parts) == 3:
                functions = parts[1].split(",")
                if len(functions) != len(times) or not set(functions) <= {"ode", "student"}:
                    raise ValueError(f"give 'ode' or 'student' for each of the {len(times)} times, found {functions}")
                point.update(consistency_function=functions, ode_steps=int(parts[2]))
            return point
        if method == "dd":
            steps, _, sigma_max = rest.partition("@")
            return {"method": "dd", "num_steps": int(steps), "sigma_max": float(sigma_max or 80.0)}
        raise ValueError("the method must be 'cp' or 'dd'")
    except ValueError as err:
        raise ValueError(f"--point {spec!r}: {err}") from None


def overrides(point: dict) -> list[str]:
    """The ``examples/evaluate.py`` overrides of one point."""
    if point["method"] == "dd":
        return ["planner=dd", f"planner.num_steps={point['num_steps']}", f"planner.sigma_max={point['sigma_max']}"]
    out = [f"planner.num_steps={point['num_steps']}", f"planner.times=[{','.join(map(str, point['times']))}]"]
    if "consistency_function" in point:
        out += [f"planner.consistency_function=[{','.join(point['consistency_function'])}]"]
        out += [f"planner.ode_steps={point['ode_steps']}"]
    return out


def folder(spec: str) -> str:
    """A folder name for a point (no commas: hydra would read a path holding one as a list)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", spec.replace(",", "-").replace("@", "_from_"))


def evaluate(spec: str, args) -> dict:
    """One point, from its cached ``results.json`` or a new ``examples/evaluate.py`` run."""
    point = parse_point(spec)
    run_dir = Path(args.work_dir) / folder(spec)
    out = run_dir / "results.json"
    if not (out.is_file() and _same_episodes(json.loads(out.read_text()), args)):
        cmd = [
            sys.executable,
            "examples/evaluate.py",
            f"checkpoint={args.checkpoint}",
            f"run_dir={run_dir}",
            *overrides(point),
            f"planner.guidance_scale={args.guidance_scale}",
            f"eval.episodes={args.episodes}",
            f"eval.seeds=[{args.seed}]",
            f"eval.num_envs={min(args.episodes, args.eval_envs)}",
            f"eval.max_episode_steps={args.max_episode_steps or 'null'}",
            f"num_threads={args.threads}",
            "logger=csv",
            "logger.progress=false",
            "eval.draw_plans=false",
            *args.eval_args,
        ]
        run_dir.mkdir(parents=True, exist_ok=True)
        run(cmd, run_dir.parent / f"{run_dir.name}.log")
    summary = json.loads(out.read_text())
    (r,) = summary["results"]
    return {
        "point": spec,
        **point,
        "guidance_scale": r["guidance_scale"],
        "episodes": r["episodes"],
        "seeds": r["seeds"],
        "normalized_score_mean": r["normalized_score_mean"],
        "normalized_score_stderr": r["normalized_score_std"] / r["episodes"] ** 0.5,
        # every episode's score, so that two points on the same resets can be paired later (the same seed, in order)
        "episode_scores": episodes_of(summary.get("task"), r)["episode_scores"],
        "network_calls_per_action": r["network_calls_per_action"],
        "ms_per_action_median": r["ms_per_action_median"],
        "num_envs": r["num_envs"],
        "eval_command": summary.get("command"),
    }


def _same_episodes(summary: dict, args) -> bool:
    (r,) = summary["results"]
    return (
        evaluated_with(summary, args.eval_args)
        and r["episodes"] == args.episodes
        and r["seeds"] == [args.seed]
        and abs(r["guidance_scale"] - args.guidance_scale) < 1e-9
    )


def first_level(p: dict) -> float:
    return p["times"][0] if p["method"] == "cp" else p["sigma_max"]


def series(p: dict) -> str:
    if p["method"] == "dd":
        return f"DD N = {p['num_steps']}"
    if "consistency_function" not in p:
        return f"CP N = {p['num_steps']} (student)"
    if set(p["consistency_function"]) == {"ode"} and p["ode_steps"] == 1:
        return f"teacher's denoiser, {p['num_steps']} step(s)"
    return f"CP N = {p['num_steps']}, {'/'.join(p['consistency_function'])} ({p['ode_steps']} Heun levels)"


def schedule(p: dict) -> str:
    if p["method"] == "dd":
        return f"Heun, {p['num_steps']} levels from {p['sigma_max']:g}"
    times = "t = " + ", ".join(f"{t:g}" for t in p["times"])
    return times if "consistency_function" not in p else f"{times} ({', '.join(p['consistency_function'])})"


def planner_name(p: dict) -> str:
    if p["method"] == "dd":
        return "DD (teacher)"
    if "consistency_function" not in p:
        return "CP (student)"
    if set(p["consistency_function"]) == {"ode"} and p["ode_steps"] == 1:
        return "teacher's guided denoiser per step"
    return f"CP, teacher's ODE ({p['ode_steps']} Heun levels) at the 'ode' steps"


def markdown(points: list[dict]) -> str:
    """The table of every point, in the order given."""
    lines = [
        "| planner | schedule | network calls | ms/action | score ± s.e. |",
        "| --- | --- | --- | --- | --- |",
    ]
    for p in points:
        lines.append(
            f"| {planner_name(p)} | {schedule(p)} | {p['network_calls_per_action']} | "
            f"{p['ms_per_action_median']:.0f} | {p['normalized_score_mean']:.1f} ± {p['normalized_score_stderr']:.1f} |"
        )
    episodes = sorted({p["episodes"] for p in points})
    seeds = sorted({s for p in points for s in p["seeds"]})
    w = sorted({p["guidance_scale"] for p in points})
    lines += [
        "",
        f"{'/'.join(map(str, episodes))} episodes of seed {','.join(map(str, seeds))} per point, w = "
        f"{','.join(f'{g:g}' for g in w)}; ms per batched call of {points[0]['num_envs']} environments.",
    ]
    return "\n".join(lines)


def plot(points: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[dict]] = {}
    for p in points:
        groups.setdefault(series(p), []).append(p)
    fig, ax = plt.subplots(figsize=(9.5, 4.5))
    for label, group in sorted(groups.items()):
        group = sorted(group, key=first_level)
        ax.errorbar(
            [first_level(p) for p in group],
            [p["normalized_score_mean"] for p in group],
            yerr=[p["normalized_score_stderr"] for p in group],
            marker="o",
            linestyle="none",  # points of one series may differ in their later times: no line between them
            capsize=3,
            label=label,
        )
    ax.set_xscale("log")
    levels = sorted({first_level(p) for p in points})
    ax.set_xticks(levels, [f"{t:g}" for t in levels], minor=False)
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("first noise level of the schedule (T = 80 is the paper's)")
    ax.set_ylabel("normalised score (± s.e.)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))  # outside: the points fill the axes
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="a distilled checkpoint (teacher and student)")
    parser.add_argument("--point", nargs="+", required=True, help="cp:TIMES[:FUNCTIONS:ODE_STEPS] or dd:N@SIGMA_MAX")
    parser.add_argument("--guidance-scale", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=1000, help="the evaluation seed (1000: the selection seed)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--eval-envs", type=int, default=50)
    parser.add_argument("--max-episode-steps", type=int, default=None, help="default: the task's")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--eval-args", nargs="*", default=[], help="extra hydra overrides of every evaluate.py call")
    parser.add_argument("--work-dir", default=str(ROOT / "runs" / "schedules"))
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "schedules.json"))
    parser.add_argument("--readme", default=None, help="rewrite this markdown file's table block (docs/results.md)")
    parser.add_argument("--block", default="schedules-table", help="the name in the block's markers")
    args = parser.parse_args(argv)
    for spec in args.point:
        parse_point(spec)  # every spec checked before the first hour of evaluation
    points = [evaluate(spec, args) for spec in args.point]
    out = Path(args.out)
    files = {"plot": str(out.with_suffix(".png"))}
    payload = header(
        "cpu",
        seeds=[args.seed],
        checkpoint=str(args.checkpoint),
        settings={
            "guidance_scale": args.guidance_scale,
            "episodes": args.episodes,
            "eval_envs": args.eval_envs,
            "eval_args": args.eval_args,
        },
        points=points,
        files=files,
    )
    write_json(out, payload)
    plot(points, Path(files["plot"]), f"{Path(args.checkpoint).name}, w = {args.guidance_scale}, seed {args.seed}")
    if args.readme:
        from report import rewrite_readme

        rewrite_readme(Path(args.readme), markdown(points), args.block)
    for p in points:
        print(
            f"{p['point']:36s} {p['network_calls_per_action']:3d} calls {p['ms_per_action_median']:7.1f} ms "
            f"{p['normalized_score_mean']:6.1f} ± {p['normalized_score_stderr']:4.1f}"
        )
    return payload


if __name__ == "__main__":
    main()
