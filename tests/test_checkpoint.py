"""torchrl_cplan.checkpoint: integrity digests written with every checkpoint and checked on every load."""

import zipfile

import pytest
import torch

from torchrl_cplan.checkpoint import FORMAT, load_checkpoint, save_checkpoint, tensor_digest


def _payload():
    g = torch.Generator().manual_seed(0)
    return {
        "model": {"obs_dim": 3},
        "teacher": {"w": torch.randn(64, 64, generator=g), "b": torch.zeros(64)},
        "inverse_dynamics": {"w": torch.randn(32, 8, generator=g)},
        "training": {"step": 7, "rng": [torch.arange(10, dtype=torch.uint8)], "flag": torch.tensor([True])},
    }


def _garble(path, storage_bytes, count=256):
    """Overwrites ``count`` bytes in the middle of the stored tensor data whose size is ``storage_bytes``."""
    with zipfile.ZipFile(path) as archive:
        info = next(i for i in archive.infolist() if "/data/" in i.filename and i.file_size == storage_bytes)
    with open(path, "r+b") as f:
        f.seek(info.header_offset + 26)
        name_len, extra_len = (int.from_bytes(f.read(2), "little") for _ in range(2))
        start = info.header_offset + 30 + name_len + extra_len + storage_bytes // 2 - count // 2
        f.seek(start)
        old = f.read(count)
        f.seek(start)
        f.write(bytes(b ^ 0xFF for b in old))


class TestDigests:
    def test_round_trip_and_digest_of_each_section(self, tmp_path):
        payload = _payload()
        path = save_checkpoint(tmp_path / "c.pt", payload)
        loaded = load_checkpoint(path)
        assert loaded["format"] == FORMAT
        assert set(loaded["digests"]) == {"teacher", "inverse_dynamics", "training"}  # "model" holds no tensor
        torch.testing.assert_close(loaded["teacher"]["w"], payload["teacher"]["w"])
        assert tensor_digest(payload["teacher"]) == loaded["digests"]["teacher"]

    def test_digest_sees_values_dtypes_shapes_and_names(self):
        base = {"w": torch.ones(4)}
        assert tensor_digest(base) == tensor_digest({"w": torch.ones(4)})
        for other in (
            {"w": torch.ones(4, dtype=torch.float64)},
            {"w": torch.ones(2, 2)},
            {"v": torch.ones(4)},
            {"w": torch.tensor([1.0, 1.0, 1.0, 1.0 + 1e-7])},
        ):
            assert tensor_digest(other) != tensor_digest(base)
        assert tensor_digest({"step": 3, "name": "x"}) is None

    def test_garbled_tensor_bytes_name_the_section(self, tmp_path):
        path = save_checkpoint(tmp_path / "c.pt", _payload())
        load_checkpoint(path)
        _garble(path, 64 * 64 * 4)  # inside the teacher's weight matrix
        with pytest.raises(ValueError, match="corrupt: the tensors of its 'teacher' section"):
            load_checkpoint(path)

    def test_files_without_digests_still_load(self, tmp_path):
        path = tmp_path / "old.pt"
        torch.save({"format": FORMAT, **_payload()}, path)  # as written before the digests section
        assert load_checkpoint(path)["training"]["step"] == 7

    def test_resaving_a_loaded_checkpoint_recomputes_its_digests(self, tmp_path):
        loaded = load_checkpoint(save_checkpoint(tmp_path / "a.pt", _payload()))
        loaded["teacher"]["w"] += 1
        assert load_checkpoint(save_checkpoint(tmp_path / "b.pt", loaded))["teacher"]["w"].mean() > 0.5
