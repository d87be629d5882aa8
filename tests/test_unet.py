import pytest
import torch

from torchrl_cplan import InverseDynamics, TemporalUnet
from torchrl_cplan.modules import ReturnEmbedding


class TestTemporalUnet:
    @pytest.mark.parametrize("length", [1, 7, 9, 24, 40, 41])
    def test_any_length(self, length):
        net = TemporalUnet(obs_dim=5, dim=8, dim_mults=(1, 2, 4))
        out = net(torch.randn(2, length, 5), torch.zeros(2), return_to_go=torch.rand(2, 1))
        assert out.shape == (2, length, 5)

    def test_batch_shapes(self):
        net = TemporalUnet(obs_dim=3, dim=8, dim_mults=(1, 2))
        x = torch.randn(2, 3, 16, 3)
        out = net(x, torch.zeros(2, 3), return_to_go=torch.rand(2, 3, 1), drop_mask=torch.zeros(2, 3, dtype=torch.bool))
        assert out.shape == x.shape
        # Batched evaluation equals the per-sample one (no mixing across the batch).
        single = net(x[1, 2][None], torch.zeros(1), return_to_go=torch.full((1, 1), 0.3))
        again = net(x, torch.zeros(2, 3), return_to_go=torch.full((2, 3, 1), 0.3))[1, 2]
        torch.testing.assert_close(single[0], again, rtol=1e-5, atol=1e-5)

    def test_paper_sizes(self):
        dd = TemporalUnet(obs_dim=11, dim=128, dim_mults=(1, 4, 8))
        diffuser = TemporalUnet(obs_dim=11, dim=32, dim_mults=(1, 2, 4, 8))
        n_dd = sum(p.numel() for p in dd.parameters())
        n_diffuser = sum(p.numel() for p in diffuser.parameters())
        assert n_dd > 10 * n_diffuser > 0

    def test_dropped_condition_is_the_null_condition(self):
        net = TemporalUnet(obs_dim=3, dim=8, dim_mults=(1, 2))
        x, c = torch.randn(2, 8, 3), torch.zeros(2)
        dropped = net(x, c, return_to_go=torch.rand(2, 1), drop_mask=torch.ones(2, dtype=torch.bool))
        torch.testing.assert_close(dropped, net(x, c, return_to_go=None))
        kept = net(x, c, return_to_go=torch.ones(2, 1), drop_mask=torch.zeros(2, dtype=torch.bool))
        assert not torch.allclose(kept, dropped)

    def test_bad_shapes(self):
        net = TemporalUnet(obs_dim=3, dim=8, dim_mults=(1, 2))
        with pytest.raises(ValueError, match="x must have shape"):
            net(torch.randn(2, 8, 4), torch.zeros(2))
        with pytest.raises(ValueError, match="c_noise"):
            net(torch.randn(2, 8, 3), torch.zeros(3))
        with pytest.raises(ValueError, match="return_to_go"):
            net(torch.randn(2, 8, 3), torch.zeros(2), return_to_go=torch.rand(2))
        with pytest.raises(ValueError, match="guidance"):
            net(torch.randn(2, 8, 3), torch.zeros(2), guidance_scale=torch.ones(2))
        with pytest.raises(ValueError, match="multiple of 8"):
            TemporalUnet(obs_dim=3, dim=12)

    def test_with_guidance_zero_initialised(self):
        net = TemporalUnet(obs_dim=3, dim=8, dim_mults=(1, 2))
        student = net.with_guidance()
        assert student.guidance_conditioned and not net.guidance_conditioned
        x, c, R = torch.randn(2, 8, 3), torch.zeros(2), torch.rand(2, 1)
        torch.testing.assert_close(
            student(x, c, return_to_go=R, guidance_scale=torch.rand(2) * 5), net(x, c, return_to_go=R)
        )
        # The zero-initialised projection still receives gradients, so w can be learned.
        student(x, c, return_to_go=R, guidance_scale=torch.rand(2)).sum().backward()
        assert student.guidance_embedding[-1].weight.grad.abs().sum() > 0


class TestReturnEmbedding:
    def test_null_condition_is_zero(self):
        emb = ReturnEmbedding(8)
        out = emb(torch.rand(4, 1), torch.tensor([True, False, True, False]), (4,))
        assert bool((out[[0, 2]] == 0).all()) and bool((out[[1, 3]] != 0).any())
        assert bool((emb(None, None, (3,)) == 0).all())


class TestInverseDynamics:
    def test_bounds(self):
        low, high = torch.tensor([-2.0, 0.0]), torch.tensor([1.0, 0.5])
        h = InverseDynamics(obs_dim=4, action_dim=2, action_low=low, action_high=high)
        for p in h.parameters():
            p.data.normal_(0, 10)
        a = h(torch.randn(1000, 4), torch.randn(1000, 4))
        assert a.shape == (1000, 2)
        assert bool((a >= low).all() and (a <= high).all())
        assert a[:, 0].min() < -1.5 and a[:, 1].max() > 0.4  # the whole range is reachable

    def test_bad_shapes(self):
        h = InverseDynamics(obs_dim=4, action_dim=2)
        with pytest.raises(ValueError, match="next_observation"):
            h(torch.randn(3, 4), torch.randn(3, 5))
        with pytest.raises(ValueError, match="same shape"):
            h(torch.randn(3, 4), torch.randn(2, 4))
        with pytest.raises(ValueError, match="action_low < action_high"):
            InverseDynamics(obs_dim=4, action_dim=2, action_low=1.0, action_high=-1.0)
