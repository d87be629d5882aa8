"""What a results file records beside its numbers: the command, the machine, the versions, the date.

Shared by ``examples/evaluate.py`` and the ``benchmarks/`` scripts, so that every results file can be traced back to
the command that wrote it. Files are written atomically (a temporary file in the same folder, then a rename).
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch

from torchrl_cplan._io import atomic_write

__all__ = ["cpu_features", "machine_info", "versions", "results_header", "write_json"]


def machine_info(device: str | torch.device = "cpu") -> dict:
    """Platform, CPU model, features and count, torch's thread count, the device (and the GPU's name on CUDA)."""
    device = str(device)
    info = {
        "platform": platform.platform(),
        "processor": _cpu_model(),
        "cpu_features": cpu_features(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "device": device,
    }
    if device.startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def cpu_features() -> dict:
    """What decides a CPU's speed here beyond its name (virtual machines often report a bare "Intel(R) Xeon(R)
    Processor"): the vector ISA torch dispatches to (``"AVX512"``, ``"AVX2"``, ...) and whether bf16 runs natively
    (AVX-512 BF16, AMX tiles), without which bf16 autocast is emulated and slower than float32.

    Examples:
        >>> sorted(cpu_features())
        ['amx_tile', 'avx512_bf16', 'capability']
    """

    def has(name: str) -> bool:  # private torch.cpu probes; absent ones (older torch) read as False
        return bool(getattr(torch.cpu, f"_is_{name}_supported", lambda: False)())

    return {
        "capability": torch.backends.cpu.get_cpu_capability(),
        "avx512_bf16": has("avx512_bf16"),
        "amx_tile": has("amx_tile"),
    }


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def versions() -> dict:
    """Versions of python, torch, torchrl, tensordict, this package, and of the simulators that make the data
    (gymnasium, mujoco, minari; ``None`` where one is not installed): a score depends on all of them."""
    from importlib import metadata

    import tensordict
    import torchrl

    import torchrl_cplan

    def installed(name: str) -> str | None:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    return {
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "torchrl_cplan": torchrl_cplan.__version__,
        **{name: installed(name) for name in ("gymnasium", "mujoco", "minari")},
    }


def results_header(device: str | torch.device = "cpu", **extra: Any) -> dict:
    """``command`` (shell-quoted: it pastes back as run), ``date`` (UTC), ``machine``, ``versions``, then ``extra``."""
    return {
        "command": shlex.join([Path(sys.executable).name, *sys.argv]),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_info(device),
        "versions": versions(),
        **extra,
    }


def write_json(path: str | os.PathLike, payload: Any) -> Path:
    """Write ``payload`` as JSON atomically: a reader (or a crash) never sees half a file."""
    return atomic_write(path, lambda f: (json.dump(payload, f, indent=1), f.write("\n")))
