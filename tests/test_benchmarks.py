"""The benchmark scripts run and write results files with the fields the README quotes (tiny settings)."""

import json
import math
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_latency_script_writes_its_fields(tmp_path):
    out = tmp_path / "latency.json"
    subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "latency.py"),
            "--networks",
            "cpu",
            "--batches",
            "1",
            "--dd-steps",
            "1",
            "20",
            "--cp-steps",
            "1",
            "2",
            "--min-calls",
            "2",
            "--min-seconds",
            "0",
            "--threads",
            "1",
            # compiled rows beside the eager ones; aot_eager traces them (dynamo + AOTAutograd) without a C++ build
            "--compile",
            "--compile-backend",
            "aot_eager",
            "--out",
            str(out),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    result = json.loads(out.read_text())
    assert {"command", "date", "machine", "versions", "seeds"} <= set(result)
    for entry in result["entries"]:
        assert {"planner", "steps", "batch", "network", "variant", "ms_per_action", "forward_ms"} <= set(entry)
        assert entry["ms_per_action"] > 0
        assert ("compile_s" in entry) == (entry["variant"] == "compiled")
    runs = {("dd", 1), ("dd", 20), ("cp", 1), ("cp", 2)}
    for variant in ("eager", "compiled"):  # both planners, every N, in each variant (no export by default)
        assert {(e["planner"], e["steps"]) for e in result["entries"] if e["variant"] == variant} == runs
    assert {e["variant"] for e in result["entries"]} == {"eager", "compiled"}
    # the compiled plain forwards are the compiled rows' limit, their first-call compile time recorded
    forwards = {f["variant"]: f for f in result["forwards"]}
    assert forwards["compiled"]["compile_s"] > 0 and forwards["eager"]["compile_s"] is None
    compiled = [e for e in result["entries"] if e["variant"] == "compiled"]
    assert all(e["forward_ms"] == forwards["compiled"]["forward_ms"] for e in compiled)
    assert result["speedup_cp2_vs_dd20"]["cpu/batch1"] > 1
    assert result["speedup_cp2_vs_dd20_compiled"]["cpu/batch1"] > 1
    assert result["cp2_over_limit"]["cpu/batch1"] > 0 and result["cp2_over_limit_compiled"]["cpu/batch1"] > 0
    assert out.with_suffix(".png").exists()


def _load(name):
    import importlib.util

    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _payload():
    import numpy as np

    rng = np.random.default_rng(0)
    episodes, entries = {}, []
    for seed in (0, 1):
        for planner, steps, ms in (
            ("decision_diffuser", 20, 120.0),
            ("consistency", 1, 8.0),
            ("consistency", 2, 12.0),
            ("behaviour_cloning", None, None),
        ):
            scores = rng.normal(50 + 10 * seed + (steps or 0), 5, size=20)
            episodes.setdefault((planner, steps), []).append(scores)
            entries.append(
                {
                    "task": "hopper-medium-expert",
                    "planner": planner,
                    "steps": steps,
                    "seeds": [seed],
                    "normalized_score_mean": float(scores.mean()),
                    "normalized_score_std": float(scores.std()),
                    "episodes": 20,
                    "ms_per_action": ms,
                    "teacher_steps": 9000,
                    "distill_steps": 6000 if planner == "consistency" else None,
                    "score_vs_teacher_steps": [
                        {"step": 3000, "normalized_score_mean": 30.0, "normalized_score_std": 4.0, "episodes": 5},
                        {"step": 6000, "normalized_score_mean": 45.0, "normalized_score_std": 3.0, "episodes": 5},
                    ],
                }
            )
    return {"date": "2026-12-13", "entries": entries}, episodes


def test_report_pools_seeds_exactly():
    import numpy as np

    report = _load("report")
    payload, episodes = _payload()
    for (planner, steps), arrays in episodes.items():
        mean, std, n = report.pooled(report.cell(payload["entries"], planner, steps))
        assert n == 40
        assert mean == pytest.approx(np.mean([a.mean() for a in arrays]))
        assert std == pytest.approx(np.concatenate(arrays).std())
    text = report.table(payload)
    row = next(line for line in text.splitlines() if line.startswith("| hopper-medium-expert"))
    cp2, dd20, bc = (
        np.mean([a.mean() for a in episodes[k]])
        for k in (("consistency", 2), ("decision_diffuser", 20), ("behaviour_cloning", None))
    )
    gaps = [np.mean(episodes[("consistency", 2)][s]) - np.mean(episodes[("decision_diffuser", 20)][s]) for s in (0, 1)]
    ses = [  # no episode_scores kept: each seed's gap has the independent episodes' standard error
        np.sqrt(episodes[("consistency", 2)][s].var() / 20 + episodes[("decision_diffuser", 20)][s].var() / 20)
        for s in (0, 1)
    ]
    # two training seeds: the larger of the spread over the seeds' gaps and the episodes' own noise
    se = max(np.std(gaps, ddof=1) / np.sqrt(2), np.sqrt(ses[0] ** 2 + ses[1] ** 2) / 2)
    assert f"| {cp2 - dd20:+.1f} ± {se:.1f} | {cp2 - bc:+.1f} |" in row
    assert "| 0,1 | 9000 / 6000 | 2.2% |" in row and "111.8 / 107.5 / 52.5" in row  # 9000 x 256 / (2e5 x 512)
    assert "D4RL-style" in text
    assert (
        f"hopper-medium-expert, CP2 − DD20 per training seed (± s.e. over its episodes): seed 0 {gaps[0]:+.1f} ± "
        f"{ses[0]:.1f}, seed 1 {gaps[1]:+.1f} ± {ses[1]:.1f}; over the 2 seeds {np.mean(gaps):+.1f} ± "
        f"{np.std(gaps, ddof=1):.1f}"
    ) in text
    one_seed = [e for e in payload["entries"] if e["seeds"] == [0]]  # one seed: the episodes' standard error
    assert report.gap_standard_error(one_seed) == pytest.approx(ses[0])


def test_report_gap_error_over_seeds_is_the_larger_estimate():
    """Seeds whose gaps agree by chance keep their episodes' noise; seeds that disagree report their spread."""
    report = _load("report")

    def gaps(values, se):
        return {seed: (g, se) for seed, g in enumerate(values)}

    for values, se, expected in (
        ([-1.0, -1.2], 6.0, math.sqrt(2 * 6.0**2) / 2),  # close gaps, noisy episodes: the episodes' noise
        ([-10.0, 10.0], 1.0, statistics.stdev([-10.0, 10.0]) / math.sqrt(2)),  # far apart: the spread
    ):
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(report, "per_seed_gaps", lambda rows, key=None, g=gaps(values, se): g)
            assert report.gap_standard_error([]) == pytest.approx(expected)


def test_report_pairs_episodes_kept_on_the_same_seeds():
    """Kept episodes on the same evaluation seeds: the gap's standard error is the per-episode differences' (far
    below the independent one when the planners' episodes move together); other seeds or counts: independent."""
    import numpy as np

    report = _load("report")
    rng = np.random.default_rng(1)
    start = rng.normal(80, 20, size=30)  # what each reset makes of an episode, shared by both planners
    dd, cp = start + rng.normal(0, 2, size=30), start + 1.0 + rng.normal(0, 2, size=30)

    def entry(planner, steps, scores, eval_seeds):
        return {
            "task": "hopper-medium-expert",
            "planner": planner,
            "steps": steps,
            "seeds": [0],
            "normalized_score_mean": float(scores.mean()),
            "normalized_score_std": float(scores.std()),
            "episodes": len(scores),
            "episode_scores": scores.tolist(),
            "eval_seeds": eval_seeds,
        }

    rows = [entry("consistency", 2, cp, [0]), entry("decision_diffuser", 20, dd, [0])]
    gap, se = report.seed_gap(rows[:1], rows[1:])
    assert gap == pytest.approx(cp.mean() - dd.mean())
    assert se == pytest.approx((cp - dd).std() / np.sqrt(30))
    independent = np.sqrt(cp.var() / 30 + dd.var() / 30)
    assert se < independent / 3 and report.gap_standard_error(rows) == pytest.approx(se)
    other_seed = [rows[0], entry("decision_diffuser", 20, dd, [1])]
    assert report.seed_gap(other_seed[:1], other_seed[1:])[1] == pytest.approx(independent)
    fewer = [rows[0], entry("decision_diffuser", 20, dd[:20], [0])]
    assert report.seed_gap(fewer[:1], fewer[1:])[1] == pytest.approx(np.sqrt(cp.var() / 30 + dd[:20].var() / 20))


def test_report_names_explicit_consistency_times():
    report = _load("report")
    payload, _ = _payload()
    row = lambda: next(line for line in report.table(payload).splitlines() if line.startswith("| hopper"))  # noqa: E731
    assert "(t = " not in row()
    for e in payload["entries"]:
        e["guidance_scale"] = 3.0
        if e["planner"] == "consistency" and e["steps"] == 2:
            e["times"] = [5.0, 0.63]
    assert "| 3 / 3 (t = 5, 0.63) |" in row()
    for e in payload["entries"]:  # Decision Diffuser from a level under T (scores.py --dd-sigma-max)
        if e["planner"] == "decision_diffuser" and e["steps"] == 20:
            e["sigma_max"] = 2.5
    assert "| 3 (from 2.5) / 3 (t = 5, 0.63) |" in row()


def test_report_adds_the_teacher_denoiser_column_only_where_measured():
    report = _load("report")
    payload, _ = _payload()
    head = lambda: report.table(payload).splitlines()[0]  # noqa: E731
    assert "denoiser" not in head() and head().endswith("| ms/action DD20 / CP2 | paper DD / CP / BC |")
    base = next(e for e in payload["entries"] if e["planner"] == "consistency" and e["steps"] == 2)
    payload["entries"].append({**base, "planner": "teacher_denoiser", "normalized_score_mean": 77.7, "episodes": 20})
    payload["entries"][-1].update(normalized_score_std=0.0, ms_per_action=58.0, distill_steps=None)
    lines = report.table(payload).splitlines()
    assert "| CP N=2 | teacher's denoiser N=2 | BC |" in lines[0] and "| ms/action DD20 / CP2 / denoiser2 |" in lines[0]
    row = next(line for line in lines if line.startswith("| hopper"))
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert cells[lines[0].split("|")[1:-1].index(" teacher's denoiser N=2 ")].startswith("77.7 ± ")
    assert cells[-2].endswith(" / 58")


def test_report_adds_the_pick_at_two_calls_or_fewer_where_marked():
    """Per training seed the CP entry marked calls_pick (N = 1 on seed 0, N = 2 on seed 1 here): its column pools
    them, its gap to DD N=20 is over the seeds' gaps, and each seed's gap has a line."""
    import numpy as np

    report = _load("report")
    payload, episodes = _payload()
    assert "CP ≤2" not in report.table(payload)  # nothing marked: no column
    for e in payload["entries"]:
        if e["planner"] == "consistency" and (e["seeds"], e["steps"]) in (([0], 1), ([1], 2)):
            e["calls_pick"] = True
    lines = report.table(payload).splitlines()
    head = [c.strip() for c in lines[0].split("|")[1:-1]]
    assert head.index("CP ≤2 calls") == head.index("CP N=2") + 1 and "CP≤2 − DD20 ± s.e." in head
    cells = [c.strip() for c in next(line for line in lines if line.startswith("| hopper")).split("|")[1:-1]]
    picked = [episodes[("consistency", 1)][0], episodes[("consistency", 2)][1]]
    pick = np.mean([a.mean() for a in picked])
    assert cells[head.index("CP ≤2 calls")] == f"{pick:.1f} ± {np.concatenate(picked).std():.1f} (N=1,2)"
    dd = [episodes[("decision_diffuser", 20)][s].mean() for s in (0, 1)]
    gaps = [picked[s].mean() - dd[s] for s in (0, 1)]
    ses = [np.sqrt(picked[s].var() / 20 + episodes[("decision_diffuser", 20)][s].var() / 20) for s in (0, 1)]
    se = max(np.std(gaps, ddof=1) / np.sqrt(2), np.sqrt(ses[0] ** 2 + ses[1] ** 2) / 2)
    assert cells[head.index("CP≤2 − DD20 ± s.e.")] == f"{pick - np.mean(dd):+.1f} ± {se:.1f}"
    assert any(line.startswith("hopper-medium-expert, CP≤2 − DD20 per training seed") for line in lines)
    assert any(line.startswith("hopper-medium-expert, CP2 − DD20 per training seed") for line in lines)
    for e in payload["entries"]:
        if e["seeds"] == [1]:
            e.pop("calls_pick", None)
    row = next(line for line in report.table(payload).splitlines() if line.startswith("| hopper"))
    assert f"| {picked[0].mean():.1f} ± {picked[0].std():.1f} (N=1; seeds 0) |" in row  # seed 1 has no pick
    assert f"| {gaps[0]:+.1f} ± " in row  # the gap over the seeds with both: seed 0's, not against both seeds' DD


def test_report_merges_files_a_later_seed_run_replacing_the_earlier(tmp_path):
    report = _load("report")
    old, _ = _payload()
    retrained = [{**e, "teacher_steps": 30000} for e in old["entries"] if e["seeds"] == [1]]
    new = {"date": "2026-12-21", "entries": retrained}
    for e in new["entries"]:
        e["normalized_score_mean"] += 100.0
    merged = report.merge([old, new])
    assert merged["date"] == "2026-12-21" and len(merged["entries"]) == len(old["entries"])
    assert [e for e in merged["entries"] if e["seeds"] == [0]] == [e for e in old["entries"] if e["seeds"] == [0]]
    assert all(e["teacher_steps"] == 30000 for e in merged["entries"] if e["seeds"] == [1])
    paths = [tmp_path / "old.json", tmp_path / "new.json"]
    for path, payload in zip(paths, (old, new)):
        path.write_text(json.dumps(payload))
    text = report.main(["--scores", *map(str, paths)])
    assert text == report.table(merged) and "| 0,1 | 9000,30000 / 6000 | 2.2%,7.5% |" in text
    with pytest.raises(FileNotFoundError, match="missing.json"):
        report.main(["--scores", str(paths[0]), str(tmp_path / "missing.json")])


def test_report_rewrites_only_its_block(tmp_path):
    report = _load("report")
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\nbefore\n{report.START}\nold table\n{report.END}\nafter\n")
    report.rewrite_readme(readme, "new table")
    assert readme.read_text() == f"# title\nbefore\n{report.START}\nnew table\n{report.END}\nafter\n"
    readme.write_text("no markers\n")
    with pytest.raises(ValueError, match="scores-table"):
        report.rewrite_readme(readme, "x")
    assert readme.read_text() == "no markers\n"


def test_score_against_steps_plot(tmp_path):
    scores = _load("scores")
    payload, _ = _payload()
    scores.plot_score_vs_steps(payload, "hopper-medium-expert", tmp_path / "fig.png")
    assert (tmp_path / "fig.png").stat().st_size > 0
    scores.plot_score_vs_steps(payload, "walker2d-medium-expert", tmp_path / "none.png")  # no entries: no figure
    assert not (tmp_path / "none.png").exists()
    scores.plot_training_curves(payload, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 0
    out = tmp_path / "results" / "scores.json"
    with pytest.raises(FileNotFoundError, match="scores.json"):
        scores.main(["--replot", "--out", str(out)])
    out.parent.mkdir()
    out.write_text(json.dumps(payload))
    scores.main(["--replot", "--out", str(out)])  # redraws, trains nothing
    assert {p.name for p in out.parent.iterdir()} == {
        "scores.json",
        "scores_vs_steps.png",
        "scores_vs_training_steps.png",
    }


def test_scores_pipeline_tiny_and_resumes(tmp_path):
    """Every stage of benchmarks/scores.py on a tiny PointMaze run; a second run redoes nothing. (Two teacher chunks,
    one student chunk and the explicit times only: each evaluation is a process of its own, and the chunking is
    tested on its own in test_train_in_chunks_stops_on_plateau.)"""
    out, work = tmp_path / "scores.json", tmp_path / "work"
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "scores.py"),
        "--tasks",
        "pointmaze-umaze",
        "--seeds",
        "0",
        "--data-steps",
        "3000",
        "--teacher-steps",
        "4",
        "--eval-every",
        "2",
        "--distill-steps",
        "4",
        "--distill-eval-every",
        "4",
        "--episodes",
        "2",
        "--curve-episodes",
        "1",
        "--max-episode-steps",
        "5",
        "--student-curve-episodes",
        "2",
        "--threads",
        "1",
        "--figure-task",
        "pointmaze-umaze",
        "--figure-cp-steps",
        "1",
        "2",
        "3",
        "--figure-dd-steps",
        "2",
        "--datasets-root",
        str(tmp_path / "datasets"),
        "--work-dir",
        str(work),
        "--out",
        str(out),
        "--teacher-args",
        "replay_buffer.batch_size=8",
        "network.dim=8",
        "--distill-args",
        "replay_buffer.batch_size=8",
        "--cp-guidance-scales",
        "0.5",
        "1.0",
        "--guidance-episodes",
        "1",
        "--cp-guidance-episodes",
        "2",
        "--cp-times",
        "5,0.63",
        "--no-cp-default-times",
        "--teacher-denoiser",
        "--student-curve-times",
        "5,0.63",
        "--curve-sigma-max",
        "2.5",
    ]
    subprocess.run(cmd, check=True, capture_output=True, timeout=600, cwd=ROOT)
    result = json.loads(out.read_text())
    assert {"command", "date", "machine", "versions", "seeds", "settings", "entries"} <= set(result)
    assert "in_progress" not in result  # the run's finished stages went with its entries
    assert result["settings"]["distill_eval_every"] == 4 and result["settings"]["curve_seed"] == 1000
    assert result["settings"]["student_curve_times"] == [5.0, 0.63] and result["settings"]["curve_sigma_max"] == 2.5
    assert (work / "pointmaze-umaze" / "seed0" / "curve_step2_from2.5" / "results.json").is_file()
    assert result["settings"]["distill_args"] == ["replay_buffer.batch_size=8"]
    assert result["settings"]["distill_distance"] == "pseudo_huber"
    got = {(e["planner"], e["steps"]) for e in result["entries"]}
    assert got == {
        ("decision_diffuser", 2),
        ("consistency", 1),
        ("consistency", 2),
        ("consistency", 3),
        ("teacher_denoiser", 2),
        ("behaviour_cloning", None),
    }
    for e in result["entries"]:
        assert {
            "task",
            "planner",
            "steps",
            "normalized_score_mean",
            "normalized_score_std",
            "episodes",
            "seeds",
            "ms_per_action",
            "command",
        } <= set(e)
        assert e["episodes"] == 2 and e["seeds"] == [0]
        # every episode kept (for pairing the planners' episodes later), its mean the entry's
        assert len(e["episode_scores"]) == 2 and e["eval_seeds"] == [0]
        assert sum(e["episode_scores"]) / 2 == pytest.approx(e["normalized_score_mean"], abs=1e-3)
        assert [c["step"] for c in e["score_vs_teacher_steps"]] == [2, 4]
        assert [c["step"] for c in e["score_vs_distill_steps"]] == [4]
        assert [c["times"] for c in e["score_vs_distill_steps"]] == [[5.0, 0.63]]  # --student-curve-times
        assert [c["sigma_max"] for c in e["score_vs_teacher_steps"]] == [2.5, 2.5]  # --curve-sigma-max
        assert all(c["eval_seed"] == 1000 for c in e["score_vs_teacher_steps"] + e["score_vs_distill_steps"])
        assert [c["episodes"] for c in e["score_vs_teacher_steps"] + e["score_vs_distill_steps"]] == [1, 1, 2]
        for c in e["score_vs_teacher_steps"] + e["score_vs_distill_steps"]:  # each chunk's episodes, for a split
            assert len(c["episode_scores"]) == c["episodes"] and c["eval_seeds"] == [1000]
            assert sum(c["episode_scores"]) / c["episodes"] == pytest.approx(c["normalized_score_mean"], abs=1e-3)
        assert e["settings"] == result["settings"]
    cp = [e for e in result["entries"] if e["planner"] == "consistency"]
    dd = [e for e in result["entries"] if e["planner"] == "decision_diffuser"]
    for e in cp:  # w and the times picked together on the curve seed, two episodes each, the table's rows at the pick
        # (N = 1 on its own, from the first time of each schedule; N = 3 from N = 2's pick)
        n = 1 if e["steps"] == 1 else 2
        assert [p["guidance_scale"] for p in e["guidance_selection"]] == [0.5, 1.0]
        assert [p["times"] for p in e["guidance_selection"]] == [[5.0, 0.63][:n]] * 2
        assert all(p["steps"] == n for p in e["guidance_selection"])
        assert all(p["eval_seed"] == 1000 and p["episodes"] == 2 for p in e["guidance_selection"])
        best = max(e["guidance_selection"], key=lambda p: p["normalized_score_mean"])
        assert e["guidance_scale"] == best["guidance_scale"]
        if e["steps"] < 3:  # N = 2 at the picked times, N = 1 from its picked first time
            assert e["times"] == best["times"]
        else:  # any other N on the Karras grid from the first of them
            assert "times" not in e and e["sigma_max"] == best["times"][0]
        assert len(e["consistency_times"]) == e["steps"] and e["consistency_times"][0] == best["times"][0]
    # the pick at two calls or fewer: the N whose selection scored higher on the curve seed (a tie: N = 1)
    (pick,) = [e for e in cp if e.get("calls_pick")]
    best = {e["steps"]: max(p["normalized_score_mean"] for p in e["guidance_selection"]) for e in cp if e["steps"] < 3}
    assert pick["steps"] == (1 if best[1] >= best[2] else 2)
    assert result["settings"]["cp_times"] == [[5.0, 0.63]] and result["settings"]["teacher_denoiser"]
    (denoiser,) = [e for e in result["entries"] if e["planner"] == "teacher_denoiser"]  # at the student's pick
    cp2 = next(e for e in cp if e["steps"] == 2)
    assert (denoiser["guidance_scale"], denoiser.get("times")) == (cp2["guidance_scale"], cp2.get("times"))
    assert denoiser["distill_steps"] is None and "calls_pick" not in denoiser
    (point,) = denoiser["guidance_selection"]  # scored once on the curve seed, at the pick, beside the student's points
    assert (point["guidance_scale"], point["times"], point["eval_seed"]) == (cp2["guidance_scale"], cp2["times"], 1000)
    assert dd[0]["guidance_selection"] == [] and dd[0]["guidance_scale"] == 1.0
    run_dir = work / "pointmaze-umaze" / "seed0"
    assert {p.name for p in (run_dir / "teacher").glob("step*.pt")} == {"step2.pt", "step4.pt"}
    best = result["entries"][0]["teacher_steps"]
    assert {p.name for p in (run_dir / f"from_teacher_step{best}" / "distill").glob("step*.pt")} == {
        "step4.pt"
    }  # the student lives beside the teacher checkpoint it was distilled from
    assert (out.with_name("scores_vs_steps.png")).is_file() and (
        out.with_name("scores_vs_training_steps.png")
    ).is_file()
    log = (run_dir / "log.txt").read_text()
    assert "examples/distill.py" in log and "loss.distance=pseudo_huber" in log
    subprocess.run(cmd, check=True, capture_output=True, timeout=600, cwd=ROOT)
    assert (run_dir / "log.txt").read_text() == log  # resumed: no stage ran again
    again = json.loads(out.read_text())["entries"]
    assert [(e["planner"], e["steps"], e["normalized_score_mean"]) for e in again] == [
        (e["planner"], e["steps"], e["normalized_score_mean"]) for e in result["entries"]
    ]
    # benchmarks/schedules.py on the pipeline's student: both planners from explicit first noise levels
    student = run_dir / f"from_teacher_step{best}" / "distill" / "step4.pt"
    points = ["cp:80,2.2448", "cp:5", "cp:5:ode:1", "cp:80,2:student,ode:2", "dd:2@5"]
    sched = [sys.executable, str(ROOT / "benchmarks" / "schedules.py"), "--checkpoint", str(student), "--point"]
    sched += [*points, "--episodes", "1", "--eval-envs", "1", "--max-episode-steps", "3", "--threads", "1"]
    sched += ["--work-dir", str(tmp_path / "schedules"), "--out", str(tmp_path / "schedules.json")]
    subprocess.run(sched, check=True, capture_output=True, timeout=600, cwd=ROOT)
    table = json.loads((tmp_path / "schedules.json").read_text())
    assert [p["point"] for p in table["points"]] == points and (tmp_path / "schedules.png").is_file()
    calls = [p["network_calls_per_action"] for p in table["points"]]
    assert calls == [2, 1, 1, 1 + 3, 3]  # Heun over K levels: 2K - 1 guided calls
    assert table["points"][4]["sigma_max"] == 5.0 and table["points"][1]["times"] == [5.0]
    assert all(p["episodes"] == 1 and p["seeds"] == [1000] for p in table["points"])
    schedules = _load("schedules")
    text = schedules.markdown(table["points"])
    assert "| CP (student) | t = 80, 2.2448 | 2 |" in text and "| DD (teacher) | Heun, 2 levels from 5 | 3 |" in text
    assert "| teacher's guided denoiser per step | t = 5 (ode) | 1 |" in text and "seed 1000" in text


def test_schedules_eval_args_reach_every_point_and_its_cache(tmp_path, monkeypatch):
    """--eval-args go on every evaluate.py command; a cached point evaluated without them is evaluated again."""
    schedules = _load("schedules")
    calls = []
    row = {"guidance_scale": 1.0, "episodes": 2, "seeds": [1000], "normalized_score_mean": 5.0}
    row.update(normalized_score_std=2.0, network_calls_per_action=1, ms_per_action_median=3.0, num_envs=2)
    row.update(returns=[10.0, 30.0], reference_scores=[-10.0, 90.0])

    def fake_run(cmd, log):
        calls.append(cmd)
        cached(" ".join(cmd))

    def cached(command):
        out = tmp_path / "work" / "cp_5" / "results.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"command": command, "results": [row]}))

    monkeypatch.setattr(schedules, "run", fake_run)
    argv = ["--checkpoint", "c.pt", "--point", "cp:5", "--episodes", "2", "--work-dir", str(tmp_path / "work")]
    argv += ["--out", str(tmp_path / "s.json"), "--eval-args", "planner.temperature=0.0"]
    cached("python examples/evaluate.py checkpoint=c.pt")  # evaluated without the override: stale
    payload = schedules.main(argv)
    assert len(calls) == 1 and calls[0][-1] == "planner.temperature=0.0"
    assert payload["settings"]["eval_args"] == ["planner.temperature=0.0"]
    assert payload["points"][0]["normalized_score_stderr"] == pytest.approx(2.0 / 2**0.5)
    assert payload["points"][0]["episode_scores"] == pytest.approx([20.0, 40.0])  # 100 (R + 10) / 100
    schedules.main(argv)
    assert len(calls) == 1  # the same override: the cache holds


def test_schedule_points_are_parsed_with_errors_that_name_them():
    schedules = _load("schedules")
    assert schedules.parse_point("cp:5,1.38") == {"method": "cp", "num_steps": 2, "times": [5.0, 1.38]}
    assert schedules.parse_point("dd:20@5") == {"method": "dd", "num_steps": 20, "sigma_max": 5.0}
    assert schedules.overrides(schedules.parse_point("cp:80,2:ode,student:10")) == [
        "planner.num_steps=2",
        "planner.times=[80.0,2.0]",
        "planner.consistency_function=[ode,student]",
        "planner.ode_steps=10",
    ]
    for bad in ("cp:1,5", "cp:5:ode", "cp:5,1:ode:3", "xx:3", "dd:two@5"):
        with pytest.raises(ValueError, match=bad.split(":")[0]):
            schedules.parse_point(bad)


def test_single_call_candidates_and_the_pick_at_two_calls_or_fewer():
    scores = _load("scores")
    assert scores.single_call_starts([None, [5.0, 0.63], [2.5, 0.6], [5.0, 1.38]]) == [None, [5.0], [2.5]]
    assert scores.single_call_starts([[5.0, 0.63]]) == [[5.0]]

    def points(*means):
        return [{"normalized_score_mean": m} for m in means]

    assert scores.calls_pick(points(90.0, 107.6), points(98.2, 95.0)) == 1  # seed 0's student on seed 1000
    assert scores.calls_pick(points(90.0), points(98.2, 95.0)) == 2
    assert scores.calls_pick(points(98.2), points(98.2)) == 1  # a tie: the cheaper
    assert scores.calls_pick([], points(98.2)) is None  # an unscored selection (one w, one schedule): no pick


def test_student_evaluations_at_each_pick():
    scores = _load("scores")
    plan = scores.student_evaluations
    assert plan(7, [1, 2], 2.0, None) == [("eval_cp_step7", [1, 2], 2.0, None, ())]  # the default times: one call
    assert plan(7, [1, 2, 4], 2.0, None, (6.0, None)) == [
        ("eval_cp1_step7", [1], 6.0, None, ()),  # N = 1 at its own w, in a folder of its own
        ("eval_cp_step7", [2, 4], 2.0, None, ()),
    ]
    assert plan(7, [1, 2, 4, 8], 2.0, [5.0, 0.63]) == [
        ("eval_cp_step7", [2], 2.0, [5.0, 0.63], ()),
        ("eval_cp_step7", [1], 2.0, [5.0], ()),  # from N = 2's first time
        ("eval_cp_step7_from5", [4, 8], 2.0, None, ("planner.sigma_max=5.0",)),
    ]
    assert plan(7, [1, 2], 2.0, [5.0, 0.63], (6.0, [2.5])) == [
        ("eval_cp1_step7", [1], 6.0, [2.5], ()),
        ("eval_cp_step7", [2], 2.0, [5.0, 0.63], ()),
    ]


def test_plateau_rule_against_its_standard_error():
    scores = _load("scores")

    def point(mean, std, episodes=25):
        return {"step": 0, "normalized_score_mean": mean, "normalized_score_std": std, "episodes": episodes}

    # s.e. of the difference: sqrt(2 * 10^2 / 25) = 2.83
    assert not scores.plateaued([point(50, 10)])  # one point: no rise measured yet
    assert not scores.plateaued([point(50, 10), point(53, 10)])  # rose by 3 > 2.83
    assert scores.plateaued([point(50, 10), point(52.8, 10)])
    assert scores.plateaued([point(50, 10), point(40, 10)])  # fell
    assert scores.plateaued([point(10, 1), point(90, 1), point(90.2, 1)])  # only the last two count
    assert not scores.plateaued([point(50, 10), {"step": 1}])  # an unscored point is not a measurement

    # with the training fit: a flat score over a denoising error still falling beyond its s.e. (hypot(3, 4) = 5)
    def fitted(mean, mse, se):
        return {**point(mean, 10), "denoising_mse": mse, "denoising_mse_se": se}

    assert not scores.plateaued([fitted(50, 120.0, 3.0), fitted(50, 114.9, 4.0)])  # fell by 5.1 > 5
    assert scores.plateaued([fitted(50, 120.0, 3.0), fitted(50, 115.0, 4.0)])  # fell by 5, within its s.e.
    assert scores.plateaued([fitted(50, 120.0, 3.0), fitted(50, 130.0, 4.0)])  # rose
    assert not scores.plateaued([fitted(50, 120.0, 3.0), fitted(53, 120.0, 4.0)])  # the score rule first
    assert scores.plateaued([point(50, 10), fitted(50, 10.0, 1.0)])  # one point without the fit: the score decides


def test_training_fit_reads_the_chunks_last_rows(tmp_path):
    from torchrl_cplan.training import make_logger

    scores = _load("scores")
    logger = make_logger("csv", str(tmp_path / "run" / "logs"), "teacher")
    for step in range(50, 2001, 50):  # 0.1 per row to step 1,000, then 0.04 / 0.06 alternating
        logger.log_scalar("train/denoising_mse", 0.1 if step <= 1000 else (0.04 if step % 100 else 0.06), step=step)
    fit = scores.training_fit(tmp_path / "run", 2000, 1000)
    assert fit["denoising_mse_rows"] == 20  # steps 1,050 .. 2,000
    assert fit["denoising_mse"] == pytest.approx(0.05)
    assert fit["denoising_mse_se"] == pytest.approx(math.sqrt(20 * 0.01**2 / 19 / 20))
    assert scores.training_fit(tmp_path / "run", 1000, 500)["denoising_mse"] == pytest.approx(0.1)
    assert scores.training_fit(tmp_path / "elsewhere", 2000, 1000) == {}  # no csv log: no fit, the score decides


def test_training_time_sums_the_logged_intervals_across_a_resume(tmp_path):
    """A chunk's training time from the csv log: each row's steps since the row before over its rate, the rows of
    a resumed run (the log truncated at its checkpoint) counted as the first run's; {} where the rows stop short."""
    from torchrl_cplan.training import make_logger

    scores = _load("scores")
    first = make_logger("csv", str(tmp_path / "run" / "logs"), "teacher")
    for step in range(50, 501, 50):  # 2 steps/s to 500: 25 s per row
        first.log_scalar("time/steps_per_second", 2.0, step=step)
    resumed = make_logger("csv", str(tmp_path / "run" / "logs"), "teacher")  # same folder: appends
    for step in range(550, 1001, 50):  # 5 steps/s after the resume: 10 s per row
        resumed.log_scalar("time/steps_per_second", 5.0, step=step)
    assert scores.training_time(tmp_path / "run", 0, 1000) == {"train_s": pytest.approx(10 * 25 + 10 * 10)}
    assert scores.training_time(tmp_path / "run", 400, 600)["train_s"] == pytest.approx(25 + 25 + 10 + 10)
    assert scores.training_time(tmp_path / "run", 1000, 2000) == {}  # the log ends at 1,000
    assert scores.training_time(tmp_path / "run", 0, 1020) == {}  # no row at the chunk's end
    assert scores.training_time(tmp_path / "elsewhere", 0, 1000) == {}
    assert scores.training_time(tmp_path / "run", 0, 1000, "distill") == {}


def test_train_in_chunks_stops_on_plateau(tmp_path, monkeypatch):
    """With until_plateau the chunks stop at the first one that did not rise; without, they run to the cap. The
    trainer is a stand-in that writes its step as text (no torch import per chunk), read back by step_of."""
    scores = _load("scores")
    monkeypatch.setattr(scores, "step_of", lambda path: int(path.read_text()) if path.is_file() else 0)
    trainer = (
        "import sys, pathlib; step = int(sys.argv[1].split('=')[1]); "
        f"pathlib.Path({str(tmp_path / 'ckpt' / 'checkpoint.pt')!r}).write_text(str(step))"
    )
    (tmp_path / "ckpt").mkdir()
    by_step = {1: 10.0, 2: 30.0, 3: 30.5, 4: 60.0}

    def score(kept, k):
        return {"normalized_score_mean": by_step[k], "normalized_score_std": 1.0, "episodes": 4}

    def chunks(until_plateau, name, fit=None):
        ckpt = tmp_path / name / "checkpoint.pt"
        ckpt.parent.mkdir()
        cmd = [sys.executable, "-c", trainer.replace(str(tmp_path / "ckpt"), str(ckpt.parent))]
        return scores.train_in_chunks(
            "t", cmd, ckpt, 1, 4, tmp_path / f"{name}.json", score, 4, tmp_path / f"{name}.log", until_plateau, fit
        )

    assert [c["step"] for c in chunks(True, "a")] == [1, 2, 3]  # 30 -> 30.5 is within sqrt(2 / 4) = 0.71
    assert [c["step"] for c in chunks(False, "b")] == [1, 2, 3, 4]
    assert not (tmp_path / "a" / "step4.pt").exists()
    # the same scores over a fit still falling (1/2 -> 1/3, s.e. 0.01 each) go on past the flat score at 3
    falling = chunks(True, "c", fit=lambda k: {"denoising_mse": 1.0 / k, "denoising_mse_se": 0.01})
    assert [c["step"] for c in falling] == [1, 2, 3, 4]
    assert [c["denoising_mse"] for c in json.loads((tmp_path / "c.json").read_text())] == [1.0, 0.5, 1 / 3, 0.25]


def test_train_in_chunks_scores_again_a_point_scored_otherwise(tmp_path, monkeypatch):
    """``scored_as``: a kept point scored with other settings (another planner's times) is scored again, without
    training again, and carries the settings it was scored with; one that holds them is kept; ``None`` matches a
    point without the key (and drops it from a point scored again)."""
    scores = _load("scores")
    monkeypatch.setattr(scores, "step_of", lambda path: int(path.read_text()) if path.is_file() else 0)
    ckpt = tmp_path / "run" / "checkpoint.pt"
    ckpt.parent.mkdir()
    trainer = f"import sys, pathlib; pathlib.Path({str(ckpt)!r}).write_text(sys.argv[1].split('=')[1])"
    cmd, curve_file, log = [sys.executable, "-c", trainer], tmp_path / "curve.json", tmp_path / "log"
    scored = []

    def chunks(times):
        def score(kept, k):
            scored.append((k, times))
            return {"normalized_score_mean": 10.0 * k, "normalized_score_std": 1.0, "episodes": 4}

        # (as the pipeline calls it: the score without the times, which train_in_chunks writes into each point)
        return scores.train_in_chunks("t", cmd, ckpt, 1, 2, curve_file, score, 4, log, scored_as={"times": times})

    chunks(None)
    assert scored == [(1, None), (2, None)]
    chunks(None)  # the same settings: nothing scored again
    assert len(scored) == 2
    curve = chunks([2.5, 0.6])  # the planner changed: both points scored again, no step trained again
    assert scored[2:] == [(1, [2.5, 0.6]), (2, [2.5, 0.6])] and [c["times"] for c in curve] == [[2.5, 0.6]] * 2
    assert int(ckpt.read_text()) == 2
    chunks([2.5, 0.6])
    assert len(scored) == 4
    curve = chunks(None)  # back to the default: scored again, the times it no longer holds dropped
    assert scored[4:] == [(1, None), (2, None)] and all("times" not in c for c in curve)
    chunks(None)
    assert len(scored) == 6


def test_train_in_chunks_from_a_run_that_stands_past_zero(tmp_path, monkeypatch):
    """``start``: a run copied at step 2 is chunked 2, 3, 4 (its own checkpoint the first point, never retrained
    from 0); the plateau rule compares 3 with 2; a run that is not at its start step is an error naming both.
    ``on_point`` sees the curve after every scored point, the points on the chunk grid only."""
    scores = _load("scores")
    monkeypatch.setattr(scores, "step_of", lambda path: int(path.read_text()) if path.is_file() else 0)
    by_step = {2: 30.0, 3: 30.5, 4: 60.0}
    scored = []

    def score(kept, k):
        scored.append((kept.name, int(kept.read_text())))
        return {"normalized_score_mean": by_step[k], "normalized_score_std": 1.0, "episodes": 4}

    def chunks(name, until_plateau, at=2, start=2):
        ckpt = tmp_path / name / "checkpoint.pt"
        ckpt.parent.mkdir()
        ckpt.write_text(str(at))
        trainer = f"import sys, pathlib; pathlib.Path({str(ckpt)!r}).write_text(sys.argv[1].split('=')[1])"
        cmd = [sys.executable, "-c", trainer]
        curve_file, log = tmp_path / f"{name}.json", tmp_path / f"{name}.log"
        return scores.train_in_chunks(
            "t", cmd, ckpt, 1, 4, curve_file, score, 4, log, until_plateau, start=start, on_point=seen.append
        )

    seen = []
    assert [c["step"] for c in chunks("a", False)] == [2, 3, 4]
    assert scored == [("step2.pt", 2), ("step3.pt", 3), ("step4.pt", 4)]
    assert [[c["step"] for c in curve] for curve in seen] == [[2], [2, 3], [2, 3, 4]]
    assert seen[-1][-1]["normalized_score_mean"] == 60.0
    assert [c["step"] for c in chunks("b", True)] == [2, 3]  # 30 -> 30.5 is within sqrt(2 / 4)
    with pytest.raises(FileNotFoundError, match="stand at step 2.*at step 1"):
        chunks("c", False, at=1)
    with pytest.raises(ValueError, match="start step 4 must be in"):
        chunks("d", False, at=4, start=4)


def test_train_in_chunks_keeps_a_recorded_score_only_for_the_same_fit(tmp_path, monkeypatch):
    """A retrained chunk whose training fit equals the recorded one (same weights) takes the recorded score and is
    not evaluated; one whose fit differs, or that was scored on another episode count, is evaluated again."""
    scores = _load("scores")
    monkeypatch.setattr(scores, "step_of", lambda path: int(path.read_text()) if path.is_file() else 0)
    ckpt = tmp_path / "run" / "checkpoint.pt"
    ckpt.parent.mkdir()
    cmd = [sys.executable, "-c", f"import sys, pathlib; pathlib.Path({str(ckpt)!r}).write_text(sys.argv[1][12:])"]
    fits = {1: 0.5, 2: 0.25, 3: 0.125}
    recorded = [
        {"step": 1, "normalized_score_mean": 11.0, "normalized_score_std": 2.0, "episodes": 4, "denoising_mse": 0.5},
        {"step": 2, "normalized_score_mean": 22.0, "normalized_score_std": 2.0, "episodes": 4, "denoising_mse": 0.2},
        {"step": 3, "normalized_score_mean": 33.0, "normalized_score_std": 2.0, "episodes": 9, "denoising_mse": 0.125},
    ]
    for r in recorded:
        r.update(denoising_mse_se=0.01, denoising_mse_rows=20, train_wall_s=99.0, train_s=99.0)
    scored = []

    def score(kept, k):
        scored.append(k)
        return {"normalized_score_mean": -1.0, "normalized_score_std": 1.0, "episodes": 4}

    def fit(k):
        return {"denoising_mse": fits[k], "denoising_mse_se": 0.01, "denoising_mse_rows": 20, "train_s": 7.0}

    curve = scores.train_in_chunks(
        "t", cmd, ckpt, 1, 3, tmp_path / "c.json", score, 4, tmp_path / "log", fit=fit, recorded=recorded
    )
    assert scored == [2, 3]  # step 2: another fit; step 3: recorded over 9 episodes
    assert [c["normalized_score_mean"] for c in curve] == [11.0, -1.0, -1.0]
    assert curve[0]["score_recorded"] and curve[0]["train_wall_s"] != 99.0
    assert curve[0]["train_s"] == 7.0  # this run's training time, not the recorded run's
    assert not any(c.get("score_recorded") for c in curve[1:])
    assert scores.same_fit(fit(1), recorded[0]) and not scores.same_fit(
        {**fit(1), "denoising_mse_rows": 19}, recorded[0]
    )
    assert not scores.same_fit({"normalized_score_mean": 11.0}, recorded[0])  # no fit logged: never the same


def _fake_run(run):
    """A scores.py run folder in miniature: 200-byte 'checkpoints', small result files."""
    files = {
        "curve.json": json.dumps(
            [{"step": 1, "normalized_score_mean": 5.0}, {"step": 2, "normalized_score_mean": 9.0}]
        ),
        "teacher/checkpoint.pt": "b" * 200,
        "teacher/step1.pt": "a" * 200,
        "teacher/step2.pt": "b" * 200,  # the best chunk, equal to the latest checkpoint
        "teacher/logs/teacher/scalars/train/denoising_mse.csv": "50,0.1\n",
        "curve_step2/results.json": "{}",
        "from_teacher_step2/distill_curve.json": json.dumps(
            [{"step": 1, "normalized_score_mean": 7.0}, {"step": 2, "normalized_score_mean": 3.0}]
        ),
        "from_teacher_step2/distill/checkpoint.pt": "d" * 200,
        "from_teacher_step2/distill/step1.pt": "c" * 200,  # the best student chunk
        "from_teacher_step2/distill/step2.pt": "d" * 200,
    }
    for name, text in files.items():
        (run / name).parent.mkdir(parents=True, exist_ok=True)
        (run / name).write_text(text)
    return files


def test_run_archive_keeps_what_resuming_reads(tmp_path):
    """The archive holds the small files, each stage's latest checkpoint and the best chunk of each curve (stored once
    where equal to the latest: a hard link), not the other chunks; unpacked, every kept file is byte for byte the
    same; unpacking over a folder with files in it, or packing a folder that is not there, is refused."""
    import tarfile

    archive = _load("run_archive")
    files = _fake_run(tmp_path / "run")
    names = archive.pack(tmp_path / "run", tmp_path / "a.tar", small=100)
    left_out = {"teacher/step1.pt", "from_teacher_step2/distill/step2.pt"}
    assert sorted(names) == sorted(set(files) - left_out)
    with tarfile.open(tmp_path / "a.tar") as tar:
        assert tar.getmember("teacher/step2.pt").islnk() and tar.getmember("teacher/step2.pt").size == 0
        assert tar.getmember("from_teacher_step2/distill/step1.pt").isfile()
    archive.unpack(tmp_path / "a.tar", tmp_path / "restored")
    for name in names:
        assert (tmp_path / "restored" / name).read_text() == files[name]
    assert not any((tmp_path / "restored" / name).exists() for name in left_out)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="busy is not empty"):
        archive.unpack(tmp_path / "a.tar", tmp_path / "busy")
    assert [p.name for p in (tmp_path / "busy").iterdir()] == ["keep.txt"]
    with pytest.raises(FileNotFoundError, match="nowhere does not exist"):
        archive.pack(tmp_path / "nowhere", tmp_path / "b.tar")
    assert not (tmp_path / "b.tar").exists()


def test_train_in_chunks_resumes_a_restored_run_without_its_chunks(tmp_path, monkeypatch):
    """A run restored from an archive stands at step 2 with its scored points at 1 and 2 and no step<k>.pt of
    theirs: it trains 2 -> 3 only and scores 3 only (step2.pt kept again from the checkpoint that stands there); a
    best chunk's checkpoint that is gone is an error naming it."""
    scores = _load("scores")
    monkeypatch.setattr(scores, "step_of", lambda path: int(path.read_text()) if path.is_file() else 0)
    ckpt = tmp_path / "run" / "checkpoint.pt"
    ckpt.parent.mkdir()
    ckpt.write_text("2")
    curve = [{"step": k, "normalized_score_mean": 10.0 * k, "normalized_score_std": 1.0, "episodes": 4} for k in (1, 2)]
    (tmp_path / "c.json").write_text(json.dumps(curve))
    trained, scored = [], []
    cmd = [sys.executable, "-c", f"import sys, pathlib; pathlib.Path({str(ckpt)!r}).write_text(sys.argv[1][12:])"]

    def score(kept, k):
        scored.append(k)
        return {"normalized_score_mean": 5.0, "normalized_score_std": 1.0, "episodes": 4}

    monkeypatch.setattr(scores, "run", lambda c, log: (trained.append(c[-2]), subprocess.run(c, check=True)))
    out = scores.train_in_chunks("t", cmd, ckpt, 1, 3, tmp_path / "c.json", score, 4, tmp_path / "log")
    assert [c["normalized_score_mean"] for c in out] == [10.0, 20.0, 5.0]
    assert trained == ["train.steps=3"] and scored == [3]
    assert ckpt.with_name("step2.pt").read_text() == "2"  # the run stood at 2: the chunk 2 scored, kept again
    assert scores.kept_chunk(ckpt.with_name("step3.pt")) == ckpt.with_name("step3.pt")
    with pytest.raises(FileNotFoundError, match="step1.pt does not exist"):
        scores.kept_chunk(ckpt.with_name("step1.pt"))


def test_recorded_curve_reads_a_results_file(tmp_path):
    scores = _load("scores")
    curve = [{"step": 1, "normalized_score_mean": 1.0}]
    path = tmp_path / "r.json"
    path.write_text(
        json.dumps({"entries": [], "in_progress": {"hopper-medium-expert seed 1": {"score_vs_teacher_steps": curve}}})
    )
    assert scores.recorded_curve(str(path), "hopper-medium-expert", 1) == curve
    assert scores.recorded_curve(str(path), "hopper-medium-expert", 2) == []
    path.write_text(json.dumps({"entries": [{"task": "t", "seeds": [2], "score_vs_teacher_steps": curve}]}))
    assert scores.recorded_curve(str(path), "t", 2) == curve
    assert scores.recorded_curve(None, "t", 2) == []
    with pytest.raises(FileNotFoundError, match="--recorded: .*missing.json"):
        scores.recorded_curve(str(tmp_path / "missing.json"), "t", 2)


def test_variants_table_reads_settings_and_checks_provenance(tmp_path):
    from torchrl_cplan.checkpoint import save_checkpoint

    variants = _load("variants")

    def student(name, step, distance, lr):
        path = tmp_path / f"{name}.pt"
        save_checkpoint(
            path,
            {
                "config": {
                    "loss": {"distance": distance, "weighting": "uniform", "num_scales": 40},
                    "optim": {"lr": lr},
                    "teacher_checkpoint": str(tmp_path / "t.pt"),
                },
                "training": {"stage": "distill", "step": step},
            },
        )
        return path

    def results(name, checkpoint, step, seeds=(0,), method="cp"):
        path = tmp_path / f"{name}.json"
        rows = [
            {
                "method": method,
                "num_steps": n,
                "normalized_score_mean": 40.0 + n,
                "normalized_score_std": 5.0,
                "episodes": 20,
                "seeds": list(seeds),
            }
            for n in (1, 2)
        ]
        path.write_text(
            json.dumps(
                {
                    "checkpoint": str(checkpoint),
                    "results": rows,
                    "checkpoint_training": {"stage": "distill", "step": step},
                }
            )
        )
        return path

    a, b = student("a", 2000, "l2", 3e-4), student("b", 4000, "pseudo_huber", 1e-4)
    out = tmp_path / "variants.json"
    payload = variants.main(
        [
            "--variant",
            "L2",
            str(results("ra", a, 2000)),
            str(a),
            "--variant",
            "pseudo-Huber",
            str(results("rb", b, 4000)),
            str(b),
            "--teacher-eval",
            str(results("dd", a, 2000, method="dd")),
            "--out",
            str(out),
        ]
    )
    assert json.loads(out.read_text()) == payload and {"command", "machine", "versions"} <= set(payload)
    got = {(e["variant"], e["steps"]): (e["distance"], e["lr"], e["distill_steps"]) for e in payload["entries"]}
    assert got[("L2", 2)] == ("l2", 3e-4, 2000) and got[("pseudo-Huber", 1)] == ("pseudo_huber", 1e-4, 4000)
    entry = payload["entries"][0]
    assert entry["target_ema"] == 0.95 and entry["next_state_weight"] == 1.0  # the defaults of older checkpoints
    assert entry["normalized_score_stderr"] == pytest.approx(5.0 / 20**0.5)
    assert [r["planner"] for r in payload["teacher_reference"]] == ["decision_diffuser"] * 2
    with pytest.raises(ValueError, match="step 4000.*step 2000"):  # the results scored another checkpoint
        variants.collect([("moved", str(results("rc", b, 2000)), str(b))], None)
    with pytest.raises(ValueError, match="same episodes"):
        variants.collect(
            [
                ("L2", str(results("ra", a, 2000)), str(a)),
                ("other seed", str(results("rd", b, 4000, seeds=(1,))), str(b)),
            ],
            None,
        )


def test_variants_table_of_teachers_with_differences(tmp_path):
    from torchrl_cplan.checkpoint import save_checkpoint

    variants = _load("variants")

    def teacher(name, decay_steps):
        path = tmp_path / f"{name}.pt"
        config = {
            "seed": 1,
            "network": {"sigma_data": 0.5},
            "replay_buffer": {"batch_size": 256, "horizon": 32},
            "optim": {"lr": 1e-3, "decay_steps": decay_steps, "min_lr": 0.0, "ema_decay": 0.995},
        }
        save_checkpoint(path, {"config": config, "training": {"stage": "teacher", "step": 10000}})
        return path

    def results(name, checkpoint, mean, std):
        path = tmp_path / f"{name}.json"
        row = {"method": "dd", "num_steps": 20, "normalized_score_mean": mean, "normalized_score_std": std}
        path.write_text(
            json.dumps(
                {
                    "checkpoint": str(checkpoint),
                    "results": [{**row, "episodes": 50, "seeds": [1000]}],
                    "checkpoint_training": {"stage": "teacher", "step": 10000},
                }
            )
        )
        return path

    a, b = teacher("const", None), teacher("cosine", 10000)
    ra, rb = results("ra", a, 70.0, 30.0), results("rb", b, 80.0, 40.0)
    runs = [("constant", str(ra), str(a)), ("cosine", str(rb), str(b))]
    payload = variants.collect(runs, None)
    assert payload["stage"] == "teacher" and payload["seeds"] == [1000]
    first, second = payload["entries"]
    assert (first["decay_steps"], second["decay_steps"], second["teacher_steps"]) == (None, 10000, 10000)
    assert first["planner"] == "decision_diffuser" and "minus_first" not in first
    assert second["minus_first"] == pytest.approx(10.0)
    assert second["minus_first_stderr"] == pytest.approx(math.hypot(30.0, 40.0) / 50**0.5)
    assert second["minus_first_paired"] is False  # no returns kept: the episodes as independent
    with pytest.raises(ValueError, match="students' reference"):
        variants.collect([("constant", str(results("ra", a, 70.0, 30.0)), str(a))], str(results("rb", b, 1.0, 1.0)))

    def kept(name, checkpoint, returns):  # the same 4 resets: the second variant gains 10, 30, 10, 30 (return units)
        path = results(name, checkpoint, 0.0, 0.0)
        summary = json.loads(path.read_text())
        summary["results"][0].update(returns=returns, reference_scores=[0.0, 200.0], episodes=4)
        path.write_text(json.dumps(summary))
        return str(path)

    first, second = variants.collect(
        [
            ("constant", kept("ka", a, [100, 50, 150, 20]), str(a)),
            ("cosine", kept("kb", b, [110, 80, 160, 50]), str(b)),
        ],
        None,
    )["entries"]
    assert first["episode_scores"] == [50.0, 25.0, 75.0, 10.0]
    assert second["minus_first_paired"] is True
    assert second["minus_first_stderr"] == pytest.approx(5.0 / 2)  # differences 5, 15, 5, 15: std 5, sqrt(4) = 2


def test_train_throughput_smoke(tmp_path, monkeypatch):
    """benchmarks/train_throughput.py on a tiny network and a synthetic dataset: every field, both stages."""
    from torchrl_cplan.data._synthetic import write_synthetic_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("TORCHRL_CPLAN_CACHE", str(tmp_path / "cache"))
    write_synthetic_minari("test/box-v0", [300, 200], obs_dim=3)
    out = tmp_path / "tt.json"
    subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "train_throughput.py"),
            "--tiny",
            "--networks",
            "cpu",
            "--options",
            "fp32",
            "bf16",
            "fused-adam",
            "bf16-inference",
            "--batch-cpu",
            "8",
            "--rounds",
            "2",
            "--steps",
            "1",
            "--loss-steps",
            "3",
            "--dataset",
            "test/box-v0",
            "--threads",
            "1",
            "--out",
            str(out),
        ],
        check=True,
        capture_output=True,
        timeout=600,
        cwd=ROOT,
    )
    result = json.loads(out.read_text())
    assert {"command", "date", "machine", "versions", "seeds", "settings", "entries"} <= set(result)
    assert [(e["stage"], e["option"]) for e in result["entries"]] == [
        ("teacher", option) for option in ("fp32", "bf16", "fused-adam")
    ] + [("distill", option) for option in ("fp32", "bf16", "fused-adam", "bf16-inference")]  # distillation only
    for e in result["entries"]:
        assert e["batch"] == 8 and len(e["rounds_steps_per_s"]) == 2 and e["samples_per_s"] > 0
        assert e["first_steps_s"] > 0 and e["loss_steps"] == 3 and e["loss_after"] > 0
        assert set(e["fp32_loss_by_seed"]) == {"0", "1"}
    fp32 = [e for e in result["entries"] if e["option"] == "fp32"]
    assert all(e["speedup_vs_fp32"] == 1.0 for e in fp32)
    # the seeds reach different losses (the spread is measured, not zero), and seed 0 is the fp32 row's own run
    assert all(e["fp32_loss_by_seed"]["0"] != e["fp32_loss_by_seed"]["1"] for e in fp32)
    assert all(e["loss_after"] == e["fp32_loss_by_seed"]["0"] for e in fp32)


def test_presets_select_flat_configs_and_old_overrides_still_work():
    scores = _load("scores")

    assert scores.stage_command("train_teacher", "cpu")[-2:] == ["--config-name", "train_teacher"]
    assert scores.stage_command("distill", "long")[-2:] == ["--config-name", "distill_long"]
    for stage in ("train_teacher", "distill", "evaluate"):
        for preset in ("cpu", "long", "paper"):
            assert (ROOT / "examples" / "config" / f"{scores.stage_command(stage, preset)[-1]}.yaml").is_file()
    assert scores.split_preset(["preset=long", "train.amp=true"]) == ("long", ["train.amp=true"])
    assert scores.split_preset(["train.amp=true"]) == (None, ["train.amp=true"])
    assert scores.preset_of({"settings": {"teacher_args": ["preset=long"]}}) == "long"  # entries written before
    assert scores.preset_of({"settings": {"preset": "paper", "teacher_args": []}}) == "paper"
    assert scores.preset_of({"settings": {}}) == "cpu"


def test_student_root_follows_the_teacher_checkpoint(tmp_path):
    scores = _load("scores")

    from torchrl_cplan.checkpoint import save_checkpoint

    teacher = tmp_path / "teacher" / "step20.pt"
    assert scores.student_root(tmp_path, teacher, 20) == tmp_path / "from_teacher_step20"
    save_checkpoint(tmp_path / "distill" / "checkpoint.pt", {"dataset": {"teacher_checkpoint": str(teacher)}})
    assert scores.student_root(tmp_path, teacher, 20) == tmp_path  # a run laid out before: its student is reused
    other = tmp_path / "teacher" / "step30.pt"
    assert scores.student_root(tmp_path, other, 30) == tmp_path / "from_teacher_step30"  # a new best: a new student


def test_validation_overhead_smoke(tmp_path):
    out = tmp_path / "vo.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "validation_overhead.py"), "--tiny", "--batches", "2"]
    cmd += ["--points", "cp:2", "dd:2", "--rounds", "1", "--calls", "2", "--threads", "1", "--out", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, timeout=300, cwd=ROOT)
    result = json.loads(out.read_text())
    assert {"command", "machine", "versions", "entries"} <= set(result)
    assert [(e["method"], e["num_steps"], e["batch"]) for e in result["entries"]] == [("cp", 2, 2), ("dd", 2, 2)]
    assert all(e["ms_validate_on"] > 0 and e["ms_validate_off"] > 0 and e["calls_each"] == 2 for e in result["entries"])


def test_return_condition_by_episode_step(tmp_path, monkeypatch):
    """benchmarks/return_condition.py against the return-to-go summed by hand (both episodes terminate: no tails)."""
    import numpy as np

    from torchrl_cplan.data import load_dataset
    from torchrl_cplan.data._synthetic import write_synthetic_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("TORCHRL_CPLAN_CACHE", str(tmp_path / "cache"))
    write_synthetic_minari("test/rtg-v0", [30, 20], terminated=[True, True])
    condition = _load("return_condition")
    out = tmp_path / "rc.json"
    condition.main(["--datasets", "test/rtg-v0", "--steps", "0", "25", "40", "--gamma", "0.9", "--out", str(out)])
    (entry,) = json.loads(out.read_text())["entries"]
    rewards = load_dataset("test/rtg-v0").steps["next", "reward"].reshape(-1).double().numpy()
    returns = []
    for start, length in ((0, 30), (30, 20)):
        r = rewards[start : start + length]
        returns.append([sum(0.9**j * x for j, x in enumerate(r[k:])) for k in range(length)])
    flat = np.concatenate(returns)
    normalised = [(np.asarray(g) - flat.min()) / (flat.max() - flat.min()) for g in returns]
    step0, step25, step40 = entry["by_step"]
    assert step0["states"] == 2 and step0["max"] == pytest.approx(max(normalised[0][0], normalised[1][0]), abs=1e-6)
    assert step0["mean"] == pytest.approx((normalised[0][0] + normalised[1][0]) / 2, abs=1e-6)
    assert step25["states"] == 1 and step25["max"] == pytest.approx(normalised[0][25], abs=1e-6)  # episode 0 only
    assert step40["states"] == 0 and step40["max"] is None
    assert entry["all_states"]["max"] == pytest.approx(1.0) and entry["all_states"]["states"] == 50
    assert out.with_suffix(".png").is_file()


def test_scores_without_default_times_needs_a_schedule(capsys):
    scores = _load("scores")
    with pytest.raises(SystemExit):
        scores.main(["--tasks", "pointmaze-umaze", "--no-cp-default-times", "--replot"])
    assert "--no-cp-default-times needs at least one --cp-times schedule" in capsys.readouterr().err


def test_scores_refuses_to_record_from_its_own_output(tmp_path, capsys):
    scores = _load("scores")
    out = tmp_path / "scores.json"
    with pytest.raises(SystemExit):
        scores.main(["--recorded", str(out), "--out", str(tmp_path / "." / "scores.json"), "--replot"])
    assert "is also --out, which the run rewrites" in capsys.readouterr().err


def test_scores_records_finished_stages_until_the_entries_land(tmp_path, monkeypatch):
    """Each finished stage goes to the results file's in_progress at once (beside other runs' entries, untouched);
    the run's entries replace its record, another run's record stays."""
    scores = _load("scores")
    out = tmp_path / "scores.json"
    kept = {"task": "hopper-medium", "seeds": [0], "planner": "behaviour_cloning", "steps": None}
    kept["normalized_score_mean"] = 1.0
    out.write_text(json.dumps({"entries": [kept], "in_progress": {"hopper-medium seed 1": {"teacher_steps": 5}}}))
    curve = [{"step": 10, "normalized_score_mean": 50.0}]
    seen = {}

    def fake_run_task(task, seed, args):
        scores.record_progress(Path(args.out), task, seed, score_vs_teacher_steps=curve, teacher_steps=10)
        scores.record_progress(Path(args.out), task, seed, distill_steps=4)
        seen.update(json.loads(out.read_text()))
        return [{**kept, "task": task, "seeds": [seed]}]

    monkeypatch.setattr(scores, "run_task", fake_run_task)
    monkeypatch.setattr(scores, "plot_all", lambda *a: None)
    scores.main(["--tasks", "hopper-medium-expert", "--seeds", "3", "--out", str(out)])
    assert seen["entries"] == [kept]  # cut off here, the file holds the finished stages and the old entries
    record = seen["in_progress"]["hopper-medium-expert seed 3"]
    machine, _ = record.pop("machine"), record.pop("date")  # the machine that wrote the record, not the file's first
    assert machine["cpu_count"] >= 1
    assert record == {"score_vs_teacher_steps": curve, "teacher_steps": 10, "distill_steps": 4}
    result = json.loads(out.read_text())
    assert result["in_progress"] == {"hopper-medium seed 1": {"teacher_steps": 5}}
    runs = [(e["task"], e["seeds"]) for e in result["entries"]]
    assert runs == [("hopper-medium", [0]), ("hopper-medium-expert", [3])]
    assert result["entries"][1]["machine"] == result["machine"]  # each new entry keeps the machine it ran on


def test_behaviour_cloning_cache_is_kept_only_for_the_planners_evaluation_seed(tmp_path):
    """A cached result scored on the evaluation seed is kept for any training seed; one from before ``eval_seeds``
    was recorded (scored on the training seed) is kept only where that was the evaluation seed."""
    scores = _load("scores")
    out, missing = tmp_path / "bc.json", tmp_path / "no_checkpoint.pt"
    cached = {"steps_trained": 10, "episodes": 2, "returns": [1.0, 2.0], "normalized_score_mean": 0.0}
    out.write_text(json.dumps({**cached, "eval_seeds": [0]}))
    assert scores.behaviour_cloning("hopper-medium", 1, 10, missing, 2, out)["eval_seeds"] == [0]
    out.write_text(json.dumps(cached))  # an old file of training seed 0: scored on seed 0, kept
    assert scores.behaviour_cloning("hopper-medium", 0, 10, missing, 2, out)["returns"] == [1.0, 2.0]
    with pytest.raises(FileNotFoundError, match="no_checkpoint"):  # of training seed 1: scored again
        scores.behaviour_cloning("hopper-medium", 1, 10, missing, 2, out)


def test_scores_eval_args_reach_every_evaluation_and_its_cache(tmp_path, monkeypatch):
    """--eval-args go on every evaluate.py command; a cached result evaluated without them is evaluated again."""
    import argparse

    scores = _load("scores")
    calls = []
    monkeypatch.setattr(scores, "run", lambda cmd, log: calls.append(cmd))
    out_dir = tmp_path / "eval"
    out_dir.mkdir()
    row = {"method": "dd", "num_steps": 20, "episodes": 5}

    def cached(command):
        (out_dir / "results.json").write_text(json.dumps({"command": command, "results": [row]}))

    args = argparse.Namespace(eval_args=["planner.return_condition=reduce"], eval_envs=5, max_episode_steps=None)
    args.threads = 1
    cached("python examples/evaluate.py checkpoint=x")  # evaluated without the override: stale
    assert scores.evaluate(tmp_path / "c.pt", out_dir, args, [], [20], 5, tmp_path / "log") == [row]
    assert len(calls) == 1 and calls[0][-1] == "planner.return_condition=reduce"
    cached("python examples/evaluate.py checkpoint=x planner.return_condition=reduce")
    scores.evaluate(tmp_path / "c.pt", out_dir, args, [], [20], 5, tmp_path / "log")
    assert len(calls) == 1  # the same override: the cache holds


def test_scores_picks_decision_diffusers_start_with_its_guidance_scale(tmp_path, monkeypatch):
    """--dd-sigma-max: every (start, w) pair is evaluated in its own folder with planner.sigma_max (T: none), and the
    best pair on the curve seed is returned with every point; a start on CP is refused."""
    import argparse

    scores = _load("scores")
    calls = []

    def fake_run(cmd, log):
        run_dir = Path(next(c for c in cmd if c.startswith("run_dir="))[len("run_dir=") :])
        w = float(next(c for c in cmd if c.startswith("planner.guidance_scale="))[len("planner.guidance_scale=") :])
        start = next((c for c in cmd if c.startswith("planner.sigma_max=")), None)
        assert ("planner=dd" in cmd) == (start is not None)  # evaluate.py's compare mode starts DD's own config only
        calls.append((run_dir.name, start))
        score = {None: 10.0, "planner.sigma_max=2.5": 50.0}[start] + w  # the low start wins, then the higher w
        row = {"method": "dd", "num_steps": 20, "episodes": 4, "guidance_scale": w}
        row.update(normalized_score_mean=score, normalized_score_std=1.0)
        run_dir.mkdir(parents=True)
        (run_dir / "results.json").write_text(json.dumps({"command": " ".join(cmd), "results": [row]}))

    monkeypatch.setattr(scores, "run", fake_run)
    args = argparse.Namespace(eval_args=[], eval_envs=4, max_episode_steps=None, threads=1, curve_seed=1000)
    args.guidance_episodes, args.cp_guidance_episodes = 4, 4
    w, start, points = scores.select_guidance(
        tmp_path / "c.pt", tmp_path / "guidance_dd", "dd", [1.0, 3.0], args, tmp_path / "log", [None, 2.5]
    )
    assert (w, start) == (3.0, 2.5)
    assert calls == [
        ("guidance_dd", None),
        ("guidance_dd_w3", None),
        ("guidance_dd_from2.5", "planner.sigma_max=2.5"),
        ("guidance_dd_w3_from2.5", "planner.sigma_max=2.5"),
    ]
    assert [(p["guidance_scale"], p.get("sigma_max"), p["normalized_score_mean"]) for p in points] == [
        (1.0, None, 11.0),
        (3.0, None, 13.0),
        (1.0, 2.5, 51.0),
        (3.0, 2.5, 53.0),
    ]
    again = scores.select_guidance(  # cached: nothing evaluated twice
        tmp_path / "c.pt", tmp_path / "guidance_dd", "dd", [1.0, 3.0], args, tmp_path / "log", [None, 2.5]
    )
    assert again[:2] == (3.0, 2.5) and len(calls) == 4
    with pytest.raises(ValueError, match="starts Decision Diffuser only"):
        scores.evaluate(tmp_path / "c.pt", tmp_path / "cp", args, [2], [], 4, tmp_path / "log", sigma_max=2.5)


def test_scores_dd_sigma_max_takes_levels_or_the_teachers(capsys):
    scores = _load("scores")
    with pytest.raises(SystemExit):
        scores.main(["--tasks", "pointmaze-umaze", "--dd-sigma-max", "T", "high", "--replot"])
    assert "--dd-sigma-max takes noise levels or T" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        scores.main(["--tasks", "pointmaze-umaze", "--dd-sigma-max", "0", "--replot"])
    assert "each level must be positive" in capsys.readouterr().err


def test_denoising_error_against_closed_forms():
    """benchmarks/denoising_error.py's per-window error: a denoiser that returns its input errs by sigma^2 n^2 on the
    planned rows, one that returns zeros by x0^2; the history rows (written back, and masked) carry nothing."""
    import torch

    errors = _load("denoising_error").denoising_errors

    class Echo(torch.nn.Module):
        def forward(self, x, sigma, return_to_go=None, drop_mask=None):
            return x

    class Zero(Echo):
        def forward(self, x, sigma, return_to_go=None, drop_mask=None):
            return torch.zeros_like(x)

    g = torch.Generator().manual_seed(0)
    B, L, D, C = 5, 7, 3, 2
    x0, noise = torch.randn(B, L, D, generator=g), torch.randn(2, B, L, D, generator=g)
    sigmas, rtg = torch.tensor([0.5, 3.0]), torch.rand(B, 1, generator=g)
    mask = (torch.arange(L) > C).expand(B, L).clone()
    mask[0, -1] = False  # a padded step of window 0
    echo = errors(Echo(), x0, mask, rtg, sigmas, noise, C)
    for k, s in enumerate(sigmas):
        expected = torch.stack([(s**2 * noise[k, b][mask[b]] ** 2).mean() for b in range(B)])
        torch.testing.assert_close(echo["conditional"][k], expected)
        torch.testing.assert_close(echo["unconditional"][k], expected)
    zero = errors(Zero(), x0, mask, rtg, sigmas, noise, C)
    expected = torch.stack([(x0[b][mask[b]] ** 2).mean() for b in range(B)])
    torch.testing.assert_close(zero["conditional"], expected.expand(2, B))
    # one level per window ([S, B]) is the same as the grid where every window has the same level
    per_window = errors(Echo(), x0, mask, rtg, sigmas[:, None].expand(2, B), noise, C)
    torch.testing.assert_close(per_window["conditional"], echo["conditional"])


def test_data_flips_against_hand_counts(tmp_path, monkeypatch):
    """benchmarks/data_flips.py: flipped episodes, first flip steps, steps past the threshold and returns, counted by
    hand on a padded batch; and the script on a synthetic dataset (no parts: the whole only), every field written."""
    import math

    import torch

    flips = _load("data_flips").flips
    nan = math.nan
    pitch = torch.tensor(
        [
            [0.0, 0.5, 2.0, 2.0, -3.0],  # past 90 degrees (1.571 rad) from step 2: 3 steps
            [0.0, -1.0, 1.0, nan, nan],  # upright, 3 steps long
            [-1.6, 0.0, 0.0, 0.0, 0.0],  # past at step 0 only
            [0.1, 0.1, nan, nan, nan],  # upright
        ],
        dtype=torch.float64,
    )
    returns, lengths = torch.tensor([1.0, 10.0, 3.0, 20.0]), torch.tensor([5, 3, 5, 2])
    got = flips(pitch, returns, lengths, 90.0)
    assert (got["episodes"], got["flipped_episodes"], got["flipped_share"]) == (4, 2, 0.5)
    assert got["first_flip_step_median"] == 0.0  # median of [2, 0]: torch takes the lower of two
    assert got["steps_flipped_share"] == pytest.approx(4 / 15)
    assert got["return_flipped_mean"] == pytest.approx(2.0) and got["return_upright_mean"] == pytest.approx(15.0)
    assert got["return_flipped_se"] == pytest.approx(math.sqrt(2.0) / math.sqrt(2))  # std 1.414 of [1, 3]
    assert flips(pitch, returns, lengths, 200.0)["flipped_episodes"] == 0
    # past by step 0: episode 2; by step 2 and after: episodes 0 and 2
    assert _load("data_flips").passed_by_step(pitch, 90.0, [0, 1, 2, 4, 9]) == [0.25, 0.25, 0.5, 0.5, 0.5]

    from torchrl_cplan.data._synthetic import write_synthetic_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("TORCHRL_CPLAN_CACHE", str(tmp_path / "cache"))
    write_synthetic_minari("test/flip-v0", [30, 20], obs_dim=3)
    out = tmp_path / "flips.json"
    subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "data_flips.py"), "--datasets", "test/flip-v0", "--steps", "0", "25"]
        + ["--out", str(out)],
        check=True,
        capture_output=True,
        timeout=300,
        cwd=ROOT,
    )
    result = json.loads(out.read_text())
    assert {"command", "date", "machine", "versions", "datasets"} <= set(result)
    (d,) = result["datasets"]
    assert d["all"]["episodes"] == 2 and d["parts"] == {}
    assert [(p["step"], p["states"]) for p in d["pitch_by_step"]] == [(0, 2), (25, 1)]
    assert all(0 <= p["passed_threshold_share"] <= 1 for p in d["pitch_by_step"])


def test_training_curve_shares_rises_and_plateau(tmp_path):
    """benchmarks/training_curve.py: shares of the paper's 2e5 x 512 samples, rises with the s.e. of the difference
    (by hand), the plateau rule of scores.py, a curve.json and a results file's entry, and errors naming the file."""
    curve = [
        {"step": 20000, "normalized_score_mean": 80.0, "normalized_score_std": 30.0, "episodes": 100,
         "denoising_mse": 0.0130, "denoising_mse_se": 0.0003},
        {"step": 10000, "normalized_score_mean": 70.0, "normalized_score_std": 40.0, "episodes": 100,
         "denoising_mse": 0.0150, "denoising_mse_se": 0.0004},
    ]  # fmt: skip
    (tmp_path / "curve.json").write_text(json.dumps(curve))
    flat = [{"step": s, "normalized_score_mean": 50.0, "normalized_score_std": 10.0, "episodes": 10} for s in (1, 2)]
    results = {"entries": [
        {"task": "hopper-medium-expert", "planner": "decision_diffuser", "seeds": [2], "teacher_batch_size": 512,
         "score_vs_teacher_steps": flat},
        {"task": "hopper-medium-expert", "planner": "consistency", "seeds": [2], "score_vs_teacher_steps": flat},
    ], "in_progress": {
        "hopper-medium-expert seed 3": {"score_vs_teacher_steps": curve},
        "hopper-medium-expert seed 4": {"score_vs_teacher_steps": curve, "teacher_batch_size": 64},
    }}  # fmt: skip
    (tmp_path / "scores.json").write_text(json.dumps(results))
    out = tmp_path / "curve_out.json"
    result = _load("training_curve").main(
        ["--curve", "a", str(tmp_path / "curve.json"), "--curve", "b", str(tmp_path / "scores.json"), "2",
         "--task", "hopper-medium-expert", "--line", "90", "target", "--out", str(out)]
    )  # fmt: skip
    a, b = result["curves"]["a"], result["curves"]["b"]
    assert [r["step"] for r in a["points"]] == [10000, 20000]
    assert a["points"][0]["share_of_paper"] == pytest.approx(10000 * 256 / (200_000 * 512))
    assert b["points"][0]["share_of_paper"] == pytest.approx(1 * 512 / (200_000 * 512))
    rise = a["points"][1]
    assert rise["score_se"] == pytest.approx(3.0)
    assert (rise["rise"], rise["rise_se"]) == (pytest.approx(10.0), pytest.approx(5.0))  # hypot(3, 4)
    assert (rise["fit_fall"], rise["fit_fall_se"]) == (pytest.approx(0.0020), pytest.approx(0.0005))
    assert not a["plateau"] and b["plateau"]  # a rose by 2 s.e.; b is flat and carries no fit
    assert json.loads(out.read_text())["settings"]["lines"] == [[90.0, "target"]]
    assert out.with_suffix(".png").stat().st_size > 0
    running = _load("training_curve").main(
        ["--curve", "r", str(tmp_path / "scores.json"), "3", "--task", "hopper-medium-expert", "--out", str(out)]
    )["curves"]["r"]  # a run not finished yet: its in_progress teacher curve, at --batch-size
    assert running["points"] == a["points"]
    small = _load("training_curve").main(
        ["--curve", "r", str(tmp_path / "scores.json"), "4", "--task", "hopper-medium-expert", "--out", str(out)]
    )["curves"]["r"]  # a record that carries its teacher's batch: that batch, not --batch-size
    assert small["points"][0]["samples"] == 10000 * 64
    import torch

    from torchrl_cplan.checkpoint import FORMAT

    (tmp_path / "teacher").mkdir()  # a scores.py work dir: the curve's batch is the one its teacher trained with
    torch.save(
        {"format": FORMAT, "config": {"replay_buffer": {"batch_size": 32}}}, tmp_path / "teacher" / "checkpoint.pt"
    )
    beside = _load("training_curve").main(["--curve", "w", str(tmp_path / "curve.json"), "--out", str(out)])
    assert beside["curves"]["w"]["points"][0]["samples"] == 10000 * 32
    with pytest.raises(ValueError, match=r"scores.json: 0 Decision Diffuser entries .* seed 1"):
        _load("training_curve").main(["--curve", "c", str(tmp_path / "scores.json"), "1", "--out", str(out)])
    with pytest.raises(ValueError, match=r"scores.json: a curve.json holds a list"):
        _load("training_curve").main(["--curve", "c", str(tmp_path / "scores.json"), "--out", str(out)])


def test_training_curve_splits_each_points_episodes(tmp_path):
    """training_curve.py --split: each point's episodes under the score and the others' mean and s.e. (by hand), from
    the point's own episode_scores or from the evaluation beside a curve.json (normalised with its references); a
    point with neither, or a run without --split, carries no split."""
    curve = [
        {"step": 10, "normalized_score_mean": 35.0, "normalized_score_std": 1.0, "episodes": 4,
         "episode_scores": [0.0, 5.0, 60.0, 75.0]},
        {"step": 20, "normalized_score_mean": 25.0, "normalized_score_std": 1.0, "episodes": 2},
        {"step": 30, "normalized_score_mean": 25.0, "normalized_score_std": 1.0, "episodes": 2},
    ]  # fmt: skip
    (tmp_path / "curve.json").write_text(json.dumps(curve))
    (tmp_path / "curve_step20").mkdir()
    returns = {"returns": [100.0, 300.0], "reference_scores": [100, 500], "seeds": [1000]}
    evaluation = {"task": "hopper-medium-expert", "results": [returns]}
    (tmp_path / "curve_step20" / "results.json").write_text(json.dumps(evaluation))
    out = tmp_path / "split.json"
    main = _load("training_curve").main
    a, b, c = main(["--curve", "a", str(tmp_path / "curve.json"), "--split", "10", "--out", str(out)])["curves"]["a"][
        "points"
    ]
    assert a["split"] == {
        "threshold": 10.0, "episodes": 4, "under": 2, "others_mean": 67.5, "others_se": pytest.approx(7.5),
        "median": 32.5,
    }  # fmt: skip
    assert (b["split"]["under"], b["split"]["others_mean"], b["split"]["others_se"]) == (1, 50.0, None)  # 0 and 50
    assert "split" not in c  # neither its episodes nor an evaluation beside it
    assert json.loads(out.read_text())["settings"]["split"] == 10.0 and out.with_suffix(".png").stat().st_size > 0
    plain = main(["--curve", "a", str(tmp_path / "curve.json"), "--out", str(out)])["curves"]["a"]["points"]
    assert not any("split" in p for p in plain)


def test_over_n_puts_the_figure_together_from_several_runs(tmp_path):
    """Rows keyed by (planner, N), a later file's replacing an earlier one's; each gap to the reference row paired
    over the same resets (closed form); behaviour cloning as a row; mismatched resets refused, naming both."""
    over_n = _load("over_n")
    reference = [0.0, 1000.0]  # normalised score = returns / 10

    def results(path, rows, seeds=(0,)):
        rows = [
            {"method": m, "num_steps": n, "guidance_scale": w, "returns": r, "reference_scores": reference,
             "seeds": list(seeds), "ms_per_action_median": 10.0 * n, "num_envs": 3}
            for m, n, w, r in rows
        ]  # fmt: skip
        path.write_text(json.dumps({"results": rows, "task": "t", "checkpoint": "c.pt"}))
        return path

    grid = results(tmp_path / "grid.json", [("cp", 1, 5.0, [100, 200, 300]), ("cp", 2, 5.0, [0, 0, 0])])
    picked = results(tmp_path / "picked.json", [("cp", 2, 5.0, [500, 700, 600])])
    dd = results(tmp_path / "dd.json", [("dd", 20, 3.0, [600, 900, 600])])
    bc = tmp_path / "bc.json"
    bc.write_text(json.dumps({"returns": [800, 800, 800], "eval_seeds": [0], "steps_trained": 7}))
    out = tmp_path / "over_n.json"
    payload = over_n.main(["--results", str(grid), str(picked), str(dd), "--bc", str(bc), "--out", str(out)])
    rows = {(r["planner"], r["steps"]): r for r in payload["rows"]}
    assert sorted(rows) == [("cp", 1), ("cp", 2), ("dd", 20)]
    assert rows[("cp", 2)]["file"] == str(picked) and rows[("cp", 2)]["normalized_score_mean"] == pytest.approx(60)
    # dd - cp2 per episode: 10, 20, 0 -> mean 10, pstdev sqrt(200/3), s.e. that / sqrt(3)
    gap = rows[("dd", 20)]["gap_to_reference"]
    assert gap["mean"] == pytest.approx(10) and gap["paired_stderr"] == pytest.approx(math.sqrt(200 / 3) / math.sqrt(3))
    assert payload["behaviour_cloning"]["gap_to_reference"]["mean"] == pytest.approx(20)
    # bc - cp2: 30, 10, 20 -> the same spread
    assert payload["behaviour_cloning"]["gap_to_reference"]["paired_stderr"] == pytest.approx(gap["paired_stderr"])
    assert json.loads(out.read_text())["rows"] == payload["rows"] and out.with_suffix(".png").exists()

    other = results(tmp_path / "other.json", [("dd", 10, 3.0, [1, 2, 3])], seeds=(1,))
    with pytest.raises(ValueError, match="different evaluation seeds"):
        over_n.main(["--results", str(grid), str(other), "--out", str(tmp_path / "x.json")])
    with pytest.raises(ValueError, match="--reference dd:5"):
        over_n.main(["--results", str(dd), "--reference", "dd:5", "--out", str(tmp_path / "x.json")])


def test_report_figure_draws_every_seed_with_its_standard_error(tmp_path):
    import numpy as np

    report = _load("report")
    payload, episodes = _payload()
    points = report.seed_points(payload["entries"])
    assert list(points) == ["DD N=20", "CP N=2", "CP N=1", "BC"]  # no denoiser, no pick: not drawn
    for (planner, steps), arrays in episodes.items():
        label = next(c[2] for c in report.COLUMNS if c[:2] == (planner, steps))
        expected = [(s, a.mean(), a.std() / np.sqrt(len(a))) for s, a in enumerate(arrays)]
        assert np.allclose(points[label], expected)
    scores = tmp_path / "scores.json"
    scores.write_text(json.dumps(payload))
    report.main(["--scores", str(scores), "--figure", str(tmp_path / "seeds.png")])
    assert (tmp_path / "seeds.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scores.json", "seeds.png"]  # no temporary file left


def test_report_breakdown_splits_each_seeds_episodes_at_the_threshold(tmp_path):
    report = _load("report")
    payload, _ = _payload()
    dd_seed1 = [20.0, 79.9, 80.0, 100.0, 110.0]  # two under 80; 80 itself counts with the others
    for entry in payload["entries"]:
        if entry["planner"] == "decision_diffuser" and entry["seeds"] == [1]:
            entry["episode_scores"] = dd_seed1
        if entry["planner"] == "behaviour_cloning":
            entry["episode_scores"] = [90.0, 95.0]
    lines = report.breakdown(payload, 80).splitlines()
    assert lines[0].split(" | ")[5] == "episodes under 80"
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]
    # only entries that kept their episodes, seed by seed, in the table's column order
    assert [(r[1], r[2]) for r in rows] == [("0", "BC"), ("1", "DD N=20"), ("1", "BC")]
    assert rows[1][3:] == ["78.0", "80.0", "2 / 5", f"{(80 + 100 + 110) / 3:.1f}"]
    assert rows[0][3:] == ["92.5", "92.5", "0 / 2", "92.5"]
    scores = tmp_path / "scores.json"
    scores.write_text(json.dumps(payload))
    doc = tmp_path / "results.md"
    doc.write_text("a\n<!-- t:start -->\n<!-- t:end -->\nb\n<!-- t-episodes:start -->\nold\n<!-- t-episodes:end -->\n")
    report.main(["--scores", str(scores), "--readme", str(doc), "--block", "t", "--breakdown", "80"])
    body = doc.read_text()
    assert "old" not in body and "| hopper-medium-expert | 1 | DD N=20 | 78.0 |" in body
    assert body.index("| DD N=20 | CP N=1 |") < body.index("t-episodes:start")  # the score table stays in its own block
