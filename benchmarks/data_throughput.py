"""Data speed: converting a 1M-step Minari dataset, opening it from the cache, sampling windows and transitions.

    python benchmarks/data_throughput.py            # -> benchmarks/results/data_throughput.json

Two synthetic 1M-step datasets (obs dim 11, action dim 3): 1,000 episodes of 1,000 steps (like hopper-expert) and
50,000 episodes of 20 steps (many short episodes, the worst case for the converter). Windows: batch 512, H = 32,
C = 8 (the target: 20k windows/s or more, far above what a training step consumes).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import header, write_json  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", type=int, default=200, help="sampled batches per measurement")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "data_throughput.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    work = Path(tempfile.mkdtemp(prefix="cplan-bench-"))
    os.environ["MINARI_DATASETS_PATH"] = str(work / "minari")
    os.environ["TORCHRL_CPLAN_CACHE"] = str(work / "cache")
    from torchrl_cplan.data import load_dataset
    from torchrl_cplan.data._synthetic import write_synthetic_minari

    results = []
    try:
        for name, lengths in (("1000x1000", [1000] * 1000), ("50000x20", [20] * 50000)):
            write_synthetic_minari(f"bench/{name}-v0", lengths, obs_dim=11, action_dim=3, seed=args.seed)
            t0 = time.perf_counter()
            data = load_dataset(f"bench/{name}-v0")
            convert_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            data = load_dataset(f"bench/{name}-v0")
            open_s = time.perf_counter() - t0
            gen = torch.Generator().manual_seed(args.seed)
            windows = data.windows(history_length=8, horizon=32, batch_size=512, generator=gen)
            transitions = data.transitions(batch_size=512, generator=gen)
            rates = {}
            for label, buffer in (("windows_per_s", windows), ("transitions_per_s", transitions)):
                for _ in range(5):
                    buffer.sample()
                t0 = time.perf_counter()
                for _ in range(args.batches):
                    buffer.sample()
                rates[label] = args.batches * 512 / (time.perf_counter() - t0)
            results.append(
                {
                    "dataset": name,
                    "steps": int(sum(lengths)),
                    "episodes": len(lengths),
                    "convert_s": convert_s,
                    "open_from_cache_s": open_s,
                    **rates,
                }
            )
            print(results[-1])
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out = write_json(
        args.out,
        header(
            "cpu",
            seeds=[args.seed],
            settings={"batch_size": 512, "horizon": 32, "history_length": 8, "obs_dim": 11, "threads": args.threads},
            entries=results,
        ),
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
