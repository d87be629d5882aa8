import minari
import numpy as np
import pytest
import torch

from torchrl_cplan.data import Normalizer, load_dataset, make_transition_buffer, make_window_buffer, return_to_go
from torchrl_cplan.data._synthetic import write_synthetic_minari

LENGTHS = [1500, 4, 700, 1, 800]
TERMINATED = [True, False, True, False, False]
C, H = 3, 6


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("windows")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
        mp.setenv("TORCHRL_CPLAN_CACHE", str(root / "cache"))
        write_synthetic_minari("test/win-v0", LENGTHS, TERMINATED, obs_dim=3, action_dim=2)
        data = load_dataset("test/win-v0")
        episodes = list(minari.load_dataset("test/win-v0").iterate_episodes())
    return data, episodes


@pytest.fixture(scope="module")
def maze(tmp_path_factory):
    root = tmp_path_factory.mktemp("maze")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
        mp.setenv("TORCHRL_CPLAN_CACHE", str(root / "cache"))
        write_synthetic_minari("test/maze-v0", [300, 200], [False, True], obs_dim=4, goal_dim=2)
        return load_dataset("test/maze-v0")


def reference_window(states: np.ndarray, k: int):
    """Rows and mask by the documented convention, one row at a time. states: [T + 1, D]."""
    T = states.shape[0] - 1
    rows = [states[min(max(k + j, 0), T)] for j in range(-C, H)]
    mask = [0 <= k + j <= T for j in range(-C, H)]
    return np.stack(rows), np.array(mask)


def reference_rtg(episodes, gamma, truncation):
    """Discounted return-to-go with a plain Python loop, then min-max normalised over all steps."""
    out = []
    for ep in episodes:
        r = ep.rewards.astype(np.float64)
        T = len(r)
        tail_value = 0.0 if ep.terminations[-1] or truncation == "ignore" else r.mean() / (1 - gamma)
        g = np.zeros(T)
        future = tail_value  # value of s_T
        for k in reversed(range(T)):
            future = r[k] + gamma * future
            g[k] = future
        out.append(g)
    g = np.concatenate(out)
    return (g - g.min()) / (g.max() - g.min())


def windows_at(rb, k):
    """The window batch of the centres ``k`` (step rows), through the buffer's own sampler, storage, transform."""
    rows = rb.sampler.window_rows(torch.as_tensor(k))
    return rb.transform(rb.storage.get(rows))


class TestWindows:
    def test_rows_and_mask_at_episode_starts_and_ends(self, dataset):
        data, episodes = dataset
        norm = data.fit_normalizer("gaussian")
        rb = make_window_buffer(data, history_length=C, horizon=H, batch_size=8, normalizer=norm)
        starts = data.episodes["start"].tolist()
        for i, ep in enumerate(episodes):
            T = len(ep.rewards)
            for k in sorted({0, 1, C, T - H, T - 2, T - 1} & set(range(T))):
                batch = windows_at(rb, [starts[i] + k])
                rows, mask = reference_window(ep.observations, k)
                torch.testing.assert_close(batch["observation"][0], norm.normalize(torch.from_numpy(rows)))
                assert batch["mask"][0].tolist() == mask.tolist()

    def test_exact_padding_values(self, dataset):
        data, episodes = dataset
        rb = make_window_buffer(data, history_length=C, horizon=H, normalizer=Normalizer.identity(3))
        # episode 1 has T = 4 steps: the window at k = 1 is padded at both ends
        ep, start = episodes[1], int(data.episodes["start"][1])
        batch = windows_at(rb, [start + 1])
        s = torch.from_numpy(ep.observations)  # s_0 .. s_4
        expected = torch.stack([s[0], s[0], s[0], s[1], s[2], s[3], s[4], s[4], s[4]])
        assert torch.equal(batch["observation"][0], expected)
        assert batch["mask"][0].tolist() == [False, False, True, True, True, True, True, False, False]
        # episode 3 has T = 1: s_0 then s_1 (Minari's final observation) repeated
        ep, start = episodes[3], int(data.episodes["start"][3])
        batch = windows_at(rb, [start])
        s = torch.from_numpy(ep.observations)
        assert torch.equal(batch["observation"][0], torch.stack([s[0]] * 4 + [s[1]] * 5))
        assert batch["mask"][0].tolist() == [False] * 3 + [True, True] + [False] * 4

    def test_sampled_batches_follow_the_convention(self, dataset):
        data, episodes = dataset
        rb = make_window_buffer(
            data,
            history_length=C,
            horizon=H,
            batch_size=256,
            normalizer=Normalizer.identity(3),
            generator=torch.Generator().manual_seed(1),
        )
        batch, info = rb.sample(return_info=True)
        assert batch["observation"].shape == (256, C + H, 3) and batch["observation"].dtype == torch.float32
        assert batch["mask"].shape == (256, C + H) and batch["mask"].dtype == torch.bool
        assert batch["return_to_go"].shape == (256, 1)
        k = info["index"][:, C].contiguous()
        episode = torch.searchsorted(data.episodes["start"], k, right=True) - 1
        for b in range(0, 256, 16):
            i = int(episode[b])
            rows, mask = reference_window(episodes[i].observations, int(k[b] - data.episodes["start"][i]))
            assert torch.equal(batch["observation"][b], torch.from_numpy(rows))
            assert batch["mask"][b].tolist() == mask.tolist()

    def test_start_share_oversamples_episode_starts(self, dataset):
        data, episodes = dataset
        start_steps, batch_size = 10, 2000
        rb = make_window_buffer(
            data,
            history_length=C,
            horizon=H,
            batch_size=batch_size,
            normalizer=Normalizer.identity(3),
            generator=torch.Generator().manual_seed(2),
            start_steps=start_steps,
            start_share=0.25,
        )
        batch, info = rb.sample(return_info=True)
        k = info["index"][:, C].contiguous()
        episode = torch.searchsorted(data.episodes["start"], k, right=True) - 1
        step = k - data.episodes["start"][episode]
        # the first round(B * share) centres are episode starts, uniform over every episode's first 10 steps
        assert bool((step[:500] < start_steps).all())
        early = [min(length, start_steps) for length in LENGTHS]  # 10, 4, 10, 1, 10 start rows
        counts = torch.bincount(episode[:500], minlength=len(LENGTHS)).double()
        expected = 500 * torch.tensor(early, dtype=torch.double) / sum(early)
        assert bool(((counts - expected).abs() < 4 * expected.sqrt() + 1).all()), (counts, expected)
        # the rest stay uniform over all steps: starts at about their share of the data (35 of 3005 rows)
        assert int((step[500:] < start_steps).sum()) < 1500 * 4 * 35 / 3005
        # and each window still follows the convention (a start pads its history with s_0)
        for b in range(0, 500, 50):
            rows, mask = reference_window(episodes[int(episode[b])].observations, int(step[b]))
            assert torch.equal(batch["observation"][b], torch.from_numpy(rows))
            assert batch["mask"][b].tolist() == mask.tolist()

    @pytest.mark.parametrize("start_steps, start_share", [(0, 0.5), (10, 0.0), (10, 1.5), (-1, 0.0)])
    def test_start_share_rejects_bad_values(self, dataset, start_steps, start_share):
        with pytest.raises(ValueError, match="start_share"):
            make_window_buffer(dataset[0], start_steps=start_steps, start_share=start_share)

    @pytest.mark.parametrize("truncation", ["bootstrap", "ignore"])
    def test_return_to_go_against_loop(self, dataset, truncation):
        data, episodes = dataset
        gamma = 0.97
        rtg, stats = return_to_go(data, gamma=gamma, truncation=truncation)
        expected = reference_rtg(episodes, gamma, truncation)
        np.testing.assert_allclose(rtg[:, 0].numpy(), expected, atol=1e-6)
        assert stats["gamma"] == gamma and stats["truncation"] == truncation and stats["max"] > stats["min"]
        rb = make_window_buffer(data, history_length=C, horizon=H, gamma=gamma, truncation=truncation)
        assert rb.return_stats == stats == data.stats["return_to_go"]
        k = torch.tensor([0, 1499, 1500, 2500, 3004])
        torch.testing.assert_close(windows_at(rb, k)["return_to_go"], rtg[k])

    def test_truncation_options_differ_only_on_truncated_episodes(self, dataset):
        data, _ = dataset
        a, sa = return_to_go(data, truncation="bootstrap")
        b, sb = return_to_go(data, truncation="ignore")
        raw_a = a[:, 0].double() * (sa["max"] - sa["min"]) + sa["min"]
        raw_b = b[:, 0].double() * (sb["max"] - sb["min"]) + sb["min"]
        terminated_rows = torch.repeat_interleave(data.episodes["terminated"], data.episodes["length"])
        torch.testing.assert_close(raw_a[terminated_rows], raw_b[terminated_rows], atol=1e-4, rtol=0)
        assert not torch.allclose(raw_a[~terminated_rows], raw_b[~terminated_rows], atol=1e-4)
        with pytest.raises(ValueError, match="truncation"):
            return_to_go(data, truncation="drop")
        with pytest.raises(ValueError, match="truncation='ignore'"):
            return_to_go(data, gamma=1.0)  # the bootstrapped tail diverges
        with pytest.raises(ValueError, match="gamma"):
            return_to_go(data, gamma=1.5)

    def test_undiscounted_return_to_go_is_the_suffix_sum(self, dataset):
        """gamma = 1 with truncation "ignore": G_k = r_k + ... + r_{T-1}, so G_0 is the episode's return."""
        data, episodes = dataset
        rtg, stats = return_to_go(data, gamma=1.0, truncation="ignore")
        raw = rtg[:, 0].double() * (stats["max"] - stats["min"]) + stats["min"]
        expected = np.concatenate([np.cumsum(ep.rewards[::-1].astype(np.float64))[::-1] for ep in episodes])
        np.testing.assert_allclose(raw.numpy(), expected, rtol=1e-6, atol=1e-4)
        starts = data.episodes["start"]
        np.testing.assert_allclose(raw[starts].numpy(), [ep.rewards.sum() for ep in episodes], rtol=1e-6)

    def test_seeded_sampling_is_reproducible(self, dataset):
        data, _ = dataset

        def draw(seed):
            rb = make_window_buffer(
                data, history_length=C, horizon=H, batch_size=64, generator=torch.Generator().manual_seed(seed)
            )
            return [rb.sample() for _ in range(3)]

        first, again, other = draw(0), draw(0), draw(1)
        for x, y in zip(first, again):
            assert (x == y).all()
        assert not (first[0]["observation"] == other[0]["observation"]).all()

    def test_device_and_default_normalizer(self, dataset):
        data, _ = dataset
        rb = make_window_buffer(data, history_length=C, horizon=H, batch_size=4, device="cpu")
        assert rb.sample().device == torch.device("cpu")
        assert rb.normalizer.method == "gaussian"
        with pytest.raises(ValueError, match="size 5"):
            make_window_buffer(data, normalizer=Normalizer.identity(5))

    def test_checkpoint_windows_are_the_teachers(self, dataset):
        """The checkpoint's C, H, return-to-go and normalizer, not the defaults."""
        data, _ = dataset
        norm = data.fit_normalizer("minmax")
        ckpt = {
            "model": {"history_length": C, "horizon": H},
            "return_stats": {"gamma": 1.0, "truncation": "ignore"},
            "normalizer": norm.state_dict(),
        }
        got = data.checkpoint_windows(ckpt, batch_size=16, generator=torch.Generator().manual_seed(3)).sample()
        want = make_window_buffer(
            data,
            history_length=C,
            horizon=H,
            batch_size=16,
            gamma=1.0,
            truncation="ignore",
            normalizer=norm,
            generator=torch.Generator().manual_seed(3),
        ).sample()
        assert got["observation"].shape == (16, C + H, 3)
        assert (got == want).all()
        default = make_window_buffer(
            data, history_length=C, horizon=H, batch_size=16, generator=torch.Generator().manual_seed(3)
        ).sample()
        assert not torch.allclose(got["return_to_go"], default["return_to_go"])
        with pytest.raises(KeyError, match="normalizer"):
            data.checkpoint_windows({k: v for k, v in ckpt.items() if k != "normalizer"}, batch_size=4)

    def test_dict_observation_current_keys(self, maze):
        rb = make_window_buffer(
            maze,
            history_length=C,
            horizon=H,
            batch_size=32,
            current_keys=("desired_goal",),
            generator=torch.Generator().manual_seed(0),
        )
        batch, info = rb.sample(return_info=True)
        assert batch["observation"].shape == (32, C + H, 4)
        assert torch.equal(batch["desired_goal"], maze.steps["desired_goal"][info["index"][:, C]])


class TestTransitions:
    def test_pairs_from_the_same_data(self, dataset):
        data, _ = dataset
        norm = data.fit_normalizer("minmax")
        rb = make_transition_buffer(data, batch_size=128, normalizer=norm, generator=torch.Generator().manual_seed(0))
        batch, info = rb.sample(return_info=True)
        k = info["index"]
        torch.testing.assert_close(batch["observation"], norm.normalize(data.steps["observation"][k]))
        torch.testing.assert_close(batch["next", "observation"], norm.normalize(data.steps["next", "observation"][k]))
        assert torch.equal(batch["action"], data.steps["action"][k])
        rb2 = make_transition_buffer(data, batch_size=128, normalizer=norm, generator=torch.Generator().manual_seed(0))
        assert (rb2.sample() == batch).all()
