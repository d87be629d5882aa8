"""Behavior policies, locomotion generation and the atomic Minari writer (tiny step counts, temporary roots)."""

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest
from minari.data_collector.episode_buffer import EpisodeBuffer

from torchrl_cplan.data.generation import (
    PolicyFileError,
    load_behavior_policy,
    locomotion,
    make_dataset,
    resolve_policies_dir,
)
from torchrl_cplan.data.generation._minari import AtomicDatasetWriter, remove_stale_staging
from torchrl_cplan.data.generation.locomotion import rollout_episodes

POLICIES = Path(__file__).resolve().parents[1].parent / "shared" / "behavior_policies"
needs_policies = pytest.mark.skipif(
    not (POLICIES / "manifest.json").is_file(),
    reason=f"behavior policies not found at {POLICIES} (../shared/behavior_policies)",
)


@pytest.fixture
def root(tmp_path, monkeypatch):
    path = tmp_path / "datasets"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(path))
    return path


def _copy_policies(tmp_path, files):
    dst = tmp_path / "policies"
    dst.mkdir()
    shutil.copy(POLICIES / "manifest.json", dst)
    for f in files:
        shutil.copy(POLICIES / f, dst)
    return dst


@needs_policies
class TestBehaviorPolicy:
    def test_load_and_forward(self):
        policy = load_behavior_policy("tqc_Hopper.npz", POLICIES)
        assert (policy.env_id, policy.family, policy.obs_dim, policy.action_dim) == ("Hopper-v5", "squashed", 11, 3)
        obs = np.random.default_rng(0).standard_normal((5, 11))
        det = policy.act(obs)
        assert det.shape == (5, 3) and det.dtype == np.float32 and np.all(np.abs(det) <= 1)
        np.testing.assert_array_equal(policy.act(obs, noise=np.zeros((5, 3))), det)
        assert not np.allclose(policy.act(obs, noise=np.ones((5, 3))), det)

    def test_time_feature_and_gaussian(self):
        policy = load_behavior_policy("ppo_Walker2d.npz", POLICIES)
        assert policy.time_feature and policy.obs_dim == 17 and policy.activation == "tanh"
        obs = np.zeros((2, 17))
        assert not np.allclose(policy.act(obs, t=np.array([0, 900])), policy.act(obs, t=np.array([500, 500])))

    def test_expert_scores_on_hopper(self):
        # the tqc forward must walk: manifest says ~3394 sampled, 3013 deterministic
        policy = load_behavior_policy("tqc_Hopper.npz", POLICIES)
        env = gym.make("Hopper-v5")
        episodes = list(rollout_episodes(env, 1000, seed=0, policy=policy))
        assert sum(episodes[0].rewards) > 1000

    def test_sha256_mismatch_names_file(self, tmp_path):
        directory = _copy_policies(tmp_path, ["sac_Hopper.npz"])
        path = directory / "sac_Hopper.npz"
        path.chmod(0o644)
        data = path.read_bytes()
        path.write_bytes(data[:-1] + bytes([data[-1] ^ 0xFF]))
        with pytest.raises(PolicyFileError, match="sha256 mismatch.*sac_Hopper.npz"):
            load_behavior_policy("sac_Hopper.npz", directory)

    def test_missing_file_and_directory(self, tmp_path, monkeypatch):
        directory = _copy_policies(tmp_path, [])
        with pytest.raises(PolicyFileError, match="missing.*tqc_Hopper.npz"):
            load_behavior_policy("tqc_Hopper.npz", directory)
        with pytest.raises(PolicyFileError, match="not listed"):
            load_behavior_policy("nope.npz", directory)
        monkeypatch.delenv("TORCHRL_CPLAN_POLICIES", raising=False)
        with pytest.raises(PolicyFileError, match="TORCHRL_CPLAN_POLICIES"):
            resolve_policies_dir(None)
        with pytest.raises(PolicyFileError, match="manifest"):
            resolve_policies_dir(tmp_path / "empty")

    def test_env_var(self, monkeypatch):
        monkeypatch.setenv("TORCHRL_CPLAN_POLICIES", str(POLICIES))
        assert load_behavior_policy("sac_Hopper.npz").file == "sac_Hopper.npz"

    def test_observation_size_mismatch(self):
        policy = load_behavior_policy("sac_Hopper.npz", POLICIES)
        with pytest.raises(PolicyFileError, match="sac_Hopper.npz.*size 11.*17"):
            rollout_episodes(gym.make("Walker2d-v5"), 10, 0, policy).__next__()


class TestLocomotion:
    def test_random_dataset(self, root):
        make_dataset("hopper-random", steps=300, seed=3)
        ds = minari.load_dataset("cplan/hopper/random-v0")
        assert ds.total_steps == 300 and ds.total_episodes >= 2
        assert ds.observation_space.shape == (11,) and ds.action_space.shape == (3,)
        ep = ds[0]
        assert ep.observations.shape == (len(ep.rewards) + 1, 11) and ep.actions.dtype == np.float32
        meta = ds.storage.metadata["cplan"]
        assert meta["seed"] == 3 and meta["recipe"] == "hopper-random" and meta["generator_version"]
        assert ds.storage.metadata["ref_max_score"] == 3234.3
        assert ds[ds.total_episodes - 1].truncations[-1]

    @needs_policies
    def test_medium_expert_metadata(self, root):
        make_dataset("walker2d-medium-expert", steps=600, policies_dir=POLICIES)
        ds = minari.load_dataset("cplan/walker2d/medium-expert-v0")
        assert ds.total_steps == 600 and ds.total_episodes >= 2
        parts = ds.storage.metadata["cplan"]["parts"]
        assert [p["policy_file"] for p in parts] == ["trpo_Walker2d.npz", "tqc_Walker2d.npz"]
        assert parts[0]["policy_sha256"] == load_behavior_policy("trpo_Walker2d.npz", POLICIES).sha256
        assert [p["steps"] for p in parts] == [300, 300] and parts[1]["episodes"][0] == parts[0]["episodes"][1]
        assert "not the D4RL files" in ds.storage.metadata["description"]

    @needs_policies
    def test_reproducible(self, tmp_path):
        def arrays(sub, seed):
            make_dataset("hopper-medium", steps=400, seed=seed, policies_dir=POLICIES, root=tmp_path / sub)
            ds = minari.dataset.minari_dataset.MinariDataset(tmp_path / sub / "cplan/hopper/medium-v0/data")
            return np.concatenate([e.observations.ravel() for e in ds] + [e.actions.ravel() for e in ds])

        a, b, c = arrays("a", 0), arrays("b", 0), arrays("c", 1)
        np.testing.assert_array_equal(a, b)
        assert a.shape != c.shape or not np.array_equal(a, c)

    def test_unknown_name(self, root):
        with pytest.raises(KeyError, match="unknown dataset 'hopper-amateur'"):
            make_dataset("hopper-amateur", steps=10)


class TestAtomicWriting:
    @staticmethod
    def _interrupt_after_first_episode(monkeypatch):
        real = locomotion.rollout_episodes

        def broken(*args, **kwargs):
            gen = real(*args, **kwargs)
            yield next(gen)
            raise KeyboardInterrupt("interrupted mid-way")

        monkeypatch.setattr(locomotion, "rollout_episodes", broken)

    def test_interrupted_run_leaves_nothing(self, root, monkeypatch):
        self._interrupt_after_first_episode(monkeypatch)
        with pytest.raises(KeyboardInterrupt):
            make_dataset("hopper-random", steps=2000)
        assert list(root.iterdir()) == []
        assert minari.list_local_datasets() == {}

    def test_existing_dataset_kept(self, root, monkeypatch):
        make_dataset("hopper-random", steps=200, seed=0)
        with pytest.raises(FileExistsError, match="--overwrite"):
            make_dataset("hopper-random", steps=200, seed=1)
        self._interrupt_after_first_episode(monkeypatch)
        with pytest.raises(KeyboardInterrupt):
            make_dataset("hopper-random", steps=2000, seed=2, overwrite=True)
        ds = minari.load_dataset("cplan/hopper/random-v0")
        assert ds.storage.metadata["cplan"]["seed"] == 0 and ds.total_steps == 200
        assert [p.name for p in root.iterdir()] == ["cplan"]

    def test_overwrite_replaces(self, root):
        make_dataset("hopper-random", steps=200, seed=0)
        make_dataset("hopper-random", steps=250, seed=5, overwrite=True)
        ds = minari.load_dataset("cplan/hopper/random-v0")
        assert ds.storage.metadata["cplan"]["seed"] == 5 and ds.total_steps == 250


class TestStaleStaging:
    """A writer killed outright leaves its staging folder; the next writer removes it once its process is gone."""

    @staticmethod
    def _dead_pid():
        proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
        return int(proc.stdout)

    @staticmethod
    def _staging(root, name, **owner):
        path = root / f".cplan-staging-{name}"
        (path / "demo" / "pendulum-v0" / "data").mkdir(parents=True)
        if owner:
            owner = {"host": socket.gethostname(), "dataset_id": "demo/pendulum-v0", **owner}
            (path / "owner.json").write_text(json.dumps(owner))
        return path

    @staticmethod
    def _write(root):
        env = gym.make("Pendulum-v1")
        with AtomicDatasetWriter("demo/other-v0", env.observation_space, env.action_space, env.spec, root=root) as w:
            w.add_episode(
                EpisodeBuffer(
                    observations=np.zeros((2, 3)),
                    actions=np.zeros((1, 1), "f"),
                    rewards=[0.0],
                    terminations=[False],
                    truncations=[True],
                )
            )

    def test_dead_owner_removed_others_kept(self, tmp_path):
        dead = self._staging(tmp_path, "dead", pid=self._dead_pid())
        live = self._staging(tmp_path, "live", pid=os.getpid())
        remote = self._staging(tmp_path, "remote", pid=self._dead_pid(), host="not-" + socket.gethostname())
        unowned = self._staging(tmp_path, "unowned")
        self._write(tmp_path)  # the next writer sweeps on entry, and leaves no staging folder of its own
        assert not dead.exists()
        assert live.exists() and remote.exists() and unowned.exists()
        assert sorted(p.name for p in tmp_path.glob(".cplan-staging-*")) == [
            ".cplan-staging-live",
            ".cplan-staging-remote",
            ".cplan-staging-unowned",
        ]
        assert (tmp_path / "demo" / "other-v0" / "data" / "metadata.json").is_file()

    def test_dataset_moved_aside_is_put_back(self, tmp_path):
        staging = self._staging(tmp_path, "killed", pid=self._dead_pid())
        (staging / ".replaced" / "data").mkdir(parents=True)  # killed between the two renames of an overwrite
        (staging / ".replaced" / "data" / "main_data.hdf5").write_bytes(b"old dataset")
        assert remove_stale_staging(tmp_path) == [staging]
        restored = tmp_path / "demo" / "pendulum-v0" / "data" / "main_data.hdf5"
        assert restored.read_bytes() == b"old dataset" and not staging.exists()

    def test_moved_aside_kept_when_its_place_is_taken(self, tmp_path):
        staging = self._staging(tmp_path, "killed", pid=self._dead_pid())
        (staging / ".replaced").mkdir()
        (tmp_path / "demo" / "pendulum-v0").mkdir(parents=True)
        assert remove_stale_staging(tmp_path) == []
        assert (staging / ".replaced").is_dir()

    def test_missing_root(self, tmp_path):
        assert remove_stale_staging(tmp_path / "absent") == []
