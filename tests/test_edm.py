import math

import pytest
import torch

from torchrl_cplan import ConsistencyPrecond, EDMPrecond, TemporalUnet, karras_sigmas

SD = 0.5
SIGMAS = [0.002, 0.01, 0.3, 0.5, 1.0, 7.5, 80.0]


def small_net(obs_dim=3, **kwargs):
    return TemporalUnet(obs_dim=obs_dim, dim=8, dim_mults=(1, 2), **kwargs)


class TestKarrasSigmas:
    def test_endpoints_and_order(self):
        t = karras_sigmas(40)
        assert t.shape == (40,) and t.dtype == torch.float64
        assert t[0].item() == 0.002 and t[-1].item() == 80.0
        assert bool((t[1:] > t[:-1]).all())

    @pytest.mark.parametrize("n,rho", [(2, 7.0), (18, 7.0), (40, 3.0)])
    def test_values_against_eq2(self, n, rho):
        eps, T = 0.002, 80.0
        t = karras_sigmas(n, eps, T, rho)
        for i in range(1, n + 1):
            expected = (eps ** (1 / rho) + (i - 1) / (n - 1) * (T ** (1 / rho) - eps ** (1 / rho))) ** rho
            assert math.isclose(t[i - 1].item(), expected, rel_tol=1e-12)

    @pytest.mark.parametrize(
        "kwargs",
        [
            dict(num_scales=1),
            dict(num_scales=10, sigma_min=0.0),
            dict(num_scales=10, sigma_min=5.0, sigma_max=1.0),
            dict(num_scales=10, rho=0.0),
        ],
    )
    def test_bad_arguments(self, kwargs):
        with pytest.raises(ValueError):
            karras_sigmas(**kwargs)


class TestEDMPrecond:
    @pytest.mark.parametrize("sigma", SIGMAS)
    def test_scalings_closed_form(self, sigma):
        D = EDMPrecond(small_net(), sigma_data=SD)
        c_skip, c_out, c_in, c_noise = D.get_scalings(torch.tensor(sigma, dtype=torch.float64))
        assert math.isclose(c_skip.item(), SD**2 / (sigma**2 + SD**2), rel_tol=1e-12)
        assert math.isclose(c_out.item(), sigma * SD / math.sqrt(sigma**2 + SD**2), rel_tol=1e-12)
        assert math.isclose(c_in.item(), 1 / math.sqrt(sigma**2 + SD**2), rel_tol=1e-12)
        assert math.isclose(c_noise.item(), math.log(sigma) / 4, rel_tol=1e-12)
        assert math.isclose(
            D.loss_weight(torch.tensor(sigma)).item(), (sigma**2 + SD**2) / (sigma * SD) ** 2, rel_tol=1e-5
        )

    def test_forward_is_the_preconditioned_network(self):
        net = small_net()
        D = EDMPrecond(net, sigma_data=SD)
        x, sigma, R = torch.randn(4, 12, 3), torch.tensor([0.1, 1.0, 3.0, 50.0]), torch.rand(4, 1)
        c_skip, c_out, c_in, c_noise = D.get_scalings(sigma)
        expected = c_skip[:, None, None] * x + c_out[:, None, None] * net(
            c_in[:, None, None] * x, c_noise, return_to_go=R
        )
        torch.testing.assert_close(D(x, sigma, return_to_go=R), expected)

    def test_bad_inputs(self):
        D = EDMPrecond(small_net())
        x = torch.randn(2, 12, 3)
        with pytest.raises(ValueError, match="x must have shape"):
            D(torch.randn(2, 12, 4), 1.0)
        with pytest.raises(ValueError, match="sigma"):
            D(x, torch.tensor([1.0, 0.0]))
        with pytest.raises(ValueError, match="sigma"):
            D(x, -1.0)
        with pytest.raises(ValueError, match="batch shape"):
            D(x, torch.ones(3))
        with pytest.raises(ValueError, match="return_to_go"):
            D(x, 1.0, return_to_go=torch.rand(2, 2))


class TestConsistencyPrecond:
    @pytest.mark.parametrize("t", SIGMAS)
    def test_scalings_closed_form(self, t):
        eps = 0.002
        f = ConsistencyPrecond(small_net(guidance_conditioned=True), sigma_data=SD, sigma_min=eps)
        c_skip, c_out, c_in, c_noise = f.get_scalings(torch.tensor(t, dtype=torch.float64))
        assert math.isclose(c_skip.item(), SD**2 / ((t - eps) ** 2 + SD**2), rel_tol=1e-12)
        assert math.isclose(c_out.item(), SD * (t - eps) / math.sqrt(SD**2 + t**2), rel_tol=1e-12, abs_tol=1e-15)
        assert math.isclose(c_in.item(), 1 / math.sqrt(t**2 + SD**2), rel_tol=1e-12)

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_boundary_condition_bit_for_bit(self, seed):
        torch.manual_seed(seed)
        f = ConsistencyPrecond(small_net(guidance_conditioned=True))
        for p in f.parameters():  # random, large weights: F is far from zero
            p.data.normal_(0, 1)
        x = torch.randn(5, 12, 3) * 3
        out = f(x, f.sigma_min, return_to_go=torch.rand(5, 1), guidance_scale=torch.rand(5))
        assert torch.equal(out, x)
        out = f(x, torch.full((5,), f.sigma_min), return_to_go=torch.rand(5, 1), guidance_scale=0.5)
        assert torch.equal(out, x)

    def test_from_teacher_starts_equal(self):
        teacher = EDMPrecond(small_net())
        for p in teacher.parameters():
            p.data.normal_(0, 0.3)
        student = ConsistencyPrecond.from_teacher(teacher)
        x, R = torch.randn(3, 12, 3), torch.rand(3, 1)
        sigma = torch.tensor([0.5, 2.0, 20.0])
        c_noise = sigma.log() / 4
        for w in (0.0, 0.7, 3.0):
            F_student = student.model(x, c_noise, return_to_go=R, guidance_scale=torch.full((3,), w))
            assert torch.equal(F_student, teacher.model(x, c_noise, return_to_go=R))
        # The student's own parameters are a copy, not shared with the teacher.
        assert all(p1.data_ptr() != p2.data_ptr() for p1, p2 in zip(student.parameters(), teacher.parameters()))
        # Far from the boundary the two scalings agree, so the outputs nearly do.
        torch.testing.assert_close(
            student(x, 20.0, return_to_go=R, guidance_scale=1.0), teacher(x, 20.0, return_to_go=R), rtol=1e-3, atol=1e-3
        )

    def test_guidance_scale_required_and_shaped(self):
        f = ConsistencyPrecond(small_net(guidance_conditioned=True))
        x = torch.randn(2, 12, 3)
        with pytest.raises(ValueError, match="guidance_scale"):
            f(x, 1.0, return_to_go=torch.rand(2, 1))
        with pytest.raises(ValueError, match="guidance_scale"):
            f(x, 1.0, return_to_go=torch.rand(2, 1), guidance_scale=torch.ones(3))
