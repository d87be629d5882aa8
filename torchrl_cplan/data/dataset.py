"""Minari datasets as TorchRL data: flat, memory-mapped step TensorDicts with an episode table, cached on disk.

TorchRL's ``MinariExperienceReplay`` (0.14) stores zeros and fails on one-episode datasets, so the data is read
here with h5py from Minari's own files (or through ``minari`` for other storage formats), converted once to a
memory-mapped TensorDict under ``$TORCHRL_CPLAN_CACHE`` (default ``~/.cache/torchrl_cplan``), and opened from there
afterwards. :func:`load_dataset` returns an :class:`OfflineDataset`; its :meth:`~OfflineDataset.windows` and
:meth:`~OfflineDataset.transitions` build the TorchRL replay buffers of :mod:`torchrl_cplan.data.windows`.

Step keys (``N`` steps, TorchRL's names; Dict observation spaces keep their other sub-keys beside ``observation``):

=================================  ==============  =======  ==============================================
key                                shape           dtype    meaning
=================================  ==============  =======  ==============================================
``observation``                    ``[N, D]``      float32  ``s_t`` (the ``observation`` sub-key of a Dict)
``action``                         ``[N, A]``      float32  ``a_t``, env units
``episode``                        ``[N]``         int64    Minari episode id
``step_count``                     ``[N]``         int64    ``t``, the index of the step in its episode
``("next", "observation")``        ``[N, D]``      float32  ``s_{t+1}`` (Minari's ``T + 1``-th row at the end)
``("next", "reward")``             ``[N, 1]``      float32  ``r_t``
``("next", "terminated")``         ``[N, 1]``      bool     Minari ``terminations``
``("next", "truncated")``          ``[N, 1]``      bool     Minari ``truncations``
``("next", "done")``               ``[N, 1]``      bool     terminated or truncated
``desired_goal`` / ``achieved_goal``  ``[N, G]``   float32  Dict sub-keys (PointMaze), also under ``"next"``
=================================  ==============  =======  ==============================================

Episode table (``E`` episodes): ``episode`` (id), ``start`` (first step row), ``length`` (``T``), ``terminated``,
``truncated`` (flags of the last step), all ``[E]``.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_cplan.data import _cache, _minari_io
from torchrl_cplan.data.normalizer import Normalizer

__all__ = ["OfflineDataset", "goal_augmented", "load_checkpoint_dataset", "load_dataset"]


class OfflineDataset:
    """The flat step data of one offline dataset, its episode table and metadata.

    Args:
        steps (TensorDictBase): step data, batch size ``[N]`` (keys in the module docstring).
        episodes (TensorDictBase): episode table, batch size ``[E]``.
        dataset_id (str): the Minari dataset id (or path) it came from.
        metadata (dict, optional): Minari's metadata (``ref_min_score``, ``env_spec``, ...).
        cache_path (Path, optional): the cache entry the tensors are memory-mapped from.

    Attributes:
        stats (dict): dataset statistics computed on demand, e.g. ``stats["return_to_go"]`` (the scale of the
            normalised return-to-go, set by :func:`torchrl_cplan.data.windows.return_to_go`).

    Examples:
        >>> data = load_dataset("mujoco/hopper/medium-v0")  # doctest: +SKIP
        >>> data.steps["observation"].shape  # doctest: +SKIP
        torch.Size([1000000, 11])
        >>> windows = data.windows(history_length=8, horizon=32, batch_size=512)  # doctest: +SKIP
        >>> windows.sample()["observation"].shape  # doctest: +SKIP
        torch.Size([512, 40, 11])
    """

    def __init__(
        self,
        steps: TensorDictBase,
        episodes: TensorDictBase,
        dataset_id: str,
        metadata: dict | None = None,
        cache_path: Path | None = None,
    ) -> None:
        self.steps = steps
        self.episodes = episodes
        self.dataset_id = dataset_id
        self.metadata = dict(metadata or {})
        self.cache_path = cache_path
        self.stats: dict[str, Any] = {}

    def __len__(self) -> int:
        return self.steps.shape[0]

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(dataset_id={self.dataset_id!r}, steps={len(self)}, "
            f"episodes={self.num_episodes}, obs_dim={self.obs_dim}, action_dim={self.action_dim})"
        )

    @property
    def num_episodes(self) -> int:
        """Number of episodes ``E``."""
        return self.episodes.shape[0]

    @property
    def obs_dim(self) -> int:
        """State size ``D``."""
        return self.steps["observation"].shape[-1]

    @property
    def action_dim(self) -> int:
        """Action size ``A``."""
        return self.steps["action"].shape[-1]

    def final_observations(self) -> torch.Tensor:
        """The last state ``s_T`` of every episode, shape ``[E, D]``."""
        last = self.episodes["start"] + self.episodes["length"] - 1
        return self.steps["next", "observation"][last]

    def episode_returns(self) -> torch.Tensor:
        """The undiscounted return of every episode (the sum of its rewards), float64, shape ``[E]``."""
        episode = torch.repeat_interleave(torch.arange(self.num_episodes), self.episodes["length"].clone())
        rewards = self.steps["next", "reward"].reshape(-1).double()
        return torch.zeros(self.num_episodes, dtype=torch.float64).index_add_(0, episode, rewards)

    def fit_normalizer(self, method: str = "gaussian", eps: float = 1e-6) -> Normalizer:
        """Fits a :class:`Normalizer` on every state of the dataset (``s_0..s_T`` of each episode).

        Examples:
            >>> norm = data.fit_normalizer("gaussian")  # doctest: +SKIP
        """
        states = torch.cat([self.steps["observation"], self.final_observations()])
        return Normalizer.fit(states, method=method, eps=eps)

    def windows(self, **kwargs: Any):
        """A replay buffer of trajectory windows; see :func:`torchrl_cplan.data.windows.make_window_buffer`."""
        from torchrl_cplan.data.windows import make_window_buffer

        return make_window_buffer(self, **kwargs)

    def checkpoint_windows(self, checkpoint: Mapping, **kwargs: Any):
        """The windows a checkpoint's networks were trained on: its ``C`` and ``H`` (``model``), its return-to-go
        (``return_stats``' ``gamma`` and ``truncation``) and its ``normalizer``; ``kwargs`` (``batch_size``,
        ``generator``, ``device``, ...) go to :meth:`windows`."""
        missing = [k for k in ("model", "return_stats", "normalizer") if k not in checkpoint]
        if missing:
            raise KeyError(f"The checkpoint lacks {missing}: a teacher's or a student's checkpoint has them.")
        model, stats = checkpoint["model"], checkpoint["return_stats"]
        return self.windows(
            history_length=model["history_length"],
            horizon=model["horizon"],
            gamma=stats["gamma"],
            truncation=stats["truncation"],
            normalizer=Normalizer.from_state_dict(checkpoint["normalizer"]),
            **kwargs,
        )

    def transitions(self, **kwargs: Any):
        """A replay buffer of ``(s, a, s')``; see :func:`torchrl_cplan.data.windows.make_transition_buffer`."""
        from torchrl_cplan.data.windows import make_transition_buffer

        return make_transition_buffer(self, **kwargs)

    @classmethod
    def from_arrays(
        cls, arrays: dict[str, np.ndarray], dataset_id: str, metadata: dict | None = None
    ) -> "OfflineDataset":
        """Builds a dataset (in memory) from the flat arrays of ``_minari_io.read_minari_steps``."""
        t = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
        n = t["action"].shape[0]
        obs_keys = [k for k in t if f"next_{k}" in t]
        steps = TensorDict(
            {
                "action": t["action"],
                "episode": t["episode"],
                "step_count": t["step_count"],
                "next": TensorDict(
                    {
                        "reward": t["reward"].unsqueeze(-1),
                        "terminated": t["terminated"].unsqueeze(-1),
                        "truncated": t["truncated"].unsqueeze(-1),
                        "done": (t["terminated"] | t["truncated"]).unsqueeze(-1),
                        **{k: t[f"next_{k}"] for k in obs_keys},
                    },
                    batch_size=[n],
                ),
                **{k: t[k] for k in obs_keys},
            },
            batch_size=[n],
        )
        last = t["episode_start"] + t["episode_length"] - 1
        episodes = TensorDict(
            {
                "episode": t["episode_id"],
                "start": t["episode_start"],
                "length": t["episode_length"],
                "terminated": t["terminated"][last],
                "truncated": t["truncated"][last],
            },
            batch_size=[t["episode_id"].shape[0]],
        )
        return cls(steps, episodes, dataset_id, metadata)


def _check_obs_dim(data: OfflineDataset, expected_obs_dim: int | None, where: Path) -> None:
    if expected_obs_dim is not None and data.obs_dim != expected_obs_dim:
        raise ValueError(
            f"Dataset {data.dataset_id!r} ({where}): key 'observation' has size {data.obs_dim}, "
            f"expected {expected_obs_dim}."
        )


def _from_cache(dataset_id: str, entry: Path, found, expected_obs_dim: int | None) -> OfflineDataset:
    td, meta = found
    data = OfflineDataset(td["steps"], td["episodes"], dataset_id, meta.get("minari_metadata"), entry)
    _check_obs_dim(data, expected_obs_dim, entry)
    return data


def load_dataset(
    dataset_id: str,
    *,
    expected_obs_dim: int | None = None,
    download: bool = False,
    cache: bool = True,
    cache_root: str | Path | None = None,
    rebuild: bool = False,
    datasets_root: str | Path | None = None,
) -> OfflineDataset:
    """Loads a Minari dataset as an :class:`OfflineDataset`, converting it once into a memory-mapped cache.

    A dataset that is not present locally fails at once (no network access unless ``download=True``, and then a
    connectivity probe bounded to two seconds comes first) with a message that says how to generate or download it.
    A cache entry whose Minari source has been deleted is still opened, with a warning.

    Args:
        dataset_id (str): a Minari dataset id (``"mujoco/hopper/medium-v0"``, looked up under
            ``$MINARI_DATASETS_PATH``) or the path of a Minari dataset folder.
        expected_obs_dim (int, optional): raise a ValueError if the state size differs (e.g. the environment's).
        download (bool, optional): try Minari's remote if the dataset is not local. Defaults to ``False``.
        cache (bool, optional): use (and fill) the cache; ``False`` reads Minari's files into memory every time.
            Defaults to ``True``.
        cache_root (str or Path, optional): the cache folder; defaults to ``$TORCHRL_CPLAN_CACHE`` or
            ``~/.cache/torchrl_cplan``.
        rebuild (bool, optional): convert again even if a valid cache entry exists. Defaults to ``False``.
        datasets_root (str or Path, optional): the Minari datasets folder to look in instead of
            ``$MINARI_DATASETS_PATH`` (or ``~/.minari/datasets``).

    Returns:
        OfflineDataset: step tensors memory-mapped from the cache (in memory when ``cache=False``).

    Raises:
        FileNotFoundError: the dataset is not present locally (and cannot be downloaded), or its data file is missing.
        ValueError: a corrupt or truncated file, a missing key, inconsistent episode lengths or an unexpected
            observation size; the message names the file and the key. An existing cache entry is never damaged.

    Examples:
        >>> data = load_dataset("mujoco/hopper/medium-v0", expected_obs_dim=11)  # doctest: +SKIP
        >>> data.steps["next", "reward"].shape  # doctest: +SKIP
        torch.Size([1000000, 1])
    """
    entry = _cache.cache_dir(dataset_id, None if cache_root is None else Path(cache_root))
    try:
        data_path = _minari_io.locate_minari_dataset(dataset_id, download=download, root=datasets_root)
    except FileNotFoundError:
        found = _cache.read_cache(entry, None) if cache and not rebuild else None
        if found is None:
            raise
        warnings.warn(f"Minari source of {dataset_id!r} not found; using its cache {entry} unverified.", stacklevel=2)
        return _from_cache(dataset_id, entry, found, expected_obs_dim)
    fingerprint = _minari_io.source_fingerprint(data_path)
    if cache and not rebuild:
        found = _cache.read_cache(entry, fingerprint)
        if found is not None:
            return _from_cache(dataset_id, entry, found, expected_obs_dim)
    arrays, metadata = _minari_io.read_minari_steps(data_path, expected_obs_dim=expected_obs_dim)
    data = OfflineDataset.from_arrays(arrays, dataset_id, metadata)
    if not cache:
        return data
    td = TensorDict({"steps": data.steps, "episodes": data.episodes}, batch_size=[])
    meta = {
        "dataset_id": dataset_id,
        "fingerprint": fingerprint,
        "minari_metadata": metadata,
        "num_steps": len(data),
        "num_episodes": data.num_episodes,
    }
    td, meta = _cache.write_cache(entry, td, meta)
    return OfflineDataset(td["steps"], td["episodes"], dataset_id, meta["minari_metadata"], entry)


def goal_augmented(data: OfflineDataset, goal_key: str) -> OfflineDataset:
    """The same dataset with ``goal_key`` appended to every state: ``observation = [s, g]`` (and under ``"next"``).

    A goal-reaching dataset (PointMaze) becomes a goal-conditioned one: the plan carries the goal in its last
    columns, the history fixes it, and the evaluation environment appends the same key
    (:func:`torchrl_cplan.envs.make_eval_env`), so that planner, inverse dynamics and normaliser need nothing
    goal-specific. Raises a ``KeyError`` naming the key when the dataset lacks it.
    """
    steps = data.steps
    for key in (goal_key, ("next", goal_key)):
        if key not in steps.keys(include_nested=True):
            raise KeyError(
                f"Dataset {data.dataset_id!r} has no key {key!r} to append to the states "
                f"(goal_key={goal_key!r}); found {sorted(map(str, steps.keys(True, True)))}."
            )
    new = steps.select(*[k for k in steps.keys() if k not in ("observation", "next")]).to_tensordict()
    new["observation"] = torch.cat([steps["observation"], steps[goal_key]], -1)
    nxt = steps["next"].exclude("observation").to_tensordict()
    nxt["observation"] = torch.cat([steps["next", "observation"], steps["next", goal_key]], -1)
    new["next"] = nxt
    return OfflineDataset(new, data.episodes, data.dataset_id, data.metadata, data.cache_path)


def load_checkpoint_dataset(
    dataset: dict,
    *,
    datasets_root: str | Path | None = None,
    cache_root: str | Path | None = None,
) -> OfflineDataset:
    """The dataset a checkpoint was trained on, from its ``dataset`` section, states built the same way.

    Opens ``dataset["id"]`` (from ``datasets_root``, else the section's ``datasets_root``, else Minari's folder),
    appends the goal when the section names a ``goal_key``, and checks the state size against ``obs_dim``.

    Examples:
        >>> from torchrl_cplan.checkpoint import load_checkpoint  # doctest: +SKIP
        >>> data = load_checkpoint_dataset(load_checkpoint("runs/teacher/x/checkpoint.pt")["dataset"])  # doctest: +SKIP
    """
    if not dataset.get("id"):
        raise ValueError("The checkpoint's dataset section names no dataset (dataset.id).")
    root = datasets_root or dataset.get("datasets_root")
    data = load_dataset(dataset["id"], cache_root=cache_root, datasets_root=root)
    if dataset.get("goal_key"):
        data = goal_augmented(data, dataset["goal_key"])
    expected = dataset.get("obs_dim")
    if expected is not None and data.obs_dim != int(expected):
        raise ValueError(
            f"Dataset {dataset['id']!r} gives {data.obs_dim}-d states (goal_key={dataset.get('goal_key')!r}), "
            f"the checkpoint's dataset section says obs_dim={expected}."
        )
    return data
