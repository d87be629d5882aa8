"""What every benchmark results file records: the command, the machine, the versions, the date."""
from __future__ import annotations

import json
import os
import platform
import shlex
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

import torch


def machine_info(device: str = "cpu") -> dict:
    info = {
        "platform": platform.platform(),
        "processor": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "device": device,
    }
    if device.startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def versions() -> dict:
    import tensordict
    import torchrl

    import torchrl_cplan

    return {"python": sys.version.split()[0], "torch": torch.__version__, "torchrl": torchrl.__version__,
            "tensordict": tensordict.__version__, "torchrl_cplan": torchrl_cplan.__version__}


def header(device: str = "cpu", **extra) -> dict:
    return {
        "command": shlex.join([Path(sys.executable).name, *sys.argv]),  # quoted: pastes back as run
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_info(device),
        "versions": versions(),
        **extra,
    }


def write_json(path: str | Path, payload: dict) -> Path:
    """Atomic write: a temporary file in the same folder, then a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(payload, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)
    return path
