"""medium-replay: a tiny real TorchRL SAC run and the transition-to-episode split."""

import minari
import numpy as np
import torch
from tensordict import TensorDict

from torchrl_cplan.data.generation import make_dataset
from torchrl_cplan.data.generation.replay import SACReplayConfig, episodes_from_transitions

TINY = SACReplayConfig(
    hidden=32, batch_size=32, init_random_frames=200, frames_per_batch=100, eval_every=200, eval_episodes=1
)


def test_split_into_episodes():
    n = 7
    done = torch.tensor([0, 0, 1, 0, 1, 0, 0], dtype=torch.bool)[:, None]
    terminated = torch.tensor([0, 0, 1, 0, 0, 0, 0], dtype=torch.bool)[:, None]
    obs = torch.arange(n, dtype=torch.float32)[:, None]
    data = TensorDict(
        {
            "observation": obs,
            "action": torch.zeros(n, 1),
            "next": {
                "observation": obs + 0.5,
                "reward": torch.ones(n, 1),
                "done": done,
                "terminated": terminated,
                "truncated": done & ~terminated,
            },
        },
        [n],
    )
    episodes = episodes_from_transitions(data)
    assert [len(e.rewards) for e in episodes] == [3, 2, 2]
    np.testing.assert_array_equal(episodes[0].observations[:, 0], [0, 1, 2, 2.5])
    assert episodes[0].terminations[-1] and not episodes[0].truncations[-1]
    assert episodes[1].truncations[-1] and not episodes[1].terminations[-1]
    assert episodes[2].truncations[-1]  # cut by the end of the run


def test_medium_replay_tiny_run(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    make_dataset("hopper-medium-replay", steps=400, seed=0, target_score=1e6, config=TINY)
    ds = minari.load_dataset("cplan/hopper/medium-replay-v0")
    assert ds.total_steps == 400 and ds.total_episodes >= 2 and ds.observation_space.shape == (11,)
    sac = ds.storage.metadata["cplan"]["sac"]
    assert sac["env_steps"] == 400 and not sac["reached_target"] and sac["gradient_steps"] > 0
    assert [e[0] for e in sac["evaluations"]] == [200, 400] and np.isfinite(sac["final_eval_score"])


def test_sac_run_resumes_from_its_checkpoint(tmp_path, monkeypatch):
    from torchrl_cplan.data.generation import replay

    checkpoint = tmp_path / "sac.pt"
    calls = {"n": 0}
    real_evaluate = replay._evaluate

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real_evaluate(*args, **kwargs)

    monkeypatch.setattr(replay, "_evaluate", interrupted)
    try:
        replay.run_sac_until("Hopper-v5", 1e9, 600, seed=0, config=TINY, checkpoint_path=checkpoint)
    except KeyboardInterrupt:
        pass
    saved = torch.load(checkpoint, weights_only=False)
    assert saved["frames"] == 200 and len(saved["evaluations"]) == 1
    monkeypatch.setattr(replay, "_evaluate", real_evaluate)
    data, info = replay.run_sac_until("Hopper-v5", 1e9, 600, seed=0, config=TINY, checkpoint_path=checkpoint)
    assert info["env_steps"] == 600 and info["resumes"] == 1 and data.shape == (600,)
    assert [e[0] for e in info["evaluations"]] == [200, 400, 600]
    torch.testing.assert_close(data["observation"][:200], saved["transitions"]["observation"])
    assert bool(data["next", "truncated"][199]) and bool(data["next", "done"][199])  # the cut episode ends there
