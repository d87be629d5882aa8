"""The example scripts: subprocess smoke tests with tiny overrides, exact resume, 2-process DDP, Ctrl-C, sweeps,
bad input. Everything runs on a 3000-step PointMaze U-Maze dataset generated once per session."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from helpers import ROOT, compose

EXAMPLES = ROOT / "examples"
sys.path.insert(0, str(EXAMPLES))

TINY_NET = [
    "network.dim=8",
    "network.dim_mults=[1,2]",
    "network.inverse_dynamics_hidden=[16]",
    "replay_buffer.batch_size=8",
    "replay_buffer.horizon=8",
    "replay_buffer.history_length=2",
]
COMMON = ["device=cpu", "num_threads=1", "logger.progress=false", "logger.log_every=2"]


@pytest.fixture(scope="session")
def datasets(tmp_path_factory):
    from torchrl_cplan.data import make_dataset

    root = tmp_path_factory.mktemp("datasets")
    make_dataset("pointmaze-umaze", steps=3000, seed=0, root=str(root))
    return {"root": str(root), "cache": str(tmp_path_factory.mktemp("cache"))}


def data_overrides(datasets):
    return [f"env.datasets_root={datasets['root']}", f"env.cache_root={datasets['cache']}"]


def run_example(script, overrides, timeout=120, check=True, **kwargs):
    env = {**os.environ, "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *overrides],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        **kwargs,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"{script} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


@pytest.fixture(scope="session")
def teacher_checkpoint(datasets, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("teacher")
    run_example(
        "train_teacher.py",
        [
            *data_overrides(datasets),
            *TINY_NET,
            *COMMON,
            f"run_dir={run_dir}",
            "train.steps=6",
            "train.checkpoint_every=3",
        ],
    )
    return run_dir / "checkpoint.pt"


@pytest.fixture(scope="session")
def student_checkpoint(teacher_checkpoint, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("distill")
    run_example(
        "distill.py",
        [
            f"teacher_checkpoint={teacher_checkpoint}",
            *COMMON,
            f"run_dir={run_dir}",
            "train.steps=4",
            "replay_buffer.batch_size=8",
            "loss.num_scales=8",
        ],
    )
    return run_dir / "checkpoint.pt"


class TestTrainTeacher:
    def test_smoke_checkpoint_layout_and_logs(self, teacher_checkpoint):
        from torchrl_cplan.checkpoint import load_checkpoint

        ckpt = load_checkpoint(
            teacher_checkpoint,
            require=(
                "model",
                "normalizer",
                "return_stats",
                "teacher",
                "inverse_dynamics",
                "dataset",
                "config",
                "training",
            ),
        )
        tr = ckpt["training"]
        assert tr["step"] == 6 and tr["stage"] == "teacher"
        assert {"teacher", "inverse_dynamics", "ema", "optimizer", "scheduler", "rng"} <= set(tr)
        assert set(tr["rng"]) >= {"torch", "numpy", "python", "generators"}
        assert ckpt["model"]["obs_dim"] == 6  # PointMaze state (4) + goal (2)
        assert ckpt["config"]["train"]["steps"] == 6  # the resolved config
        # the sampling weights are the EMA, not the raw weights
        assert not all(torch.equal(ckpt["teacher"][k], tr["teacher"][k]) for k in tr["teacher"])
        logs = teacher_checkpoint.parent / "logs" / "teacher" / "scalars"
        assert (logs / "train" / "loss_edm.csv").read_text().count("\n") == 3
        assert (logs / "time" / "steps_per_second.csv").is_file()


class TestDistill:
    def test_smoke_keeps_stage1_sections(self, student_checkpoint, teacher_checkpoint):
        from torchrl_cplan.checkpoint import build_student, load_checkpoint, load_state

        ckpt = load_checkpoint(student_checkpoint, require=("student", "teacher", "inverse_dynamics", "normalizer"))
        source = load_checkpoint(teacher_checkpoint)
        assert ckpt["training"]["stage"] == "distill" and ckpt["training"]["step"] == 4
        assert all(torch.equal(ckpt["teacher"][k], v) for k, v in source["teacher"].items())
        load_state(build_student(ckpt["model"]), ckpt["student"], "student")

    def test_missing_teacher_checkpoint_fails_before_training(self, tmp_path):
        import distill

        cfg = compose("distill", [f"teacher_checkpoint={tmp_path}/nope.pt", f"run_dir={tmp_path}", *COMMON])
        with pytest.raises(FileNotFoundError, match="No checkpoint"):
            distill.train(cfg)
        assert not (tmp_path / "checkpoint.pt").exists()

    def test_checkpoint_that_does_not_fit_the_data(self, teacher_checkpoint, tmp_path):
        import distill

        from torchrl_cplan.checkpoint import load_checkpoint, save_checkpoint

        ckpt = load_checkpoint(teacher_checkpoint)
        ckpt.pop("format")
        ckpt["model"] = {**ckpt["model"], "obs_dim": 4}
        save_checkpoint(tmp_path / "bad.pt", ckpt)
        cfg = compose("distill", [f"teacher_checkpoint={tmp_path}/bad.pt", f"run_dir={tmp_path}/run", *COMMON])
        with pytest.raises(ValueError, match="obs_dim=4"):
            distill.train(cfg)


def test_training_path_says_when_bf16_is_emulated(monkeypatch):
    from omegaconf import OmegaConf

    import utils

    for native in (False, True):
        monkeypatch.setattr(utils, "native_bf16", lambda device, native=native: native)
        for train in ({"amp": True}, {"inference_amp": True}, {"amp": False}):
            path = utils.training_path(OmegaConf.create(train), torch.device("cpu"))
            assert ("emulated" in path) is (not native and train != {"amp": False}), (native, train, path)


def test_mixed_precision_both_stages(datasets, teacher_checkpoint, tmp_path):
    """train.amp=true (bf16 autocast on CPU) trains both stages: finite losses, float32 weights in the checkpoints."""
    import math

    from torchrl_cplan.checkpoint import load_checkpoint

    run_example(
        "train_teacher.py",
        [*data_overrides(datasets), *TINY_NET, *COMMON, f"run_dir={tmp_path / 't'}", "train.steps=4", "train.amp=true"],
    )
    run_example(
        "distill.py",
        [
            f"teacher_checkpoint={teacher_checkpoint}",
            *COMMON,
            f"run_dir={tmp_path / 'd'}",
            "train.steps=4",
            "replay_buffer.batch_size=8",
            "loss.num_scales=8",
            "train.amp=true",
        ],
    )
    proc = run_example(  # the teacher step and the target alone in bf16
        "distill.py",
        [
            f"teacher_checkpoint={teacher_checkpoint}",
            *COMMON,
            f"run_dir={tmp_path / 'i'}",
            "train.steps=4",
            "replay_buffer.batch_size=8",
            "loss.num_scales=8",
            "train.inference_amp=true",
            "loss.zero_start_sigma=2.5",  # and a share of the inputs on a deterministic plan's path
            "loss.zero_start_share=1.0",
            "loss.zero_start_ode_steps=2",  # and the start pulled to the teacher's plan from there
        ],
    )
    assert "float32 (the teacher step and target in bf16 autocast)" in proc.stdout + proc.stderr
    for stage, run, key, loss in (
        ("teacher", "t", "teacher", "loss_edm"),
        ("distill", "d", "student", "loss_consistency"),
        ("distill", "i", "student", "loss_consistency"),
    ):
        ckpt = load_checkpoint(tmp_path / run / "checkpoint.pt")
        train = ckpt["config"]["train"]
        assert train["amp"] is (run != "i") and train.get("inference_amp", False) is (run == "i")
        assert ckpt["config"].get("loss", {}).get("zero_start_share", 0.0) == (1.0 if run == "i" else 0.0)
        if run == "i":  # the direct term is logged beside the consistency loss
            rows = (tmp_path / run / "logs" / stage / "scalars" / "train" / "loss_zero_start.csv").read_text().split()
            assert len(rows) == 2 and all(math.isfinite(float(r.split(",")[-1])) for r in rows)
        assert all(v.dtype == torch.float32 for v in ckpt[key].values() if v.is_floating_point())
        rows = (tmp_path / run / "logs" / stage / "scalars" / "train" / f"{loss}.csv").read_text().split()
        values = [float(r.split(",")[-1]) for r in rows]
        assert len(values) == 2 and all(math.isfinite(v) for v in values), rows
    # the same 4 teacher steps in float32: bf16 changes the loss a little (autocast is really on), not a lot
    run_example(
        "train_teacher.py",
        [*data_overrides(datasets), *TINY_NET, *COMMON, f"run_dir={tmp_path / 'f'}", "train.steps=4"],
    )
    first = [
        float((tmp_path / r / "logs/teacher/scalars/train/loss_edm.csv").read_text().split()[0].split(",")[-1])
        for r in ("t", "f")
    ]
    assert first[0] != first[1] and first[0] == pytest.approx(first[1], rel=0.05), first


class TestEvaluate:
    def test_smoke_both_planners_json_and_plots(self, student_checkpoint, tmp_path):
        proc = run_example(
            "evaluate.py",
            [
                f"checkpoint={student_checkpoint}",
                f"run_dir={tmp_path}",
                *COMMON,
                "eval.compare=true",
                "eval.cp_steps=[1,2]",
                "eval.dd_steps=[2]",
                "eval.episodes=2",
                "eval.num_envs=2",
                "eval.max_episode_steps=6",
                "planner=dd",
                "planner.S_churn=5",
                "planner.temperature=0.5",  # both planners' noise scale
                "planner.episode_latent=true",  # one latent per episode (the primer carries it through env.step)
                "planner.return_condition=reduce",  # the condition updated by the rewards (envs.ReturnToGoCondition)
            ],
        )
        summary = json.loads((tmp_path / "results.json").read_text())
        assert {"command", "date", "machine", "versions"} <= set(summary) and "evaluate.py" in summary["command"]
        assert summary["versions"]["torchrl_cplan"] and summary["machine"]["device"] == "cpu"
        rows = {(r["method"], r["num_steps"]): r for r in summary["results"]}
        assert set(rows) == {("cp", 1), ("cp", 2), ("dd", 2)}
        for r in rows.values():
            assert r["episodes"] == 2 and len(r["returns"]) == 2 and r["ms_per_action_median"] > 0
            assert r["env_steps_per_second"] > 0
            if summary["goal_conditioned"]:
                assert "steps_to_goal_mean" in r and 0 <= r["success_rate"] <= 1
            else:  # no goal: a positive reward is no success
                assert r["success_rate"] is None and r["steps_to_goal_mean"] is None
            assert r["return_condition"] == "reduce" and r["temperature"] == 0.5 and r["episode_latent"] is True
        assert ("to goal" in proc.stdout) == summary["goal_conditioned"]  # the maze columns for goal-conditioned data
        assert rows[("dd", 2)]["network_calls_per_action"] == 3
        assert rows[("dd", 2)]["S_churn"] == 5.0 and "S_churn" not in rows[("cp", 2)]
        for path in summary["files"].values():
            assert Path(path).stat().st_size > 1000
        assert "consistency (CP)" in proc.stdout and "Decision Diffuser (DD)" in proc.stdout

    def test_spare_envs_of_a_last_round_are_not_counted(self, student_checkpoint, tmp_path, monkeypatch):
        """3 episodes on 2 envs per seed (the second round runs one spare env), 2 seeds: 3 episodes each."""
        from torchrl_cplan.envs import first_episode_returns

        import evaluate

        def start_as_return(rollout):  # the maze's sparse return is 0 here: each episode's start tells them apart
            _, success = first_episode_returns(rollout)
            return rollout["observation"][..., 0, 0].double().numpy(), success

        monkeypatch.setattr(evaluate, "first_episode_returns", start_as_return)
        small = [*COMMON, "eval.episodes=3", "eval.num_envs=2", "eval.max_episode_steps=4", "eval.plot=false"]

        def returns(seeds, out):
            cfg = [f"checkpoint={student_checkpoint}", f"run_dir={out}", *small, f"eval.seeds=[{seeds}]"]
            evaluate.run(compose("evaluate", cfg))
            (row,) = json.loads((out / "results.json").read_text())["results"]
            return row["returns"]

        both = returns("0,1", tmp_path / "both")
        assert len(both) == 6 and len(set(both)) == 6
        # each seed alone gives the same 3 episodes: none of the 6 came from a spare env
        assert both == pytest.approx(returns("0", tmp_path / "s0") + returns("1", tmp_path / "s1"))

    def test_consistency_times(self, student_checkpoint, tmp_path):
        import evaluate

        small = [*COMMON, "eval.episodes=1", "eval.num_envs=1", "eval.max_episode_steps=4", "eval.plot=false"]
        cfg = compose(
            "evaluate", [f"checkpoint={student_checkpoint}", f"run_dir={tmp_path}", *small, "planner.times=[80.0,1.5]"]
        )
        evaluate.run(cfg)
        (row,) = json.loads((tmp_path / "results.json").read_text())["results"]
        assert row["times"] == [80.0, 1.5] and row["network_calls_per_action"] == 2
        cfg = compose(
            "evaluate", [f"checkpoint={student_checkpoint}", f"run_dir={tmp_path}", *small, "planner.times=[80.0]"]
        )
        with pytest.raises(ValueError, match="planner.times holds 1 times for N = 2"):
            evaluate.run(cfg)

    def test_first_noise_level_and_the_ode_diagnostic(self, student_checkpoint, tmp_path):
        import evaluate

        small = [*COMMON, "eval.episodes=1", "eval.num_envs=1", "eval.max_episode_steps=3", "eval.plot=false"]
        compare = ["eval.compare=true", "eval.cp_steps=[2]", "eval.dd_steps=[2]", "planner.sigma_max=5.0"]
        evaluate.run(compose("evaluate", [f"checkpoint={student_checkpoint}", f"run_dir={tmp_path}", *small, *compare]))
        cp, dd = json.loads((tmp_path / "results.json").read_text())["results"]
        assert (cp["method"], cp["sigma_max"]) == ("cp", 5.0) and "sigma_max" not in dd  # CP's setting only
        ode = ["planner.times=[80.0,2.0]", "planner.consistency_function=[student,ode]", "planner.ode_steps=3"]
        evaluate.run(compose("evaluate", [f"checkpoint={student_checkpoint}", f"run_dir={tmp_path}", *small, *ode]))
        (row,) = json.loads((tmp_path / "results.json").read_text())["results"]
        assert row["consistency_function"] == ["student", "ode"] and row["network_calls_per_action"] == 1 + 5

    def test_consistency_planner_needs_a_student(self, teacher_checkpoint, tmp_path):
        import evaluate

        cfg = compose("evaluate", [f"checkpoint={teacher_checkpoint}", f"run_dir={tmp_path}", *COMMON])
        with pytest.raises(ValueError, match="student"):
            evaluate.run(cfg)

    def test_eval_env_closes_and_restores_threads(self, teacher_checkpoint):
        from torchrl_cplan import TrajectoryPlanner
        from torchrl_cplan.checkpoint import load_checkpoint
        from torchrl_cplan.envs import eval_env

        planner = TrajectoryPlanner.from_checkpoint(teacher_checkpoint, method="dd", num_steps=2)
        dataset = load_checkpoint(teacher_checkpoint)["dataset"]
        threads = torch.get_num_threads()
        try:
            torch.set_num_threads(1)
            with pytest.raises(RuntimeError, match="inside"):
                with eval_env(dataset, planner, num_envs=2) as env:
                    env.reset()  # starts the batched env's workers
                    assert env.batch_size == (2,) and not env.is_closed
                    raise RuntimeError("inside")
            assert env.is_closed and torch.get_num_threads() == 1
            with eval_env(dataset, planner, num_envs=2) as env:
                pass  # never started: leaving must not raise
        finally:
            torch.set_num_threads(threads)


class TestResume:
    def test_20_steps_equal_10_resume_10(self, datasets, tmp_path):
        import train_teacher

        base = [
            *data_overrides(datasets),
            *TINY_NET,
            *COMMON,
            "logger=none",
            "optim.warmup_steps=5",
            "train.checkpoint_every=1000",
        ]
        train_teacher.train(compose("train_teacher", [*base, f"run_dir={tmp_path}/a", "train.steps=20"]))
        train_teacher.train(compose("train_teacher", [*base, f"run_dir={tmp_path}/b", "train.steps=10"]))
        train_teacher.train(
            compose("train_teacher", [*base, f"run_dir={tmp_path}/b", "train.steps=20", "checkpoint.resume=true"])
        )
        a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
        b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
        assert a["training"]["step"] == b["training"]["step"] == 20
        for section in ("teacher", "inverse_dynamics"):
            for key, value in a[section].items():
                assert torch.equal(value, b[section][key]), f"EMA {section}.{key} differs"
            for key, value in a["training"][section].items():
                assert torch.equal(value, b["training"][section][key]), f"raw {section}.{key} differs"
        assert torch.equal(a["training"]["rng"]["torch"], b["training"]["rng"]["torch"])

    def test_distill_resume_is_exact(self, teacher_checkpoint, tmp_path):
        import distill

        base = [
            f"teacher_checkpoint={teacher_checkpoint}",
            *COMMON,
            "logger=none",
            "replay_buffer.batch_size=8",
            "loss.num_scales=8",
            "train.checkpoint_every=1000",
        ]
        distill.train(compose("distill", [*base, f"run_dir={tmp_path}/a", "train.steps=6"]))
        distill.train(compose("distill", [*base, f"run_dir={tmp_path}/b", "train.steps=3"]))
        distill.train(compose("distill", [*base, f"run_dir={tmp_path}/b", "train.steps=6", "checkpoint.resume=true"]))
        a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
        b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
        for key, value in a["training"]["loss"].items():  # raw student, target network
            assert torch.equal(value, b["training"]["loss"][key]), key
        assert all(torch.equal(v, b["student"][k]) for k, v in a["student"].items())

    def test_start_oversampling_resume_warns_and_distill_inherits(self, datasets, tmp_path, monkeypatch):
        """replay_buffer.start_steps / start_share: a resume that changes them says so; the student's windows take
        the teacher's unless given."""
        import distill
        import train_teacher

        from torchrl_cplan.data import OfflineDataset

        base = [*data_overrides(datasets), *TINY_NET, *COMMON, "logger=none", f"run_dir={tmp_path}/t"]
        start = ["replay_buffer.start_steps=5", "replay_buffer.start_share=0.5"]
        train_teacher.train(compose("train_teacher", [*base, *start, "train.steps=2"]))
        with pytest.warns(UserWarning, match="start_steps / start_share change"):
            train_teacher.train(compose("train_teacher", [*base, "train.steps=3", "checkpoint.resume=true"]))
        with pytest.warns(UserWarning, match="from {'start_steps': 0, 'start_share': 0.0}"):  # and back again
            train_teacher.train(compose("train_teacher", [*base, *start, "train.steps=4", "checkpoint.resume=true"]))
        seen = []
        original = OfflineDataset.checkpoint_windows

        def spy(self, checkpoint, **kwargs):
            seen.append({k: kwargs[k] for k in ("start_steps", "start_share")})
            return original(self, checkpoint, **kwargs)

        monkeypatch.setattr(OfflineDataset, "checkpoint_windows", spy)
        common = [f"teacher_checkpoint={tmp_path}/t/checkpoint.pt", *COMMON, "logger=none", "train.steps=1"]
        common += ["replay_buffer.batch_size=8", "loss.num_scales=8"]
        distill.train(compose("distill", [*common, f"run_dir={tmp_path}/d1"]))
        distill.train(compose("distill", [*common, f"run_dir={tmp_path}/d2", "replay_buffer.start_share=0.25"]))
        assert seen == [{"start_steps": 5, "start_share": 0.5}, {"start_steps": 5, "start_share": 0.25}]

    def test_resume_takes_the_configs_ema_decay(self, datasets, tmp_path):
        """A resumed run averages with ``optim.ema_decay`` and ``optim.ema_rampup_ratio`` as given now (the
        checkpoint stores the old ones)."""
        import train_teacher

        base = [*data_overrides(datasets), *TINY_NET, *COMMON, "logger=none", f"run_dir={tmp_path}"]
        train_teacher.train(compose("train_teacher", [*base, "train.steps=1", "optim.ema_decay=0.9"]))
        ema = torch.load(tmp_path / "checkpoint.pt", weights_only=False)["training"]["ema"]
        assert [state["_extra_state"]["rampup_ratio"] for state in ema.values()] == [None, None]
        resumed = ["train.steps=2", "checkpoint.resume=true", "optim.ema_decay=0.5", "optim.ema_rampup_ratio=0.05"]
        train_teacher.train(compose("train_teacher", [*base, *resumed]))
        ema = torch.load(tmp_path / "checkpoint.pt", weights_only=False)["training"]["ema"]
        assert {name: state["_extra_state"]["decay"] for name, state in ema.items()} == {
            "teacher": 0.5,
            "inverse_dynamics": 0.5,
        }
        assert [state["_extra_state"]["rampup_ratio"] for state in ema.values()] == [0.05, 0.05]

    def test_resume_without_checkpoint_fails(self, datasets, tmp_path):
        import train_teacher

        cfg = compose(
            "train_teacher", [*data_overrides(datasets), *COMMON, f"run_dir={tmp_path}", "checkpoint.resume=true"]
        )
        with pytest.raises(FileNotFoundError, match="No checkpoint"):
            train_teacher.train(cfg)


class TestBadInput:
    def test_unknown_config_key(self, tmp_path):
        proc = run_example("train_teacher.py", [f"run_dir={tmp_path}", "optim.lrr=1e-3"], check=False)
        assert proc.returncode != 0 and "optim.lrr" in proc.stderr

    def test_missing_dataset(self, tmp_path):
        import train_teacher

        cfg = compose(
            "train_teacher",
            [f"env.datasets_root={tmp_path}/empty", f"env.cache_root={tmp_path}/c", *COMMON, f"run_dir={tmp_path}/run"],
        )
        with pytest.raises(FileNotFoundError, match="cplan data make|not found|No "):
            train_teacher.train(cfg)
        assert not (tmp_path / "run" / "checkpoint.pt").exists()


def _torchrun(script, overrides, timeout=180):
    env = {**os.environ, "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1"}
    # --standalone: torchrun picks a free local port (a fixed one can be held by another run's leftovers)
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        str(EXAMPLES / script),
        *overrides,
    ]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        _, stderr = proc.communicate(timeout=timeout)  # a hang at exit (a process group freed late) fails here
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # no worker is left behind
        raise
    assert proc.returncode == 0, stderr[-3000:]


def _assert_identical_replicas(run_dir):
    replicas = json.loads((run_dir / "replicas.json").read_text())
    assert replicas["world_size"] == 2
    assert replicas["fingerprints"][0] == replicas["fingerprints"][1]
    assert torch.load(run_dir / "checkpoint.pt", weights_only=False)["training"]["world_size"] == 2


def test_ddp_two_processes_keep_identical_weights(datasets, tmp_path):
    _torchrun(
        "train_teacher.py",
        [*data_overrides(datasets), *TINY_NET, *COMMON, "logger=none", f"run_dir={tmp_path}", "train.steps=3"],
    )
    _assert_identical_replicas(tmp_path)


def test_ddp_distillation_keeps_identical_students(teacher_checkpoint, tmp_path):
    _torchrun(
        "distill.py",
        [
            f"teacher_checkpoint={teacher_checkpoint}",
            *COMMON,
            "logger=none",
            f"run_dir={tmp_path}",
            "train.steps=3",
            "replay_buffer.batch_size=8",
            "loss.num_scales=8",
        ],
    )
    _assert_identical_replicas(tmp_path)


def test_ctrl_c_leaves_a_whole_checkpoint(datasets, tmp_path):
    env = {**os.environ, "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        str(EXAMPLES / "train_teacher.py"),
        *data_overrides(datasets),
        *TINY_NET,
        *COMMON,
        "logger=none",
        f"run_dir={tmp_path}",
        "train.steps=100000",
        "train.checkpoint_every=5",
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 60
        while not (tmp_path / "checkpoint.pt").exists() and time.time() < deadline:
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    from torchrl_cplan.checkpoint import load_checkpoint

    ckpt = load_checkpoint(tmp_path / "checkpoint.pt", require=("teacher", "training"))
    assert 5 <= ckpt["training"]["step"] < 100000
    assert not list(tmp_path.glob(".checkpoint.pt.*.tmp"))


SWEEP_CONFIGS = {"evaluate.py": "evaluate", "distill.py": "distill", "train_teacher.py": "train_teacher"}


@pytest.mark.parametrize("sweep", sorted((EXAMPLES / "sweeps").glob("*.yaml")), ids=lambda p: p.stem)
def test_sweep_parameters_are_valid_overrides(sweep):
    spec = yaml.safe_load(sweep.read_text())
    program = Path(spec["program"])
    assert (ROOT / program).is_file()
    assert "${args_no_hyphens}" in spec["command"] and "${program}" in spec["command"]
    name = SWEEP_CONFIGS[program.name]
    base = {"evaluate": ["checkpoint=x"], "distill": ["teacher_checkpoint=x"], "train_teacher": []}[name]
    grid = []
    for key, param in spec["parameters"].items():
        values = param.get("values", [param.get("value", param.get("min"))])
        grid.append([f"{key}={v}" for v in values])
    for overrides in zip(*[g * max(map(len, grid)) for g in grid]):
        cfg = compose(
            name, [*base, *[o for o in overrides if o.split("=")[0] not in ("checkpoint", "teacher_checkpoint")]]
        )
        for override in overrides:
            key, value = override.split("=", 1)
            if "." in key:
                from omegaconf import OmegaConf

                assert OmegaConf.select(cfg, key, throw_on_missing=False) is not None or value == "None", override


class TestQuickstart:
    def test_smoke_every_stage_and_the_table(self, tmp_path):
        tiny = {
            "teacher": [
                "network.dim=8",
                "network.dim_mults=[1,2]",
                "network.inverse_dynamics_hidden=[16]",
                "replay_buffer.batch_size=8",
                "replay_buffer.horizon=8",
                "replay_buffer.history_length=2",
                "train.steps=4",
                "logger.progress=false",
            ],
            "distill": ["replay_buffer.batch_size=8", "train.steps=3", "loss.num_scales=8", "logger.progress=false"],
            "evaluate": [
                "eval.compare=true",
                "eval.episodes=2",
                "eval.num_envs=2",
                "eval.cp_steps=[1,2]",
                "eval.dd_steps=[2]",
                "eval.max_episode_steps=20",
                "logger.progress=false",
            ],
        }
        overrides = [f"run_dir={tmp_path}", "dataset.steps=3000"]
        overrides += [
            f"{stage}=[{','.join(repr(o).replace(chr(39), chr(34)) for o in items)}]" for stage, items in tiny.items()
        ]
        proc = run_example("quickstart.py", overrides, timeout=300)
        for row in ("consistency (CP)           1", "consistency (CP)           2", "Decision Diffuser (DD)     2"):
            assert row in proc.stdout
        assert "score ± s.e.  success  to goal" in proc.stdout  # a maze: success and steps to the goal
        assert (tmp_path / "quickstart.txt").is_file() and (tmp_path / "evaluate" / "results_vs_N.png").is_file()
        assert (tmp_path / "teacher" / "checkpoint.pt").is_file() and (tmp_path / "distill" / "checkpoint.pt").is_file()
        # a second run skips the finished stages
        again = run_example("quickstart.py", overrides, timeout=300)
        assert "teacher" not in again.stdout.split("stage times (s):")[1].split("\n")[0]


def test_consistency_check_script(teacher_checkpoint, student_checkpoint, tmp_path):
    """benchmarks/consistency_check.py: every curve ends at exactly 0 (f(x, eps) = x, and x_eps is the ODE end)."""
    out = tmp_path / "cc.json"
    subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "consistency_check.py"),
            "--teacher",
            str(teacher_checkpoint),
            "--students",
            str(student_checkpoint),
            "--labels",
            "tiny student",
            "--num-scales",
            "6",
            "--batch",
            "4",
            "--out",
            str(out),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    result = json.loads(out.read_text())
    assert {"command", "date", "machine", "versions", "seeds", "times", "independent_plans_mse"} <= set(result)
    assert (
        set(result["consistency_mse"])
        == set(result["next_state_consistency_mse"])
        == {"initialisation (teacher denoiser)", "tiny student"}
    )
    for curves in (result["consistency_mse"], result["next_state_consistency_mse"]):
        for errors in curves.values():
            assert len(errors) == 6 and errors[-1] == 0.0 and all(e >= 0 for e in errors)
    assert result["independent_plans_mse"] > 0 and result["independent_plans_next_state_mse"] > 0
    assert out.with_suffix(".png").is_file()
    bad = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "consistency_check.py"),
            "--teacher",
            str(teacher_checkpoint),
            "--students",
            str(student_checkpoint),
            "--labels",
            "a",
            "b",
            "--out",
            str(tmp_path / "bad.json"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode != 0 and "--labels: 2 names for 1 students" in bad.stderr


def _own_minari_dataset(root, dataset_id="user/invertedpendulum/random-v0", steps=600):
    """What a user does for a new environment: record episodes with Minari itself (no package code)."""
    import gymnasium as gym
    import minari
    import numpy as np
    from minari.data_collector import EpisodeBuffer

    env, rng, buffers, total = gym.make("InvertedPendulum-v5"), np.random.default_rng(0), [], 0
    while total < steps:
        obs, _ = env.reset(seed=len(buffers))
        o, a, r, te, tr = [obs], [], [], [], []
        for t in range(50):
            act = rng.uniform(-1, 1, size=1).astype(np.float32)
            obs, rew, term, trunc, _ = env.step(act)
            o.append(obs), a.append(act), r.append(rew), te.append(term), tr.append(trunc or t == 49)
            if term or tr[-1]:
                break
        buffers.append(
            EpisodeBuffer(
                id=len(buffers),
                observations=np.asarray(o),
                actions=np.asarray(a),
                rewards=np.asarray(r),
                terminations=np.asarray(te),
                truncations=np.asarray(tr),
            )
        )
        total += len(r)
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        minari.create_dataset_from_buffers(
            dataset_id, buffers, env=env, eval_env=env.spec, algorithm_name="uniform random"
        )
    finally:
        os.environ.pop("MINARI_DATASETS_PATH") if old is None else os.environ.__setitem__("MINARI_DATASETS_PATH", old)
    return dataset_id


def test_a_task_of_the_users_own(tmp_path):
    """A new environment needs no package code: a Minari dataset, env overrides (or a yaml), optional references.
    Evaluation writes the returns either way, and normalised scores only where references are known (the task
    without them: the same checkpoint with its dataset section's task and references cleared, one training)."""
    from torchrl_cplan.checkpoint import load_checkpoint, save_checkpoint

    dataset_id = _own_minari_dataset(tmp_path / "datasets")
    env = [
        "env=hopper-medium",
        "env.name=pendulum",
        f"env.dataset_id={dataset_id}",
        "env.task=inverted-pendulum",
        "env.gym_id=InvertedPendulum-v5",
        "env.max_episode_steps=20",
        "env.reference_scores=[0.0,10.0]",
        f"env.datasets_root={tmp_path / 'datasets'}",
        f"env.cache_root={tmp_path / 'cache'}",
    ]
    run_example("train_teacher.py", [*env, *TINY_NET, *COMMON, f"run_dir={tmp_path / 't'}", "train.steps=3"])
    known = tmp_path / "t" / "checkpoint.pt"
    unknown = tmp_path / "unknown.pt"
    ckpt = load_checkpoint(known)
    save_checkpoint(unknown, {**ckpt, "dataset": {**ckpt["dataset"], "task": None, "reference_scores": None}})
    for checkpoint, run_dir in ((known, tmp_path / "e"), (unknown, tmp_path / "u")):
        proc = run_example(
            "evaluate.py",
            [
                f"checkpoint={checkpoint}",
                f"run_dir={run_dir}",
                "planner=dd",
                "planner.num_steps=2",
                "eval.episodes=2",
                "eval.num_envs=2",
                *COMMON,
            ],
        )
        summary = json.loads((run_dir / "results.json").read_text())
        (result,) = summary["results"]
        assert len(result["returns"]) == 2 and result["return_mean"] == pytest.approx(sum(result["returns"]) / 2)
        assert result["success_rate"] is None  # a reward of +1 per step is no goal reached
        if checkpoint == unknown:
            assert result["normalized_score_mean"] is None and result["reference_scores"] is None
            assert f"no reference scores are known for task {dataset_id!r}" in summary["scores"]  # named by its data
            assert summary["scores"] in proc.stdout and "return" in proc.stdout.splitlines()[0]
        else:
            assert result["reference_scores"] == [0.0, 10.0]
            assert result["normalized_score_mean"] == pytest.approx(10 * result["return_mean"])


@pytest.fixture(scope="session")
def cheetah_checkpoints(tmp_path_factory):
    """A tiny teacher and student on 3,000 steps of HalfCheetah-v5 random data (no behaviour policy needed)."""
    from torchrl_cplan.data import make_dataset

    root, cache = tmp_path_factory.mktemp("cheetah_data"), tmp_path_factory.mktemp("cheetah_cache")
    make_dataset("halfcheetah-random", steps=3000, seed=0, root=str(root))
    data = [
        "env=halfcheetah-medium",
        "env.dataset_id=cplan/halfcheetah/random-v0",
        f"env.datasets_root={root}",
        f"env.cache_root={cache}",
    ]
    teacher_dir, student_dir = tmp_path_factory.mktemp("cheetah_teacher"), tmp_path_factory.mktemp("cheetah_student")
    run_example("train_teacher.py", [*data, *TINY_NET, *COMMON, f"run_dir={teacher_dir}", "train.steps=4"])
    run_example(
        "distill.py",
        [
            f"teacher_checkpoint={teacher_dir / 'checkpoint.pt'}",
            *COMMON,
            f"run_dir={student_dir}",
            "train.steps=2",
            "replay_buffer.batch_size=8",
            "loss.num_scales=8",
        ],
    )
    return teacher_dir / "checkpoint.pt", student_dir / "checkpoint.pt"


def test_plan_feasibility_script(cheetah_checkpoints, teacher_checkpoint, tmp_path):
    """benchmarks/plan_feasibility.py: putting MuJoCo in a dataset state and stepping it with the dataset's action
    gives back the dataset's next state (the simulator is set up right); every field and the plot are written; a
    PointMaze checkpoint (goal-augmented states) is refused by name."""
    teacher, student = cheetah_checkpoints
    out = tmp_path / "pf.json"
    subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "plan_feasibility.py"),
            "--planners",
            f"dd:2:{teacher}",
            f"cp:1:{student}",
            "--batch",
            "8",
            "--rollout-steps",
            "3",
            "--rollout-envs",
            "2",
            "--return-condition",
            "reduce",
            "--guidance-scale",
            "2",
            "--episode-latent",
            "--out",
            str(out),
        ],
        check=True,
        capture_output=True,
        timeout=300,
        cwd=ROOT,
    )
    result = json.loads(out.read_text())
    assert {
        "command",
        "date",
        "machine",
        "versions",
        "seeds",
        "one_step_change_nmse",
        "inverse_dynamics_nmse",
        "data_forward_velocity",
    } <= set(result)
    assert result["data_action_nmse"] < 1e-8 < result["one_step_change_nmse"]
    assert [(e["planner"], e["steps"]) for e in result["planners"]] == [("dd", 2), ("cp", 1)]
    for e in result["planners"]:
        assert e["plan_nmse"] > 0 and e["rollout_plan_nmse"] > 0
        for key in ("plan_nmse", "plan_vs_data_nmse"):  # the per-dimension errors average to the whole
            assert len(e[f"{key}_per_dim"]) == 17 and np.mean(e[f"{key}_per_dim"]) == pytest.approx(e[key], rel=1e-5)
        assert len(e["rollout_planned_forward_velocity"]) == len(e["rollout_plan_nmse_per_step"]) == 3
        assert e["rollout_alive"] == [2.0, 2.0, 2.0]  # HalfCheetah never terminates
        assert e["rollout_return_condition"] == "reduce" and len(e["rollout_max_abs_pitch"]) == 2
        assert e["guidance_scale"] == 2.0 and e["episode_latent"] is True
        assert max(map(abs, e["rollout_reached_pitch"])) <= max(e["rollout_max_abs_pitch"]) + 1e-6
        traces = np.asarray(e["rollout_reached_pitch_per_episode"], dtype=float)  # [E, T]: the means are theirs
        assert traces.shape == (2, 3) and np.allclose(traces.mean(0), e["rollout_reached_pitch"], atol=1e-6)
        assert np.allclose(np.abs(traces).max(1), e["rollout_max_abs_pitch"], atol=1e-6)
        assert np.asarray(e["rollout_reached_forward_velocity_per_episode"]).shape == (2, 3)
    assert out.with_suffix(".png").is_file()
    bad = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "plan_feasibility.py"),
            "--planners",
            f"dd:2:{teacher_checkpoint}",
            "--out",
            str(tmp_path / "bad.json"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert bad.returncode != 0 and "its states are goal-augmented" in bad.stderr
    assert not (tmp_path / "bad.json").exists()
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from plan_feasibility import parse_planner

    with pytest.raises(ValueError, match="'dd:x:path' is not"):
        parse_planner("dd:x:path")


class _ReplayPlanner:
    """A stand-in planner for the closed loop from data: the action the data took in the nearest data state, and a
    plan of that state and the data's next state (what a perfect planner of the data would do)."""

    history_length, target_return, target_return_key = 2, 0.5, "target_return"  # 0.5: no clamp at 0 or 1

    def __init__(self, data):
        self.data, self.conditions = data, []

    def __call__(self, td):
        obs = self.data.steps["observation"]
        rows = torch.cdist(td["observation_history"][:, -1], obs).argmin(-1)
        self.conditions.append(td["target_return"][:, 0].clone())
        td["action"] = self.data.steps["action"][rows]
        td["plan"] = torch.stack([obs[rows], self.data.steps["next", "observation"][rows]], 1)
        return td


def test_plan_feasibility_closed_loop_from_data(cheetah_checkpoints):
    """``--rollout-from data``: a planner that replays the data's actions from the data's state at step K earns
    the data's own return over the same steps and reaches its plans; the condition at K is the target reduced by
    the data's rewards before K (the closed form for gamma = 1: target - sum(r) / (max - min))."""
    from types import SimpleNamespace

    from torchrl_cplan.checkpoint import load_checkpoint
    from torchrl_cplan.data import load_checkpoint_dataset

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from plan_feasibility import Simulator, closed_loop_from_data

    ckpt = load_checkpoint(cheetah_checkpoints[0])
    data = load_checkpoint_dataset(ckpt["dataset"])
    sim = Simulator("HalfCheetah-v5", data.obs_dim)
    planner = _ReplayPlanner(data)
    stats = {"gamma": 1.0, "min": -1000.0, "max": 1000.0}
    args = SimpleNamespace(data_start_step=6, rollout_steps=5, rollout_envs=2, return_condition="reduce")
    out = closed_loop_from_data(planner, data, sim, args, data.fit_normalizer(), vel=8, return_stats=stats)
    assert out["rollout_return"] == pytest.approx(out["data_return_same_steps"], rel=1e-3, abs=1e-3)
    assert out["rollout_plan_nmse"] < 1e-6 and out["rollout_alive"] == [2.0] * 5
    reward = data.steps["next", "reward"].reshape(-1).double()
    returns = [float(reward[s : s + n].sum()) for s, n in zip(data.episodes["start"], data.episodes["length"])]
    assert out["data_episodes"] == sorted(range(len(returns)), key=lambda i: -returns[i])[:2]  # the best two
    for i, episode in enumerate(out["data_episodes"]):
        start = int(data.episodes["start"][episode])
        before = float(reward[start : start + 6].sum())
        assert float(planner.conditions[0][i]) == pytest.approx(0.5 - before / 2000.0, abs=1e-5)
    with pytest.raises(ValueError, match="before the planner's history"):
        early = SimpleNamespace(**{**vars(args), "data_start_step": 1})
        closed_loop_from_data(planner, data, sim, early, None, vel=8, return_stats=stats)


def test_denoising_error_script(teacher_checkpoint, tmp_path):
    """benchmarks/denoising_error.py: a teacher against itself differs by exactly 0 (same windows, same noise)."""
    out = tmp_path / "de.json"
    script = str(ROOT / "benchmarks" / "denoising_error.py")
    common = ["--teachers", str(teacher_checkpoint), str(teacher_checkpoint), "--windows", "8", "--batch", "3"]
    common += ["--transitions", "16"]
    subprocess.run(
        [sys.executable, script, *common, "--labels", "a", "b", "--sigmas", "0.1", "2", "--out", str(out)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    result = json.loads(out.read_text())
    assert {"command", "date", "machine", "versions", "seeds", "sigmas", "teachers"} <= set(result)
    a, b = result["teachers"]["a"], result["teachers"]["b"]
    assert result["baseline"] == "a" and "conditional_minus_baseline" not in a
    for key in ("conditional", "unconditional"):
        assert len(a[f"{key}_mse"]) == 2 and all(m > 0 for m in a[f"{key}_mse"])
        assert a[f"{key}_mse"] == b[f"{key}_mse"] and b[f"{key}_minus_baseline"] == [0.0, 0.0]
    for key in ("training", "inverse_dynamics"):
        assert b[f"{key}_minus_baseline"] == [0.0] and a[f"{key}_mse"][0] > 0
    assert out.with_suffix(".png").is_file()
    bad = subprocess.run(
        [sys.executable, script, *common, "--labels", "a", "a", "--out", str(tmp_path / "bad.json")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode != 0 and "--labels: a name is given twice" in bad.stderr
