"""Behavior policies from ``behavior_policies/manifest.json``: sha256 check and the numpy forward pass.

The eighteen actors (rl-baselines3-zoo, MIT) are *data* read from a directory given by the caller (an argument, or
the environment variable ``TORCHRL_CPLAN_POLICIES``); the project never hard-codes where they live. Each manifest
entry states the exact forward computation, which :class:`BehaviorPolicy` implements for three families:

- ``squashed``  (sac, tqc): ``h = relu(W2 relu(W0 o + b0) + b2)``, ``mean = mu(h)``,
  ``log_std = clamp(log_std(h), -20, 2)``, ``action = tanh(mean + exp(log_std) * noise)``.
- ``gaussian``  (a2c, ppo, trpo): ``o_norm = clip((o - obs_mean) / sqrt(obs_var + 1e-8), -10, 10)``,
  ``h = act(body.2 act(body.0 o_norm))``, ``action = clip(mean + exp(log_std) * noise, -1, 1)``; optionally a time
  feature ``1 - t / 1000`` appended to the observation before normalisation.
- ``linear``    (ars): ``action = clip(action_net.weight @ o_norm, -1, 1)``.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "POLICIES_ENV_VAR",
    "BehaviorPolicy",
    "PolicyFileError",
    "load_behavior_policy",
    "read_manifest",
    "resolve_policies_dir",
    "sha256_of",
]

POLICIES_ENV_VAR = "TORCHRL_CPLAN_POLICIES"
_TIME_FEATURE_HORIZON = 1000.0


class PolicyFileError(RuntimeError):
    """A behavior-policy file is missing, does not match its manifest hash, or does not fit the environment."""


def resolve_policies_dir(policies_dir: str | os.PathLike | None = None) -> Path:
    """Return the behavior-policy directory: the argument, else ``$TORCHRL_CPLAN_POLICIES``.

    Args:
        policies_dir: explicit directory, or ``None`` to read the environment variable.

    Returns:
        The directory as a :class:`~pathlib.Path` (it must contain ``manifest.json``).

    Raises:
        PolicyFileError: if neither is given or the directory has no ``manifest.json``.

    Examples:
        >>> resolve_policies_dir("/nonexistent")  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        PolicyFileError: ...
    """
    if policies_dir is None:
        policies_dir = os.environ.get(POLICIES_ENV_VAR)
    if policies_dir is None:
        raise PolicyFileError(
            f"no behavior-policy directory given: pass it explicitly (CLI: --policies DIR) or set ${POLICIES_ENV_VAR}"
        )
    path = Path(policies_dir).expanduser()
    if not (path / "manifest.json").is_file():
        raise PolicyFileError(f"behavior-policy manifest not found: {path / 'manifest.json'}")
    return path


def read_manifest(policies_dir: str | os.PathLike | None = None) -> dict:
    """Read ``manifest.json`` and index its entries by file name.

    Returns:
        ``{"source": ..., "d4rl_reference_scores": ..., "policies": {file_name: entry}}``.
    """
    path = resolve_policies_dir(policies_dir)
    with open(path / "manifest.json") as f:
        manifest = json.load(f)
    manifest["policies"] = {entry["file"]: entry for entry in manifest["policies"]}
    return manifest


def sha256_of(path: str | os.PathLike) -> str:
    """Hex sha256 digest of a file."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass
class BehaviorPolicy:
    """A manifest-described actor evaluated in numpy (float32), batched.

    Args:
        file: file name in the policy directory (``"tqc_Hopper.npz"``).
        env_id: Gymnasium v5 environment id from the manifest.
        family: ``"squashed"``, ``"gaussian"`` or ``"linear"``.
        params: the arrays of the ``.npz`` file.
        sha256: verified digest of the file.
        activation: hidden activation of the ``gaussian`` family (``"relu"`` or ``"tanh"``).
        time_feature: whether ``1 - t / 1000`` is appended to the observation.
        manifest_entry: the full manifest entry, kept for dataset metadata.

    Examples:
        >>> import os
        >>> policy = load_behavior_policy("tqc_Hopper.npz", os.environ["TORCHRL_CPLAN_POLICIES"])  # doctest: +SKIP
        >>> policy.act(np.zeros((4, 11)), t=np.zeros(4), noise=np.zeros((4, 3))).shape  # doctest: +SKIP
        (4, 3)
    """

    file: str
    env_id: str
    family: str
    params: dict[str, np.ndarray]
    sha256: str
    activation: str = "relu"
    time_feature: bool = False
    manifest_entry: dict = field(default_factory=dict)

    @property
    def obs_dim(self) -> int:
        """Size of the environment observation the policy expects (without the time feature)."""
        key = {"squashed": "actor.latent_pi.0.weight", "gaussian": "body.0.weight", "linear": "action_net.weight"}
        return int(self.params[key[self.family]].shape[1]) - int(self.time_feature)

    @property
    def action_dim(self) -> int:
        """Size of the action."""
        key = {"squashed": "actor.mu.weight", "gaussian": "action_net.weight", "linear": "action_net.weight"}
        return int(self.params[key[self.family]].shape[0])

    def check_observation_size(self, obs_dim: int) -> None:
        """Raise :class:`PolicyFileError` naming the file if the environment observation size differs."""
        if obs_dim != self.obs_dim:
            raise PolicyFileError(
                f"{self.file}: the policy expects observations of size {self.obs_dim} "
                f"(first-layer weight), the environment gives {obs_dim}"
            )

    def _normalise(self, obs: np.ndarray) -> np.ndarray:
        p = self.params
        return np.clip((obs - p["obs_mean"]) / np.sqrt(p["obs_var"] + 1e-8), -10.0, 10.0).astype(np.float32)

    def act(self, obs: np.ndarray, t: np.ndarray | None = None, noise: np.ndarray | None = None) -> np.ndarray:
        """Actions for a batch of observations.

        Args:
            obs: observations, shape ``[batch, obs_dim]``.
            t: step index within each episode (0 at reset), shape ``[batch]``; used by the time feature only.
            noise: standard normal noise, shape ``[batch, action_dim]``; ``None`` gives the deterministic action.

        Returns:
            Actions in ``[-1, 1]``, float32, shape ``[batch, action_dim]``.
        """
        p = self.params
        obs = np.asarray(obs, dtype=np.float64)
        noise = None if noise is None else np.asarray(noise, dtype=np.float32)
        if self.time_feature:
            t = np.zeros(obs.shape[0]) if t is None else np.asarray(t, dtype=np.float64)
            obs = np.concatenate([obs, (1.0 - t / _TIME_FEATURE_HORIZON)[:, None]], axis=-1)
        if self.family == "squashed":
            o = obs.astype(np.float32)
            h = np.maximum(o @ p["actor.latent_pi.0.weight"].T + p["actor.latent_pi.0.bias"], 0.0)
            h = np.maximum(h @ p["actor.latent_pi.2.weight"].T + p["actor.latent_pi.2.bias"], 0.0)
            mean = h @ p["actor.mu.weight"].T + p["actor.mu.bias"]
            if noise is None:
                return np.tanh(mean).astype(np.float32)
            log_std = np.clip(h @ p["actor.log_std.weight"].T + p["actor.log_std.bias"], -20.0, 2.0)
            return np.tanh(mean + np.exp(log_std) * noise).astype(np.float32)
        o = self._normalise(obs)
        if self.family == "linear":
            return np.clip(o @ p["action_net.weight"].T, -1.0, 1.0).astype(np.float32)
        act = np.tanh if self.activation == "tanh" else (lambda x: np.maximum(x, 0.0))
        h = act(o @ p["body.0.weight"].T + p["body.0.bias"])
        h = act(h @ p["body.2.weight"].T + p["body.2.bias"])
        mean = h @ p["action_net.weight"].T + p["action_net.bias"]
        if noise is not None:
            mean = mean + np.exp(p["log_std"]) * noise
        return np.clip(mean, -1.0, 1.0).astype(np.float32)


_REQUIRED_KEYS = {
    "squashed": (
        "actor.latent_pi.0.weight",
        "actor.latent_pi.0.bias",
        "actor.latent_pi.2.weight",
        "actor.latent_pi.2.bias",
        "actor.mu.weight",
        "actor.mu.bias",
        "actor.log_std.weight",
        "actor.log_std.bias",
    ),
    "gaussian": (
        "body.0.weight",
        "body.0.bias",
        "body.2.weight",
        "body.2.bias",
        "action_net.weight",
        "action_net.bias",
        "obs_mean",
        "obs_var",
        "log_std",
    ),
    "linear": ("action_net.weight", "obs_mean", "obs_var"),
}


def _family(entry: dict) -> str:
    arch = entry["architecture"]
    if arch.startswith("squashed Gaussian"):
        return "squashed"
    if arch.startswith("Gaussian actor"):
        return "gaussian"
    if arch.startswith("linear policy"):
        return "linear"
    raise PolicyFileError(f"{entry['file']}: unknown architecture in manifest.json: {arch!r}")


def load_behavior_policy(file: str, policies_dir: str | os.PathLike | None = None) -> BehaviorPolicy:
    """Load one behavior policy after checking its sha256 against ``manifest.json``.

    Args:
        file: file name listed in the manifest, e.g. ``"sac_Hopper.npz"``.
        policies_dir: the policy directory (default ``$TORCHRL_CPLAN_POLICIES``).

    Returns:
        The :class:`BehaviorPolicy`.

    Raises:
        PolicyFileError: unknown file, missing file, hash mismatch or a missing array key (each names the file).

    Examples:
        >>> policy = load_behavior_policy("sac_Hopper.npz", "../shared/behavior_policies")  # doctest: +SKIP
        >>> policy.env_id, policy.obs_dim, policy.action_dim  # doctest: +SKIP
        ('Hopper-v5', 11, 3)
    """
    directory = resolve_policies_dir(policies_dir)
    manifest = read_manifest(directory)
    if file not in manifest["policies"]:
        raise PolicyFileError(f"{file} is not listed in {directory / 'manifest.json'}")
    entry = manifest["policies"][file]
    path = directory / file
    if not path.is_file():
        raise PolicyFileError(f"behavior-policy file missing: {path}")
    digest = sha256_of(path)
    if digest != entry["sha256"]:
        raise PolicyFileError(f"sha256 mismatch for {path}: file has {digest}, manifest.json says {entry['sha256']}")
    family = _family(entry)
    with np.load(path) as npz:
        params = {key: npz[key] for key in npz.files}
    for key in _REQUIRED_KEYS[family]:
        if key not in params:
            raise PolicyFileError(f"{path}: array {key!r} missing for a {family} actor")
    return BehaviorPolicy(
        file=file,
        env_id=entry["env_id"],
        family=family,
        params=params,
        sha256=digest,
        activation=entry.get("hidden_activation") or "relu",
        time_feature="time_feature" in entry,
        manifest_entry=entry,
    )
