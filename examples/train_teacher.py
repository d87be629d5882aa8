"""Stage 1: train the EDM teacher and the inverse dynamics model on an offline dataset (the paper's eq. 4).

The loop is an explicit gradient-step loop, as in TorchRL's offline sota-implementations (IQL, Decision
Transformer): TorchRL's ``Trainer`` is organised around a data collector and its batches, while offline training
samples two replay buffers (windows for the denoiser, transitions for the inverse dynamics) at every step, keeps an
EMA of the weights and must resume exactly. ``update()`` below is one step;
:func:`torchrl_cplan.training.gradient_steps` (shared with distillation) runs it with the progress bar, the logging
and checkpoint cadence and a clean stop on Ctrl-C.

Every step: one window batch and one transition batch from the same seeded generator, ``loss_edm +
inverse_dynamics_weight * loss_inverse_dynamics`` (one Adam optimiser over both networks), gradient clipping, a
warm-up schedule, then an EMA update of both networks. The checkpoint (``torchrl_cplan/checkpoint.py`` layout)
stores the EMA weights in ``teacher`` / ``inverse_dynamics`` (what the planners sample with) and everything needed
to resume bit for bit in ``training``.

Examples:
    python examples/train_teacher.py                                  # cpu preset, PointMaze U-Maze
    python examples/train_teacher.py --config-name train_teacher_paper env=hopper-medium-expert logger=wandb
    torchrun --nproc_per_node 2 examples/train_teacher.py device=cpu  # DistributedDataParallel (gloo)
    python examples/train_teacher.py run_dir=runs/teacher/X checkpoint.resume=true
"""

from __future__ import annotations

import gc
import warnings

import hydra
import torch
from omegaconf import DictConfig
from torch.nn.parallel import DistributedDataParallel

from torchrl_cplan.checkpoint import build_inverse_dynamics, build_teacher, load_state
from torchrl_cplan.data import Normalizer
from torchrl_cplan.objectives import EDMLoss, InverseDynamicsLoss, TeacherObjective
from torchrl_cplan.training import autocast, optimizer_step, restore_rng_state

import utils


def train(cfg: DictConfig) -> str:
    """Runs stage 1 and returns the checkpoint path."""
    ctx = utils.setup(cfg)
    data = utils.make_offline_data(
        cfg.env.dataset_id, cfg.env.goal_key, cfg.env.datasets_root, cfg.env.cache_root, ctx=ctx
    )
    resume = utils.load_resume(cfg, "teacher")
    model = utils.make_model_config(cfg, data)
    if resume is not None:
        utils.check_fits(resume["model"], data, cfg.checkpoint.path)
        if resume["model"] != model:
            raise ValueError(
                f"checkpoint.resume: the network/window config differs from the one in "
                f"{cfg.checkpoint.path!r} ({resume['model']} vs {model})."
            )
        normalizer = Normalizer.from_state_dict(resume["normalizer"])
    else:
        normalizer = data.fit_normalizer(cfg.replay_buffer.normalizer)

    rb_cfg = cfg.replay_buffer
    start = utils.start_options(rb_cfg)
    if resume is not None:  # a sampling option, not the network: a change is allowed, but said
        before = utils.start_options(resume.get("config", {}).get("replay_buffer", {}))
        if before != start:
            warnings.warn(
                f"checkpoint.resume: replay_buffer start_steps / start_share change from {before} (in "
                f"{cfg.checkpoint.path!r}) to {start}: the windows are sampled differently from here on.",
                stacklevel=1,
            )
    batch_size = utils.per_rank_batch(rb_cfg.batch_size, ctx)
    generator = torch.Generator().manual_seed(cfg.seed + 7919 * ctx.rank)
    windows = data.windows(
        history_length=rb_cfg.history_length,
        horizon=rb_cfg.horizon,
        batch_size=batch_size,
        gamma=rb_cfg.gamma,
        truncation=rb_cfg.truncation,
        normalizer=normalizer,
        generator=generator,
        device=ctx.device,
        **start,
    )
    transitions = data.transitions(batch_size=batch_size, normalizer=normalizer, device=ctx.device, generator=generator)

    teacher = build_teacher(model).to(ctx.device)
    inverse_dynamics = build_inverse_dynamics(model).to(ctx.device)
    objective = TeacherObjective(
        EDMLoss(
            teacher,
            history_length=rb_cfg.history_length,
            p_uncond=cfg.loss.p_uncond,
            P_mean=cfg.loss.P_mean,
            P_std=cfg.loss.P_std,
            goal_conditioned=cfg.loss.goal_conditioned,
            next_state_weight=cfg.loss.get("next_state_weight", 1.0),
        ),
        InverseDynamicsLoss(inverse_dynamics),
        cfg.loss.inverse_dynamics_weight,
    )
    optimizer, scheduler = utils.make_optimizer(cfg.optim, objective.parameters())
    emas = {
        "teacher": utils.make_ema(teacher, cfg.optim),
        "inverse_dynamics": utils.make_ema(inverse_dynamics, cfg.optim),
    }
    step, logger_state = 0, None
    if resume is not None:
        tr = resume["training"]
        load_state(teacher, tr["teacher"], "raw teacher", cfg.checkpoint.path)
        load_state(inverse_dynamics, tr["inverse_dynamics"], "raw inverse dynamics", cfg.checkpoint.path)
        for name, ema in emas.items():
            utils.resume_ema(ema, tr["ema"][name])
        optimizer.load_state_dict(tr["optimizer"])
        scheduler.load_state_dict(tr["scheduler"])
        step, logger_state = tr["step"], tr.get("logger")
    if cfg.train.compile:
        teacher.model.compile()
        inverse_dynamics.compile()
    model_fn = DistributedDataParallel(objective, forward_sync_buffers=False) if ctx.enabled else objective
    logger = utils.make_logger(cfg, ctx, logger_state, resume_step=step if resume is not None else None)
    generators = {"replay_buffer": generator}

    def payload(step: int) -> dict:
        return {
            "model": model,
            "normalizer": normalizer.state_dict(),
            "return_stats": windows.return_stats,
            "teacher": emas["teacher"].module.state_dict(),
            "inverse_dynamics": emas["inverse_dynamics"].module.state_dict(),
            "dataset": utils.dataset_section(cfg.env, data),
            "config": utils.resolved_config(cfg),
            "training": utils.training_state(
                step,
                generators,
                stage="teacher",
                world_size=ctx.world_size,
                teacher=teacher.state_dict(),
                inverse_dynamics=inverse_dynamics.state_dict(),
                ema={name: ema.state_dict() for name, ema in emas.items()},
                optimizer=optimizer.state_dict(),
                scheduler=scheduler.state_dict(),
                logger=None if logger is None else logger.state_dict(),
            ),
        }

    if resume is not None:  # last: everything above may draw random numbers
        restore_rng_state(resume["training"]["rng"], generators)

    def update() -> dict:
        batch, trans = windows.sample(), transitions.sample()
        with autocast(ctx.device, cfg.train.amp):
            loss, metrics = model_fn(batch, trans)
        grad_norm = optimizer_step(loss, optimizer, scheduler, cfg.optim.grad_clip)
        for name, net in (("teacher", teacher), ("inverse_dynamics", inverse_dynamics)):
            emas[name].update(net)
        return {
            **{f"train/{k}": v for k, v in metrics.items()},
            "train/loss": loss.detach(),
            "train/grad_norm": grad_norm,
            "train/lr": scheduler.get_last_lr()[0],
        }

    step, interrupted = utils.run_gradient_steps(
        cfg,
        ctx,
        update,
        step=step,
        logger=logger,
        payload=payload,
        desc="teacher",
        postfix=("train/loss", "train/loss_edm"),
    )
    model_fn = None  # DDP's reducer holds the process group: free it before finish() destroys the group
    gc.collect()  # (freed after the destroy, gloo's destructor can wait forever on a peer that has exited)
    return utils.finish(cfg, payload(step), objective, ctx, interrupted=interrupted, step=step)


@hydra.main(config_path="config", config_name="train_teacher", version_base=None)
def main(cfg: DictConfig) -> None:
    train(cfg)


if __name__ == "__main__":
    main()
