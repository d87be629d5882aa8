"""Training samples per second of both stages, per execution option, side by side (and the loss each one reaches).

One teacher step (EDM + inverse dynamics losses, backward, gradient clipping, Adam, EMA of both networks) and one
distillation step (Algorithm 1: the guided teacher's Heun step, the target network, the student's forward and
backward, Adam, the target's soft update and the student's EMA), for the cpu and the paper network, for each option:

- ``fp32``: float32 eager (the default of the presets before ``long``);
- ``bf16``: ``torch.autocast(bfloat16)`` around the losses (float32 master weights; AMX / AVX-512 bf16 on this CPU);
- ``compile`` / ``bf16+compile``: the networks under ``torch.compile`` (inductor; what ``train.compile=true`` does);
- ``fused-adam``: ``torch.optim.Adam(fused=True)`` (``foreach`` is already the default where supported);
- ``bf16-inference`` (distillation only): bf16 autocast of the no-grad half of the step alone, the teacher's Heun
  step and the target network (``train.inference_amp=true``); the student trains in float32.

Timing: the options are built once, warmed up (the first two steps, which include compilation: reported as
``first_steps_s``), then timed in interleaved rounds of ``--steps`` steps on pre-sampled batches; the median round is
reported. Quality: each option then trains ``--loss-steps`` steps from the same seed on fresh batches of the real
dataset, and the mean loss over the last tenth is reported beside the float32 losses of ``--loss-seeds`` (their
spread is the seed-to-seed noise a faster option must stay within).

    python benchmarks/train_throughput.py                                      # both networks, every option
    python benchmarks/train_throughput.py --networks cpu --options fp32 bf16 --loss-steps 1000
    python benchmarks/train_throughput.py --device cuda --out benchmarks/results/train_throughput_gpu.json

Writes ``benchmarks/results/train_throughput.json`` (command, machine, versions, seeds).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch
from torchrl.objectives import SoftUpdate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from torchrl_cplan.checkpoint import build_inverse_dynamics, build_teacher, model_config  # noqa: E402
from torchrl_cplan.data import load_dataset  # noqa: E402
from torchrl_cplan.modules import ConsistencyPrecond  # noqa: E402
from torchrl_cplan.objectives import EDMLoss, GuidedConsistencyDistillationLoss, InverseDynamicsLoss  # noqa: E402
from torchrl_cplan.training import ExponentialMovingAverage, warmup_schedule  # noqa: E402

from _common import header, write_json  # noqa: E402

NETWORKS = {"cpu": {"dim": 32, "dim_mults": (1, 2, 4)}, "paper": {"dim": 128, "dim_mults": (1, 4, 8)}}
OPTIONS = ("fp32", "bf16", "compile", "bf16+compile", "fused-adam", "bf16-inference")
DISTILL_ONLY = ("bf16-inference",)
HISTORY, HORIZON = 8, 32
# The optimiser of each stage as the cpu and long presets run it (examples/config/{train_teacher,distill}_long.yaml).
STAGE_OPTIM = {
    "teacher": {"lr": 1e-3, "warmup_steps": 200, "ema_decay": 0.995},
    "distill": {"lr": 1e-4, "warmup_steps": 100, "ema_decay": 0.99},
}


class Stage:
    """One stage's networks, losses and optimiser under one option; ``step(batch)`` is one full update."""

    def __init__(self, stage: str, cfg: dict, option: str, device: torch.device, seed: int, teacher_state=None):
        torch.manual_seed(seed)
        self.stage, self.device = stage, device
        self.amp = option in ("bf16", "bf16+compile")  # autocast around the whole loss
        teacher = build_teacher(cfg).to(device)
        if teacher_state is not None:
            teacher.load_state_dict(teacher_state)
        if stage == "teacher":
            self.inverse_dynamics = build_inverse_dynamics(cfg).to(device)
            self.edm = EDMLoss(teacher, history_length=HISTORY)
            self.idm = InverseDynamicsLoss(self.inverse_dynamics)
            self.trained = [teacher, self.inverse_dynamics]
            params = [*teacher.parameters(), *self.inverse_dynamics.parameters()]
            if "compile" in option:
                teacher.model.compile()
                self.inverse_dynamics.compile()
        else:
            student = ConsistencyPrecond.from_teacher(teacher)
            self.loss = GuidedConsistencyDistillationLoss(
                student,
                teacher,
                history_length=HISTORY,
                inference_dtype=torch.bfloat16 if option == "bf16-inference" else None,
            ).to(device)
            self.target_updater = SoftUpdate(self.loss, eps=0.95)
            self.trained = [student]
            params = [p for p in self.loss.parameters() if p.requires_grad]
            if "compile" in option:
                student.model.compile()
                teacher.model.compile()
        self.params = params
        optim = STAGE_OPTIM[stage]
        self.optimizer = torch.optim.Adam(params, lr=optim["lr"], fused=True if option == "fused-adam" else None)
        self.scheduler = warmup_schedule(self.optimizer, optim["warmup_steps"])
        self.emas = [ExponentialMovingAverage(net, optim["ema_decay"]) for net in self.trained]

    def step(self, batch) -> float:
        windows, transitions = batch
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp):
            if self.stage == "teacher":
                loss = self.edm(windows)["loss_edm"] + self.idm(transitions)["loss_inverse_dynamics"]
            else:
                loss = self.loss(windows)["loss_consistency"]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, 1.0)
        self.optimizer.step()
        self.scheduler.step()
        if self.stage == "distill":
            self.target_updater.step()
        for ema, net in zip(self.emas, self.trained):
            ema.update(net)
        return float(loss.detach())


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(args, data, normalizer, stage: str, network: str, device: torch.device) -> list[dict]:
    batch_size = args.batch[network]
    cfg = model_config(
        data.obs_dim,
        data.action_dim,
        history_length=HISTORY,
        horizon=HORIZON,
        **NETWORKS[network] if not args.tiny else {"dim": 8, "dim_mults": (1, 2)},
    )
    generator = torch.Generator().manual_seed(0)
    windows = data.windows(
        history_length=HISTORY,
        horizon=HORIZON,
        batch_size=batch_size,
        normalizer=normalizer,
        generator=generator,
        device=device,
    )
    transitions = data.transitions(batch_size=batch_size, normalizer=normalizer, generator=generator, device=device)
    batches = [(windows.sample(), transitions.sample()) for _ in range(4)]
    teacher_state = build_teacher(cfg).state_dict() if stage == "distill" else None  # every option: one teacher
    built, rows = {}, []
    for option in [o for o in args.options if stage == "distill" or o not in DISTILL_ONLY]:
        start = time.perf_counter()
        built[option] = Stage(stage, cfg, option, device, seed=0, teacher_state=teacher_state)
        for b in batches[:2]:
            built[option].step(b)
        sync(device)
        rows.append(
            {
                "stage": stage,
                "network": network,
                "option": option,
                "batch": batch_size,
                "network_parameters": sum(p.numel() for p in built[option].trained[0].parameters()),
                "first_steps_s": time.perf_counter() - start,
                "rounds_steps_per_s": [],
            }
        )
    for r in range(args.rounds):  # interleaved: every option sees the same machine load
        for row in rows:
            runner = built[row["option"]]
            sync(device)
            t0 = time.perf_counter()
            for i in range(args.steps):
                runner.step(batches[i % len(batches)])
            sync(device)
            row["rounds_steps_per_s"].append(args.steps / (time.perf_counter() - t0))
    base = None
    for row in rows:
        row["steps_per_s"] = statistics.median(row["rounds_steps_per_s"])
        row["samples_per_s"] = row["steps_per_s"] * batch_size
        base = row["samples_per_s"] if row["option"] == "fp32" else base
    for row in rows:
        row["speedup_vs_fp32"] = row["samples_per_s"] / base if base else None
    del built
    if args.loss_steps:
        for row in rows:
            row["loss_steps"] = args.loss_steps
            row["loss_after"] = final_loss(
                stage, cfg, row["option"], device, 0, args.loss_steps, windows, transitions, generator, teacher_state
            )
        fp32_seed0 = next((r["loss_after"] for r in rows if r["option"] == "fp32"), None)
        seeds = [
            fp32_seed0  # the same computation: not run twice
            if s == 0 and fp32_seed0 is not None
            else final_loss(
                stage, cfg, "fp32", device, s, args.loss_steps, windows, transitions, generator, teacher_state
            )
            for s in args.loss_seeds
        ]
        for row in rows:
            row["fp32_loss_by_seed"] = dict(zip(map(str, args.loss_seeds), seeds))
    return rows


def final_loss(stage, cfg, option, device, seed, steps, windows, transitions, generator, teacher_state) -> float:
    """The mean loss over the last tenth of ``steps`` updates from ``seed``: the same batches (the buffers'
    ``generator`` reseeded) and the same loss noise for every option of a seed."""
    runner = Stage(stage, cfg, option, device, seed=seed, teacher_state=teacher_state)
    generator.manual_seed(seed)
    torch.manual_seed(seed)
    losses = [runner.step((windows.sample(), transitions.sample())) for _ in range(steps)]
    tail = losses[-max(1, steps // 10) :]
    return sum(tail) / len(tail)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--networks", nargs="+", default=list(NETWORKS), choices=list(NETWORKS))
    parser.add_argument("--stages", nargs="+", default=["teacher", "distill"], choices=["teacher", "distill"])
    parser.add_argument("--options", nargs="+", default=list(OPTIONS), choices=list(OPTIONS))
    parser.add_argument("--batch-cpu", type=int, default=256, help="batch of the cpu network (its preset's)")
    parser.add_argument("--batch-paper", type=int, default=32, help="batch of the paper network (512 in the paper)")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=5, help="timed steps per round")
    parser.add_argument("--loss-steps", type=int, default=1000, help="steps of the quality check (0: none)")
    parser.add_argument("--loss-seeds", nargs="+", type=int, default=[0, 1], help="float32 seeds for the spread")
    parser.add_argument("--dataset", default="cplan/hopper/medium-expert-v0")
    parser.add_argument("--datasets-root", default=None)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--tiny", action="store_true", help="a tiny network (the smoke test)")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "train_throughput.json"))
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    args.batch = {"cpu": args.batch_cpu, "paper": args.batch_paper}
    device = torch.device(args.device)
    if args.datasets_root:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(args.datasets_root).resolve())
    data = load_dataset(args.dataset)
    normalizer = data.fit_normalizer("gaussian")
    entries = []
    for network in args.networks:
        for stage in args.stages:
            entries += measure(args, data, normalizer, stage, network, device)
            print(
                f"{network} {stage}: "
                + ", ".join(f"{e['option']} {e['samples_per_s']:.0f}/s" for e in entries[-len(args.options) :]),
                flush=True,
            )
    settings = {
        k: getattr(args, k)
        for k in (
            "device",
            "networks",
            "stages",
            "options",
            "batch",
            "rounds",
            "steps",
            "loss_steps",
            "loss_seeds",
            "dataset",
            "tiny",
        )
    }
    write_json(
        Path(args.out),
        header(
            str(device),
            seeds=[0, *args.loss_seeds],
            settings={**settings, "optim": STAGE_OPTIM},
            entries=entries,
            torch_threads=torch.get_num_threads(),
        ),
    )


if __name__ == "__main__":
    main()
