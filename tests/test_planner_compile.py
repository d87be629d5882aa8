"""The planner's compiled (``torch.compile``, inductor) and exported (``torch.export`` + AOTInductor) paths give the
eager planner's actions. A tiny network (dim 8, one level: mults (1,)) keeps each inductor build short: two compiles
(one per planner) and one AOTInductor package in all."""

import os
import shutil
import subprocess
import sys
import textwrap

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_cplan import TrajectoryPlanner
from torchrl_cplan.checkpoint import build_inverse_dynamics, build_student, build_teacher, model_config
from torchrl_cplan.data import Normalizer
from torchrl_cplan.modules.export import PlannerProgram
from torchrl_cplan.modules.planner import resolve_compile_options

OBS, ACT, C, H, B = 3, 2, 2, 8, 3


def _inductor_unavailable() -> str | None:
    """Why inductor cannot build C++ kernels here, or None."""
    try:
        import torch._inductor  # noqa: F401
        from torch._inductor.cpp_builder import get_cpp_compiler

        compiler = get_cpp_compiler()
    except Exception as err:  # noqa: BLE001 - any failure means no inductor
        return f"inductor is unavailable ({type(err).__name__}: {err})"
    if shutil.which(compiler) is None and not os.path.exists(compiler):
        return f"inductor's C++ compiler {compiler!r} is not installed"
    return None


needs_inductor = pytest.mark.skipif(_inductor_unavailable() is not None, reason=str(_inductor_unavailable()))


@pytest.fixture
def one_compile_thread():
    """Inductor builds in this process (no worker pool): the machine's other cores stay free."""
    import torch._inductor.config as inductor_config

    with inductor_config.patch(compile_threads=1):
        yield


def make_planner(method, num_steps=2, **kwargs):
    torch.manual_seed(0)
    cfg = model_config(OBS, ACT, history_length=C, horizon=H, dim=8, dim_mults=(1,), inverse_dynamics_hidden=(32,))
    normalizer = Normalizer.fit(torch.randn(200, OBS) * 2 + 1)
    h = build_inverse_dynamics(cfg)
    kwargs = {"history_length": C, "horizon": H, "seed": 0, **kwargs}
    if method == "cp":
        return TrajectoryPlanner.consistency(build_student(cfg), h, normalizer, num_steps=num_steps, **kwargs)
    return TrajectoryPlanner.decision_diffuser(build_teacher(cfg), h, normalizer, num_steps=num_steps, **kwargs)


def history_td(**entries):
    torch.manual_seed(1)
    td = {"observation_history": torch.randn(B, (C + 1) * OBS) * 2 + 1, "step_count": torch.tensor([[0], [1], [9]])}
    return TensorDict({**td, **entries}, [B])


class TestCompileOption:
    def test_options(self, tmp_path):
        assert resolve_compile_options({}, "cuda") == {"mode": "reduce-overhead"}
        assert resolve_compile_options({}, "cpu") == {}
        assert resolve_compile_options({"mode": "max-autotune"}, "cuda") == {"mode": "max-autotune"}
        assert resolve_compile_options({"backend": "aot_eager"}, "cuda") == {"backend": "aot_eager"}
        eager, compiled = make_planner("cp"), make_planner("cp", compile=True)
        assert not eager.compiled and compiled.compiled
        assert make_planner("dd", compile={"fullgraph": True})._compile_options == {"fullgraph": True}
        with pytest.raises(TypeError, match="compile must be"):
            make_planner("cp", compile="yes")
        # open_loop's planner is built through the constructor: the same modules and options, its own action count
        policy = compiled.open_loop(3)
        actor = policy.actor
        assert type(actor) is TrajectoryPlanner and actor is not compiled and actor.compiled
        assert actor.denoiser is compiled.denoiser and actor.sampler is compiled.sampler
        assert actor.inverse_dynamics is compiled.inverse_dynamics and actor.normalizer is compiled.normalizer
        assert (actor.action_steps, compiled.action_steps) == (3, 1)
        assert compiled.compile_denoiser(False) is compiled and not compiled.compiled

    def test_compiled_planner_keeps_the_state_dict(self):
        # aot_eager: dynamo and AOTAutograd without a C++ build; the compiled callable is no submodule
        planner = make_planner("cp").compile_denoiser(backend="aot_eager")
        keys = set(planner.state_dict())
        planner(history_td())
        assert set(planner.state_dict()) == keys and not any("_compiled" in k for k in keys)

    @needs_inductor
    @pytest.mark.parametrize("method", ["cp", "dd"])
    def test_inductor_gives_the_eager_actions(self, method, one_compile_thread):
        """One inductor graph per planner (the denoiser at this batch), shared by both modes and the open loop."""
        num_steps = 2 if method == "cp" else 4
        eager = make_planner(method, num_steps, return_plan=True)
        compiled = make_planner(method, num_steps, return_plan=True, compile=True)
        # Same seed, so the same noise. DETERMINISTIC (a zero latent) only for cp: through the untrained teacher's
        # Heun ODE the zero latent is ill-conditioned (kernel rounding grows to ~1e-4 in the actions).
        modes = (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC) if method == "cp" else (ExplorationType.RANDOM,)
        for mode in modes:
            eager.set_seed(0)
            compiled.set_seed(0)
            with set_exploration_type(mode):
                a, b = eager(history_td()), compiled(history_td())
            torch.testing.assert_close(b["action"], a["action"], rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(b["plan"], a["plan"], rtol=1e-4, atol=1e-3)
        assert compiled._compiled is not None  # the compiled callable ran
        frames = torch._dynamo.utils.counters["stats"]["unique_graphs"]
        actor = compiled.open_loop(2).actor
        actor(history_td())  # same denoiser, same shape: dynamo's cache, no new graph
        assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == frames


class TestExport:
    @pytest.mark.parametrize(
        "method, options",
        [
            ("cp", {"num_steps": 3, "return_plan": True, "temperature": 0.5}),
            ("dd", {"num_steps": 4, "S_churn": 5.0, "goal_key": "goal", "goal_dims": [0, 2], "temperature": 0.5}),
            ("cp", {"num_steps": 2, "action_steps": 3}),
        ],
    )
    def test_program_is_the_eager_planner(self, method, options):
        """The exported maths, run eagerly: bit for bit the planner's actions for the planner's own noise."""
        planner = make_planner(method, **options)
        td = history_td(goal=torch.randn(B, 2))
        expected = planner(td.clone())
        program = PlannerProgram(planner, step_count=True)
        assert program.noise_draws == (options["num_steps"] if method == "cp" else 1 + 4)
        noise = program.sample_noise(B, torch.Generator().manual_seed(0))
        extra = {"goal": td["goal"]} if program.with_goal else {}
        with torch.no_grad():
            out = program(td["observation_history"], noise, step_count=td["step_count"], **extra)
        action = out[0] if planner.return_plan else out
        assert torch.equal(action, expected["action"])
        if planner.return_plan:
            assert torch.equal(out[1], expected["plan"])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            deterministic = planner(td.clone())["action"]
        zeros = program.sample_noise(B, deterministic=True)
        with torch.no_grad():
            out = program(td["observation_history"], zeros, step_count=td["step_count"], **extra)
        assert torch.equal(out[0] if planner.return_plan else out, deterministic)

    def test_export_errors(self, tmp_path):
        planner = make_planner("cp")
        with pytest.raises(ValueError, match=r"\.pt2"):
            planner.export(tmp_path / "planner.zip")
        planner.sampler = lambda *args, **kwargs: None
        with pytest.raises(TypeError, match="can be exported"):
            PlannerProgram(planner)

    @needs_inductor
    @pytest.mark.filterwarnings("ignore:.*LeafSpec:FutureWarning")  # torch.export's own pytree pickling
    def test_aoti_package_runs_without_torchrl_cplan(self, tmp_path, one_compile_thread):
        """Export, then load and call the package in a process where torchrl_cplan cannot be imported."""
        planner = make_planner("cp", num_steps=2)
        training = planner.denoiser.training
        path = planner.export(tmp_path / "planner.pt2", batch_size=B, step_count=True)
        assert path.is_file() and planner.denoiser.training == training
        td = history_td()
        expected = planner(td.clone())["action"]
        noise = PlannerProgram(planner).sample_noise(B, torch.Generator().manual_seed(0))
        torch.save(
            {"history": td["observation_history"], "noise": noise, "step_count": td["step_count"]}, tmp_path / "in.pt"
        )
        script = textwrap.dedent(
            """
            import sys
            sys.modules["torchrl_cplan"] = None  # importing it would fail
            import torch
            torch.set_num_threads(1)
            policy = torch._inductor.aoti_load_package(sys.argv[1])
            x = torch.load(sys.argv[2])
            action = policy(x["history"], x["noise"], step_count=x["step_count"])
            torch.save({"action": action, "metadata": policy.get_metadata()}, sys.argv[3])
            """
        )
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        subprocess.run(
            [sys.executable, "-c", script, str(path), str(tmp_path / "in.pt"), str(tmp_path / "out.pt")],
            check=True,
            timeout=300,
            env=env,
            cwd=tmp_path,
        )
        out = torch.load(tmp_path / "out.pt")
        torch.testing.assert_close(out["action"], expected, rtol=1e-4, atol=1e-4)
        meta = out["metadata"]
        assert meta["method"] == "cp" and meta["noise_draws"] == "2" and meta["batch_size"] == str(B)
        assert "step_count" in meta["inputs"]
