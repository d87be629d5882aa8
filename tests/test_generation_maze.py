"""PointMaze waypoint controller, evaluation protocol and continuing-stream datasets."""

import minari
import numpy as np
import pytest

from torchrl_cplan.data.generation import make_dataset
from torchrl_cplan.data.generation.maze import WaypointController, evaluate_maze_policy, make_maze_env, stream_episodes


@pytest.fixture
def root(tmp_path, monkeypatch):
    path = tmp_path / "datasets"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(path))
    return path


class TestWaypointController:
    def test_bfs_path_in_umaze(self):
        controller = WaypointController(make_maze_env("umaze").unwrapped.maze)
        nxt = controller.next_cells((3, 1))  # bottom-left cell; the U goes round through column 3
        path, cell = [(1, 1)], (1, 1)
        while cell != (3, 1):
            cell = nxt[cell]
            path.append(cell)
        assert path == [(1, 1), (1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]
        assert (2, 1) not in nxt  # a wall

    def test_reaches_goals_with_noise(self):
        stats = {}
        for _ in stream_episodes("umaze", 3000, seed=0, noise_std=0.5, max_segment_steps=300, stats=stats):
            pass
        assert stats["goals_reached"] >= 20 and stats["segments_timed_out"] == 0
        assert max(stats["steps_per_goal"]) < 300

    def test_evaluation_protocol(self):
        controller = evaluate_maze_policy("umaze", "controller", n_episodes=3)
        random = evaluate_maze_policy("umaze", "random", n_episodes=3)
        assert controller["success_rate"] == 1.0 and controller["episode_length"] == 300
        assert controller["mean_return"] > 150 > random["mean_return"]
        with pytest.raises(KeyError, match="unknown maze 'tiny'"):
            make_maze_env("tiny")


class TestMazeDataset:
    def test_dict_dataset(self, root):
        make_dataset("pointmaze-umaze", steps=1500, seed=1)
        ds = minari.load_dataset("cplan/pointmaze/umaze-v0")
        assert ds.total_steps == 1500 and ds.total_episodes >= 2
        assert set(ds.observation_space.spaces) == {"observation", "achieved_goal", "desired_goal"}
        for ep in list(ds)[:-1]:  # one goal per episode, reached on its last step
            goal = ep.observations["desired_goal"]
            assert np.all(goal == goal[0]) and ep.rewards[-1] == 1.0 and ep.truncations[-1]
            assert not ep.terminations.any()
        first, second = ds[0], ds[1]
        np.testing.assert_array_equal(first.observations["observation"][-1], second.observations["observation"][0])
        assert not np.array_equal(first.observations["desired_goal"][-1], second.observations["desired_goal"][0])
        meta = ds.storage.metadata
        assert meta["cplan"]["stream"]["success_rate"] == 1.0 and meta["ref_max_score"] > meta["ref_min_score"]
        assert meta["cplan"]["seed"] == 1

    def test_reproducible(self, tmp_path):
        def actions(sub):
            make_dataset("pointmaze-umaze", steps=500, seed=4, root=tmp_path / sub)
            ds = minari.dataset.minari_dataset.MinariDataset(tmp_path / sub / "cplan/pointmaze/umaze-v0/data")
            return np.concatenate([e.actions for e in ds])

        np.testing.assert_array_equal(actions("a"), actions("b"))


def test_building_mazes_leaves_no_file(tmp_path, monkeypatch):
    """Gymnasium-Robotics writes each maze's XML into the temp folder and keeps it; the package's builders don't."""
    import tempfile

    import gymnasium as gym

    from torchrl_cplan.envs import make_gym_env

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # this test's own temp folder: only its files count
    gym.make("PointMaze_UMaze-v3").close()
    leaked = list(tmp_path.glob("ant_maze*.xml"))
    assert len(leaked) == 1  # the library's behaviour, which the package works around
    leaked[0].unlink()
    make_maze_env("umaze").close()
    make_maze_env("medium", stream=True).close()
    env = make_gym_env("PointMaze_UMaze-v3", {"continuing_task": True}, 300, "cpu")
    env.rollout(3)
    env.close()
    assert list(tmp_path.iterdir()) == []
    assert tempfile.tempdir == str(tmp_path)  # restored after each build
