"""What the planner's input checks cost per action: ``validate_args`` on against off, side by side.

The value checks (finite history, step counts, target return, guidance scale, the finite action and the sampler's
finite latent) each read a tensor back to the host: free of a device sync on a CPU, one sync each on a GPU. Both
planners of the cpu network (random weights: latency does not depend on them), batches 1 and 50, the two settings
interleaved call by call over ``--rounds`` rounds; the median of each is reported with their ratio.

    python benchmarks/validation_overhead.py
    python benchmarks/validation_overhead.py --device cuda --out benchmarks/results/validation_overhead_gpu.json

Writes ``benchmarks/results/validation_overhead.json`` (command, machine, versions, seed).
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

from _common import header, write_json  # noqa: E402

OBS_DIM, ACTION_DIM, HORIZON, HISTORY = 11, 3, 32, 8


def planners(method: str, steps: int, cfg: dict, device: str) -> dict[str, TrajectoryPlanner]:
    h, norm = build_inverse_dynamics(cfg), Normalizer.identity(OBS_DIM)
    kw = dict(num_steps=steps, history_length=HISTORY, horizon=HORIZON, seed=0, device=device)
    if method == "cp":
        net = build_student(cfg)
        make = TrajectoryPlanner.consistency
    else:
        net = build_teacher(cfg)
        make = TrajectoryPlanner.decision_diffuser
    return {
        "on": make(net, h, norm, validate_args=True, **kw).eval(),
        "off": make(net, h, norm, validate_args=False, **kw).eval(),
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 50])
    parser.add_argument("--points", nargs="+", default=["cp:2", "dd:20"], help="method:N")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--calls", type=int, default=20, help="calls per setting and round")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--tiny", action="store_true", help="a tiny network (the smoke test)")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "validation_overhead.json"))
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = {"dim": 8, "dim_mults": (1, 2)} if args.tiny else {"dim": 32, "dim_mults": (1, 2, 4)}
    cfg = model_config(OBS_DIM, ACTION_DIM, history_length=HISTORY, horizon=HORIZON, **net)
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    entries = []
    for point in args.points:
        method, steps = point.split(":")
        pair = planners(method, int(steps), cfg, args.device)
        for batch in args.batches:
            td = TensorDict(
                {
                    "observation_history": torch.randn(batch, (HISTORY + 1) * OBS_DIM, device=args.device),
                    "step_count": torch.full((batch, 1), 20, device=args.device),
                },
                [batch],
            )
            times = {"on": [], "off": []}
            with torch.no_grad():
                for planner in pair.values():  # warm-up
                    planner(td.clone())
                for _ in range(args.rounds):
                    for _ in range(args.calls):
                        for name, planner in pair.items():  # interleaved call by call
                            sync()
                            t0 = time.perf_counter()
                            planner(td.clone())
                            sync()
                            times[name].append(1e3 * (time.perf_counter() - t0))
            on, off = statistics.median(times["on"]), statistics.median(times["off"])
            entries.append(
                {
                    "method": method,
                    "num_steps": int(steps),
                    "batch": batch,
                    "ms_validate_on": on,
                    "ms_validate_off": off,
                    "on_over_off": on / off,
                    "calls_each": len(times["on"]),
                }
            )
            print(f"{method} N={steps} batch {batch}: on {on:.2f} ms, off {off:.2f} ms ({on / off:.3f}x)", flush=True)
    write_json(
        Path(args.out),
        header(
            args.device,
            seeds=[0],
            settings={k: getattr(args, k) for k in ("batches", "points", "rounds", "calls", "tiny")},
            network=net,
            entries=entries,
            torch_threads=torch.get_num_threads(),
        ),
    )


if __name__ == "__main__":
    main()
