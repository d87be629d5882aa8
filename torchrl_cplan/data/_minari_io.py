"""Private: find a Minari dataset on disk and read it into flat step arrays (h5py fast path, minari fallback).

Every error names the dataset, the file and, where it applies, the key; nothing is written here.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import socket
import warnings
from pathlib import Path

import numpy as np

__all__ = ["locate_minari_dataset", "read_minari_steps", "source_fingerprint", "minari_root"]

_MAIN_FILE = "main_data.hdf5"
_METADATA_FILE = "metadata.json"
_REMOTE_PROBE = ("huggingface.co", 443)
_PROBE_TIMEOUT_S = 2.0


def minari_root() -> Path:
    """Minari's local datasets folder (``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``), not created here."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    return Path(root) if root is not None else Path.home() / ".minari" / "datasets"


def _recipe_guess(dataset_id: str) -> str:
    """``"mujoco/hopper/medium-v0"`` -> ``"hopper-medium"`` (the naming of ``cplan data make`` recipes)."""
    parts = [p for p in dataset_id.split("/") if p]
    kind = re.sub(r"-v\d+$", "", parts[-1]) if parts else "<name>"
    return f"{parts[-2]}-{kind}" if len(parts) >= 2 else kind


def _not_found_message(dataset_id: str, path: Path) -> str:
    return (
        f"Minari dataset {dataset_id!r} is not present locally (looked for {path / _METADATA_FILE}; set "
        f"MINARI_DATASETS_PATH to change the folder). Generate a D4RL-style dataset here with "
        f"`cplan data make <name> [--policies DIR] [--steps N]` (names: `cplan data list`; e.g. "
        f"`cplan data make {_recipe_guess(dataset_id)}`), or, where the network allows, download it with "
        f"`minari download {dataset_id}` or `load_dataset({dataset_id!r}, download=True)`."
    )


def _network_reachable() -> bool:
    try:
        with socket.create_connection(_REMOTE_PROBE, timeout=_PROBE_TIMEOUT_S):
            return True
    except OSError:
        return False


def locate_minari_dataset(dataset_id: str, download: bool = False, root: str | os.PathLike | None = None) -> Path:
    """Returns the ``data`` folder of a local Minari dataset (a dataset id or a path to a dataset folder).

    ``root``: the datasets folder to look in (and download to) instead of :func:`minari_root`.

    Raises:
        FileNotFoundError: at once when the dataset is not local and ``download`` is False, or when the remote cannot
            be reached within a couple of seconds; the message says how to generate or download it.
    """
    candidate = Path(dataset_id)
    if (candidate / "data" / _METADATA_FILE).is_file():
        return candidate / "data"
    if (candidate / _METADATA_FILE).is_file() and candidate.name == "data":
        return candidate
    base = Path(os.path.expanduser(root)).resolve() if root is not None else minari_root()
    data_path = base / dataset_id / "data"
    if (data_path / _METADATA_FILE).is_file():
        return data_path
    if not download:
        raise FileNotFoundError(_not_found_message(dataset_id, data_path))
    if not _network_reachable():
        raise FileNotFoundError(
            f"Cannot reach the Minari remote ({_REMOTE_PROBE[0]}) within {_PROBE_TIMEOUT_S:.0f} s. "
            + _not_found_message(dataset_id, data_path)
        )
    import minari

    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(base)  # where minari downloads to
    try:
        minari.download_dataset(dataset_id)
    except Exception as err:  # minari raises several types for an unknown remote id
        raise FileNotFoundError(
            f"Downloading {dataset_id!r} failed: {err}. " + _not_found_message(dataset_id, data_path)
        ) from err
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous
    return data_path


def read_metadata(data_path: Path) -> dict:
    """Reads Minari's ``metadata.json``; a ValueError names the file when it cannot be parsed."""
    file = data_path / _METADATA_FILE
    try:
        with open(file) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"Cannot read Minari metadata file {file}: {err}") from err


def source_fingerprint(data_path: Path) -> dict:
    """A cheap identity of a Minari dataset on disk: name, size and mtime of every file, and the metadata hash."""
    files = {}
    for file in sorted(p for p in data_path.rglob("*") if p.is_file()):
        stat = file.stat()
        files[str(file.relative_to(data_path))] = [stat.st_size, stat.st_mtime_ns]
    meta = (data_path / _METADATA_FILE).read_bytes()
    return {"path": str(data_path.resolve()), "files": files, "metadata_sha256": hashlib.sha256(meta).hexdigest()}


def _leaf_2d(array: np.ndarray, where: str) -> np.ndarray:
    if array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2:
        raise ValueError(f"{where}: expected a [T, D] array of features, found shape {array.shape}.")
    return array


def _split_observations(obs, where: str) -> dict[str, np.ndarray]:
    """Maps one episode's observations (array or dict of arrays, [T + 1, *]) to ``{key: [T + 1, D]}``."""
    if isinstance(obs, dict):
        if "observation" not in obs:
            raise ValueError(f"{where}: a Dict observation space needs an 'observation' key; found {sorted(obs)}.")
        out = {}
        for key, value in obs.items():
            if isinstance(value, dict):
                raise ValueError(f"{where}/{key}: nested Dict observations are not supported.")
            out[key] = _leaf_2d(np.asarray(value), f"{where}/{key}")
        return out
    return {"observation": _leaf_2d(np.asarray(obs), where)}


def _episodes_h5py(data_path: Path, total_episodes: int):
    """Yields minari-like episode dicts read straight from ``main_data.hdf5`` (no decoding of infos)."""
    import h5py

    file_path = data_path / _MAIN_FILE
    if not file_path.is_file():
        raise FileNotFoundError(f"Minari data file {file_path} is missing.")
    try:
        handle = h5py.File(file_path, "r")
    except OSError as err:
        raise ValueError(f"Cannot open Minari HDF5 file {file_path} (corrupt or truncated?): {err}") from err

    def read(group_id, key: str, where: str):
        # h5py's low-level API: about 3x less overhead per dataset than ``group[key][()]`` (many short episodes)
        try:
            node = h5py.h5o.open(group_id, key.encode())
        except (KeyError, OSError, RuntimeError, ValueError) as err:
            raise ValueError(f"Minari HDF5 file {file_path} has no readable key {where}/{key}: {err}") from err
        try:
            if isinstance(node, h5py.h5g.GroupID):
                return {name.decode(): read(node, name.decode(), f"{where}/{key}") for name in node}
            out = np.empty(node.shape, node.dtype)
            node.read(h5py.h5s.ALL, h5py.h5s.ALL, out)
            return out
        except (OSError, RuntimeError, KeyError, TypeError) as err:
            raise ValueError(f"Cannot read {file_path}:{where}/{key} (corrupt or truncated file?): {err}") from err

    with handle:
        for i in range(total_episodes):
            name = f"/episode_{i}"
            try:
                group_id = h5py.h5g.open(handle.id, name.encode())
            except (KeyError, OSError, RuntimeError, ValueError) as err:
                raise ValueError(
                    f"Minari HDF5 file {file_path} has no readable key {name}, but {data_path / _METADATA_FILE} "
                    f"claims total_episodes={total_episodes} (a truncated file or a wrong metadata.json): {err}"
                ) from err
            episode = {"id": i, "where": f"{file_path}:{name}"}
            for key in ("observations", "actions", "rewards", "terminations", "truncations"):
                episode[key] = read(group_id, key, name)
            yield episode


def _episodes_minari(data_path: Path):
    """Yields episode dicts through minari itself (any storage format minari supports)."""
    import minari

    dataset = minari.MinariDataset(data_path)
    for ep in dataset.iterate_episodes():
        yield {
            "id": int(ep.id),
            "where": f"{data_path}:episode_{ep.id}",
            "observations": ep.observations,
            "actions": ep.actions,
            "rewards": ep.rewards,
            "terminations": ep.terminations,
            "truncations": ep.truncations,
        }


def read_minari_steps(data_path: Path, expected_obs_dim: int | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Reads a local Minari dataset into flat per-step arrays.

    Returns:
        ``(arrays, metadata)``. ``arrays`` holds, for ``N`` steps over ``E`` episodes: ``observation`` and
        ``next_observation`` ``[N, D]`` float32 (and the same pair for every other Dict sub-key, e.g.
        ``desired_goal``), ``action`` ``[N, A]`` float32, ``reward`` ``[N]`` float32, ``terminated`` and
        ``truncated`` ``[N]`` bool, ``episode`` and ``step_count`` ``[N]`` int64, and the episode table
        ``episode_id``, ``episode_start``, ``episode_length`` ``[E]`` int64. ``metadata`` is Minari's.
    """
    metadata = read_metadata(data_path)
    total_episodes = int(metadata.get("total_episodes", 0))
    if metadata.get("data_format", "hdf5") == "hdf5":
        episodes = _episodes_h5py(data_path, total_episodes)
    else:
        episodes = _episodes_minari(data_path)
    chunks: dict[str, list[np.ndarray]] = {}
    lengths, ids = [], []
    obs_keys = None
    for ep in episodes:
        where = ep["where"]
        obs = _split_observations(ep["observations"], f"{where}/observations")
        if isinstance(ep["actions"], dict):
            raise ValueError(f"{where}/actions: Dict action spaces are not supported.")
        action = _leaf_2d(np.asarray(ep["actions"]), f"{where}/actions")
        length = action.shape[0]
        fields = {"rewards": ep["rewards"], "terminations": ep["terminations"], "truncations": ep["truncations"]}
        for key, value in fields.items():
            if np.shape(value) != (length,):
                raise ValueError(
                    f"{where}/{key}: expected shape ({length},) to match actions, found {np.shape(value)}."
                )
        for key, value in obs.items():
            if value.shape[0] != length + 1:
                raise ValueError(
                    f"{where}/observations/{key}: expected {length + 1} rows (one more than actions), "
                    f"found {value.shape[0]}."
                )
        if obs_keys is None:
            obs_keys = sorted(obs)
            found = obs["observation"].shape[1]
            if expected_obs_dim is not None and found != expected_obs_dim:
                raise ValueError(
                    f"{where}/observations: observation size {found} differs from the expected {expected_obs_dim}."
                )
        elif sorted(obs) != obs_keys:
            raise ValueError(f"{where}/observations: keys {sorted(obs)} differ from the first episode's {obs_keys}.")
        if length == 0:
            warnings.warn(f"{where}: empty episode skipped.", stacklevel=2)
            continue
        for key, value in [
            *((f"observations/{k}", v) for k, v in obs.items()),
            ("actions", action),
            ("rewards", ep["rewards"]),
        ]:
            finite = np.isfinite(np.asarray(value))
            if not finite.all():
                row = int(np.argwhere(~finite)[0][0])
                raise ValueError(
                    f"{where}/{key}: {int((~finite).sum())} non-finite value(s) (NaN or inf), the "
                    f"first at step {row}; clean or drop this episode."
                )
        for key, value in obs.items():
            chunks.setdefault(key, []).append(value[:-1])
            chunks.setdefault("next_" + key, []).append(value[1:])
        chunks.setdefault("action", []).append(action)
        chunks.setdefault("reward", []).append(np.asarray(ep["rewards"]))
        chunks.setdefault("terminated", []).append(np.asarray(ep["terminations"]))
        chunks.setdefault("truncated", []).append(np.asarray(ep["truncations"]))
        lengths.append(length)
        ids.append(ep["id"])
    if not lengths:
        raise ValueError(f"Minari dataset at {data_path} holds no non-empty episode.")
    arrays = {}
    for key, parts in chunks.items():
        dtype = bool if key in ("terminated", "truncated") else np.float32
        arrays[key] = np.concatenate(parts).astype(dtype, copy=False)
    length = np.asarray(lengths, dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(length)[:-1]]).astype(np.int64)
    arrays["episode_id"] = np.asarray(ids, dtype=np.int64)
    arrays["episode_start"] = start
    arrays["episode_length"] = length
    arrays["episode"] = np.repeat(arrays["episode_id"], length)
    arrays["step_count"] = np.arange(int(length.sum()), dtype=np.int64) - np.repeat(start, length)
    return arrays, metadata
