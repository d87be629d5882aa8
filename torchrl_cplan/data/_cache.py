"""Private: the on-disk cache of converted datasets (memory-mapped TensorDicts), written atomically.

Layout of one entry, ``<root>/<dataset id>/``: ``data/`` (a memory-mapped TensorDict with the sub-TensorDicts
``steps`` and ``episodes``) and ``meta.json`` (format version, the source fingerprint, Minari's metadata, statistics).
An entry is built in a hidden temporary sibling folder and renamed into place only once complete, so an interrupted
conversion leaves nothing that a later run would trust; an entry whose source fingerprint or format version differs
from the current one is rebuilt (the old entry is replaced only after the new one is complete).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import uuid
import warnings
from pathlib import Path

from tensordict import TensorDict, TensorDictBase

__all__ = ["cache_root", "cache_dir", "read_cache", "write_cache"]

FORMAT_VERSION = 1
_META = "meta.json"
_DATA = "data"
_TMP_PREFIX = ".tmp-"
_STALE_TMP_S = 24 * 3600


def cache_root() -> Path:
    """``$TORCHRL_CPLAN_CACHE``, else ``~/.cache/torchrl_cplan``."""
    root = os.environ.get("TORCHRL_CPLAN_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "torchrl_cplan"


def cache_dir(dataset_id: str, root: Path | None = None) -> Path:
    """The cache folder of a dataset id (a filesystem path given as id maps to a hashed name)."""
    root = cache_root() if root is None else Path(root)
    if os.path.isabs(dataset_id) or dataset_id.startswith(".") or os.path.isdir(dataset_id):
        digest = hashlib.sha256(str(Path(dataset_id).resolve()).encode()).hexdigest()[:16]
        return root / "_paths" / f"{Path(dataset_id).name}-{digest}"
    return root / dataset_id


def read_cache(path: Path, fingerprint: dict | None) -> tuple[TensorDictBase, dict] | None:
    """Opens a complete cache entry whose source fingerprint matches, else returns None (the caller rebuilds).

    ``fingerprint=None`` accepts any complete entry of the current format (the source is gone).
    """
    meta_file = path / _META
    if not meta_file.is_file():
        return None
    try:
        with open(meta_file) as f:
            meta = json.load(f)
    except (OSError, json.JSONDecodeError):
        warnings.warn(f"Ignoring unreadable cache metadata {meta_file}; the cache is rebuilt.", stacklevel=3)
        return None
    if meta.get("format_version") != FORMAT_VERSION or fingerprint not in (None, meta.get("fingerprint")):
        return None
    try:
        data = TensorDict.load_memmap(path / _DATA)
    except Exception as err:  # a damaged entry is rebuilt rather than trusted
        warnings.warn(f"Ignoring unreadable cache {path / _DATA} ({err}); the cache is rebuilt.", stacklevel=3)
        return None
    return data, meta


def _sweep_stale_tmp(parent: Path) -> None:
    """Removes temporary folders left by conversions killed more than a day ago."""
    now = time.time()
    for tmp in parent.glob(_TMP_PREFIX + "*"):
        try:
            if now - tmp.stat().st_mtime > _STALE_TMP_S:
                shutil.rmtree(tmp, ignore_errors=True)
        except OSError:
            pass


def write_cache(path: Path, data: TensorDictBase, meta: dict) -> tuple[TensorDictBase, dict]:
    """Writes ``data`` (memory-mapped) and ``meta`` to ``path`` atomically and returns the memory-mapped copy.

    The entry is written to ``<parent>/.tmp-<name>-<uuid>`` and renamed to ``path``; on any exception the temporary
    folder is removed and an existing entry at ``path`` is left untouched. An entry of the same source that another
    process installed in the meantime is kept (never swapped under a reader) and returned instead.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    _sweep_stale_tmp(path.parent)
    tmp = path.parent / f"{_TMP_PREFIX}{path.name}-{uuid.uuid4().hex}"
    meta = dict(meta, format_version=FORMAT_VERSION)
    try:
        tmp.mkdir()
        data.memmap(tmp / _DATA, num_threads=0)
        with open(tmp / _META, "w") as f:
            json.dump(meta, f, indent=1, default=str)
        installed = read_cache(path, meta.get("fingerprint"))
        if installed is not None:  # a concurrent conversion of the same source finished first: use its entry
            shutil.rmtree(tmp, ignore_errors=True)
            return installed
        old = None
        if path.exists():  # a stale entry: moved aside, deleted once the new one is in place
            old = path.parent / f"{_TMP_PREFIX}{path.name}-old-{uuid.uuid4().hex}"
            os.replace(path, old)
        try:
            os.replace(tmp, path)
        except OSError:
            if not (path / _META).is_file():
                raise
            shutil.rmtree(tmp, ignore_errors=True)  # a concurrent conversion installed its entry first
        finally:
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return TensorDict.load_memmap(path / _DATA), meta
