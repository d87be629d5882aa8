"""TorchRL loggers (csv, tensorboard, wandb) with a wandb that never waits on a network.

wandb runs online only when it has an API key (``WANDB_API_KEY`` or a ``~/.netrc`` entry for api.wandb.ai) AND the
server answers a TCP probe within ``probe_timeout`` seconds; otherwise it runs offline and writes its run files under
``<log_dir>/wandb`` (``wandb sync`` uploads them later). ``WANDB_INIT_TIMEOUT`` is bounded in every case.
"""

from __future__ import annotations

import netrc
import os
import socket
import threading
from typing import Any, Mapping

from torchrl.record.loggers import Logger, get_logger

from torchrl_cplan._io import atomic_write

__all__ = ["make_logger", "read_csv_scalar", "truncate_csv_scalars", "wandb_mode"]

_WANDB_HOST = "api.wandb.ai"


def _has_wandb_key() -> bool:
    if os.environ.get("WANDB_API_KEY"):
        return True
    try:
        return netrc.netrc().authenticators(_WANDB_HOST) is not None
    except (FileNotFoundError, netrc.NetrcParseError, OSError):
        return False


def _reachable(host: str, port: int, timeout: float) -> bool:
    """A TCP connection within ``timeout`` seconds, DNS included (run in a thread so a stuck resolver cannot hang)."""
    result = []

    def probe():
        try:
            with socket.create_connection((host, port), timeout=timeout):
                result.append(True)
        except OSError:
            pass

    thread = threading.Thread(target=probe, daemon=True)
    thread.start()
    thread.join(timeout)
    return bool(result)


def wandb_mode(requested: str = "auto", probe_timeout: float = 1.0) -> str:
    """``"online"``, ``"offline"`` or ``"disabled"``: ``"auto"`` is online only with a key and a reachable server.

    ``WANDB_MODE`` set in the environment wins over ``"auto"``.

    Examples:
        >>> wandb_mode("offline")
        'offline'
    """
    if requested not in ("auto", "online", "offline", "disabled"):
        raise ValueError(f"wandb mode must be auto, online, offline or disabled; found {requested!r}.")
    if requested != "auto":
        return requested
    env = os.environ.get("WANDB_MODE")
    if env in ("offline", "dryrun", "disabled", "online"):
        return "offline" if env == "dryrun" else env
    if _has_wandb_key() and _reachable(_WANDB_HOST, 443, probe_timeout):
        return "online"
    return "offline"


def make_logger(
    backend: str | None,
    log_dir: str,
    exp_name: str,
    *,
    project: str = "torchrl_cplan",
    mode: str = "auto",
    config: Mapping[str, Any] | None = None,
    state_dict: Mapping[str, Any] | None = None,
    resume_step: int | None = None,
    init_timeout: float = 10.0,
) -> Logger | None:
    """A TorchRL logger, with the resolved configuration logged as hyperparameters.

    Args:
        backend: ``"csv"``, ``"tensorboard"``, ``"wandb"``, or ``None`` / ``""`` for no logger.
        log_dir: where the logger writes (csv files, tensorboard events, wandb run files).
        exp_name: the experiment (run) name.
        project: the wandb project.
        mode: wandb's mode, see :func:`wandb_mode`.
        config: the resolved configuration (plain containers).
        state_dict: a logger ``state_dict()`` saved in a checkpoint: continue the same run (same wandb run id,
            same csv counters). The logger writes under ``log_dir`` and ``exp_name`` all the same, not where the
            saved state says it wrote: a run folder copied to branch a run resumes in the copy and leaves the
            original's logs as they were.
        resume_step: the step of the checkpoint a run resumes from. csv rows logged after it (by the run that was
            interrupted; the resumed run logs those steps again) are dropped, so every step appears once.
        init_timeout: the bound given to ``WANDB_INIT_TIMEOUT`` (seconds).

    Returns:
        The logger, or ``None``.

    Examples:
        >>> logger = make_logger("csv", "/tmp/cplan-logs", "demo", config={"lr": 1e-3})  # doctest: +SKIP
        >>> logger.log_scalar("train/loss", 0.5, step=1)  # doctest: +SKIP
    """
    if not backend:
        return None
    if backend not in ("csv", "tensorboard", "wandb"):
        raise ValueError(f"logger backend must be csv, tensorboard, wandb or none; found {backend!r}.")
    kwargs: dict[str, Any] = {}
    if backend == "wandb":
        resolved = wandb_mode(mode)
        os.environ["WANDB_MODE"] = resolved
        os.environ["WANDB_INIT_TIMEOUT"] = str(
            min(float(os.environ.get("WANDB_INIT_TIMEOUT", init_timeout)), init_timeout)
        )
        os.environ.setdefault("WANDB_SILENT", "true")
        kwargs["wandb_kwargs"] = {
            "project": project,
            "offline": resolved == "offline",
            "mode": resolved,
            "config": dict(config or {}),
        }
    elif backend == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError as err:
            raise ImportError("logger=tensorboard needs the tensorboard package (pip install tensorboard).") from err
    os.makedirs(log_dir, exist_ok=True)
    if state_dict is not None:  # TorchRL's state names the folder it wrote to, the original's for a copied run
        state_dict = {**state_dict, "log_dir": os.path.abspath(log_dir), "exp_name": exp_name}
    logger = get_logger(backend, logger_name=log_dir, experiment_name=exp_name, state_dict=state_dict, **kwargs)
    if backend == "csv" and resume_step is not None:
        truncate_csv_scalars(logger.experiment.log_dir, resume_step)
    if config is not None and backend != "wandb":
        logger.log_hparams(dict(config))
    return logger


def truncate_csv_scalars(experiment_dir: str, step: int) -> int:
    """Drop the rows logged after ``step`` from every ``scalars/**.csv`` of a TorchRL ``CSVLogger`` experiment.

    Each file is rewritten atomically (:func:`~torchrl_cplan._io.atomic_write`): an interruption leaves it whole.

    Returns:
        The number of rows dropped.
    """
    root = os.path.join(experiment_dir, "scalars")
    dropped = 0
    for folder, _, names in os.walk(root):
        for name in names:
            if not name.endswith(".csv"):
                continue
            path = os.path.join(folder, name)
            with open(path) as f:
                rows = f.readlines()
            kept = [row for row in rows if not row.strip() or float(row.split(",", 1)[0]) <= step]
            if len(kept) == len(rows):
                continue
            dropped += len(rows) - len(kept)
            atomic_write(path, lambda f: f.writelines(kept))
    return dropped


def read_csv_scalar(experiment_dir: str, name: str) -> list[tuple[int, float]]:
    """The ``(step, value)`` rows a TorchRL ``CSVLogger`` experiment logged for the scalar ``name`` (e.g.
    ``"train/denoising_mse"``: ``<experiment_dir>/scalars/train/denoising_mse.csv``), in step order.

    Returns ``[]`` where the experiment logged no such scalar (another backend, or none yet).

    Raises:
        ValueError: a row that is not ``step,value``, naming the file and the line.
    """
    path = os.path.join(experiment_dir, "scalars", *name.split("/")) + ".csv"
    if not os.path.isfile(path):
        return []
    rows = []
    with open(path) as f:
        for line_number, row in enumerate(f, start=1):
            if not row.strip():
                continue
            try:
                step, value = row.split(",")
                rows.append((int(float(step)), float(value)))
            except ValueError as err:
                raise ValueError(f"{path}, line {line_number}: expected 'step,value', found {row.strip()!r}.") from err
    return sorted(rows)
