import os
import time

import h5py
import minari
import numpy as np
import pytest
import torch
from tensordict import MemoryMappedTensor

from torchrl_cplan.data import OfflineDataset, _cache, _minari_io, load_dataset
from torchrl_cplan.data._synthetic import write_synthetic_minari

LENGTHS = [1500, 4, 700, 1, 800]  # 3005 steps; a 1-step and a 4-step episode
TERMINATED = [True, False, True, False, False]


@pytest.fixture
def paths(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("TORCHRL_CPLAN_CACHE", str(tmp_path / "cache"))
    return tmp_path


def _h5(dataset_id):
    return minari.load_dataset(dataset_id).storage.data_path / "main_data.hdf5"


def assert_equals_minari(data: OfflineDataset, dataset_id: str, goal_keys=()):
    """Every loaded field against what minari itself reads, episode by episode."""
    episodes = list(minari.load_dataset(dataset_id).iterate_episodes())
    assert data.num_episodes == len(episodes)
    assert len(data) == sum(len(ep.rewards) for ep in episodes)
    steps, returns = data.steps, data.episode_returns()
    for i, ep in enumerate(episodes):
        T = len(ep.rewards)
        start = int(data.episodes["start"][i])
        assert int(data.episodes["episode"][i]) == ep.id
        assert int(data.episodes["length"][i]) == T
        assert bool(data.episodes["terminated"][i]) == bool(ep.terminations[-1])
        assert bool(data.episodes["truncated"][i]) == bool(ep.truncations[-1])
        s = slice(start, start + T)
        obs = ep.observations["observation"] if goal_keys else ep.observations
        np.testing.assert_array_equal(steps["observation"][s].numpy(), obs[:-1])
        np.testing.assert_array_equal(steps["next", "observation"][s].numpy(), obs[1:])
        for key in goal_keys:
            np.testing.assert_array_equal(steps[key][s].numpy(), ep.observations[key][:-1])
            np.testing.assert_array_equal(steps["next", key][s].numpy(), ep.observations[key][1:])
        np.testing.assert_array_equal(steps["action"][s].numpy(), ep.actions)
        np.testing.assert_array_equal(steps["next", "reward"][s, 0].numpy(), ep.rewards.astype(np.float32))
        np.testing.assert_array_equal(steps["next", "terminated"][s, 0].numpy(), ep.terminations)
        np.testing.assert_array_equal(steps["next", "truncated"][s, 0].numpy(), ep.truncations)
        np.testing.assert_array_equal(steps["next", "done"][s, 0].numpy(), ep.terminations | ep.truncations)
        assert (steps["episode"][s] == ep.id).all()
        assert torch.equal(steps["step_count"][s], torch.arange(T))
        assert float(returns[i]) == pytest.approx(float(ep.rewards.astype(np.float32).astype(np.float64).sum()))
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        assert steps[key].dtype == torch.float32
    assert steps["observation"].abs().sum() > 0  # the MinariExperienceReplay defect stored zeros


def test_torchrl_minari_loader_still_loses_the_values(paths):
    """Why the package keeps its own loader: TorchRL's MinariExperienceReplay (0.14.1 and 0.15.0 alike) fills its
    data, then calls ``memmap_like``, which copies shapes only. If this fails, TorchRL keeps the values now: the
    package could load through it instead (its regression test, ``assert_equals_minari``, says what must hold)."""
    from torchrl.data.datasets import MinariExperienceReplay

    write_synthetic_minari("test/box-v0", [30, 20], obs_dim=3)
    theirs = MinariExperienceReplay(
        "test/box-v0", batch_size=4, root=str(paths / "torchrl"), load_from_local_minari=True
    )
    stored = theirs[:]
    assert stored["observation"].shape[-1] == 3 and stored["observation"].numel() > 0
    assert stored["observation"].abs().sum() == 0 and stored["next", "reward"].abs().sum() == 0
    assert load_dataset("test/box-v0").steps["observation"].abs().sum() > 0  # ours keeps them


class TestLoadDataset:
    def test_values_equal_minari_and_cache(self, paths):
        write_synthetic_minari("test/box-v0", LENGTHS, TERMINATED, obs_dim=3, action_dim=2)
        data = load_dataset("test/box-v0", expected_obs_dim=3)
        assert data.cache_path is not None and (data.cache_path / "meta.json").is_file()
        assert_equals_minari(data, "test/box-v0")
        again = load_dataset("test/box-v0")  # from the cache
        assert isinstance(again.steps["observation"], MemoryMappedTensor)
        assert_equals_minari(again, "test/box-v0")

    def test_without_cache_in_memory(self, paths):
        write_synthetic_minari("test/box-v0", [30, 20], obs_dim=2)
        data = load_dataset("test/box-v0", cache=False)
        assert data.cache_path is None and not (paths / "cache").exists()
        assert_equals_minari(data, "test/box-v0")

    def test_one_episode(self, paths):
        write_synthetic_minari("test/one-v0", [2000], [False], obs_dim=4, action_dim=1)
        data = load_dataset("test/one-v0")
        assert data.num_episodes == 1 and len(data) == 2000
        assert_equals_minari(data, "test/one-v0")

    def test_dict_observations(self, paths):
        write_synthetic_minari("test/maze-v0", [600, 400], [False, True], obs_dim=4, action_dim=2, goal_dim=2)
        data = load_dataset("test/maze-v0", expected_obs_dim=4)
        assert data.obs_dim == 4 and data.steps["desired_goal"].shape == (1000, 2)
        assert_equals_minari(data, "test/maze-v0", goal_keys=("achieved_goal", "desired_goal"))

    def test_by_path(self, paths):
        write_synthetic_minari("test/box-v0", [30, 20], obs_dim=2)
        data = load_dataset(str(paths / "minari" / "test" / "box-v0"))
        assert_equals_minari(data, "test/box-v0")

    def test_missing_dataset_fails_at_once(self, paths):
        t0 = time.monotonic()
        with pytest.raises(FileNotFoundError, match="cplan data make") as info:
            load_dataset("mujoco/hopper/medium-v0")
        assert time.monotonic() - t0 < 1.0
        assert "minari download mujoco/hopper/medium-v0" in str(info.value)

    def test_download_without_network_fails_fast(self, paths, monkeypatch):
        monkeypatch.setattr(_minari_io, "_REMOTE_PROBE", ("127.0.0.1", 9))  # a closed port: refused at once
        t0 = time.monotonic()
        with pytest.raises(FileNotFoundError, match="Cannot reach.*cplan data make hopper-medium"):
            load_dataset("mujoco/hopper/medium-v0", download=True)
        assert time.monotonic() - t0 < 3.0

    def test_cache_without_source(self, paths):
        write_synthetic_minari("test/box-v0", [30, 20], obs_dim=2)
        obs = load_dataset("test/box-v0").steps["observation"].clone()
        minari.delete_dataset("test/box-v0")
        with pytest.warns(UserWarning, match="unverified"):
            data = load_dataset("test/box-v0")
        assert torch.equal(data.steps["observation"], obs)
        with pytest.raises(FileNotFoundError, match="cplan data make"):
            load_dataset("test/box-v0", cache=False)

    def test_source_change_rebuilds_cache(self, paths):
        write_synthetic_minari("test/box-v0", [30, 20], obs_dim=2, seed=0)
        first = load_dataset("test/box-v0").steps["observation"].clone()
        minari.delete_dataset("test/box-v0")
        write_synthetic_minari("test/box-v0", [30, 20], obs_dim=2, seed=1)
        data = load_dataset("test/box-v0")
        assert not torch.equal(data.steps["observation"], first)
        assert_equals_minari(data, "test/box-v0")

    def test_wrong_obs_dim(self, paths):
        write_synthetic_minari("test/box-v0", [30, 20], obs_dim=3)
        with pytest.raises(ValueError, match=r"main_data.hdf5.*observations.*3.*expected 11"):
            load_dataset("test/box-v0", expected_obs_dim=11)
        load_dataset("test/box-v0")
        with pytest.raises(ValueError, match=r"'observation'.*3.*expected 11"):  # from the cache
            load_dataset("test/box-v0", expected_obs_dim=11)

    def test_corrupt_file_names_it_and_keeps_cache(self, paths):
        write_synthetic_minari("test/box-v0", [300, 200], obs_dim=3)
        good = load_dataset("test/box-v0")
        entry = good.cache_path
        before = sorted(p.name for p in entry.rglob("*"))
        h5 = _h5("test/box-v0")
        with open(h5, "r+b") as f:
            f.truncate(os.path.getsize(h5) // 3)
        with pytest.raises(ValueError, match="main_data.hdf5"):
            load_dataset("test/box-v0")
        assert sorted(p.name for p in entry.rglob("*")) == before  # nothing saved is damaged
        assert not list(entry.parent.glob(".tmp-*"))

    def test_garbage_file(self, paths):
        write_synthetic_minari("test/box-v0", [30, 20], obs_dim=3)
        with open(_h5("test/box-v0"), "wb") as f:
            f.write(b"not an hdf5 file at all")
        with pytest.raises(ValueError, match="corrupt or truncated"):
            load_dataset("test/box-v0")

    def test_missing_key_is_named(self, paths):
        write_synthetic_minari("test/box-v0", [30, 20], obs_dim=3)
        with h5py.File(_h5("test/box-v0"), "a") as f:
            del f["episode_1/rewards"]
        with pytest.raises(ValueError, match="episode_1/rewards"):
            load_dataset("test/box-v0")

    def test_metadata_claiming_more_episodes_names_the_files(self, paths):
        import json

        write_synthetic_minari("test/box-v0", [30, 20], obs_dim=3)
        meta_path = _h5("test/box-v0").with_name("metadata.json")
        meta = json.loads(meta_path.read_text())
        meta["total_episodes"] = 11
        meta_path.write_text(json.dumps(meta))
        with pytest.raises(
            ValueError,
            match=r"main_data.hdf5 has no readable key /episode_2, but .*metadata.json "
            r"claims total_episodes=11",
        ):
            load_dataset("test/box-v0")

    @pytest.mark.parametrize("key", ["observations", "actions", "rewards"])
    def test_non_finite_values_name_the_episode_and_key(self, paths, key):
        write_synthetic_minari("test/box-v0", [30, 20], obs_dim=3)
        with h5py.File(_h5("test/box-v0"), "a") as f:
            values = f[f"episode_1/{key}"][()]
            values[4] = np.nan
            del f[f"episode_1/{key}"]
            f[f"episode_1/{key}"] = values
        with pytest.raises(ValueError, match=rf"main_data.hdf5:/episode_1/{key}[/a-z]*: \d+ non-finite .* at step 4"):
            load_dataset("test/box-v0")

    def test_interrupted_conversion_leaves_nothing(self, paths, monkeypatch):
        write_synthetic_minari("test/box-v0", [300, 200], obs_dim=3)

        def interrupted(*args, **kwargs):
            raise KeyboardInterrupt

        monkeypatch.setattr(_cache.json, "dump", interrupted)  # after the tensors are written
        with pytest.raises(KeyboardInterrupt):
            load_dataset("test/box-v0")
        root = paths / "cache" / "test"
        assert not (root / "box-v0").exists()
        assert not list(root.glob(".tmp-*"))
        monkeypatch.undo()
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(paths / "minari"))
        monkeypatch.setenv("TORCHRL_CPLAN_CACHE", str(paths / "cache"))
        assert_equals_minari(load_dataset("test/box-v0"), "test/box-v0")

    def test_incomplete_entry_is_not_trusted(self, paths):
        write_synthetic_minari("test/box-v0", [30, 20], obs_dim=3)
        entry = load_dataset("test/box-v0").cache_path
        (entry / "meta.json").unlink()  # as if the metadata was never written
        data = load_dataset("test/box-v0")
        assert (entry / "meta.json").is_file()
        assert_equals_minari(data, "test/box-v0")
