"""Milliseconds per action of the Decision Diffuser baseline and the consistency planner (paper Tables 5 and 6).

Same networks, same process, same run: for each network size and batch, one plain forward pass of the network (the
physical limit: N consistency steps cannot beat N forwards), then the planner per N. Median over many calls after a
warm-up. Network weights are random: latency does not depend on them.

    python benchmarks/latency.py                                   # CPU, both networks, batches 1 and 50
    python benchmarks/latency.py --device cuda --compile --cuda-graphs --out benchmarks/results/latency_gpu.json

Writes ``benchmarks/results/latency.json`` (and a plot beside it). An entry whose single call would exceed
``--budget-s`` is not run; it is listed under ``skipped`` with its reason (never estimated).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from torchrl_cplan import TrajectoryPlanner  # noqa: E402
from torchrl_cplan.checkpoint import build_inverse_dynamics, build_student, build_teacher, model_config  # noqa: E402
from torchrl_cplan.data import Normalizer  # noqa: E402
from torchrl_cplan.progress import progress_bar  # noqa: E402

from _common import header, write_json  # noqa: E402

NETWORKS = {"paper": dict(dim=128, dim_mults=(1, 4, 8)), "cpu": dict(dim=32, dim_mults=(1, 2, 4))}
OBS_DIM, ACTION_DIM, HORIZON, HISTORY = 11, 3, 32, 8


def timed(fn, device, min_calls, min_seconds, max_calls, warmup):
    def sync():
        if device.startswith("cuda"):
            torch.cuda.synchronize(device)

    for _ in range(warmup):
        fn()
    sync()
    times, start = [], time.perf_counter()
    while len(times) < max_calls and (len(times) < min_calls or time.perf_counter() - start < min_seconds):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    q = statistics.quantiles(times, n=4) if len(times) >= 4 else [min(times), None, max(times)]
    return {"ms": statistics.median(times), "q25": q[0], "q75": q[-1], "calls": len(times)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--networks", nargs="+", default=list(NETWORKS), choices=list(NETWORKS))
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 50])
    parser.add_argument("--dd-steps", nargs="+", type=int, default=[1, 2, 5, 10, 20, 40, 100])
    parser.add_argument("--cp-steps", nargs="+", type=int, default=[1, 2, 5, 10, 20, 40])
    parser.add_argument("--min-calls", type=int, default=10)
    parser.add_argument("--min-seconds", type=float, default=2.0)
    parser.add_argument("--max-calls", type=int, default=300)
    parser.add_argument("--budget-s", type=float, default=30.0, help="skip entries whose one call would take longer")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--compile", action="store_true", help="run the denoiser under torch.compile")
    parser.add_argument("--cuda-graphs", action="store_true", help="torch.compile(mode='reduce-overhead')")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "latency.json"))
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    device = args.device

    entries, skipped, summary = [], [], {}
    for net_name in args.networks:
        cfg = model_config(OBS_DIM, ACTION_DIM, history_length=HISTORY, horizon=HORIZON, **NETWORKS[net_name])
        teacher, student = build_teacher(cfg).to(device).eval(), build_student(cfg).to(device).eval()
        h = build_inverse_dynamics(cfg).to(device).eval()
        normalizer = Normalizer.identity(OBS_DIM).to(device)
        params = sum(p.numel() for p in teacher.parameters())
        for batch in args.batches:
            x = torch.randn(batch, HISTORY + HORIZON, OBS_DIM, device=device)
            c_noise = torch.zeros(batch, device=device)
            R, w = torch.ones(batch, 1, device=device), torch.ones(batch, device=device)
            with torch.no_grad():
                fwd = timed(
                    lambda: student.model(x, c_noise, return_to_go=R, guidance_scale=w),
                    device,
                    args.min_calls,
                    args.min_seconds,
                    args.max_calls,
                    warmup=3,
                )
                fwd_cfg = timed(
                    lambda: teacher.model(
                        torch.cat([x, x]), torch.cat([c_noise, c_noise]), return_to_go=torch.cat([R, R])
                    ),
                    device,
                    args.min_calls,
                    args.min_seconds,
                    args.max_calls,
                    warmup=3,
                )
            td = TensorDict(
                {
                    "observation_history": torch.randn(batch, (HISTORY + 1) * OBS_DIM, device=device),
                    "step_count": torch.full((batch, 1), 50, device=device),
                },
                [batch],
            )
            runs = [("dd", n) for n in args.dd_steps] + [("cp", n) for n in args.cp_steps]
            for planner_name, steps in progress_bar(runs, desc=f"{net_name} network, batch {batch}"):
                if planner_name == "dd":
                    planner = TrajectoryPlanner.decision_diffuser(
                        teacher, h, normalizer, num_steps=steps, horizon=HORIZON, history_length=HISTORY, seed=0
                    )
                    predicted_s = planner.network_calls * fwd_cfg["ms"] / 1e3
                else:
                    planner = TrajectoryPlanner.consistency(
                        student, h, normalizer, num_steps=steps, horizon=HORIZON, history_length=HISTORY, seed=0
                    )
                    predicted_s = planner.network_calls * fwd["ms"] / 1e3
                if predicted_s > args.budget_s:
                    skipped.append(
                        {
                            "planner": planner_name,
                            "steps": steps,
                            "batch": batch,
                            "network": net_name,
                            "reason": f"{planner.network_calls} network calls of "
                            f"{fwd_cfg['ms'] if planner_name == 'dd' else fwd['ms']:.0f} ms "
                            f"exceed the {args.budget_s:.0f} s budget per call",
                        }
                    )
                    continue
                if args.compile or args.cuda_graphs:
                    planner.compile_denoiser(mode="reduce-overhead" if args.cuda_graphs else None)
                result = timed(
                    lambda: planner(td),
                    device,
                    args.min_calls,
                    args.min_seconds,
                    args.max_calls,
                    warmup=3 if predicted_s < 1 else 1,
                )
                entries.append(
                    {
                        "planner": planner_name,
                        "steps": steps,
                        "batch": batch,
                        "network": net_name,
                        "network_parameters": params,
                        "network_calls": planner.network_calls,
                        "ms_per_action": result["ms"],
                        "ms_q25": result["q25"],
                        "ms_q75": result["q75"],
                        "calls_timed": result["calls"],
                        "forward_ms": fwd["ms"],
                        "forward_cfg_ms": fwd_cfg["ms"],
                    }
                )
            by = {(e["planner"], e["steps"]): e for e in entries if e["network"] == net_name and e["batch"] == batch}
            key = f"{net_name}/batch{batch}"
            summary[key] = {"forward_ms": fwd["ms"]}
            if ("cp", 2) in by:
                summary[key]["cp2_over_limit"] = by[("cp", 2)]["ms_per_action"] / (2 * fwd["ms"])
                if ("dd", 20) in by:
                    summary[key]["speedup_cp2_vs_dd20"] = (
                        by[("dd", 20)]["ms_per_action"] / by[("cp", 2)]["ms_per_action"]
                    )

    payload = header(
        device,
        seeds=[args.seed],
        settings={
            "obs_dim": OBS_DIM,
            "action_dim": ACTION_DIM,
            "horizon": HORIZON,
            "history_length": HISTORY,
            "networks": {k: {"dim": v["dim"], "dim_mults": list(v["dim_mults"])} for k, v in NETWORKS.items()},
            "compile": args.compile,
            "cuda_graphs": args.cuda_graphs,
        },
        entries=entries,
        skipped=skipped,
        summary=summary,
    )
    # the per-network headline figures the README quotes
    for key, value in summary.items():
        payload.setdefault("speedup_cp2_vs_dd20", {})[key] = value.get("speedup_cp2_vs_dd20")
        payload.setdefault("cp2_over_limit", {})[key] = value.get("cp2_over_limit")
    out = write_json(args.out, payload)
    plot(payload, out.with_suffix(".png"))
    for key, value in summary.items():
        print(key, {k: round(v, 3) for k, v in value.items()})
    print(f"wrote {out}")


def plot(payload, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sorted({(e["network"], e["batch"]) for e in payload["entries"]})
    if not panels:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.8), squeeze=False)
    for ax, (net, batch) in zip(axes[0], panels):
        rows = [e for e in payload["entries"] if e["network"] == net and e["batch"] == batch]
        for name, label, marker in (("dd", "Decision Diffuser (Heun + CFG)", "o"), ("cp", "Consistency planner", "s")):
            pts = sorted((e["steps"], e["ms_per_action"]) for e in rows if e["planner"] == name)
            if pts:
                ax.plot(*zip(*pts), marker=marker, label=label)
        fwd = rows[0]["forward_ms"]
        ns = sorted({e["steps"] for e in rows})
        ax.plot(ns, [n * fwd for n in ns], "k--", lw=1, label="N plain forwards (limit)")
        ax.set(
            xscale="log",
            yscale="log",
            xlabel="N (steps)",
            ylabel="ms per action",
            title=f"{net} network, batch {batch}",
        )
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"latency on {payload['machine']['device']} ({payload['machine']['processor']})", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
