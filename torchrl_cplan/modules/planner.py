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

**Validation.** Every input check that reads values (finite history and goal, whole non-negative step counts,
target returns in [0, 1], guidance scales inside the distilled range) and the finite-action check sit in one place,
:meth:`TrajectoryPlanner._validate`, behind a switch: ``validate_args`` (on by default; the class default is flipped by
``TrajectoryPlanner.set_default_validate_args``, as in ``torch.distributions``). Each of those checks is a
device-to-host sync; with ``validate_args=False`` the planner itself does none (shape and key checks stay on: they
read no values).

**Compile and export.** ``compile=True`` (or a dict of ``torch.compile`` keyword arguments) runs every network call
through ``torch.compile`` (CUDA graphs, ``mode="reduce-overhead"``, on CUDA; inductor's default mode on CPU), see
:meth:`TrajectoryPlanner.compile_denoiser`. :meth:`TrajectoryPlanner.export` writes the whole planner (normaliser,
history inpainting, every sampler step, inverse dynamics, action clamp) as one AOTInductor ``.pt2`` package that a
process without ``torchrl_cplan`` loads with ``torch._inductor.aoti_load_package``
(:mod:`torchrl_cplan.modules.export`).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.nn.probabilistic import InteractionType, interaction_type
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MultiStepActorWrapper

from torchrl_cplan._utils import ValidateArgs, check_finite, get_entry
from torchrl_cplan.modules.edm import ConsistencyPrecond, EDMPrecond
from torchrl_cplan.modules.inverse_dynamics import InverseDynamics
from torchrl_cplan.modules.sampling import ConsistencyPlanSampler, HeunPlanSampler, inpaint_history

_TRANSFORMS_HINT = (
    "Add the planner's transforms to the environment: TransformedEnv(env, planner.make_env_transforms())."
)


def _as_compile_options(value: bool | Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The ``compile`` option as ``torch.compile`` kwargs (``None``: eager); mappings (a hydra config too) are copied
    into plain dicts."""
    if value is None or value is False:
        return None
    if value is True:
        return {}
    if isinstance(value, Mapping):

        def plain(v):
            return {str(k): plain(x) for k, x in v.items()} if isinstance(v, Mapping) else v

        return plain(value)
    raise TypeError(f"compile must be a bool or a dict of torch.compile keyword arguments, found {value!r}.")


def resolve_compile_options(options: Mapping[str, Any], device_type: str) -> dict[str, Any]:
    """``torch.compile`` kwargs for a device: ``mode="reduce-overhead"`` (CUDA graphs) on CUDA unless ``mode``,
    ``options`` or a backend other than inductor is given; inductor's default mode elsewhere.

    Examples:
        >>> resolve_compile_options({}, "cuda"), resolve_compile_options({}, "cpu")
        ({'mode': 'reduce-overhead'}, {})
        >>> resolve_compile_options({"backend": "aot_eager"}, "cuda")
        {'backend': 'aot_eager'}
    """
    out = dict(options)
    inductor = out.get("backend", "inductor") == "inductor"
    if device_type == "cuda" and inductor and out.get("mode") is None and out.get("options") is None:
        out["mode"] = "reduce-overhead"
    return out


class TrajectoryPlanner(ValidateArgs, TensorDictModuleBase):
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
            :meth:`open_loop`, which builds such a planner around the same modules).
        guidance_check: what a guidance scale outside the student's distilled range (``denoiser.guidance_range``,
            e.g. ``(0, 1)``) does: ``"warn"`` (once), ``"raise"`` or ``"off"``. A NaN one raises. The constructor's
            values are always checked; per-call ones are checks of :meth:`_validate` (with ``validate_args``).
        validate_args: run :meth:`_validate` (every input check that reads values: one device-to-host sync each) at
            every call; ``None`` (default) takes the class default, ``True`` unless flipped by
            ``TrajectoryPlanner.set_default_validate_args(False)`` (or, for every class with the switch, the losses
            too, ``torchrl_cplan._utils.ValidateArgs.set_default_validate_args``). Off, invalid inputs give undefined
            actions instead of errors.
        compile: ``True`` or a dict of ``torch.compile`` keyword arguments: every network call goes through
            ``torch.compile(denoiser)`` (see :meth:`compile_denoiser`); ``False`` (default): eager.
        episode_latent: draw the plan's initial latent ``z [C+H, obs_dim]`` once per episode (where ``is_init`` is
            set, or none is carried yet) and reuse it for every plan of that episode, carried in the tensordict
            under ``latent_key`` (the primer of :meth:`make_env_transforms` declares it), instead of a fresh draw
            per plan (``False``, the paper's): consecutive plans then follow one draw of the model's spread, and with
            a deterministic sampler (Heun, ``S_churn = 0``) each plan is a function of the history and that draw.
            The consistency sampler's re-noising between steps stays fresh. ``temperature`` scales the latent.
            A deterministic call (below) plans from the zero latent and keeps the carried one (a zero one where an
            episode starts under it).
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
        latent_key: NestedKey = "plan_latent",
        is_init_key: NestedKey = "is_init",
        return_plan: bool = False,
        action_steps: int = 1,
        guidance_check: str = "warn",
        episode_latent: bool = False,
        validate_args: bool | None = None,
        compile: bool | Mapping[str, Any] | None = False,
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
        self.episode_latent = bool(episode_latent)
        self.latent_key, self.is_init_key = latent_key, is_init_key
        self.in_keys = [history_key] + ([goal_key] if goal_key is not None else [])
        self.out_keys = [action_key] + ([plan_key] if return_plan else [])
        if self.episode_latent:
            self.in_keys += [is_init_key, latent_key]
            self.out_keys += [latent_key]
        self._init_validate_args(validate_args)
        self._seed = seed
        self._generator: torch.Generator | None = None
        self._compile_options = _as_compile_options(compile)
        # (device type, denoiser, its compiled callable): a tuple, so that nn.Module registers no submodule for it
        self._compiled: tuple[str, nn.Module, Callable] | None = None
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
        sigma_max: float | None = None,
        temperature: float = 1.0,
        **kwargs,
    ) -> "TrajectoryPlanner":
        """The consistency planner: ``num_steps`` consistency steps with the guidance-conditioned student, at
        ``times`` or at evenly spaced indices of a ``num_scales`` Karras grid from ``sigma_max`` (default the
        student's T) down to its ``sigma_min`` (:func:`~torchrl_cplan.modules.sampling.consistency_times`);
        ``temperature`` scales its noise (see :class:`ConsistencyPlanSampler`)."""
        sigma_max = student.sigma_max if sigma_max is None else float(sigma_max)
        sampler = ConsistencyPlanSampler(
            num_steps,
            times=times,
            num_scales=num_scales,
            sigma_min=student.sigma_min,
            sigma_max=sigma_max,
            temperature=temperature,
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
        sigma_max: float | None = None,
        temperature: float = 1.0,
        **kwargs,
    ) -> "TrajectoryPlanner":
        """The Decision Diffuser baseline: the EDM teacher, Heun with classifier-free guidance, ``num_steps`` levels
        (``S_churn > 0``: EDM's stochastic sampler, see :class:`HeunPlanSampler`) from ``sigma_max`` (default the
        teacher's T) down to its ``sigma_min``; ``temperature`` scales its noise (Decision Diffuser's code: 0.5)."""
        sigma_max = teacher.sigma_max if sigma_max is None else float(sigma_max)
        sampler = HeunPlanSampler(
            num_steps, sigma_min=teacher.sigma_min, sigma_max=sigma_max, S_churn=S_churn, temperature=temperature
        )
        return cls(teacher, sampler, inverse_dynamics, normalizer, **kwargs)

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path | dict,
        method: str = "cp",
        *,
        num_steps: int | None = None,
        device: torch.device | str | None = None,
        compile: bool | Mapping[str, Any] | None = False,
        **kwargs,
    ) -> "TrajectoryPlanner":
        """Builds a planner from one checkpoint file (:mod:`torchrl_cplan.checkpoint` layout), or from its already
        loaded dictionary: :func:`torchrl_cplan.checkpoint.load_planner`, building this class.

        ``method="cp"`` uses the ``student`` weights, ``"dd"`` the ``teacher``'s; the history length and horizon
        come from the checkpoint's ``model`` section, the planner options from its ``planner`` section (if any),
        then from ``kwargs``. ``compile``: see the constructor (``True``, or a dict of ``torch.compile`` kwargs).
        """
        from torchrl_cplan.checkpoint import load_planner  # checkpoint imports the modules: import it here

        return load_planner(
            path, method, num_steps=num_steps, device=device, compile=compile, planner_class=cls, **kwargs
        )

    def config(self) -> dict[str, Any]:
        """The planner options, as saved in a checkpoint's ``planner`` section."""
        out = {"target_return": self.target_return, "guidance_scale": self.guidance_scale}
        if self.goal_key is not None:
            out.update(goal_key=self.goal_key, goal_dims=self.goal_dims)
        return out

    def make_env_transforms(self):
        """The transforms this policy needs on a ``TransformedEnv``: ``StepCounter``, ``CatFrames``, ``InitTracker``
        (and, with ``episode_latent``, a ``TensorDictPrimer`` declaring the episode's latent).

        ``CatFrames(N=C+1, padding="same")`` stacks the last ``C + 1`` observations, repeating the first one after a
        reset (per environment, so partial resets of batched environments work); ``StepCounter`` lets the planner
        check the padding; ``InitTracker`` marks resets (needed by :meth:`open_loop`, ``episode_latent`` and expected
        by collectors). The primer makes ``latent_key [C+H, obs_dim]`` an environment key, so that it survives
        ``env.step`` in every layout (``ParallelEnv`` with per-worker transforms included).
        """
        from torchrl.data import Unbounded
        from torchrl.envs.transforms import CatFrames, Compose, InitTracker, StepCounter, TensorDictPrimer

        transforms = Compose(
            StepCounter(step_count_key=self.step_count_key),
            CatFrames(
                N=self.history_length + 1,
                dim=-1,
                in_keys=[self.observation_key],
                out_keys=[self.history_key],
                padding="same",
            ),
            InitTracker(init_key=self.is_init_key),
        )
        if self.episode_latent:
            shape = (self.history_length + self.horizon, self.obs_dim)
            transforms.append(TensorDictPrimer({self.latent_key: Unbounded(shape=shape)}, expand_specs=True))
        return transforms

    def open_loop(self, n_steps: int) -> "OpenLoopPlanner":
        """An :class:`OpenLoopPlanner` executing ``n_steps`` planned actions per plan (shares this planner's networks).

        Actions ``a_{k+j} = h(s_{k+j}, s_{k+j+1})`` for ``j < n_steps`` along the plan (the first from the observed
        state); it re-plans every ``n_steps`` steps and at every reset (``InitTracker``). Build its environments with
        *its* :meth:`OpenLoopPlanner.make_env_transforms`, which also carry the cached actions.
        """
        if not 1 <= n_steps <= self.horizon - 1:
            raise ValueError(f"n_steps must be in [1, horizon - 1 = {self.horizon - 1}], found {n_steps}.")
        return OpenLoopPlanner(self._rebuild(action_steps=int(n_steps)))

    def _rebuild(self, **changes) -> "TrajectoryPlanner":
        """A new planner through the constructor around the SAME modules (denoiser, sampler, inverse dynamics,
        normaliser), with this one's options (:meth:`_options`) updated by ``changes``, e.g. ``action_steps=4``."""
        options = {**self._options(), **changes}
        return type(self)(self.denoiser, self.sampler, self.inverse_dynamics, self.normalizer, **options)

    def _options(self) -> dict[str, Any]:
        """The constructor's keyword arguments that rebuild this planner around its modules (current values)."""
        return {
            "horizon": self.horizon,
            "history_length": self.history_length,
            "target_return": self.target_return,
            "guidance_scale": self.guidance_scale,
            "action_spec": self.action_spec,
            "observation_key": self.observation_key,
            "history_key": self.history_key,
            "action_key": self.action_key,
            "plan_key": self.plan_key,
            "step_count_key": self.step_count_key,
            "target_return_key": self.target_return_key,
            "guidance_scale_key": self.guidance_scale_key,
            "goal_key": self.goal_key,
            "goal_dims": self.goal_dims,
            "latent_key": self.latent_key,
            "is_init_key": self.is_init_key,
            "return_plan": self.return_plan,
            "action_steps": self.action_steps,
            "guidance_check": self.guidance_check,
            "episode_latent": self.episode_latent,
            "validate_args": self.validate_args,
            "compile": False if self._compile_options is None else dict(self._compile_options),
            "seed": self._seed,
            "device": self.device,
        }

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

    @property
    def compiled(self) -> bool:
        """Whether the network calls go through ``torch.compile`` (:meth:`compile_denoiser`)."""
        return self._compile_options is not None

    def compile_denoiser(self, enabled: bool = True, **kwargs) -> "TrajectoryPlanner":
        """Runs every network call of the sampler through ``torch.compile(denoiser, **kwargs)``; returns ``self``.

        The constructor's ``compile`` option, set afterwards (``enabled=False``: back to eager). Without ``mode``,
        ``options`` or another ``backend`` in ``kwargs``, the mode follows the planner's device at the first call:
        ``"reduce-overhead"`` (CUDA graphs) on CUDA, inductor's default on CPU. The sampler steps and inpainting stay
        in Python between the calls: one graph serves every step (the noise level is a tensor input), compiled at
        the first call of each input shape (batch size) and reused by every later planner over a network of that
        structure in the process (dynamo's cache), e.g. each ``N`` of a benchmark or :meth:`open_loop`'s planner.
        Input validation (:meth:`_validate`) runs outside the compiled region; the networks' own value checks are
        skipped inside it. For one ahead-of-time artifact of the whole planner, see :meth:`export`.
        """
        self._compile_options = dict(kwargs) if enabled else None
        self._compiled = None
        return self

    def _network(self) -> Callable:
        """The denoiser, or its compiled callable (made once per device type and denoiser)."""
        if self._compile_options is None:
            return self.denoiser
        device_type = self.device.type
        cached = self._compiled
        if cached is None or cached[0] != device_type or cached[1] is not self.denoiser:
            options = resolve_compile_options(self._compile_options, device_type)
            self._compiled = cached = (device_type, self.denoiser, torch.compile(self.denoiser, **options))
        return cached[2]

    def export(
        self,
        path: str | Path,
        batch_size: int = 1,
        *,
        step_count: bool = False,
        inductor_configs: dict[str, Any] | None = None,
    ) -> Path:
        """Writes this planner as one ahead-of-time compiled ``.pt2`` package (``torch.export`` + AOTInductor).

        See :func:`torchrl_cplan.modules.export.export_planner` (the inputs, the noise and the metadata). A process
        without ``torchrl_cplan`` loads and calls it with torch alone::

            policy = torch._inductor.aoti_load_package("planner.pt2")
            action = policy(observation_history, noise)  # [B, (C+1) * obs_dim], [B, K, C+H, obs_dim]
        """
        from torchrl_cplan.modules.export import export_planner

        return export_planner(self, path, batch_size, step_count=step_count, inductor_configs=inductor_configs)

    # ---------------------------------------------------------------- validation
    def _validate(self, tensordict: TensorDictBase) -> None:
        """Every input check that reads values, in one place: ``forward`` calls it first when ``validate_args``.

        The history and the goal are finite; ``step_count`` holds whole counts ``>= 0``; a per-call target return
        lies in [0, 1]; a per-call guidance scale is not NaN and lies inside the student's distilled range
        (``guidance_check``). Each raises naming the key. Each is a device-to-host sync, which is why they sit
        behind the switch; the key and shape checks (no sync) run in ``forward`` either way.
        """
        history = self._read_history(tensordict)
        check_finite(f"{self.history_key!r}", history)
        batch = history[..., 0, 0].numel()
        step_count = self._read_step_count(tensordict, batch)
        if step_count is not None:
            self._check_step_count(step_count)
        if self.target_return_key in tensordict.keys(include_nested=True):
            target_return = self._per_call(tensordict, self.target_return_key, self.target_return, batch)
            self._check_target_return(target_return, f"{self.target_return_key!r}")
        if self.guidance_scale_key in tensordict.keys(include_nested=True):
            guidance_scale = self._per_call(tensordict, self.guidance_scale_key, self.guidance_scale, batch)
            self._check_guidance_scale(guidance_scale, f"{self.guidance_scale_key!r}")
        if self.goal_key is not None:
            check_finite(f"{self.goal_key!r}", get_entry(tensordict, self.goal_key))

    @staticmethod
    def _check_action(action: torch.Tensor) -> None:
        """The output check of ``validate_args``: a non-finite action raises."""
        if not bool(torch.isfinite(action).all()):
            raise ValueError("The planner produced a non-finite action (check the networks' weights and inputs).")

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
            warnings.warn(message, stacklevel=4)
            self._warned_guidance = True

    @staticmethod
    def _check_target_return(value: torch.Tensor, name: str) -> None:
        if not bool(((value >= 0) & (value <= 1)).all()):
            raise ValueError(f"{name} must lie in [0, 1] (a normalised return), found {value.flatten()[:8].tolist()}.")

    def _check_step_count(self, step_count: torch.Tensor) -> None:
        """Whole (integral, finite) counts ``>= 0``; ``step_count`` as read by :meth:`_read_step_count`."""
        name = f"{self.step_count_key!r}"
        if step_count.is_floating_point():
            if not bool((torch.isfinite(step_count) & (step_count == step_count.round())).all()):
                raise ValueError(f"{name} must hold whole step counts, found {step_count[:8].tolist()}.")
        if bool((step_count < 0).any()):
            raise ValueError(f"{name} must be >= 0, found {step_count[:8].tolist()}.")

    # ---------------------------------------------------------------- inputs (key and shape checks: no sync)
    def _read_history(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The history as ``[*B, C+1, obs_dim]``, as stored (dtype and device kept); key and shape checked."""
        history = get_entry(tensordict, self.history_key, hint=_TRANSFORMS_HINT)
        rows, dim = self.history_length + 1, self.obs_dim
        if history.shape[-1] == rows * dim:
            history = history.reshape(*history.shape[:-1], rows, dim)
        elif history.ndim < 2 or tuple(history.shape[-2:]) != (rows, dim):
            raise ValueError(
                f"{self.history_key!r} must have shape [*B, {rows * dim}] or [*B, {rows}, {dim}] (C + 1 = {rows} "
                f"observations of size {dim}), found {list(history.shape)}: check the observation size and "
                f"CatFrames' N."
            )
        return history

    def _read_step_count(self, tensordict: TensorDictBase, batch: int) -> torch.Tensor | None:
        """``step_count`` as ``[B]`` (its dtype kept), or ``None``; a wrong shape or dtype raises naming the key."""
        step_count = tensordict.get(self.step_count_key, default=None)
        if step_count is None:
            return None
        name = f"{self.step_count_key!r}"
        if step_count.numel() != batch or (step_count.ndim and step_count.shape[-1] not in (1, batch)):
            raise ValueError(
                f"{name} must have shape [*B, 1] with one count per environment ({batch} in all), "
                f"found {list(step_count.shape)}."
            )
        if step_count.dtype == torch.bool or step_count.is_complex():
            raise ValueError(f"{name} must be an integer tensor, found dtype {step_count.dtype}.")
        return step_count.reshape(-1)

    def _read_goal(self, tensordict: TensorDictBase, batch: int) -> torch.Tensor:
        return get_entry(tensordict, self.goal_key).to(self.device, torch.float32).reshape(batch, -1)

    def _episode_latent(self, tensordict: TensorDictBase, fresh: torch.Tensor) -> torch.Tensor:
        """The episode's latent ``[B, C+H, D]``: the carried one, or ``fresh`` where an episode starts (``is_init``)
        or none is carried yet (a first call). A carried latent without ``is_init`` raises: episodes cannot be told
        apart."""
        latent = tensordict.get(self.latent_key, default=None)
        if latent is None:
            return fresh
        is_init = get_entry(
            tensordict,
            self.is_init_key,
            hint=f"episode_latent=True needs it (InitTracker) with {self.latent_key!r}. {_TRANSFORMS_HINT}",
        )
        batch = fresh.shape[0]
        if latent.numel() != fresh.numel() or tuple(latent.shape[-2:]) != tuple(fresh.shape[1:]):
            raise ValueError(
                f"{self.latent_key!r} must have shape [*B, {fresh.shape[1]}, {fresh.shape[2]}] (C + H rows of the "
                f"plan, {batch} in all), found {list(latent.shape)}."
            )
        if is_init.numel() != batch:
            raise ValueError(
                f"{self.is_init_key!r} must hold one flag per environment ({batch}), found {list(is_init.shape)}."
            )
        start = is_init.reshape(batch, 1, 1).to(fresh.device, torch.bool)
        return torch.where(start, fresh, latent.reshape(fresh.shape).to(fresh.device, fresh.dtype))

    def _per_call(self, tensordict: TensorDictBase, key: NestedKey, default: float, batch: int) -> torch.Tensor:
        value = tensordict.get(key, default=None)
        if value is None:
            return torch.full((batch,), default, device=self.device)
        value = torch.as_tensor(value, dtype=torch.float32, device=self.device)
        if value.numel() not in (1, batch):
            raise ValueError(f"{key!r} must hold 1 or {batch} values, found shape {list(value.shape)}.")
        return value.reshape(-1).expand(batch)

    # ---------------------------------------------------------------- forward
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.validate_args:
            self._validate(tensordict)
        history = self._read_history(tensordict).to(self.device, torch.float32)
        batch_shape = history.shape[:-2]
        history = history.reshape(-1, self.history_length + 1, self.obs_dim)
        batch = history.shape[0]
        step_count = self._read_step_count(tensordict, batch)
        if step_count is not None:
            history = self._repad(history, step_count.to(history.device).long())
        known = self.normalizer.normalize(history)
        target_return = self._per_call(tensordict, self.target_return_key, self.target_return, batch)
        guidance_scale = self._per_call(tensordict, self.guidance_scale_key, self.guidance_scale, batch)
        goal_row = None if self.goal_key is None else self._goal_row(self._read_goal(tensordict, batch))
        inpaint = self._inpainter(known, goal_row)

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
        # the episode's latent (validated, redrawn where is_init); a deterministic call plans from zeros and keeps it
        latent = self._episode_latent(tensordict, noise) if self.episode_latent else noise
        if not deterministic:
            noise = latent
        denoiser = self._network()
        if self.compiled and self.device.type == "cuda":
            torch.compiler.cudagraph_mark_step_begin()  # a new plan: CUDA graphs may reuse the last plan's buffers
        with torch.no_grad():
            plan = self.sampler(
                denoiser,
                noise,
                return_to_go=target_return[:, None],
                guidance_scale=guidance_scale,
                inpaint=inpaint,
                generator=generator,
                **({"deterministic": True} if deterministic else {}),
                **({} if self.validate_args else {"validate_args": False}),  # the sampler's own finite check
            )
            action = self._actions(known[:, -1], plan)
        if self.validate_args:
            self._check_action(action)
        action = self._clamp(action)
        tensordict.set(self.action_key, action.reshape(*batch_shape, *action.shape[1:]))
        if self.episode_latent:
            tensordict.set(self.latent_key, latent.reshape(*batch_shape, length, self.obs_dim))
        if self.return_plan:
            plan_env = self.normalizer.unnormalize(plan[:, self.history_length :])
            tensordict.set(self.plan_key, plan_env.reshape(*batch_shape, self.horizon, self.obs_dim))
        return tensordict

    # ---------------------------------------------------------------- the tensor maths (shared with the export)
    def _repad(self, history: torch.Tensor, step_count: torch.Tensor) -> torch.Tensor:
        """Rows of ``history [B, C+1, D]`` before the episode start repeat the first real row (``step_count [B]``)."""
        rows = torch.arange(self.history_length + 1, device=history.device)
        index = torch.maximum(rows, (self.history_length - step_count).clamp(min=0)[:, None])
        index = index.clamp(max=self.history_length)
        return history.gather(-2, index[:, :, None].expand_as(history))

    def _goal_row(self, goal: torch.Tensor) -> torch.Tensor:
        """The normalised last plan row ``[B, 1, D]`` from a goal ``[B, goal_dim]`` (other dimensions 0)."""
        batch = goal.shape[0]
        dims = self.goal_dims if self.goal_dims is not None else list(range(goal.shape[-1]))
        if len(dims) != goal.shape[-1] or max(dims) >= self.obs_dim:
            raise ValueError(
                f"{self.goal_key!r} of size {goal.shape[-1]} does not match goal_dims {dims} of a "
                f"{self.obs_dim}-d state."
            )
        row = torch.zeros(batch, self.obs_dim, device=goal.device)
        row[:, dims] = goal
        return self.normalizer.normalize(row)[:, None]

    @staticmethod
    def _inpainter(known: torch.Tensor, goal_row: torch.Tensor | None) -> Callable[[torch.Tensor], torch.Tensor]:
        """``x -> x`` with the normalised history ``known`` in rows ``0..C`` (and the goal in the last row)."""

        def inpaint(x: torch.Tensor) -> torch.Tensor:
            x = inpaint_history(x, known)
            if goal_row is not None:
                x = torch.cat([x[:, :-1], goal_row], dim=1)
            return x

        return inpaint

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
