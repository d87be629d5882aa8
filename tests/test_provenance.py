"""torchrl_cplan.provenance: what results files record, written atomically."""

import json
import os
import shlex
import stat
import sys

import pytest

from torchrl_cplan.provenance import results_header, write_json


def test_header_command_reproduces_the_arguments(monkeypatch):
    """The recorded command splits back into the very arguments, spaces and quotes included."""
    argv = ["benchmarks/consistency_check.py", "--labels", "L2, lr 3e-4, 2000", "it's", "--out", "a b.json"]
    monkeypatch.setattr(sys, "argv", argv)
    header = results_header("cpu", seeds=[0])
    assert shlex.split(header["command"])[1:] == argv
    assert header["seeds"] == [0] and header["machine"]["device"] == "cpu"
    assert {"python", "torch", "torchrl", "tensordict", "torchrl_cplan"} <= set(header["versions"])


def test_write_json_is_atomic(tmp_path, monkeypatch):
    path = write_json(tmp_path / "sub" / "results.json", {"a": 1})
    assert json.loads(path.read_text()) == {"a": 1}

    def fail(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(json, "dump", fail)
    with pytest.raises(RuntimeError, match="disk full"):
        write_json(path, {"a": 2})
    assert json.loads(path.read_text()) == {"a": 1}  # the saved file is untouched
    assert [p.name for p in path.parent.iterdir()] == ["results.json"]  # no temporary file left behind


@pytest.mark.skipif(os.name != "posix", reason="POSIX permission bits")
def test_write_json_keeps_the_permissions_open_would_give(tmp_path):
    """Not the temporary file's private 0o600: a new file gets 0o666 less the umask, a replaced one keeps its mode."""
    umask = os.umask(0o022)
    try:
        path = write_json(tmp_path / "results.json", {"a": 1})
        assert stat.S_IMODE(path.stat().st_mode) == 0o644
        path.chmod(0o640)
        write_json(path, {"a": 2})
        assert stat.S_IMODE(path.stat().st_mode) == 0o640 and json.loads(path.read_text()) == {"a": 2}
    finally:
        os.umask(umask)
