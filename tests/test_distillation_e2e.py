"""End to end on a toy trajectory distribution: EDM teacher, guided consistency student, few-step samples.

Trajectories in 2-D stand still for the C history rows and the current state, then move in a straight line in one of
four directions. Returns: 1 for the two "east/north" modes, 0 for "west/south". Conditioned on R = 1 the
distribution is bimodal, so a sample must pick a mode: the conditional MEAN (what an undistilled teacher gives in
one step) lies between the two modes, much closer to the start.
"""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from torchrl_cplan import (
    ConsistencyPrecond,
    EDMLoss,
    EDMPrecond,
    GuidedConsistencyDistillationLoss,
    TemporalUnet,
    consistency_sampler,
    consistency_times,
    heun_sampler,
    karras_sigmas,
)
from torchrl_cplan.modules import inpaint_history

C, H, D = 2, 6, 2
ANGLES = torch.tensor([0.0, 0.5, 1.0, 1.5]) * math.pi
RETURNS = torch.tensor([1.0, 1.0, 0.0, 0.0])


def sample_windows(n, generator=None):
    mode = torch.randint(0, 4, (n,), generator=generator)
    start = 0.05 * torch.randn(n, 1, D, generator=generator)
    progress = (torch.arange(C + H) - C).clamp(min=0) / (H - 1)
    direction = torch.stack([ANGLES[mode].cos(), ANGLES[mode].sin()], -1)
    noise = 0.03 * torch.randn(n, C + H, D, generator=generator) * (progress > 0)[None, :, None]
    x = start + progress[None, :, None] * direction[:, None, :] + noise
    return TensorDict({"observation": x, "return_to_go": RETURNS[mode][:, None]}, [n]), mode


def fit(loss, steps, lr, updater=None):
    opt = torch.optim.Adam(loss.parameters(), lr=lr)
    for _ in range(steps):
        td, _ = sample_windows(128)
        opt.zero_grad()
        sum(v for k, v in loss(td).items() if k.startswith("loss")).backward()
        opt.step()
        if updater is not None:
            updater.step()


@pytest.fixture(scope="module")
def trained():
    torch.manual_seed(0)
    teacher = EDMPrecond(TemporalUnet(obs_dim=D, dim=16, dim_mults=(1, 2)))
    fit(EDMLoss(teacher, history_length=C), steps=400, lr=3e-3)
    student = ConsistencyPrecond.from_teacher(teacher)
    distill = GuidedConsistencyDistillationLoss(student, teacher, history_length=C, num_scales=18)
    fit(distill, steps=400, lr=1e-3, updater=SoftUpdate(distill, eps=0.95))
    return teacher.eval(), student.eval()


def endpoints_stats(x, return_to_go):
    end = x[:, -1]
    angle = torch.atan2(end[:, 1], end[:, 0]) % (2 * math.pi)
    mode = ((angle / (math.pi / 2)).round() % 4).long()
    good = return_to_go[:, 0] == 1
    return {
        "mean": end.mean(0),
        "std": end.std(0),
        "norm": end.norm(dim=-1).mean(),
        # among R = 1 samples: the share in mode 0 (the rest should be in mode 1), and the share off-condition
        "share_mode0": (mode[good] == 0).float().mean(),
        "off_condition": (mode[good] >= 2).float().mean(),
    }


@torch.no_grad()
def test_student_matches_teacher_in_one_and_two_steps(trained):
    teacher, student = trained
    gen = torch.Generator().manual_seed(1)
    td, _ = sample_windows(1000, gen)
    history, R = td["observation"][:, : C + 1], td["return_to_go"]
    inpaint = lambda y: inpaint_history(y, history)  # noqa: E731
    x_T = 80.0 * torch.randn(1000, C + H, D, generator=gen)
    samples = {
        "heun18": heun_sampler(
            teacher, x_T, karras_sigmas(18).flip(0), return_to_go=R, guidance_scale=1.0, inpaint=inpaint
        ),
        "cm1": consistency_sampler(
            student, x_T, [80.0], return_to_go=R, guidance_scale=1.0, inpaint=inpaint, generator=gen
        ),
        "cm2": consistency_sampler(
            student, x_T, consistency_times(2, 18), return_to_go=R, guidance_scale=1.0, inpaint=inpaint, generator=gen
        ),
    }
    ref = endpoints_stats(samples["heun18"], R)
    data = endpoints_stats(td["observation"], R)
    assert abs(ref["norm"] - data["norm"]) < 0.1  # the teacher itself is right
    for name in ("cm1", "cm2"):
        stats = endpoints_stats(samples[name], R)
        assert torch.equal(samples[name][:, : C + 1], history), name  # inpainting is exact
        # Mean and spread of the final state within 0.1 (the data's spread is about 0.7 per coordinate).
        assert (stats["mean"] - ref["mean"]).abs().max() < 0.1, (name, stats, ref)
        assert (stats["std"] - ref["std"]).abs().max() < 0.1, (name, stats, ref)
        assert abs(stats["norm"] - ref["norm"]) < 0.1, (name, stats, ref)
        # Both modes of R = 1 are sampled, and the condition is obeyed.
        assert 0.3 < stats["share_mode0"] < 0.7, (name, stats)
        assert stats["off_condition"] < 0.1, (name, stats)
    # Negative control: one step of the undistilled teacher is the conditional mean, between the modes.
    mean_only = endpoints_stats(inpaint(teacher(inpaint(x_T), 80.0, return_to_go=R)), R)
    assert mean_only["norm"] < ref["norm"] - 0.15
