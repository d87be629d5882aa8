"""The planner policy: sample a plan, keep the observed history in it, act through the inverse dynamics model.

One planner, two samplers (the paper's Algorithm 2 and Figure 1):

* :meth:`TrajectoryPlanner.consistency`: the consistency student, N consistency steps (default N = 2);
* :meth:`TrajectoryPlanner.decision_diffuser`: the EDM teacher, Heun with classifier-free guidance, N steps.

**History.** The policy holds no state: its input is the last ``C + 1`` observations ``s_{k-C} .. s_k``, stacked by
the environment transforms of :meth:`TrajectoryPlanner.make_env_transforms` (TorchRL ``CatFrames``). During the first
``C`` steps of an episode the missing rows repeat the episode's first observation, the convention the training
windows use (``torchrl_cplan.data.windows``); with a ``step_count`` entry (``StepCounter``, part of the transforms)
the planner enforces it itself, so that a history padded any other way (zeros, say) is re-padded by repeating the
first real row. It never pads with zeros in normalised space.

**Plan.** Rows ``0..C`` of the ``C + H`` planned states are the observed (normalised) history, written in before
every network call and after the last step; optionally (maze tasks) the goal is written into the last row
(Diffuser's maze2d conditioning). The action is ``h(s_k, s_{k+1})`` with ``s_k`` the OBSERVED current state and
``s_{k+1}`` the planned next state.
"""

from __future__ import annotations

import copy
import warnings
from pathlib import Path
from typing import Any, Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.nn.probabilistic import InteractionType, interaction_type
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MultiStepActorWrapper

from torchrl_cplan._utils import check_finite, get_entry
from torchrl_cplan.modules.edm import ConsistencyPrecond, EDMPrecond
from torchrl_cplan.modules.inverse_dynamics import InverseDynamics
from torchrl_cplan.modules.planner_samplers import ConsistencyPlanSampler, HeunPlanSampler
from torchrl_cplan.modules.samplers import inpaint_history


class TrajectoryPlanner(TensorDictModuleBase):
    """A TorchRL policy that plans ``H`` future states with a diffusion or consistency model and acts on the first.

    Reads ``observation_history`` (``[*B, (C+1) * obs_dim]`` from ``CatFrames``, or ``[*B, C+1, obs_dim]``), and
    optionally ``step_count [*B, 1]``, a per-call ``target_return [*B, 1]`` and ``guidance_scale [*B]`` or
    ``[*B, 1]``, and the goal (``goal_key``); writes ``action [*B, action_dim]`` inside the action spec and, with
    ``return_plan=True``, ``plan [*B, H, obs_dim]`` in environment units (row 0 is the observed current state).

    Args:
        denoiser: an :class:`EDMPrecond` (with a Heun sampler) or a :class:`ConsistencyPrecond` (consistency sampler).
        sampler: a :class:`HeunPlanSampler` or :class:`ConsistencyPlanSampler` (or any callable with their signature).
        inverse_dynamics: the :class:`InverseDynamics` model ``a = h(s, s')`` over normalised states.
        normalizer: the dataset's normaliser (``normalize``/``unnormalize`` over ``[..., obs_dim]``).
        horizon: H, planned states from the current one on.
        history_length: C, observed states before the current one.
        target_return: the normalised return condition in [0, 1] (paper: 1.0).
        guidance_scale: w, in the paper's convention ``(w + 1) D(x, c) - w D(x, null)``.
        action_spec: a TorchRL spec; actions are clamped into its bounds.
        goal_key: where to read a goal from (e.g. ``"desired_goal"``); ``None`` disables goal conditioning.
        goal_dims: which state dimensions the goal sets in the last plan row (default: the first ``goal_dim``);
            the other dimensions of that row are set to 0 in environment units (Diffuser's maze2d: zero velocity).
        return_plan: also write the plan.
        action_steps: actions written per plan, ``[*B, action_steps, action_dim]`` along the plan when above 1 (for
            :meth:`open_loop`, which sets it).
        guidance_check: what a guidance scale outside the student's distilled range (``denoiser.guidance_range``,
            e.g. ``(0, 1)``) does: ``"warn"`` (once), ``"raise"`` or ``"off"``. A NaN one always raises.
        seed: seed of the planner's own ``torch.Generator`` (all its noise comes from it). Under
            ``set_exploration_type(ExplorationType.DETERMINISTIC)`` the planner draws no noise at all: the plan starts
            from a zero latent and nothing is injected between steps (TorchRL's ``DiffusionActor`` convention), so
            equal inputs give equal actions; the default (random) mode samples the plan.
        device: where the networks and the generator live.

    Examples:
        >>> from torchrl_cplan.checkpoint import model_config, build_student, build_inverse_dynamics
        >>> from torchrl_cplan.data import Normalizer
        >>> cfg = model_config(11, 3, history_length=8, horizon=32, dim=8, dim_mults=(1, 2))
        >>> planner = TrajectoryPlanner.consistency(build_student(cfg), build_inverse_dynamics(cfg),
        ...                                         Normalizer.identity(11), num_steps=2)
        >>> from tensordict import TensorDict
        >>> planner(TensorDict({"observation_history": torch.randn(4, 9 * 11)}, [4]))["action"].shape
        torch.Size([4, 3])
    """

    def __init__(
        self,
        denoiser: nn.Module,
        sampler: Callable,
        inverse_dynamics: InverseDynamics,
        normalizer: nn.Module,
        *,
        horizon: int = 32,
        history_length: int = 8,
        target_return: float = 1.0,
        guidance_scale: float = 1.0,
        action_spec: Any = None,
        observation_key: NestedKey = "observation",
        history_key: NestedKey = "observation_history",
        action_key: NestedKey = "action",
        plan_key: NestedKey = "plan",
        step_count_key: NestedKey = "step_count",
        target_return_key: NestedKey = "target_return",
        guidance_scale_key: NestedKey = "guidance_scale",
        goal_key: NestedKey | None = None,
        goal_dims: Sequence[int] | None = None,
        return_plan: bool = False,
        action_steps: int = 1,
        guidance_check: str = "warn",
        seed: int | None = None,
        device: torch.device | str | None = None,
    ):
        super().__init__()
        if not 1 <= int(action_steps) <= horizon - 1:
            raise ValueError(f"action_steps must be in [1, horizon - 1 = {horizon - 1}], found {action_steps}.")
        if guidance_check not in ("warn", "raise", "off"):
            raise ValueError(f"guidance_check must be 'warn', 'raise' or 'off', found {guidance_check!r}.")
        if horizon < 2 or history_length < 0:
            raise ValueError(f"Need horizon >= 2 and history_length >= 0, found {horizon} and {history_length}.")
        obs_dim = getattr(denoiser, "obs_dim", None)
        if obs_dim is None or obs_dim != inverse_dynamics.obs_dim:
            raise ValueError(
                f"denoiser obs_dim {obs_dim} and inverse dynamics obs_dim {inverse_dynamics.obs_dim} differ."
            )
        self._check_target_return(torch.as_tensor(float(target_return)), "target_return")
        self.denoiser = denoiser
        self.sampler = sampler
        self.inverse_dynamics = inverse_dynamics
        self.normalizer = normalizer
        self.obs_dim, self.action_dim = int(obs_dim), int(inverse_dynamics.action_dim)
        self.horizon, self.history_length = int(horizon), int(history_length)
        self.target_return, self.guidance_scale = float(target_return), float(guidance_scale)
        self.guidance_check = guidance_check
        self._warned_guidance = False
        self._check_guidance_scale(torch.as_tensor(self.guidance_scale), "guidance_scale")
        self.action_spec = action_spec
        self._set_action_bounds(action_spec)
        self.observation_key, self.history_key, self.action_key = observation_key, history_key, action_key
        self.plan_key, self.step_count_key = plan_key, step_count_key
        self.target_return_key, self.guidance_scale_key = target_return_key, guidance_scale_key
        self.goal_key = goal_key
        self.goal_dims = None if goal_dims is None else [int(d) for d in goal_dims]
        self.return_plan = bool(return_plan)
        self.action_steps = int(action_steps)
        self.in_keys = [history_key] + ([goal_key] if goal_key is not None else [])
        self.out_keys = [action_key] + ([plan_key] if return_plan else [])
        self._seed = seed
        self._generator: torch.Generator | None = None
        self._compiled: Callable | None = None
        if device is not None:
            self.to(device)

    # ---------------------------------------------------------------- construction
    @classmethod
    def consistency(
        cls,
        student: ConsistencyPrecond,
        inverse_dynamics: InverseDynamics,
        normalizer: nn.Module,
        *,
        num_steps: int = 2,
        times: Sequence[float] | None = None,
        num_scales: int = 40,
        **kwargs,
    ) -> "TrajectoryPlanner":
        """The consistency planner: ``num_steps`` consistency steps with the guidance-conditioned student."""
        sampler = ConsistencyPlanSampler(
            num_steps, times=times, num_scales=num_scales, sigma_min=student.sigma_min, sigma_max=student.sigma_max
        )
        return cls(student, sampler, inverse_dynamics, normalizer, **kwargs)

    @classmethod
    def decision_diffuser(
        cls,
        teacher: EDMPrecond,
        inverse_dynamics: InverseDynamics,
        normalizer: nn.Module,
        *,
        num_steps: int = 20,
        S_churn: float = 0.0,
        **kwargs,
    ) -> "TrajectoryPlanner":
        """The Decision Diffuser baseline: the EDM teacher, Heun with classifier-free guidance, ``num_steps`` levels
        (``S_churn > 0``: EDM's stochastic sampler, see :class:`HeunPlanSampler`)."""
        sampler = HeunPlanSampler(num_steps, sigma_min=teacher.sigma_min, sigma_max=teacher.sigma_max, S_churn=S_churn)
        return cls(teacher, sampler, inverse_dynamics, normalizer, **kwargs)

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        method: str = "cp",
        *,
        num_steps: int | None = None,
        device: torch.device | str | None = None,
        **kwargs,
    ) -> "TrajectoryPlanner":
        """Builds a planner from one checkpoint file (:mod:`torchrl_cplan.checkpoint` layout).

        ``method="cp"`` uses the ``student`` weights, ``"dd"`` the ``teacher``'s; the history length and horizon
        come from the checkpoint's ``model`` section, the planner options from its ``planner`` section (if any),
        then from ``kwargs``.
        """
        from torchrl_cplan.checkpoint import (
            build_inverse_dynamics,
            build_student,
            build_teacher,
            distilled_guidance_range,
            load_checkpoint,
            load_state,
        )
        from torchrl_cplan.data.normalizer import Normalizer

        if method not in ("cp", "dd"):
            raise ValueError(
                f"method must be 'cp' (consistency planner) or 'dd' (Decision Diffuser), found {method!r}."
            )
        network = "student" if method == "cp" else "teacher"
        ckpt = load_checkpoint(path, require=("model", "normalizer", "inverse_dynamics", network))
        cfg = ckpt["model"]
        denoiser = build_student(cfg) if method == "cp" else build_teacher(cfg)
        load_state(denoiser, ckpt[network], network, path)
        if method == "cp":
            denoiser.guidance_range = distilled_guidance_range(ckpt)
        inverse_dynamics = build_inverse_dynamics(cfg)
        load_state(inverse_dynamics, ckpt["inverse_dynamics"], "inverse_dynamics", path)
        normalizer = Normalizer.from_state_dict(ckpt["normalizer"])
        options = {"horizon": cfg["horizon"], "history_length": cfg["history_length"], **ckpt.get("planner", {})}
        options.update(kwargs)
        if num_steps is not None:
            options["num_steps"] = num_steps
        build = cls.consistency if method == "cp" else cls.decision_diffuser
        return build(denoiser.eval(), inverse_dynamics.eval(), normalizer, device=device, **options)

    def config(self) -> dict[str, Any]:
        """The planner options, as saved in a checkpoint's ``planner`` section."""
        out = {"target_return": self.target_return, "guidance_scale": self.guidance_scale}
        if self.goal_key is not None:
            out.update(goal_key=self.goal_key, goal_dims=self.goal_dims)
        return out

    def make_env_transforms(self):
        """The transforms this policy needs on a ``TransformedEnv``: ``StepCounter``, ``CatFrames``, ``InitTracker``.

        ``CatFrames(N=C+1, padding="same")`` stacks the last ``C + 1`` observations, repeating the first one after a
        reset (per environment, so partial resets of batched environments work); ``StepCounter`` lets the planner
        check the padding; ``InitTracker`` marks resets (needed by :meth:`open_loop` and expected by collectors).
        """
        from torchrl.envs.transforms import CatFrames, Compose, InitTracker, StepCounter

        return Compose(
            StepCounter(step_count_key=self.step_count_key),
            CatFrames(
                N=self.history_length + 1,
                dim=-1,
                in_keys=[self.observation_key],
                out_keys=[self.history_key],
                padding="same",
            ),
            InitTracker(),
        )

    def open_loop(self, n_steps: int) -> "OpenLoopPlanner":
        """An :class:`OpenLoopPlanner` executing ``n_steps`` planned actions per plan (shares this planner's networks).

        Actions ``a_{k+j} = h(s_{k+j}, s_{k+j+1})`` for ``j < n_steps`` along the plan (the first from the observed
        state); it re-plans every ``n_steps`` steps and at every reset (``InitTracker``). Build its environments with
        *its* :meth:`OpenLoopPlanner.make_env_transforms`, which also carry the cached actions.
        """
        if not 1 <= n_steps <= self.horizon - 1:
            raise ValueError(f"n_steps must be in [1, horizon - 1 = {self.horizon - 1}], found {n_steps}.")
        planner = copy.copy(self)  # the same modules, another number of actions per plan
        planner.action_steps = int(n_steps)
        return OpenLoopPlanner(planner)

    # ---------------------------------------------------------------- state
    @property
    def network_calls(self) -> int:
        """Network forward passes per plan (Heun: ``2N - 1`` batched CFG passes; consistency: ``N``)."""
        return self.sampler.network_calls

    @property
    def device(self) -> torch.device:
        return next(self.inverse_dynamics.parameters()).device

    def set_seed(self, seed: int | None) -> int | None:
        """Re-seeds the planner's generator (``None``: a fresh random seed)."""
        self._seed = seed
        self._generator = None
        return seed

    def _get_generator(self) -> torch.Generator:
        if self._generator is None or self._generator.device != self.device:
            self._generator = torch.Generator(device=self.device)
            if self._seed is None:
                self._generator.seed()
            else:
                self._generator.manual_seed(self._seed)
        return self._generator

    def compile_denoiser(self, **kwargs) -> "TrajectoryPlanner":
        """Runs the denoiser under ``torch.compile(**kwargs)`` (e.g. ``mode="reduce-overhead"`` for CUDA graphs)."""
        self._compiled = torch.compile(self.denoiser, **kwargs)
        return self

    # ---------------------------------------------------------------- forward
    def _check_guidance_scale(self, value: torch.Tensor, name: str) -> None:
        """NaN raises; outside the student's distilled ``guidance_range`` warns once, raises or passes."""
        if bool(torch.isnan(value).any()):
            raise ValueError(f"{name} (the guidance scale w) is NaN: {value.flatten()[:8].tolist()}.")
        w_range = getattr(self.denoiser, "guidance_range", None)
        if w_range is None or self.guidance_check == "off":
            return
        lo, hi = w_range
        if bool(((value >= lo) & (value <= hi)).all()):
            return
        message = (
            f"{name} {value.flatten()[:8].tolist()} lies outside [{lo}, {hi}], the range the student was "
            f"distilled for: its plans there are extrapolation (guidance_check='off' silences this)."
        )
        if self.guidance_check == "raise":
            raise ValueError(message)
        if not self._warned_guidance:
            warnings.warn(message, stacklevel=3)
            self._warned_guidance = True

    @staticmethod
    def _check_target_return(value: torch.Tensor, name: str) -> None:
        if not bool(((value >= 0) & (value <= 1)).all()):
            raise ValueError(f"{name} must lie in [0, 1] (a normalised return), found {value.flatten()[:8].tolist()}.")

    def _read_history(self, tensordict: TensorDictBase) -> torch.Tensor:
        hint = "Add the planner's transforms to the environment: TransformedEnv(env, planner.make_env_transforms())."
        history = get_entry(tensordict, self.history_key, hint=hint)
        rows, dim = self.history_length + 1, self.obs_dim
        if history.shape[-1] == rows * dim:
            history = history.reshape(*history.shape[:-1], rows, dim)
        elif history.ndim < 2 or tuple(history.shape[-2:]) != (rows, dim):
            raise ValueError(
                f"{self.history_key!r} must have shape [*B, {rows * dim}] or [*B, {rows}, {dim}] (C + 1 = {rows} "
                f"observations of size {dim}), found {list(history.shape)}: check the observation size and "
                f"CatFrames' N."
            )
        check_finite(f"{self.history_key!r}", history)
        return history.to(self.device, torch.float32)

    def _repad(self, history: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """Rows before the episode start repeat the first real row (needs ``step_count``)."""
        step_count = tensordict.get(self.step_count_key, default=None)
        if step_count is None:
            return history
        step_count = self._check_step_count(step_count, history.shape[0]).to(history.device)
        rows = torch.arange(self.history_length + 1, device=history.device)
        index = torch.maximum(rows, (self.history_length - step_count).clamp(min=0)[:, None])
        index = index.clamp(max=self.history_length)
        return history.gather(-2, index[:, :, None].expand_as(history))

    def _check_step_count(self, step_count: torch.Tensor, batch: int) -> torch.Tensor:
        """``step_count`` as ``[B]`` int64: integral floats are cast, anything else raises naming the key."""
        name = f"{self.step_count_key!r}"
        if step_count.numel() != batch or (step_count.ndim and step_count.shape[-1] not in (1, batch)):
            raise ValueError(
                f"{name} must have shape [*B, 1] with one count per environment ({batch} in all), "
                f"found {list(step_count.shape)}."
            )
        step_count = step_count.reshape(-1)
        if step_count.is_floating_point():
            if not bool((torch.isfinite(step_count) & (step_count == step_count.round())).all()):
                raise ValueError(f"{name} must hold whole step counts, found {step_count[:8].tolist()}.")
            step_count = step_count.long()
        elif step_count.dtype == torch.bool or step_count.is_complex():
            raise ValueError(f"{name} must be an integer tensor, found dtype {step_count.dtype}.")
        if bool((step_count < 0).any()):
            raise ValueError(f"{name} must be >= 0, found {step_count[:8].tolist()}.")
        return step_count.long()

    def _per_call(self, tensordict: TensorDictBase, key: NestedKey, default: float, batch: int) -> torch.Tensor:
        value = tensordict.get(key, default=None)
        if value is None:
            return torch.full((batch,), default, device=self.device)
        value = torch.as_tensor(value, dtype=torch.float32, device=self.device)
        if value.numel() not in (1, batch):
            raise ValueError(f"{key!r} must hold 1 or {batch} values, found shape {list(value.shape)}.")
        return value.reshape(-1).expand(batch)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        history = self._read_history(tensordict)
        batch_shape = history.shape[:-2]
        history = history.reshape(-1, self.history_length + 1, self.obs_dim)
        batch = history.shape[0]
        history = self._repad(history, tensordict)
        known = self.normalizer.normalize(history)

        target_return = self._per_call(tensordict, self.target_return_key, self.target_return, batch)
        self._check_target_return(target_return, f"{self.target_return_key!r}")
        guidance_scale = self._per_call(tensordict, self.guidance_scale_key, self.guidance_scale, batch)
        if self.guidance_scale_key in tensordict.keys(include_nested=True):
            self._check_guidance_scale(guidance_scale, f"{self.guidance_scale_key!r}")

        goal_row = None
        if self.goal_key is not None:
            goal_row = self._goal_row(tensordict, batch)

        def inpaint(x: torch.Tensor) -> torch.Tensor:
            x = inpaint_history(x, known)
            if goal_row is not None:
                x = torch.cat([x[:, :-1], goal_row], dim=1)
            return x

        length = self.history_length + self.horizon
        generator = self._get_generator()
        # ExplorationType.DETERMINISTIC (TorchRL's DiffusionActor convention): a zero latent and no noise injected.
        deterministic = interaction_type() == InteractionType.DETERMINISTIC
        shape = (batch, length, self.obs_dim)
        noise = (
            torch.zeros(shape, device=self.device)
            if deterministic
            else torch.randn(shape, generator=generator, device=self.device)
        )
        denoiser = self._compiled if self._compiled is not None else self.denoiser
        with torch.no_grad():
            plan = self.sampler(
                denoiser,
                noise,
                return_to_go=target_return[:, None],
                guidance_scale=guidance_scale,
                inpaint=inpaint,
                generator=generator,
                **({"deterministic": True} if deterministic else {}),
            )
            action = self._actions(known[:, -1], plan)
        if not bool(torch.isfinite(action).all()):
            raise ValueError("The planner produced a non-finite action (check the networks' weights and inputs).")
        action = self._clamp(action)
        tensordict.set(self.action_key, action.reshape(*batch_shape, *action.shape[1:]))
        if self.return_plan:
            plan_env = self.normalizer.unnormalize(plan[:, self.history_length :])
            tensordict.set(self.plan_key, plan_env.reshape(*batch_shape, self.horizon, self.obs_dim))
        return tensordict

    def _goal_row(self, tensordict: TensorDictBase, batch: int) -> torch.Tensor:
        goal = get_entry(tensordict, self.goal_key).to(self.device, torch.float32).reshape(batch, -1)
        check_finite(f"{self.goal_key!r}", goal)
        dims = self.goal_dims if self.goal_dims is not None else list(range(goal.shape[-1]))
        if len(dims) != goal.shape[-1] or max(dims) >= self.obs_dim:
            raise ValueError(
                f"{self.goal_key!r} of size {goal.shape[-1]} does not match goal_dims {dims} of a "
                f"{self.obs_dim}-d state."
            )
        row = torch.zeros(batch, self.obs_dim, device=self.device)
        row[:, dims] = goal
        return self.normalizer.normalize(row)[:, None]

    def _actions(self, current: torch.Tensor, plan: torch.Tensor) -> torch.Tensor:
        """``a_k = h(observed s_k, planned s_{k+1})``; open loop: ``[B, n, A]`` along the plan."""
        n = self.action_steps
        C = self.history_length
        if n == 1:
            return self.inverse_dynamics(current, plan[:, C + 1])
        states = torch.cat([current[:, None], plan[:, C + 1 : C + n]], dim=1)
        return self.inverse_dynamics(states, plan[:, C + 1 : C + n + 1])

    def _set_action_bounds(self, spec: Any) -> None:
        """Per-dimension bounds ``[action_dim]`` from a (possibly batched) TorchRL spec: the tightest over the batch."""
        space = getattr(spec, "space", None)
        low, high = getattr(space, "low", None), getattr(space, "high", None)
        if low is None or high is None:
            self.action_low = self.action_high = None
            return
        if low.shape[-1] != self.action_dim:
            raise ValueError(
                f"action_spec has shape {list(low.shape)}, the inverse dynamics outputs {self.action_dim}."
            )
        low = low.reshape(-1, self.action_dim).amax(0).float()
        high = high.reshape(-1, self.action_dim).amin(0).float()
        self.register_buffer("action_low", low, persistent=False)
        self.register_buffer("action_high", high, persistent=False)

    def _clamp(self, action: torch.Tensor) -> torch.Tensor:
        if self.action_low is None:
            return action
        return torch.maximum(torch.minimum(action, self.action_high), self.action_low)

    def extra_repr(self) -> str:
        return (
            f"sampler={self.sampler!r}, horizon={self.horizon}, history_length={self.history_length}, "
            f"target_return={self.target_return}, guidance_scale={self.guidance_scale}, goal_key={self.goal_key!r}"
        )


class OpenLoopPlanner(MultiStepActorWrapper):
    """TorchRL's ``MultiStepActorWrapper`` around a planner with ``action_steps > 1``: one plan per ``n_steps``
    environment steps (or a reset), its actions replayed from a cache in the tensordict.

    The cache (``action_orig [*B, n, action_dim]`` and ``counter [*B, 1]``) must survive ``env.step`` in every layout,
    ``ParallelEnv`` with per-worker transforms included, where only keys in the environment's specs are carried:
    :meth:`make_env_transforms` adds a ``TensorDictPrimer`` that declares them.

    Example (per-worker transforms)::

        policy = planner.open_loop(4)
        env = ParallelEnv(4, lambda: TransformedEnv(GymEnv("Hopper-v5"), policy.make_env_transforms()))
        rollout = env.rollout(1000, policy, break_when_any_done=False)
    """

    def __init__(self, planner: TrajectoryPlanner):
        super().__init__(planner, n_steps=planner.action_steps, action_keys=[planner.action_key])

    def make_env_transforms(self):
        """The planner's transforms (``StepCounter``, ``CatFrames``, ``InitTracker``) and the cache's primer."""
        from torchrl.data import Unbounded
        from torchrl.envs.transforms import TensorDictPrimer

        planner = self.actor
        specs = {}
        for key in self.out_keys:
            if key in planner.out_keys:
                continue
            if key == self.counter_key:
                specs[key] = Unbounded(shape=(1,), dtype=torch.int32)
            else:
                specs[key] = Unbounded(shape=(self.n_steps, planner.action_dim))
        transforms = planner.make_env_transforms()
        transforms.append(TensorDictPrimer(specs, expand_specs=True))
        return transforms
