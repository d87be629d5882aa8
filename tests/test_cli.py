"""The ``cplan`` command line: help, listing, a tiny ``data make`` as a subprocess, clear errors."""

import os
import subprocess
import sys
from pathlib import Path

import minari
import pytest

from torchrl_cplan.cli import main

REPO = Path(__file__).resolve().parents[1]


def _run(*args, root):
    env = {
        **os.environ,
        "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        "MINARI_DATASETS_PATH": str(root),
    }
    return subprocess.run(
        [sys.executable, "-m", "torchrl_cplan.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=120,
    )


@pytest.mark.parametrize("argv", [["--help"], ["data", "--help"], ["data", "make", "--help"]])
def test_help(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "usage: cplan" in out
    if "make" in argv:
        for option in ("--policies", "--steps", "--seed", "--root", "--overwrite", "TORCHRL_CPLAN_POLICIES"):
            assert option in out


def test_list(tmp_path, capsys):
    assert main(["data", "list", "--root", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "hopper-medium-expert" in out and "cplan/pointmaze/umaze-v0" in out and "present" not in out


def test_errors(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("TORCHRL_CPLAN_POLICIES", raising=False)
    assert main(["data", "make", "hopper-amateur", "--root", str(tmp_path)]) == 2
    assert "unknown dataset 'hopper-amateur'" in capsys.readouterr().err
    assert main(["data", "make", "hopper-medium", "--steps", "10", "--root", str(tmp_path)]) == 2
    assert "--policies" in capsys.readouterr().err


def test_make_subprocess(tmp_path):
    root = tmp_path / "datasets"
    result = _run("data", "make", "pointmaze-umaze", "--steps", "400", "--seed", "2", "--root", str(root), root=root)
    assert result.returncode == 0, result.stderr
    assert "wrote cplan/pointmaze/umaze-v0" in result.stdout and "not the D4RL files" in result.stdout
    ds = minari.dataset.minari_dataset.MinariDataset(root / "cplan/pointmaze/umaze-v0/data")
    assert ds.total_steps == 400 and ds.total_episodes >= 2
    again = _run("data", "make", "pointmaze-umaze", "--steps", "400", "--root", str(root), root=root)
    assert again.returncode == 2 and "--overwrite" in again.stderr
    assert main(["data", "list", "--root", str(root)]) == 0
