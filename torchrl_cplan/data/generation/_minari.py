"""Atomic, streaming writing of a local Minari dataset.

Minari (``create_dataset_from_buffers``) writes straight into ``<root>/<dataset_id>`` and refuses to overwrite. Here
the episodes are streamed (a few at a time, so 4M steps never sit in memory) into a hidden staging folder
``<root>/.cplan-staging-<uuid>/<dataset_id>/data`` with the final id already in ``metadata.json``; only when the
generator finishes is the folder renamed into place. A dataset that already exists is replaced only with
``overwrite=True``, by two renames (old -> hidden trash, staged -> final), so a reader never sees a half-written
dataset and an interrupted run leaves nothing behind. A run killed outright (no exception, no ``finally``) leaves its
staging folder; the next writer in the same root removes it once the process that owned it (``owner.json``: host, pid,
dataset id) is gone, first putting back a dataset it had moved aside for replacement. Hidden folders are ignored by
``minari.list_local_datasets``.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import uuid
from pathlib import Path

import gymnasium as gym
import minari
from minari.data_collector.episode_buffer import EpisodeBuffer
from minari.dataset.minari_dataset import parse_dataset_id
from minari.dataset.minari_storage import MinariStorage

__all__ = ["AtomicDatasetWriter", "dataset_path", "datasets_root", "remove_stale_staging"]

_AUTHOR = "torchrl_cplan"
_STAGING_PREFIX = ".cplan-staging-"
_OWNER_FILE = "owner.json"


def datasets_root(root: str | os.PathLike | None = None) -> Path:
    """The local Minari datasets root: ``root``, else ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``."""
    if root is not None:
        return Path(root).expanduser()
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env).expanduser() if env else Path.home() / ".minari" / "datasets"


def dataset_path(dataset_id: str, root: str | os.PathLike | None = None) -> Path:
    """Folder of a local dataset (the one that holds ``data/``)."""
    return datasets_root(root) / dataset_id


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_stale_staging(root: str | os.PathLike | None = None) -> list[Path]:
    """Remove the staging folders under ``root`` whose writer (on this host) is no longer running.

    A folder whose ``owner.json`` is missing, unreadable, from another host or from a live process is left alone. A
    dataset the dead writer had moved aside to replace it (``.replaced``) is renamed back into place first, if its
    place is still empty. Returns the folders removed.
    """
    removed = []
    root = datasets_root(root)
    for staging in sorted(root.glob(f"{_STAGING_PREFIX}*")) if root.is_dir() else []:
        try:
            owner = json.loads((staging / _OWNER_FILE).read_text())
            host, pid, dataset_id = owner["host"], int(owner["pid"]), owner["dataset_id"]
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if host != socket.gethostname() or _process_alive(pid):
            continue
        trash, final = staging / ".replaced", root / dataset_id
        if trash.exists():
            if final.exists():
                continue  # both the moved-aside and a new dataset exist: leave it for a person to decide
            final.parent.mkdir(parents=True, exist_ok=True)
            os.rename(trash, final)
        shutil.rmtree(staging, ignore_errors=True)
        removed.append(staging)
    return removed


class AtomicDatasetWriter:
    """Context manager that streams episodes into a staged Minari dataset and renames it into place on success.

    Args:
        dataset_id: final Minari id, e.g. ``"cplan/hopper/medium-v0"``.
        observation_space: observation space (a ``Box`` or a ``Dict``).
        action_space: action space.
        env_spec: spec of the environment that produced the data (stored as ``env_spec``).
        eval_env_spec: spec of the evaluation environment (stored as ``eval_env_spec``), default ``env_spec``.
        root: datasets root (default: Minari's).
        overwrite: replace an existing dataset with this id.
        flush_steps: buffered steps that trigger a write to disk.

    Raises:
        FileExistsError: on entry, if the dataset exists and ``overwrite`` is false (nothing is touched).

    Examples:
        >>> import numpy as np, tempfile
        >>> env, tmp = gym.make("Pendulum-v1"), tempfile.TemporaryDirectory()
        >>> with AtomicDatasetWriter("demo/pendulum-v0", env.observation_space, env.action_space,
        ...                          env.spec, root=tmp.name) as writer:
        ...     writer.add_episode(EpisodeBuffer(observations=np.zeros((3, 3)), actions=np.zeros((2, 1), "f"),
        ...                                      rewards=[0.0, 0.0], terminations=[False, False],
        ...                                      truncations=[False, True]))
        ...     writer.update_metadata({"description": "two steps"})
        >>> writer.path.joinpath("data", "metadata.json").exists()
        True
        >>> tmp.cleanup()
    """

    def __init__(
        self,
        dataset_id: str,
        observation_space: gym.Space,
        action_space: gym.Space,
        env_spec: gym.envs.registration.EnvSpec | None = None,
        eval_env_spec: gym.envs.registration.EnvSpec | None = None,
        root: str | os.PathLike | None = None,
        overwrite: bool = False,
        flush_steps: int = 100_000,
    ):
        parse_dataset_id(dataset_id)  # raises on a malformed id
        self.dataset_id = dataset_id
        self.root = datasets_root(root)
        self.path = self.root / dataset_id
        self.observation_space = observation_space
        self.action_space = action_space
        self.env_spec = env_spec
        self.eval_env_spec = eval_env_spec if eval_env_spec is not None else env_spec
        self.overwrite = overwrite
        self.flush_steps = flush_steps
        self._staging: Path | None = None
        self._storage: MinariStorage | None = None
        self._pending: list[EpisodeBuffer] = []
        self._pending_steps = 0
        self._metadata: dict = {}
        self.total_steps = 0
        self.total_episodes = 0

    def __enter__(self) -> AtomicDatasetWriter:
        if self.path.exists() and not self.overwrite:
            raise FileExistsError(
                f"dataset {self.dataset_id} already exists at {self.path}; pass overwrite=True (CLI: --overwrite)"
            )
        self.root.mkdir(parents=True, exist_ok=True)
        remove_stale_staging(self.root)
        self._staging = self.root / f"{_STAGING_PREFIX}{uuid.uuid4().hex}"
        data_path = self._staging / self.dataset_id / "data"
        data_path.mkdir(parents=True)
        owner = {"host": socket.gethostname(), "pid": os.getpid(), "dataset_id": self.dataset_id}
        (self._staging / _OWNER_FILE).write_text(json.dumps(owner))
        self._storage = MinariStorage.new(
            data_path,
            observation_space=self.observation_space,
            action_space=self.action_space,
            env_spec=self.env_spec,
        )
        return self

    def add_episode(self, episode: EpisodeBuffer) -> None:
        """Queue one episode (observations of length ``T + 1``, the rest of length ``T``); flushes when full."""
        self._pending.append(episode)
        self._pending_steps += len(episode.rewards)
        self.total_steps += len(episode.rewards)
        self.total_episodes += 1
        if self._pending_steps >= self.flush_steps:
            self.flush()

    def flush(self) -> None:
        """Write the queued episodes into the staged HDF5 file."""
        if self._pending:
            self._storage.update_episodes(self._pending)
        self._pending, self._pending_steps = [], 0

    def update_metadata(self, metadata: dict) -> None:
        """Add entries to the dataset metadata (written at the end, JSON-serialisable values)."""
        self._metadata.update(metadata)

    def _finalise_metadata(self) -> None:
        metadata = {
            "dataset_id": self.dataset_id,
            "author": {_AUTHOR},
            "minari_version": minari.__version__,
        }
        if self.eval_env_spec is not None:
            metadata["eval_env_spec"] = self.eval_env_spec.to_json()
        metadata.update(self._metadata)
        self._storage.update_metadata(metadata)

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                self.flush()
                if self.total_episodes == 0:
                    raise ValueError(f"no episode was written for {self.dataset_id}")
                self._finalise_metadata()
                self._commit()
        finally:
            if self._staging is not None and self._staging.exists():
                shutil.rmtree(self._staging, ignore_errors=True)
        return False

    def _commit(self) -> None:
        staged = self._staging / self.dataset_id
        self.path.parent.mkdir(parents=True, exist_ok=True)
        trash = None
        if self.path.exists():
            if not self.overwrite:
                raise FileExistsError(f"dataset {self.dataset_id} appeared at {self.path} during generation")
            trash = self._staging / ".replaced"
            os.rename(self.path, trash)
        try:
            os.rename(staged, self.path)
        except BaseException:
            if trash is not None:  # put the old dataset back before the staging folder is removed
                os.rename(trash, self.path)
            raise
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)
