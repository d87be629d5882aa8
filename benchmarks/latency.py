"""Milliseconds per action of the Decision Diffuser baseline and the consistency planner (paper Tables 5 and 6).

Same networks, same process, same run: for each network size and batch, one plain forward pass of the network (the
physical limit: N consistency steps cannot beat N forwards), then the planner per N. Median over many calls after a
warm-up. Network weights are random: latency does not depend on them.

    python benchmarks/latency.py                                   # CPU, both networks, batches 1 and 50
    python benchmarks/latency.py --compile --export                # + compiled and AOTInductor rows (CPU)
    python benchmarks/latency.py --device cuda --compile --out benchmarks/results/latency_gpu.json  # CUDA graphs

Every entry has a ``variant``: ``eager``; ``compiled`` (``--compile``: both planners with ``compile=...``, i.e.
``torch.compile`` of the denoiser, ``mode="reduce-overhead"`` / CUDA graphs on CUDA and inductor's default on CPU
unless ``--compile-mode`` / ``--compile-backend`` say otherwise); ``exported`` (``--export``: each planner written
by ``planner.export`` as one AOTInductor ``.pt2`` package, loaded back with ``torch._inductor.aoti_load_package``
and called on a history and fresh noise). Each variant's ``forward_ms`` / ``forward_cfg_ms`` is its limit: the
eager forward for eager rows, the forward compiled with the same options for the compiled and exported rows (listed
under ``forwards`` with its ``compile_s``), so that a speed-up over the limit stays honest. The first call of a
compiled planner is timed apart (``compile_s``, wall time of that call): compilation happens once per process,
network and shape, so only the first N of a network and batch pays it and the later N reuse the graph. Exported rows
record ``export_s`` (``torch.export`` + the AOTInductor build), ``load_s`` and ``first_call_s``; planners of more
than ``--export-max-calls`` network calls are not exported (one unrolled graph each) and listed under ``skipped``.

Writes ``benchmarks/results/latency.json`` (and a plot beside it). An entry whose single call would exceed
``--budget-s`` is not run; it is listed under ``skipped`` with its reason (never estimated).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from torchrl_cplan import TrajectoryPlanner  # noqa: E402
from torchrl_cplan.checkpoint import build_inverse_dynamics, build_student, build_teacher, model_config  # noqa: E402
from torchrl_cplan.data import Normalizer  # noqa: E402
from torchrl_cplan.modules.export import PlannerProgram  # noqa: E402
from torchrl_cplan.modules.planner import resolve_compile_options  # noqa: E402
from torchrl_cplan.progress import progress_bar  # noqa: E402

from _common import header, write_json  # noqa: E402

NETWORKS = {"paper": dict(dim=128, dim_mults=(1, 4, 8)), "cpu": dict(dim=32, dim_mults=(1, 2, 4))}
OBS_DIM, ACTION_DIM, HORIZON, HISTORY = 11, 3, 32, 8


def sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize(device)


def timed(fn, device, min_calls, min_seconds, max_calls, warmup):
    for _ in range(warmup):
        fn()
    sync(device)
    times, start = [], time.perf_counter()
    while len(times) < max_calls and (len(times) < min_calls or time.perf_counter() - start < min_seconds):
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    q = statistics.quantiles(times, n=4) if len(times) >= 4 else [min(times), None, max(times)]
    return {"ms": statistics.median(times), "q25": q[0], "q75": q[-1], "calls": len(times)}


def first_call(fn, device) -> float:
    """Seconds of one call of ``fn`` (for a compiled callable's first call: the compile and the call)."""
    sync(device)
    t0 = time.perf_counter()
    fn()
    sync(device)
    return time.perf_counter() - t0


def exported_call(planner, td, folder: Path, device):
    """Exports ``planner`` for ``td``'s batch, loads the package back, and returns ``(call, timings)``; a call
    draws fresh noise (the eager planner draws its own inside) and runs the package on the history."""
    batch = td.batch_size[0]
    path = folder / f"{planner.sampler.kind}{planner.sampler.num_steps}_b{batch}.pt2"
    t0 = time.perf_counter()
    planner.export(path, batch_size=batch, step_count=True)
    export_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    policy = torch._inductor.aoti_load_package(str(path))
    load_s = time.perf_counter() - t0
    noise_shape = (batch, *PlannerProgram(planner).noise_shape)
    history, step_count = td["observation_history"], td["step_count"].long()

    def call():
        return policy(history, torch.randn(noise_shape, device=device), step_count=step_count)

    with torch.no_grad():
        first_call_s = first_call(call, device)
    return call, {"export_s": export_s, "load_s": load_s, "first_call_s": first_call_s}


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
    parser.add_argument(
        "--compile", action="store_true", help="add compiled rows (both planners and the plain forwards)"
    )
    parser.add_argument(
        "--compile-mode", default=None, help="torch.compile mode (default: reduce-overhead on CUDA, default on CPU)"
    )
    parser.add_argument("--compile-backend", default=None, help="torch.compile backend (default: inductor)")
    parser.add_argument("--cuda-graphs", action="store_true", help="same as --compile --compile-mode reduce-overhead")
    parser.add_argument("--export", action="store_true", help="add AOTInductor rows (planner.export, .pt2)")
    parser.add_argument(
        "--export-max-calls", type=int, default=40, help="export only planners of at most this many network calls"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "latency.json"))
    args = parser.parse_args(argv)
    if args.cuda_graphs:
        args.compile, args.compile_mode = True, args.compile_mode or "reduce-overhead"
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    device = args.device

    entries, skipped, summary, forwards = [], [], {}, []
    variants = ["eager"] + (["compiled"] if args.compile else []) + (["exported"] if args.export else [])
    compile_kwargs = {k: v for k, v in (("mode", args.compile_mode), ("backend", args.compile_backend)) if v}
    compile_kwargs = resolve_compile_options(compile_kwargs, torch.device(device).type)
    cuda_graphs = device.startswith("cuda") and compile_kwargs.get("mode") in ("reduce-overhead", "max-autotune")
    package_dir = tempfile.TemporaryDirectory(prefix="cplan_latency_") if args.export else None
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
            x2, c2, R2 = torch.cat([x, x]), torch.cat([c_noise, c_noise]), torch.cat([R, R])
            timing = (device, args.min_calls, args.min_seconds, args.max_calls)
            # The limits: one plain forward of each raw network (the CFG one over the doubled batch), eager for the
            # eager rows, compiled with the same options for the compiled rows, and with inductor's defaults (the
            # kernels AOTInductor builds, no CUDA graphs) for the exported rows: the speed-ups stay honest.
            limits = {}
            for variant in variants:
                options = {"eager": None, "compiled": compile_kwargs, "exported": {}}[variant]
                same = [v for v in limits if limits[v]["options"] == options]
                if same:
                    limits[variant] = limits[same[0]]
                    continue
                s_net, t_net, compile_s = student.model, teacher.model, None
                if options is not None:
                    s_net, t_net = torch.compile(s_net, **options), torch.compile(t_net, **options)
                marks = options is not None and cuda_graphs and options == compile_kwargs

                def fwd_fn(s_net=s_net, marks=marks):
                    if marks:
                        torch.compiler.cudagraph_mark_step_begin()
                    return s_net(x, c_noise, return_to_go=R, guidance_scale=w)

                def fwd_cfg_fn(t_net=t_net, marks=marks):
                    if marks:
                        torch.compiler.cudagraph_mark_step_begin()
                    return t_net(x2, c2, return_to_go=R2)

                with torch.no_grad():
                    if options is not None:
                        compile_s = first_call(fwd_fn, device) + first_call(fwd_cfg_fn, device)
                    fwd = timed(fwd_fn, *timing, warmup=3)
                    fwd_cfg = timed(fwd_cfg_fn, *timing, warmup=3)
                limits[variant] = {"forward_ms": fwd["ms"], "forward_cfg_ms": fwd_cfg["ms"], "options": options}
                forwards.append(
                    {
                        "network": net_name,
                        "batch": batch,
                        "variant": variant,
                        "compile_options": None if options is None else {k: str(v) for k, v in options.items()},
                        "forward_ms": fwd["ms"],
                        "forward_cfg_ms": fwd_cfg["ms"],
                        "compile_s": compile_s,
                    }
                )
            fwd, fwd_cfg = limits["eager"]["forward_ms"], limits["eager"]["forward_cfg_ms"]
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
                    build = functools.partial(TrajectoryPlanner.decision_diffuser, teacher)
                    one_ms = fwd_cfg
                else:
                    build = functools.partial(TrajectoryPlanner.consistency, student)
                    one_ms = fwd
                build = functools.partial(
                    build, h, normalizer, num_steps=steps, horizon=HORIZON, history_length=HISTORY, seed=0
                )
                planner = build()
                predicted_s = planner.network_calls * one_ms / 1e3
                where = {"planner": planner_name, "steps": steps, "batch": batch, "network": net_name}
                if predicted_s > args.budget_s:
                    skipped.append(
                        {
                            **where,
                            "variant": "all",
                            "reason": f"{planner.network_calls} network calls of {one_ms:.0f} ms "
                            f"exceed the {args.budget_s:.0f} s budget per call",
                        }
                    )
                    continue
                for variant in variants:
                    extra = {}
                    if variant == "eager":
                        fn = functools.partial(planner, td)
                    elif variant == "compiled":
                        fn = functools.partial(build(compile=compile_kwargs), td)  # the same networks, compiled
                        extra["compile_s"] = first_call(fn, device)  # the compile, at this network's first N
                    else:
                        if planner.network_calls > args.export_max_calls:
                            skipped.append(
                                {
                                    **where,
                                    "variant": variant,
                                    "reason": f"{planner.network_calls} network calls exceed --export-max-calls "
                                    f"{args.export_max_calls} (one unrolled graph per planner)",
                                }
                            )
                            continue
                        fn, extra = exported_call(planner, td, Path(package_dir.name), device)
                    result = timed(fn, *timing, warmup=3 if predicted_s < 1 else 1)
                    limit = {k: limits[variant][k] for k in ("forward_ms", "forward_cfg_ms")}
                    entries.append(
                        {
                            **where,
                            "variant": variant,
                            "network_parameters": params,
                            "network_calls": planner.network_calls,
                            "ms_per_action": result["ms"],
                            "ms_q25": result["q25"],
                            "ms_q75": result["q75"],
                            "calls_timed": result["calls"],
                            **limit,
                            **extra,
                        }
                    )
            key = f"{net_name}/batch{batch}"
            summary[key] = {"forward_ms": fwd}
            for variant in variants:
                suffix = "" if variant == "eager" else f"_{variant}"
                by = {
                    (e["planner"], e["steps"]): e
                    for e in entries
                    if e["network"] == net_name and e["batch"] == batch and e["variant"] == variant
                }
                limit_ms = limits[variant]["forward_ms"]
                if variant != "eager":
                    summary[key][f"forward_ms{suffix}"] = limit_ms
                if ("cp", 2) in by:
                    summary[key][f"cp2_over_limit{suffix}"] = by[("cp", 2)]["ms_per_action"] / (2 * limit_ms)
                    if ("dd", 20) in by:
                        summary[key][f"speedup_cp2_vs_dd20{suffix}"] = (
                            by[("dd", 20)]["ms_per_action"] / by[("cp", 2)]["ms_per_action"]
                        )
    if package_dir is not None:
        package_dir.cleanup()

    payload = header(
        device,
        seeds=[args.seed],
        settings={
            "obs_dim": OBS_DIM,
            "action_dim": ACTION_DIM,
            "horizon": HORIZON,
            "history_length": HISTORY,
            "networks": {k: {"dim": v["dim"], "dim_mults": list(v["dim_mults"])} for k, v in NETWORKS.items()},
            "variants": variants,
            "compile": args.compile,
            "compile_options": {k: str(v) for k, v in compile_kwargs.items()} if args.compile else None,
            "cuda_graphs": bool(args.compile and cuda_graphs),
            "export": args.export,
        },
        entries=entries,
        skipped=skipped,
        summary=summary,
        forwards=forwards,
    )
    # the per-network headline figures the README quotes (eager), and the compiled / exported ones beside them
    for key, value in summary.items():
        for variant in variants:
            suffix = "" if variant == "eager" else f"_{variant}"
            for name in ("speedup_cp2_vs_dd20", "cp2_over_limit"):
                payload.setdefault(name + suffix, {})[key] = value.get(name + suffix)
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
        ns = sorted({e["steps"] for e in rows})
        planners = (("dd", "Decision Diffuser (Heun + CFG)", "o", "C0"), ("cp", "Consistency planner", "s", "C1"))
        for variant, style in (("eager", "-"), ("compiled", "--"), ("exported", ":")):
            mine = [e for e in rows if e.get("variant", "eager") == variant]
            if not mine:
                continue
            suffix = "" if variant == "eager" else f" ({variant})"
            for name, label, marker, color in planners:
                pts = sorted((e["steps"], e["ms_per_action"]) for e in mine if e["planner"] == name)
                if pts:
                    ax.plot(*zip(*pts), style, marker=marker, color=color, label=label + suffix)
            if variant != "exported":  # the exported rows share the compiled forward as their limit
                fwd = mine[0]["forward_ms"]
                ax.plot(ns, [n * fwd for n in ns], "k" + style, lw=1, label=f"N plain forwards{suffix} (limit)")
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
