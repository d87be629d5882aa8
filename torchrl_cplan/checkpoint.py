"""Checkpoints: one file holds everything needed to rebuild the networks, the normaliser and a planner.

Layout of the dictionary written by :func:`save_checkpoint` (``format = "torchrl_cplan/1"``)::

    model             network configuration, see :func:`model_config` (enough to rebuild every network)
    normalizer        Normalizer state_dict (shared by the data and the planner)
    return_stats      the return-to-go normalisation of the data (gamma, truncation, min, max)
    teacher           EDMPrecond state_dict used for sampling (the EMA weights)
    inverse_dynamics  InverseDynamics state_dict used for acting (the EMA weights)
    student           ConsistencyPrecond state_dict used for sampling (optional, after distillation)
    guidance_range    [w_min, w_max] the student was distilled for (with student)
    dataset           where the data came from (id, task, ...)
    config            the resolved training configuration
    training          what a trainer needs to resume exactly (raw weights, optimisers, step, RNG states)
    digests           SHA-256 of each section's tensors, checked by :func:`load_checkpoint`

Writes are atomic: a temporary file in the same folder, flushed, then renamed over the target. :func:`load_planner`
builds a planner from a checkpoint (``TrajectoryPlanner.from_checkpoint`` calls it).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any, Sequence

import torch

from torchrl_cplan._io import atomic_write
from torchrl_cplan.modules import ConsistencyPrecond, EDMPrecond, InverseDynamics, TemporalUnet, TrajectoryPlanner

FORMAT = "torchrl_cplan/1"


def model_config(
    obs_dim: int,
    action_dim: int,
    *,
    history_length: int,
    horizon: int,
    dim: int = 32,
    dim_mults: Sequence[int] = (1, 2, 4),
    kernel_size: int = 5,
    inverse_dynamics_hidden: Sequence[int] = (256, 256),
    action_low: Sequence[float] | float = -1.0,
    action_high: Sequence[float] | float = 1.0,
    sigma_data: float = 0.5,
    sigma_min: float = 0.002,
    sigma_max: float = 80.0,
) -> dict[str, Any]:
    """The ``model`` section of a checkpoint: plain python values only."""

    def as_list(v):
        return [float(a) for a in torch.as_tensor(v, dtype=torch.float64).expand(action_dim).tolist()]

    return {
        "obs_dim": int(obs_dim),
        "action_dim": int(action_dim),
        "history_length": int(history_length),
        "horizon": int(horizon),
        "unet": {"dim": int(dim), "dim_mults": [int(m) for m in dim_mults], "kernel_size": int(kernel_size)},
        "inverse_dynamics": {
            "hidden_sizes": [int(h) for h in inverse_dynamics_hidden],
            "action_low": as_list(action_low),
            "action_high": as_list(action_high),
        },
        "edm": {"sigma_data": float(sigma_data), "sigma_min": float(sigma_min), "sigma_max": float(sigma_max)},
    }


def _unet(cfg: dict, guidance_conditioned: bool) -> TemporalUnet:
    u = cfg["unet"]
    return TemporalUnet(
        obs_dim=cfg["obs_dim"],
        dim=u["dim"],
        dim_mults=tuple(u["dim_mults"]),
        kernel_size=u["kernel_size"],
        guidance_conditioned=guidance_conditioned,
    )


def build_teacher(cfg: dict) -> EDMPrecond:
    """A fresh :class:`EDMPrecond` over a :class:`TemporalUnet` from a ``model`` config."""
    return EDMPrecond(_unet(cfg, False), **cfg["edm"])


def build_student(cfg: dict) -> ConsistencyPrecond:
    """A fresh :class:`ConsistencyPrecond` (guidance-conditioned network) from a ``model`` config."""
    return ConsistencyPrecond(_unet(cfg, True), **cfg["edm"])


def build_inverse_dynamics(cfg: dict) -> InverseDynamics:
    """A fresh :class:`InverseDynamics` from a ``model`` config."""
    h = cfg["inverse_dynamics"]
    return InverseDynamics(
        cfg["obs_dim"],
        cfg["action_dim"],
        hidden_sizes=h["hidden_sizes"],
        action_low=torch.tensor(h["action_low"]),
        action_high=torch.tensor(h["action_high"]),
    )


def distilled_guidance_range(checkpoint: dict) -> tuple[float, float] | None:
    """The student's ``(w_min, w_max)``: the ``guidance_range`` section, else the distillation config's loss
    (checkpoints written before the section), else ``None``."""
    if checkpoint.get("guidance_range") is not None:
        return tuple(float(w) for w in checkpoint["guidance_range"])
    loss = (checkpoint.get("config") or {}).get("loss") or {}
    if "guidance_scale_min" in loss and "guidance_scale_max" in loss:
        return float(loss["guidance_scale_min"]), float(loss["guidance_scale_max"])
    return None


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Writes ``payload`` (plus ``format`` and a ``digests`` section: the SHA-256 of every section's tensors) to
    ``path`` atomically; an existing file is replaced only when done."""
    payload = {key: value for key, value in payload.items() if key not in ("format", "digests")}
    digests = {key: digest for key, value in payload.items() if (digest := tensor_digest(value)) is not None}
    return atomic_torch_save(path, {"format": FORMAT, **payload, "digests": digests})


def tensor_digest(value: Any) -> str | None:
    """SHA-256 over every tensor in a nested dict / list / tuple (paths, dtypes, shapes and bytes, in order);
    ``None`` when it holds no tensor."""
    sha, found = hashlib.sha256(), False

    def visit(obj: Any, where: str) -> None:
        nonlocal found
        if isinstance(obj, torch.Tensor):
            found = True
            data = obj.detach().cpu().contiguous()
            sha.update(f"{where}|{data.dtype}|{tuple(data.shape)}|".encode())
            sha.update(data.reshape(-1).view(torch.uint8).numpy().tobytes() if data.numel() else b"")
        elif isinstance(obj, dict):
            for key in obj:
                visit(obj[key], f"{where}/{key}")
        elif isinstance(obj, (list, tuple)):
            for i, item in enumerate(obj):
                visit(item, f"{where}[{i}]")

    visit(value, "")
    return sha.hexdigest() if found else None


def atomic_torch_save(path: str | os.PathLike, obj: Any) -> Path:
    """``torch.save`` to a temporary file in the same folder, flushed, then renamed over ``path``."""
    return atomic_write(path, lambda f: torch.save(obj, f), binary=True)


def load_checkpoint(
    path: str | os.PathLike, map_location: str | torch.device = "cpu", require: Sequence[str] = ("model",)
) -> dict[str, Any]:
    """Reads a checkpoint, checking that it is one of ours and holds the sections in ``require``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"No checkpoint at {str(path)!r}.")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a corrupt file
        raise ValueError(f"Checkpoint {str(path)!r} cannot be read ({type(err).__name__}: {err}).") from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{str(path)!r} is not a torchrl_cplan checkpoint (expected format {FORMAT!r}).")
    missing = [key for key in require if key not in payload]
    if missing:
        raise ValueError(f"Checkpoint {str(path)!r} lacks the section(s) {missing}; found {sorted(payload)}.")
    for key, expected in (payload.get("digests") or {}).items():  # files written before digests have none
        if tensor_digest(payload.get(key)) != expected:
            raise ValueError(
                f"Checkpoint {str(path)!r} is corrupt: the tensors of its {key!r} section do not match "
                f"the digest written with them (the file changed after it was saved)."
            )
    return payload


def load_state(module: torch.nn.Module, state_dict: dict, name: str, path: str | os.PathLike = "") -> None:
    """``module.load_state_dict`` with an error that names the network, the file and the mismatching shapes."""
    own = module.state_dict()
    problems = [
        f"{k}: checkpoint {list(v.shape)} vs network {list(own[k].shape)}"
        for k, v in state_dict.items()
        if k in own and hasattr(v, "shape") and v.shape != own[k].shape
    ]
    missing = sorted(set(own) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(own))
    if problems or missing or unexpected:
        raise ValueError(
            f"The {name} weights in {str(path)!r} do not fit the network: shape mismatches {problems[:5]}, "
            f"missing {missing[:5]}, unexpected {unexpected[:5]}."
        )
    module.load_state_dict(state_dict)


def load_planner(
    path_or_payload: str | os.PathLike | dict[str, Any],
    method: str = "cp",
    *,
    num_steps: int | None = None,
    device: torch.device | str | None = None,
    compile: bool | dict[str, Any] | None = False,
    planner_class: type[TrajectoryPlanner] | None = None,
    **kwargs,
) -> TrajectoryPlanner:
    """A :class:`~torchrl_cplan.modules.TrajectoryPlanner` from one checkpoint: a file, or its loaded dictionary.

    ``method="cp"`` uses the ``student`` weights, ``"dd"`` the ``teacher``'s; the history length and horizon come
    from the checkpoint's ``model`` section, the planner options from its ``planner`` section (if any), then from
    ``kwargs`` (any constructor or sampler option: ``guidance_scale``, ``S_churn``, ``seed``, ...). The networks are
    in eval mode. ``compile``: ``True`` or a dict of ``torch.compile`` kwargs (see
    :meth:`~torchrl_cplan.modules.TrajectoryPlanner.compile_denoiser`). A dictionary is taken as loaded (its format
    and sections are checked; its digests were when :func:`load_checkpoint` read it). ``planner_class``: the class
    to build (default ``TrajectoryPlanner``; ``TrajectoryPlanner.from_checkpoint`` passes its own).

    Examples:
        >>> from torchrl_cplan.data import Normalizer
        >>> cfg = model_config(3, 2, history_length=2, horizon=8, dim=8, dim_mults=(1, 2))
        >>> payload = {"format": FORMAT, "model": cfg, "teacher": build_teacher(cfg).state_dict(),
        ...            "inverse_dynamics": build_inverse_dynamics(cfg).state_dict(),
        ...            "normalizer": Normalizer.identity(3).state_dict()}
        >>> load_planner(payload, "dd", num_steps=5).network_calls
        9
    """
    from torchrl_cplan.data.normalizer import Normalizer

    if method not in ("cp", "dd"):
        raise ValueError(f"method must be 'cp' (consistency planner) or 'dd' (Decision Diffuser), found {method!r}.")
    network = "student" if method == "cp" else "teacher"
    require = ("model", "normalizer", "inverse_dynamics", network)
    if isinstance(path_or_payload, dict):
        ckpt, where = path_or_payload, "<checkpoint dictionary>"
        if ckpt.get("format") != FORMAT:
            raise ValueError(f"The dictionary is not a torchrl_cplan checkpoint (expected format {FORMAT!r}).")
        missing = [key for key in require if key not in ckpt]
        if missing:
            raise ValueError(f"The checkpoint dictionary lacks the section(s) {missing}; found {sorted(ckpt)}.")
    else:
        ckpt, where = load_checkpoint(path_or_payload, require=require), path_or_payload
    cfg = ckpt["model"]
    denoiser = build_student(cfg) if method == "cp" else build_teacher(cfg)
    load_state(denoiser, ckpt[network], network, where)
    if method == "cp":
        denoiser.guidance_range = distilled_guidance_range(ckpt)
    inverse_dynamics = build_inverse_dynamics(cfg)
    load_state(inverse_dynamics, ckpt["inverse_dynamics"], "inverse_dynamics", where)
    normalizer = Normalizer.from_state_dict(ckpt["normalizer"])
    options = {"horizon": cfg["horizon"], "history_length": cfg["history_length"], **ckpt.get("planner", {})}
    options.update(kwargs)
    if num_steps is not None:
        options["num_steps"] = num_steps
    cls = TrajectoryPlanner if planner_class is None else planner_class
    build = cls.consistency if method == "cp" else cls.decision_diffuser
    return build(denoiser.eval(), inverse_dynamics.eval(), normalizer, device=device, compile=compile, **options)
