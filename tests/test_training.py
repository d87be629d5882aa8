"""Training helpers: EMA of weights, RNG state capture, warm-up, loggers (wandb offline without a network)."""

import math
import random
import shutil

import numpy as np
import pytest
import torch
from torch import nn

from torchrl_cplan.training import (
    ExponentialMovingAverage,
    capture_rng_state,
    make_logger,
    native_bf16,
    parameters_fingerprint,
    read_csv_scalar,
    restore_rng_state,
    wandb_mode,
    warmup_schedule,
)


@pytest.mark.parametrize("avx512_bf16, amx, native", [(False, False, False), (True, False, True), (False, True, True)])
def test_native_bf16_on_cpu_is_avx512_bf16_or_amx(monkeypatch, avx512_bf16, amx, native):
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    assert native_bf16("cpu") is native and native_bf16(torch.device("cpu")) is native


class TestExponentialMovingAverage:
    def test_closed_form_without_warmup(self):
        net = nn.Linear(3, 2)
        ema = ExponentialMovingAverage(net, decay=0.9, warmup=False)
        before = net.weight.detach().clone()
        with torch.no_grad():
            net.weight.add_(1.0)
        ema.update(net)
        torch.testing.assert_close(ema.module.weight, 0.9 * before + 0.1 * net.weight.detach())

    def test_warmup_decay_and_raw_weights(self):
        net = nn.Linear(3, 2)
        ema = ExponentialMovingAverage(net, decay=0.999)
        assert ema.current_decay() == pytest.approx(1 / 10)
        ema.num_updates = 10_000
        assert ema.current_decay() == 0.999
        raw = ExponentialMovingAverage(net, decay=0.0)
        with torch.no_grad():
            net.weight.mul_(3.0)
        raw.update(net)
        torch.testing.assert_close(raw.module.weight, net.weight.detach())

    def test_buffers_copied_and_no_grad(self):
        net = nn.BatchNorm1d(4)
        ema = ExponentialMovingAverage(net)
        net.running_mean.fill_(2.0)
        ema.update(net)
        assert torch.equal(ema.module.running_mean, net.running_mean)
        assert not any(p.requires_grad for p in ema.module.parameters())

    def test_state_dict_round_trip(self):
        net = nn.Linear(3, 2)
        ema = ExponentialMovingAverage(net, decay=0.99)
        for _ in range(3):
            ema.update(net)
        other = ExponentialMovingAverage(nn.Linear(3, 2), decay=0.5)
        other.load_state_dict(ema.state_dict())
        assert other.num_updates == 3 and other.decay == 0.99
        assert torch.equal(other.module.weight, ema.module.weight)

    def test_rejects_bad_decay(self):
        with pytest.raises(ValueError, match="decay"):
            ExponentialMovingAverage(nn.Linear(1, 1), decay=1.0)
        with pytest.raises(ValueError, match="rampup_ratio"):
            ExponentialMovingAverage(nn.Linear(1, 1), rampup_ratio=0.0)

    def test_edm_rampup_half_life(self):
        """EDM's ramp: after n updates the half-life is ``r (n + 1)`` updates, capped by ``decay``."""
        ema = ExponentialMovingAverage(nn.Linear(1, 1), decay=0.9995, rampup_ratio=0.05)
        ema.num_updates = 9_999  # the 10,000th update: a half-life of 500 updates
        assert ema.current_decay() == pytest.approx(0.5 ** (1 / 500))
        assert ema.current_decay() ** 500 == pytest.approx(0.5)
        ema.num_updates = 40_000  # 0.05 * 40,001 updates would outgrow the cap's half-life of about 1,386
        assert ema.current_decay() == 0.9995
        ema.num_updates = 0  # the first update all but copies the weights
        assert ema.current_decay() == pytest.approx(0.5**20)

    def test_edm_rampup_average_in_closed_form(self):
        """Weights ``w_k = k`` averaged under the ramp r = 1 (``d_n = 0.5 ** (1 / (n + 1))``, cap 0.9): the EMA
        after each update equals the product-of-decays sum computed here in float64."""
        net = nn.Linear(1, 1, bias=False)
        with torch.no_grad():
            net.weight.fill_(0.0)
        ema = ExponentialMovingAverage(net, decay=0.9, rampup_ratio=1.0)
        expected = 0.0
        for k in range(1, 8):
            with torch.no_grad():
                net.weight.fill_(float(k))
            d = min(0.9, 0.5 ** (1.0 / k))
            expected = d * expected + (1 - d) * k
            ema.update(net)
            assert ema.module.weight.item() == pytest.approx(expected, rel=1e-6)
        assert 0.5 ** (1 / 6) < 0.9 < 0.5 ** (1 / 7)  # the ramp for 6 updates, the cap on the 7th

    def test_rampup_state_round_trip_and_older_states(self):
        ema = ExponentialMovingAverage(nn.Linear(3, 2), decay=0.99, rampup_ratio=0.05)
        other = ExponentialMovingAverage(nn.Linear(3, 2), decay=0.99)
        other.load_state_dict(ema.state_dict())
        assert other.rampup_ratio == 0.05
        state = ema.state_dict()
        del state["_extra_state"]["rampup_ratio"]  # a checkpoint written before the ramp existed
        other.load_state_dict(state)
        assert other.rampup_ratio is None and other.current_decay() == pytest.approx(1 / 10)


class TestRngState:
    def test_restores_every_generator(self):
        g = torch.Generator().manual_seed(3)
        state = capture_rng_state({"replay_buffer": g})
        first = (torch.rand(3), np.random.rand(3), random.random(), torch.rand(3, generator=g))
        restore_rng_state(state, {"replay_buffer": g})
        second = (torch.rand(3), np.random.rand(3), random.random(), torch.rand(3, generator=g))
        assert torch.equal(first[0], second[0]) and np.array_equal(first[1], second[1])
        assert first[2] == second[2] and torch.equal(first[3], second[3])

    def test_missing_generator_is_an_error(self):
        state = capture_rng_state({})
        with pytest.raises(KeyError, match="replay_buffer"):
            restore_rng_state(state, {"replay_buffer": torch.Generator()})


class TestWarmupSchedule:
    def test_linear_then_constant(self):
        opt = torch.optim.SGD([nn.Parameter(torch.zeros(1))], lr=1.0)
        sched = warmup_schedule(opt, 4)
        lrs = []
        for _ in range(6):
            lrs.append(opt.param_groups[0]["lr"])
            opt.step()
            sched.step()
        assert lrs == pytest.approx([0.25, 0.5, 0.75, 1.0, 1.0, 1.0])

    def test_cosine_decay_closed_form_and_resume(self):
        def lrs(steps, resume_at=None):
            opt = torch.optim.SGD([nn.Parameter(torch.zeros(1))], lr=2.0)
            sched = warmup_schedule(opt, 2, decay_steps=12, min_lr=0.2)
            out = []
            for k in range(steps):
                if k == resume_at:  # a resumed run: a new optimizer and schedule from the saved states
                    state = (opt.state_dict(), sched.state_dict())
                    opt = torch.optim.SGD([nn.Parameter(torch.zeros(1))], lr=2.0)
                    sched = warmup_schedule(opt, 2, decay_steps=12, min_lr=0.2)
                    opt.load_state_dict(state[0])
                    sched.load_state_dict(state[1])
                out.append(opt.param_groups[0]["lr"])
                opt.step()
                sched.step()
            return out

        got = lrs(15)
        # warm-up 1.0 (step 0), then 0.2 + 1.8 (1 + cos(pi p)) / 2 with p = min((k - 1) / 10, 1)
        expected = [1.0] + [0.2 + 0.9 * (1 + math.cos(math.pi * min((k - 1) / 10, 1.0))) for k in range(1, 15)]
        assert got == pytest.approx(expected)
        assert got[1] == pytest.approx(2.0) and got[11:] == pytest.approx([0.2] * 4)
        assert lrs(15, resume_at=6) == pytest.approx(got)  # fixed by its arguments, not by the run length
        with pytest.raises(ValueError, match="decay_steps"):
            warmup_schedule(torch.optim.SGD([nn.Parameter(torch.zeros(1))], lr=1.0), 5, decay_steps=5)


def test_parameters_fingerprint_changes_with_weights():
    net = nn.Linear(2, 2)
    a = parameters_fingerprint(net)
    with torch.no_grad():
        net.bias.add_(1e-3)
    assert not torch.equal(a, parameters_fingerprint(net))


class TestLoggers:
    def test_wandb_auto_is_offline_without_key(self, monkeypatch, tmp_path):
        monkeypatch.delenv("WANDB_API_KEY", raising=False)
        monkeypatch.delenv("WANDB_MODE", raising=False)
        monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.netrc
        assert wandb_mode("auto") == "offline"
        with pytest.raises(ValueError, match="wandb mode"):
            wandb_mode("sometimes")

    def test_wandb_offline_writes_run_files(self, monkeypatch, tmp_path):
        monkeypatch.delenv("WANDB_API_KEY", raising=False)
        monkeypatch.delenv("WANDB_MODE", raising=False)
        monkeypatch.setenv("HOME", str(tmp_path))
        logger = make_logger("wandb", str(tmp_path / "logs"), "unit", config={"optim": {"lr": 1e-3}})
        logger.log_scalar("train/loss", 0.5, step=1)
        logger.experiment.finish()
        runs = list((tmp_path / "logs" / "wandb").glob("offline-run-*"))
        assert runs and any(f.suffix == ".wandb" for f in runs[0].iterdir())

    def test_csv_logs_scalars_and_config(self, tmp_path):
        logger = make_logger("csv", str(tmp_path), "unit", config={"optim": {"lr": 1e-3}})
        logger.log_scalar("train/loss", 0.25, step=3)
        text = (tmp_path / "unit" / "scalars" / "train" / "loss.csv").read_text()
        assert text.strip() == "3,0.25"
        assert "lr" in (tmp_path / "unit" / "texts" / "hparams0.txt").read_text()

    def test_csv_resume_drops_rows_after_the_checkpoint(self, tmp_path):
        first = make_logger("csv", str(tmp_path), "unit")
        for step in (10, 20, 30):  # the checkpoint was at 20; step 30 was logged, then the run was killed
            first.log_scalar("train/loss", step / 100, step=step)
        first.log_scalar("lr", 1.0, step=10)
        resumed = make_logger("csv", str(tmp_path), "unit", state_dict=first.state_dict(), resume_step=20)
        resumed.log_scalar("train/loss", 0.35, step=30)
        rows = (tmp_path / "unit" / "scalars" / "train" / "loss.csv").read_text().split()
        assert rows == ["10,0.1", "20,0.2", "30,0.35"]
        assert (tmp_path / "unit" / "scalars" / "lr.csv").read_text().split() == ["10,1.0"]
        assert not list((tmp_path / "unit").rglob("*.tmp"))

    def test_csv_resume_of_a_copied_run_writes_to_the_copy(self, tmp_path):
        original = tmp_path / "original" / "logs"
        first = make_logger("csv", str(original), "teacher")
        for step in (10, 20, 30):
            first.log_scalar("train/loss", step / 100, step=step)
        before = (original / "teacher" / "scalars" / "train" / "loss.csv").read_text()
        copy = tmp_path / "copy" / "logs"  # the run folder copied to branch the run from its step-20 checkpoint
        shutil.copytree(original, copy)
        resumed = make_logger("csv", str(copy), "teacher", state_dict=first.state_dict(), resume_step=20)
        resumed.log_scalar("train/loss", 0.5, step=30)
        assert (original / "teacher" / "scalars" / "train" / "loss.csv").read_text() == before
        rows = (copy / "teacher" / "scalars" / "train" / "loss.csv").read_text().split()
        assert rows == ["10,0.1", "20,0.2", "30,0.5"]

    def test_read_csv_scalar_reads_back_what_the_logger_wrote(self, tmp_path):
        logger = make_logger("csv", str(tmp_path), "unit")
        for step, value in ((20, 0.5), (10, 0.75), (30, 0.125)):
            logger.log_scalar("train/denoising_mse", value, step=step)
        experiment = str(tmp_path / "unit")
        assert read_csv_scalar(experiment, "train/denoising_mse") == [(10, 0.75), (20, 0.5), (30, 0.125)]
        assert read_csv_scalar(experiment, "train/never_logged") == []
        (tmp_path / "unit" / "scalars" / "train" / "denoising_mse.csv").write_text("10,0.75\n20;0.5\n")
        with pytest.raises(ValueError, match=r"denoising_mse.csv, line 2"):
            read_csv_scalar(experiment, "train/denoising_mse")

    def test_unknown_backend(self, tmp_path):
        with pytest.raises(ValueError, match="backend"):
            make_logger("mlflowz", str(tmp_path), "x")


class TestGradientSteps:
    def make(self):
        from torchrl_cplan.training import make_optimizer, optimizer_step

        torch.manual_seed(0)
        net = nn.Linear(2, 1)
        optimizer, scheduler = make_optimizer(net.parameters(), lr=0.1, warmup_steps=0)

        def update():
            loss = (net(torch.ones(4, 2)) - 3.0).pow(2).mean()
            return {"train/loss": loss.detach(), "train/grad_norm": optimizer_step(loss, optimizer, scheduler)}

        return net, update

    def test_cadence_and_resume_step(self):
        from torchrl_cplan.training import gradient_steps

        _, update = self.make()
        logged, saved = [], []
        step, interrupted = gradient_steps(
            update,
            step=3,
            total_steps=12,
            log_every=4,
            checkpoint_every=5,
            on_log=lambda s, m: logged.append((s, sorted(m))),
            on_checkpoint=saved.append,
            progress=False,
        )
        assert (step, interrupted) == (12, False)
        assert [s for s, _ in logged] == [4, 8, 12]  # and the last step, always
        assert logged[0][1] == ["time/steps_per_second", "train/grad_norm", "train/loss"]
        assert saved == [5, 10]  # the final checkpoint is the caller's

    def test_loss_goes_down_and_metrics_are_floats(self):
        from torchrl_cplan.training import gradient_steps

        _, update = self.make()
        losses = []
        gradient_steps(
            update,
            step=0,
            total_steps=30,
            log_every=1,
            on_log=lambda s, m: losses.append(m["train/loss"]),
            progress=False,
        )
        assert all(isinstance(v, float) for v in losses) and losses[-1] < 0.1 * losses[0]

    def test_a_signal_stops_between_two_steps(self):
        import os
        import signal

        from torchrl_cplan.training import gradient_steps

        _, inner = self.make()
        calls = []

        def update():
            calls.append(1)
            if len(calls) == 3:
                os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C during the third step
            return inner()

        previous = signal.getsignal(signal.SIGINT)
        step, interrupted = gradient_steps(update, step=0, total_steps=100, log_every=50, progress=False)
        assert (step, interrupted, len(calls)) == (3, True, 3)  # the third step is finished, no fourth starts
        assert signal.getsignal(signal.SIGINT) is previous  # the handler is put back


def test_trainers_is_a_deprecated_alias_of_training():
    import importlib
    import sys

    import torchrl_cplan.training as training

    sys.modules.pop("torchrl_cplan.trainers", None)
    with pytest.warns(DeprecationWarning, match="torchrl_cplan.training"):
        trainers = importlib.import_module("torchrl_cplan.trainers")
    assert all(getattr(trainers, name) is getattr(training, name) for name in training.__all__)
