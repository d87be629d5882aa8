"""The README's score table, rendered from ``benchmarks/results/scores.json`` (never typed by hand).

    python benchmarks/report.py                      # print the markdown table
    python benchmarks/report.py --readme docs/results.md   # rewrite the block between the scores-table markers
    python benchmarks/report.py --scores benchmarks/results/scores_long.json --block scores-long-table \
        --readme docs/results.md                               # the long preset's table, its own block
    python benchmarks/report.py --scores A.json B.json          # B's (task, training seed) runs replace A's
    python benchmarks/report.py --scores A.json --figure A.png  # also draw every seed's score per planner
    python benchmarks/report.py --scores A.json --breakdown 80  # also each seed's episodes: under 80, and the rest

Scores are the mean normalised score of the per-seed means; ``±`` is the standard deviation over all evaluation
episodes of all seeds pooled. Tasks trained on several seeds get a line of CP N=2 minus DD N=20 seed by seed, each
with its standard error over its episodes (paired episode by episode where the entries kept their
``episode_scores``). Where entries are marked ``calls_pick`` (``benchmarks/scores.py``: whichever of CP N=1 and 2
scored higher on the selection seed), a "CP ≤2 calls" column and its gap to DD N=20 stand beside. The paper's
numbers (D4RL v2 files, GPU, 150 planning seeds) stand beside ours for reference only: ours are measured on
D4RL-style data generated here on Gymnasium v5 and PointMaze.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from torchrl_cplan._io import atomic_write  # noqa: E402

from _common import paired_stderr  # noqa: E402
from scores import preset_of  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
START, END = "<!-- scores-table:start -->", "<!-- scores-table:end -->"


def markers(block: str = "scores-table") -> tuple[str, str]:
    """The start and end markers of a table block in a markdown file."""
    return f"<!-- {block}:start -->", f"<!-- {block}:end -->"


# The paper's Table 1 (DD, "Ours" = CP N = 2, BC) and Table 2 (Maze2D: Diffuser in the DD column, no BC given).
PAPER = {
    "hopper-medium-expert": {"dd": 111.8, "cp": 107.5, "bc": 52.5},
    "hopper-medium": {"dd": 79.3, "cp": 87.8, "bc": 52.9},
    "hopper-medium-replay": {"dd": 100.0, "cp": 97.8, "bc": 18.1},
    "walker2d-medium-expert": {"dd": 108.8, "cp": 109.8, "bc": 107.5},
    "halfcheetah-medium-expert": {"dd": 90.6, "cp": 94.0, "bc": 55.2},
    "pointmaze-umaze": {"dd": 113.9, "cp": 122.7, "bc": None},
}
COLUMNS = (
    ("decision_diffuser", 20, "DD N=20"),
    ("consistency", 1, "CP N=1"),
    ("consistency", 2, "CP N=2"),
    ("behaviour_cloning", None, "BC"),
)
# shown where a results file has it (benchmarks/scores.py --teacher-denoiser): the teacher's guided denoiser called at
# the student's w and times, the no-distillation baseline of two calls
TEACHER_DENOISER = ("teacher_denoiser", 2, "teacher's denoiser N=2")
# shown where a results file has it (benchmarks/scores.py's calls_pick): per training seed, whichever of CP N=1 and
# N=2 scored higher on the selection seed, the consistency planner at two network calls or fewer
CALLS_PICK = ("consistency", "≤2", "CP ≤2 calls")


def pooled(entries: list[dict]) -> tuple[float, float, int]:
    """(mean of the seed means, std over all episodes pooled, total episodes) of one cell's entries."""
    n = sum(e["episodes"] for e in entries)
    mean = sum(e["normalized_score_mean"] for e in entries) / len(entries)
    second = (
        sum(e["episodes"] * (e["normalized_score_std"] ** 2 + e["normalized_score_mean"] ** 2) for e in entries) / n
    )
    episode_mean = sum(e["episodes"] * e["normalized_score_mean"] for e in entries) / n
    return mean, math.sqrt(max(second - episode_mean**2, 0.0)), n


def cell(entries: list[dict], planner: str, steps) -> list[dict]:
    """The entries of one column: ``planner`` at ``steps`` (``None``: any; ``"≤2"``: the entries marked
    ``calls_pick``)."""
    if steps == CALLS_PICK[1]:
        return [e for e in entries if e["planner"] == planner and e.get("calls_pick")]
    return [e for e in entries if e["planner"] == planner and (steps is None or e["steps"] == steps)]


PAPER_SAMPLES = 200_000 * 512  # the paper's teacher: 2e5 steps at batch 512


def seed_gap(cp: list[dict], dd: list[dict]) -> tuple[float, float]:
    """CP N=2 minus DD N=20 of one training seed's cells, and its standard error: from the per-episode differences
    (their std / sqrt(episodes)) where each cell is one evaluation that kept its episodes (``episode_scores``) on the
    same evaluation seeds, so that episode i of both started from the same reset; else from the episodes as
    independent, sqrt(std_cp^2 / n_cp + std_dd^2 / n_dd)."""
    (m_cp, s_cp, n_cp), (m_dd, s_dd, n_dd) = pooled(cp), pooled(dd)
    if (
        len(cp) == len(dd) == 1
        and cp[0].get("eval_seeds") is not None
        and cp[0]["eval_seeds"] == dd[0].get("eval_seeds")
    ):
        se = paired_stderr(cp[0].get("episode_scores"), dd[0].get("episode_scores"))
        if se is not None:
            return m_cp - m_dd, se
    return m_cp - m_dd, math.sqrt(s_cp**2 / n_cp + s_dd**2 / n_dd)


def per_seed_gaps(rows: list[dict], cp_key=("consistency", 2)) -> dict[int, tuple[float, float]]:
    """CP N=2 (or the column ``cp_key``) minus DD N=20 and its standard error (:func:`seed_gap`) for every training
    seed that has both cells."""
    gaps = {}
    for seed in sorted({s for e in rows for s in e["seeds"]}):
        cp, dd = (cell([e for e in rows if e["seeds"] == [seed]], *key) for key in (cp_key, ("decision_diffuser", 20)))
        if cp and dd:
            gaps[seed] = seed_gap(cp, dd)
    return gaps


def gap_standard_error(rows: list[dict], cp_key=("consistency", 2)) -> float:
    """The standard error of CP N=2 (or the column ``cp_key``) minus DD N=20.

    With several training seeds, the mean of their gaps has two estimates of its error: the spread between the seeds
    (sample std / sqrt(seeds)) and the episodes' own noise (sqrt(sum of the seeds' squared errors) / seeds); with two
    or three seeds the first can fall far under the second by chance, so the larger is reported. With one seed, its
    error from its episodes (:func:`seed_gap`)."""
    gaps = per_seed_gaps(rows, cp_key)
    if len(gaps) >= 2:
        between = statistics.stdev(g for g, _ in gaps.values()) / math.sqrt(len(gaps))
        within = math.sqrt(sum(se**2 for _, se in gaps.values())) / len(gaps)
        return max(between, within)
    if gaps:
        return next(iter(gaps.values()))[1]
    return seed_gap(*(cell(rows, *key) for key in (cp_key, ("decision_diffuser", 20))))[1]


def samples_share(rows: list[dict]) -> str:
    """The teacher's training samples (steps x batch) as a share of the paper's, per distinct teacher."""
    # Entries written before teacher_batch_size was recorded all ran the cpu preset (batch 256).
    shares = sorted(
        {
            e["teacher_steps"] * e.get("teacher_batch_size", 256) / PAPER_SAMPLES
            for e in rows
            if e.get("teacher_steps") is not None
        }
    )
    return ",".join(f"{100 * x:.1f}%" for x in shares) or "–"


def seed_gaps(entries: list[dict], tasks: list[str]) -> list[str]:
    """One line per task trained on several seeds and CP column (N=2, and the pick at two calls or fewer where
    marked): CP minus DD N=20 seed by seed, then over the seeds."""
    lines = []
    for task in tasks:
        for key, short in ((("consistency", 2), "CP2"), (CALLS_PICK[:2], "CP≤2")):
            gaps = per_seed_gaps([e for e in entries if e["task"] == task], key)
            if len(gaps) < 2:
                continue
            values = [g for g, _ in gaps.values()]
            per_seed = ", ".join(f"seed {s} {g:+.1f} ± {se:.1f}" for s, (g, se) in gaps.items())
            lines.append(
                f"\n{task}, {short} − DD20 per training seed (± s.e. over its episodes): {per_seed}; "
                f"over the {len(values)} seeds "
                f"{statistics.mean(values):+.1f} ± {statistics.stdev(values):.1f} (sample std)"
            )
    return lines


def table(payload: dict) -> str:
    """The markdown table: one row per task, ours then the paper's, and CP N=2 minus DD N=20 and minus BC."""
    entries = payload["entries"]
    tasks = [t for t in PAPER if any(e["task"] == t for e in entries)]
    tasks += sorted({e["task"] for e in entries} - set(tasks))
    columns = list(COLUMNS)
    if any(e["planner"] == TEACHER_DENOISER[0] for e in entries):
        columns.insert(3, TEACHER_DENOISER)
    picks = any(e.get("calls_pick") for e in entries)
    if picks:
        columns.insert(3, CALLS_PICK)
    timed = {("decision_diffuser", 20): "DD20", ("consistency", 2): "CP2", TEACHER_DENOISER[:2]: "denoiser2"}
    timed = {key: short for key, short in timed.items() if key in {c[:2] for c in columns}}
    head = [
        "task",
        "seeds",
        "teacher / student steps",
        "teacher samples / paper's",
        "w DD20 / CP2",
        *(c[2] for c in columns),
        "CP2 − DD20 ± s.e.",
        *(["CP≤2 − DD20 ± s.e."] if picks else []),
        "CP2 − BC",
        "ms/action " + " / ".join(timed.values()),
        "paper DD / CP / BC",
    ]
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
    for task in tasks:
        rows = [e for e in entries if e["task"] == task]
        seeds = sorted({s for e in rows for s in e["seeds"]})
        teacher = sorted({e["teacher_steps"] for e in rows if e.get("teacher_steps") is not None})
        student = sorted(
            {e["distill_steps"] for e in rows if e["planner"] == "consistency" and e.get("distill_steps") is not None}
        )
        values, means = [], {}
        for planner, steps, _ in columns:
            found = sorted(cell(rows, planner, steps), key=lambda e: e["seeds"])
            if not found:
                values.append("–")
                continue
            mean, std, n = pooled(found)
            means[(planner, steps)] = mean
            which = ""
            if steps == CALLS_PICK[1]:  # the N picked per seed, and the seeds where not every seed has a pick
                picked = sorted({s for e in found for s in e["seeds"]})
                which = f" (N={','.join(str(e['steps']) for e in found)}"
                which += ")" if picked == seeds else f"; seeds {','.join(map(str, picked))})"
            values.append(f"{mean:.1f} ± {std:.1f}{which}")
        pairs = [(("consistency", 2), ("decision_diffuser", 20))]
        pairs += [(CALLS_PICK[:2], ("decision_diffuser", 20))] if picks else []
        pairs += [(("consistency", 2), ("behaviour_cloning", None))]
        gaps = []
        for cp, other in pairs:
            if not {cp, other} <= set(means):
                gaps.append("–")
                continue
            if other[0] == "decision_diffuser":  # over the training seeds that have both (the mean of their gaps)
                by_seed = [g for g, _ in per_seed_gaps(rows, cp).values()]
                gap = statistics.mean(by_seed) if by_seed else means[cp] - means[other]
                gaps.append(f"{gap:+.1f} ± {gap_standard_error(rows, cp):.1f}")
            else:
                gaps.append(f"{means[cp] - means[other]:+.1f}")
        w = [
            ",".join(f"{g:g}" for g in sorted({e["guidance_scale"] for e in cell(rows, p, n) if "guidance_scale" in e}))
            or "–"
            for p, n in (("decision_diffuser", 20), ("consistency", 2))
        ]
        starts = sorted({e["sigma_max"] for e in cell(rows, "decision_diffuser", 20) if e.get("sigma_max")})
        if starts:  # Decision Diffuser from a level under T (benchmarks/scores.py --dd-sigma-max)
            w[0] += " (from " + "; ".join(f"{s:g}" for s in starts) + ")"
        w = " / ".join(w)
        picked = sorted({tuple(e["times"]) for e in cell(rows, "consistency", 2) if e.get("times")})
        if picked:  # explicit consistency times (benchmarks/scores.py --cp-times): the default is 80, 2.24
            w += " (t = " + "; ".join(", ".join(f"{t:g}" for t in times) for times in picked) + ")"
        ms = [cell(rows, p, n) for p, n in timed]
        ms = " / ".join(f"{sorted(e['ms_per_action'] for e in m)[len(m) // 2]:.0f}" if m else "–" for m in ms)
        paper = PAPER.get(task, {})
        ref = " / ".join("–" if paper.get(k) is None else f"{paper[k]:.1f}" for k in ("dd", "cp", "bc"))
        steps = f"{','.join(map(str, teacher)) or '–'} / {','.join(map(str, student)) or '–'}"
        lines.append(
            "| "
            + " | ".join([task, ",".join(map(str, seeds)), steps, samples_share(rows), w, *values, *gaps, ms, ref])
            + " |"
        )
    episodes = sorted({e["episodes"] for e in entries})
    presets = sorted({preset_of(e) for e in entries})
    lines.extend(seed_gaps(entries, tasks))
    lines.append("")
    lines.append(
        f"Measured on D4RL-style data generated here (Gymnasium v5 MuJoCo, PointMaze), "
        f"{'/'.join(presets)} preset, "
        f"{'/'.join(map(str, episodes))} evaluation episodes per seed, date {payload.get('date', '?')}; "
        "the paper's columns are its Tables 1 and 2 (D4RL v2 files; for PointMaze U-Maze its Maze2D "
        "U-Maze row with Diffuser in the DD column) and are not the same measurement."
    )
    return "\n".join(lines)


FIGURE_COLUMNS = (COLUMNS[0], COLUMNS[2], CALLS_PICK, COLUMNS[1], TEACHER_DENOISER, COLUMNS[3])


def seed_points(rows: list[dict]) -> dict[str, list[tuple[int, float, float]]]:
    """Per column label, every single-seed entry of one task as (training seed, mean, s.e. = std / sqrt(episodes)),
    in seed order; columns without entries are left out."""
    points = {}
    for planner, steps, label in FIGURE_COLUMNS:
        found = sorted((e for e in cell(rows, planner, steps) if len(e["seeds"]) == 1), key=lambda e: e["seeds"])
        if found:
            points[label] = [
                (e["seeds"][0], e["normalized_score_mean"], e["normalized_score_std"] / math.sqrt(e["episodes"]))
                for e in found
            ]
    return points


def figure(payload: dict, path: Path) -> None:
    """Every training seed's score per planner (:func:`seed_points`), one panel per task, so that the seed-to-seed
    spread and each seed's noise are seen together; dashed lines are each planner's mean over the seeds. Written
    atomically (a temporary file, then a rename)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entries = payload["entries"]
    tasks = [t for t in PAPER if any(e["task"] == t for e in entries)]
    tasks += sorted({e["task"] for e in entries} - set(tasks))
    fig, axes = plt.subplots(1, len(tasks), figsize=(2.6 + 3.6 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        rows = [e for e in entries if e["task"] == task]
        seeds = sorted({s for e in rows for s in e["seeds"]})
        points = seed_points(rows)
        width = 0.8 / max(len(points), 1)
        for k, (label, found) in enumerate(points.items()):
            seed, mean, se = zip(*found)
            x = [seeds.index(s) - 0.4 + (k + 0.5) * width for s in seed]
            bars = ax.errorbar(x, mean, yerr=se, fmt="o", ms=4, capsize=2, label=label)
            ax.axhline(statistics.mean(mean), color=bars[0].get_color(), ls="--", lw=0.8, alpha=0.6)
        ax.set_xticks(range(len(seeds)), [f"seed {s}" for s in seeds])
        ax.set(title=task, ylabel="normalised score (mean ± s.e.)")
        ax.grid(True, axis="y", alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    episodes = "/".join(map(str, sorted({e["episodes"] for e in entries})))
    fig.suptitle(f"{episodes} episodes per planner and training seed; D4RL-style data generated here", fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, dpi=120, format=path.suffix.lstrip(".") or "png"), binary=True)
    plt.close(fig)


def split(scores: list[float], threshold: float) -> dict:
    """How episodes split at ``threshold``: the count under it (the falls and stalls), the mean and s.e. of the others
    (the pace of the episodes that ran), and the median."""
    others = [x for x in scores if x >= threshold]
    se = statistics.stdev(others) / math.sqrt(len(others)) if len(others) > 1 else None
    return {
        "threshold": threshold,
        "episodes": len(scores),
        "under": len(scores) - len(others),
        "others_mean": statistics.fmean(others) if others else None,
        "others_se": se,
        "median": statistics.median(scores),
    }


def breakdown(payload: dict, threshold: float) -> str:
    """Where a mean comes from, as a markdown table: per task, training seed and planner (single-seed entries that
    kept their ``episode_scores``), the median episode, the episodes scoring under ``threshold`` (the falls and
    stalls) and the mean of the others (the pace of the episodes that ran)."""
    lines = [
        f"| task | training seed | planner | mean | median | episodes under {threshold:g} | mean of the others |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for task in sorted({e["task"] for e in payload["entries"]}):
        rows = [e for e in payload["entries"] if e["task"] == task and e.get("episode_scores")]
        for seed in sorted({e["seeds"][0] for e in rows if len(e["seeds"]) == 1}):
            for planner, steps, label in (COLUMNS[0], COLUMNS[2], COLUMNS[1], TEACHER_DENOISER, COLUMNS[3]):
                for entry in cell([e for e in rows if e["seeds"] == [seed]], planner, steps):
                    scores = entry["episode_scores"]
                    part = split(scores, threshold)
                    rest = part["others_mean"]
                    lines.append(
                        f"| {task} | {seed} | {label} | {statistics.mean(scores):.1f} | "
                        f"{part['median']:.1f} | {part['under']} / {len(scores)} | "
                        f"{'-' if rest is None else f'{rest:.1f}'} |"
                    )
    return "\n".join(lines)


def merge(payloads: list[dict]) -> dict:
    """One payload of several results files: a later file's entries replace an earlier one's of the same task and
    training seeds (a seed trained again, e.g. to its plateau); the date is the latest file's."""
    entries = []
    for payload in payloads:
        runs = {(e["task"], tuple(e["seeds"])) for e in payload["entries"]}
        entries = [e for e in entries if (e["task"], tuple(e["seeds"])) not in runs] + payload["entries"]
    return {**payloads[-1], "entries": entries}


def rewrite_readme(readme: Path, text: str, block: str = "scores-table") -> None:
    """Replace the block between the markers, atomically (a temporary file, then a rename)."""
    start, end = markers(block)
    body = readme.read_text()
    if start not in body or end not in body or body.index(start) > body.index(end):
        raise ValueError(f"{readme} has no {start} ... {end} block to rewrite")
    new = body[: body.index(start) + len(start)] + "\n" + text + "\n" + body[body.index(end) :]
    atomic_write(readme, lambda f: f.write(new))


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--scores",
        nargs="+",
        default=[str(ROOT / "benchmarks" / "results" / "scores.json")],
        help="results files of benchmarks/scores.py; with several, a later file's (task, seed) runs replace an "
        "earlier one's",
    )
    parser.add_argument("--readme", default=None, help="rewrite this markdown file's table block (docs/results.md)")
    parser.add_argument("--block", default="scores-table", help="the name in the block's markers")
    parser.add_argument("--figure", default=None, help="also draw every training seed's score per planner here (.png)")
    parser.add_argument(
        "--breakdown",
        type=float,
        default=None,
        metavar="SCORE",
        help="also each training seed's episodes per planner: median, how many score under SCORE, the others' mean "
        "(printed, or with --readme its block '<block>-episodes')",
    )
    args = parser.parse_args(argv)
    payloads = []
    for path in map(Path, args.scores):
        if not path.is_file():
            raise FileNotFoundError(f"{path} does not exist: run benchmarks/scores.py first")
        payloads.append(json.loads(path.read_text()))
    merged = merge(payloads)
    text = table(merged)
    if args.figure:
        figure(merged, Path(args.figure))
    episodes = None if args.breakdown is None else breakdown(merged, args.breakdown)
    if args.readme:
        rewrite_readme(Path(args.readme), text, args.block)
        if episodes is not None:
            rewrite_readme(Path(args.readme), episodes, f"{args.block}-episodes")
    else:
        print(text if episodes is None else f"{text}\n\n{episodes}")
    return text


if __name__ == "__main__":
    main()
