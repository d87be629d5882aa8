"""Stage 2: distil the consistency student from a stage-1 checkpoint (guided consistency distillation, Algorithm 1).

The student starts as a copy of the teacher's EMA network (plus a zero-initialised guidance-scale embedding); each
step draws a window batch, ``n ~ U{1..N-1}`` and ``w ~ U[w_min, w_max]`` inside
:class:`~torchrl_cplan.objectives.GuidedConsistencyDistillationLoss`, takes one Adam step on the student, updates
the target network ``theta^-`` with ``SoftUpdate(eps=mu)`` and the sampling EMA of the student. An explicit loop
for the reasons given in ``train_teacher.py`` (TorchRL's ``Trainer`` needs a collector).

The checkpoint keeps the stage-1 sections (``model``, ``normalizer``, ``return_stats``, ``teacher``,
``inverse_dynamics``, ``dataset``) and adds ``student`` (the EMA weights), so that one file builds both planners.

Examples:
    python examples/distill.py teacher_checkpoint=runs/teacher/X/checkpoint.pt
    python examples/distill.py --config-name distill_paper teacher_checkpoint=... logger=wandb
    torchrun --nproc_per_node 2 examples/distill.py teacher_checkpoint=... device=cpu
"""

from __future__ import annotations

import gc

import hydra
import torch
from omegaconf import DictConfig
from torch.nn.parallel import DistributedDataParallel
from torchrl.objectives import SoftUpdate

from torchrl_cplan.checkpoint import build_teacher, load_checkpoint, load_state
from torchrl_cplan.modules import ConsistencyPrecond
from torchrl_cplan.objectives import GuidedConsistencyDistillationLoss
from torchrl_cplan.training import autocast, optimizer_step, restore_rng_state

import utils

STAGE1_SECTIONS = ("model", "normalizer", "return_stats", "teacher", "inverse_dynamics", "dataset", "config")


def train(cfg: DictConfig) -> str:
    """Runs stage 2 and returns the checkpoint path."""
    ctx = utils.setup(cfg)
    source = load_checkpoint(cfg.teacher_checkpoint, require=STAGE1_SECTIONS)
    resume = utils.load_resume(cfg, "distill")
    ds = source["dataset"]
    data = utils.make_offline_data(
        ds["id"],
        ds.get("goal_key"),
        cfg.dataset.datasets_root or ds.get("datasets_root"),
        cfg.dataset.cache_root,
        ctx=ctx,
    )
    model = source["model"]
    utils.check_fits(model, data, cfg.teacher_checkpoint)
    teacher_cfg = source["config"]
    goal_conditioned = cfg.loss.goal_conditioned
    if goal_conditioned is None:
        goal_conditioned = bool(teacher_cfg.get("loss", {}).get("goal_conditioned", False))

    generator = torch.Generator().manual_seed(cfg.seed + 7919 * ctx.rank)
    batch_size = utils.per_rank_batch(cfg.replay_buffer.batch_size, ctx)
    start = utils.start_options(cfg.replay_buffer, utils.start_options(teacher_cfg.get("replay_buffer", {})))
    windows = data.checkpoint_windows(source, batch_size=batch_size, generator=generator, device=ctx.device, **start)

    teacher = build_teacher(model)
    load_state(teacher, source["teacher"], "teacher", cfg.teacher_checkpoint)
    teacher = teacher.to(ctx.device).requires_grad_(False).eval()
    student = ConsistencyPrecond.from_teacher(teacher).requires_grad_(True).train()
    loss_cfg = cfg.loss
    loss_module = GuidedConsistencyDistillationLoss(
        student,
        teacher,
        history_length=model["history_length"],
        num_scales=loss_cfg.num_scales,
        guidance_scale_min=loss_cfg.guidance_scale_min,
        guidance_scale_max=loss_cfg.guidance_scale_max,
        solver=loss_cfg.solver,
        distance=loss_cfg.distance,
        weighting=loss_cfg.weighting,
        goal_conditioned=goal_conditioned,
        next_state_weight=loss_cfg.get("next_state_weight", 1.0),
        zero_start_sigma=loss_cfg.get("zero_start_sigma"),
        zero_start_share=loss_cfg.get("zero_start_share", 0.0),
        zero_start_ode_steps=loss_cfg.get("zero_start_ode_steps", 0),
        zero_start_ode_share=loss_cfg.get("zero_start_ode_share", 0.25),
        zero_start_ode_weight=loss_cfg.get("zero_start_ode_weight", 1.0),
        inference_dtype=torch.bfloat16 if cfg.train.get("inference_amp") else None,
    )
    target_updater = SoftUpdate(loss_module, eps=loss_cfg.target_ema)  # before the first forward
    optimizer, scheduler = utils.make_optimizer(cfg.optim, loss_module.parameters())
    ema = utils.make_ema(student, cfg.optim)
    step, logger_state = 0, None
    if resume is not None:
        if resume["model"] != model:
            raise ValueError(f"checkpoint.resume: {cfg.checkpoint.path!r} was distilled from another network.")
        tr = resume["training"]
        loss_module.load_state_dict(tr["loss"])
        utils.resume_ema(ema, tr["ema"])
        optimizer.load_state_dict(tr["optimizer"])
        scheduler.load_state_dict(tr["scheduler"])
        step, logger_state = tr["step"], tr.get("logger")
    if cfg.train.compile:
        student.model.compile()
        teacher.model.compile()
    loss_fn = DistributedDataParallel(loss_module, forward_sync_buffers=False) if ctx.enabled else loss_module
    logger = utils.make_logger(cfg, ctx, logger_state, resume_step=step if resume is not None else None)
    generators = {"replay_buffer": generator}

    def payload(step: int) -> dict:
        return {
            **{key: source[key] for key in ("model", "normalizer", "return_stats", "teacher", "inverse_dynamics")},
            "student": ema.module.state_dict(),
            "guidance_range": [float(loss_cfg.guidance_scale_min), float(loss_cfg.guidance_scale_max)],
            "dataset": {**source["dataset"], "teacher_checkpoint": str(cfg.teacher_checkpoint)},
            "config": utils.resolved_config(cfg),
            "training": utils.training_state(
                step,
                generators,
                stage="distill",
                world_size=ctx.world_size,
                teacher_config=teacher_cfg,
                goal_conditioned=goal_conditioned,
                loss=loss_module.state_dict(),
                ema=ema.state_dict(),
                optimizer=optimizer.state_dict(),
                scheduler=scheduler.state_dict(),
                logger=None if logger is None else logger.state_dict(),
            ),
        }

    if resume is not None:
        restore_rng_state(resume["training"]["rng"], generators)

    def update() -> dict:
        with autocast(ctx.device, cfg.train.amp):
            out = loss_fn(windows.sample())
        loss = sum(value for key, value in out.items() if key.startswith("loss_"))
        grad_norm = optimizer_step(loss, optimizer, scheduler, cfg.optim.grad_clip)
        target_updater.step()
        ema.update(student)
        return {
            **{f"train/{k}": v for k, v in out.detach().items()},
            "train/grad_norm": grad_norm,
            "train/lr": scheduler.get_last_lr()[0],
        }

    bar = ("train/loss_consistency", "train/loss_zero_start")  # (the second where the term is on)
    step, interrupted = utils.run_gradient_steps(
        cfg, ctx, update, step=step, logger=logger, payload=payload, desc="distill", postfix=bar
    )
    loss_fn = None  # DDP's reducer holds the process group: free it before finish() destroys the group
    gc.collect()  # (freed after the destroy, gloo's destructor can wait forever on a peer that has exited)
    return utils.finish(cfg, payload(step), student, ctx, interrupted=interrupted, step=step)


@hydra.main(config_path="config", config_name="distill", version_base=None)
def main(cfg: DictConfig) -> None:
    train(cfg)


if __name__ == "__main__":
    main()
