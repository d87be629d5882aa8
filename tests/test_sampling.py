import math

import pytest
import torch

from torchrl_cplan import consistency_sampler, consistency_times, heun_sampler, karras_sigmas
from torchrl_cplan.modules import (
    ConsistencyPlanSampler,
    HeunPlanSampler,
    ODEConsistencySampler,
    guided_denoise,
    heun_step,
    inpaint_history,
    to_d,
)

SD = 0.5


def gaussian_denoiser(x, sigma, return_to_go=None, drop_mask=None):
    """The exact denoiser E[x0 | x] for data N(0, SD^2 I)."""
    sigma = torch.as_tensor(sigma, dtype=x.dtype)
    sigma = sigma.reshape(*sigma.shape, *(1,) * (x.ndim - sigma.ndim))
    return x * SD**2 / (sigma**2 + SD**2)


class CountingDenoiser:
    """Conditional output c * x, unconditional output u * x; counts calls and records batch sizes."""

    def __init__(self, cond=2.0, uncond=0.5):
        self.cond, self.uncond, self.calls, self.inputs = cond, uncond, [], []

    def __call__(self, x, sigma, return_to_go=None, drop_mask=None):
        self.calls.append(x.shape[0])
        self.inputs.append(x.clone())
        if drop_mask is None:
            drop_mask = torch.full(x.shape[:1], return_to_go is None)
        scale = torch.where(drop_mask, torch.tensor(self.uncond), torch.tensor(self.cond))
        return x * scale[:, None, None]


class TestHeunStep:
    def exact(self, x, t_cur, t_next):
        # the probability-flow ODE of N(0, SD^2 I): x(t) = x(t0) sqrt((t^2 + SD^2) / (t0^2 + SD^2))
        return x * math.sqrt((t_next**2 + SD**2) / (t_cur**2 + SD**2))

    def test_to_d_is_the_ode_derivative(self):
        x = torch.randn(3, 4, 2, dtype=torch.float64)
        sigma = torch.tensor([0.1, 1.0, 10.0], dtype=torch.float64)
        expected = x * sigma[:, None, None] / (sigma[:, None, None] ** 2 + SD**2)
        torch.testing.assert_close(to_d(x, sigma, gaussian_denoiser(x, sigma)), expected)

    @pytest.mark.parametrize("second_order,order", [(True, 3), (False, 2)])
    def test_local_error_order(self, second_order, order):
        # the local error of one step of size h is O(h^(p + 1)): Heun p = 2, Euler p = 1
        x = torch.ones(1, 1, 1, dtype=torch.float64)
        denoise = gaussian_denoiser
        errors = []
        for h in (0.2, 0.1):
            out = heun_step(denoise, x, 1.0, 1.0 - h, second_order=second_order)
            errors.append((out - self.exact(x, 1.0, 1.0 - h)).abs().item())
        assert math.log2(errors[0] / errors[1]) == pytest.approx(order, abs=0.3)

    def test_per_sample_times_equal_scalar_times(self):
        x = torch.randn(3, 5, 2, dtype=torch.float64)
        t_cur = torch.tensor([2.0, 1.0, 0.5], dtype=torch.float64)
        t_next = torch.tensor([1.5, 0.4, 0.1], dtype=torch.float64)
        batched = heun_step(gaussian_denoiser, x, t_cur, t_next)
        for i in range(3):
            one = heun_step(gaussian_denoiser, x[i : i + 1], float(t_cur[i]), float(t_next[i]))
            torch.testing.assert_close(batched[i : i + 1], one)

    @pytest.mark.parametrize("second_order,calls", [(True, 2), (False, 1)])
    def test_inpaints_every_denoiser_input(self, second_order, calls):
        inputs = []

        def denoise(y, t):
            inputs.append(y.clone())
            return gaussian_denoiser(y, t)

        known = torch.zeros(1, 2, 3)
        heun_step(
            denoise,
            torch.randn(1, 6, 3),
            1.0,
            0.5,
            second_order=second_order,
            inpaint=lambda y: inpaint_history(y, known),
        )
        assert len(inputs) == calls and all(torch.equal(y[:, :2], known) for y in inputs)


class TestHeunSampler:
    @pytest.mark.parametrize("num_steps,rtol", [(18, 0.06), (100, 2e-3), (400, 1e-4)])
    def test_matches_probability_flow_solution(self, num_steps, rtol):
        # dx/dsigma = x sigma / (sigma^2 + SD^2)  =>  x(0) = x(T) SD / sqrt(T^2 + SD^2).
        T = 80.0
        x_T = T * torch.randn(256, 8, 2, dtype=torch.float64)
        out = heun_sampler(gaussian_denoiser, x_T, karras_sigmas(num_steps).flip(0))
        exact = x_T * SD / math.sqrt(T**2 + SD**2)
        torch.testing.assert_close(out, exact, rtol=rtol, atol=0)

    def test_second_order_convergence(self):
        x_T = torch.full((1, 1, 1), 80.0, dtype=torch.float64)
        exact = 80.0 * SD / math.sqrt(80**2 + SD**2)
        errors = {
            n: abs(heun_sampler(gaussian_denoiser, x_T, karras_sigmas(n).flip(0)).item() - exact) for n in (40, 100)
        }
        order = math.log(errors[40] / errors[100]) / math.log(100 / 40)
        assert 1.8 < order < 2.5

    def test_number_of_evaluations(self):
        D = CountingDenoiser(1.0, 1.0)
        heun_sampler(D, torch.randn(3, 4, 2), karras_sigmas(5).flip(0))
        assert len(D.calls) == 2 * 5 - 1

    def test_cfg_one_batched_forward(self):
        D = CountingDenoiser()
        heun_sampler(D, torch.randn(3, 4, 2), [10.0, 1.0], return_to_go=torch.ones(3, 1), guidance_scale=1.5)
        assert D.calls == [6, 6, 6]  # 3 evaluations, each one forward over [cond; uncond]

    def test_cfg_formula(self):
        D = CountingDenoiser(cond=2.0, uncond=0.5)
        x = torch.randn(3, 4, 2)
        w = torch.tensor([0.0, 1.0, 2.5])
        out = guided_denoise(D, x, 1.0, torch.ones(3, 1), w)
        torch.testing.assert_close(out, ((w + 1) * 2.0 - w * 0.5)[:, None, None] * x)
        # w = 0 equals the conditional model; identical outputs equal either.
        torch.testing.assert_close(guided_denoise(D, x, 1.0, torch.ones(3, 1), 0.0), 2.0 * x)
        same = CountingDenoiser(cond=1.3, uncond=1.3)
        torch.testing.assert_close(guided_denoise(same, x, 1.0, torch.ones(3, 1), 4.0), 1.3 * x)

    def test_inpainting_before_every_call_and_at_the_end(self):
        D = CountingDenoiser(0.9, 0.9)
        history = torch.randn(3, 2, 2)
        out = heun_sampler(
            D, 10 * torch.randn(3, 6, 2), [10.0, 3.0, 1.0], inpaint=lambda y: inpaint_history(y, history)
        )
        assert torch.equal(out[:, :2], history)
        assert all(torch.equal(x[:, :2], history) for x in D.inputs)

    def test_deterministic_and_churn_uses_generator(self):
        x = 10 * torch.randn(2, 4, 2)
        sig = karras_sigmas(6, sigma_max=10.0).flip(0)
        assert torch.equal(heun_sampler(gaussian_denoiser, x, sig), heun_sampler(gaussian_denoiser, x, sig))
        a = heun_sampler(gaussian_denoiser, x, sig, S_churn=5.0, generator=torch.Generator().manual_seed(1))
        b = heun_sampler(gaussian_denoiser, x, sig, S_churn=5.0, generator=torch.Generator().manual_seed(1))
        c = heun_sampler(gaussian_denoiser, x, sig, S_churn=5.0, generator=torch.Generator().manual_seed(2))
        assert torch.equal(a, b) and not torch.equal(a, c)

    def test_churn_keeps_the_data_distribution_with_the_exact_denoiser(self):
        # With the exact score, EDM's stochastic sampler still ends at N(0, SD^2); the churned samples are no longer
        # the ODE's deterministic image of x_T (correlation < 1), but their variance is SD^2.
        T, n = 80.0, 40_000
        x_T = T * torch.randn(n, 1, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        sig = karras_sigmas(256).flip(0).double()  # churn's discretisation error needs many steps (16: +33%)
        gen = torch.Generator().manual_seed(1)
        out = heun_sampler(gaussian_denoiser, x_T, sig, S_churn=100.0, generator=gen).flatten()
        ode = heun_sampler(gaussian_denoiser, x_T, sig).flatten()
        assert (
            abs(out.var().item() / SD**2 - 1) < 0.04
        )  # ~6 standard errors (sqrt(2 / n) = 0.007) of a variance over 40k samples
        assert abs(ode.var().item() / SD**2 - 1) < 0.04
        assert torch.corrcoef(torch.stack([out, ode]))[0, 1] < 0.9

    @pytest.mark.parametrize("sigmas", [[1.0, 0.0], [1.0, -0.5], [1.0, 2.0], [], [float("nan")]])
    def test_bad_sigmas(self, sigmas):
        with pytest.raises(ValueError, match="sigmas"):
            heun_sampler(gaussian_denoiser, torch.randn(2, 4, 2), sigmas)

    def test_nan_input(self):
        x = torch.randn(2, 4, 2)
        x[0, 1, 1] = float("nan")
        with pytest.raises(ValueError, match="NaN"):
            heun_sampler(gaussian_denoiser, x, [1.0])


def exact_consistency(x, t, return_to_go=None, guidance_scale=None, eps=0.002):
    """The exact consistency function for data N(0, SD^2 I): x_t -> x_eps along the probability flow ODE."""
    t = torch.as_tensor(t, dtype=x.dtype)
    t = t.reshape(*t.shape, *(1,) * (x.ndim - t.ndim))
    return x * torch.sqrt((eps**2 + SD**2) / (t**2 + SD**2))


class TestConsistencySampler:
    def test_one_step_is_exact_in_distribution(self):
        x_T = 80 * torch.randn(20000, 1, 1, dtype=torch.float64)
        out = consistency_sampler(exact_consistency, x_T, [80.0], sigma_min=0.002)
        assert abs(out.std().item() - SD) < 0.01

    def test_algorithm_2_by_hand(self):
        eps, times = 0.002, [80.0, 2.0, 0.5]
        calls = []

        def f(x, t, return_to_go=None, guidance_scale=None):
            assert t.shape == x.shape[:-2]  # a per-sample tensor of noise levels
            calls.append((t[0].item(), guidance_scale))
            return 0.5 * x + t[:, None, None]

        x_T = 80 * torch.randn(2, 4, 3)
        out = consistency_sampler(
            f, x_T, times, guidance_scale=0.7, generator=torch.Generator().manual_seed(3), sigma_min=eps
        )
        gen = torch.Generator().manual_seed(3)
        x = 0.5 * x_T + 80.0
        for t in times[1:]:
            x = 0.5 * (x + math.sqrt(t**2 - eps**2) * torch.randn(x.shape, generator=gen)) + t
        torch.testing.assert_close(out, x)
        assert calls == [(80.0, 0.7), (2.0, 0.7), (0.5, 0.7)]

    def test_inpainting_and_reproducibility(self):
        history = torch.randn(3, 2, 2)
        seen = []

        def f(x, t, return_to_go=None):
            seen.append(x[:, :2].clone())
            return x * 0.1

        kw = dict(inpaint=lambda y: inpaint_history(y, history), sigma_min=0.002)
        x_T = 80 * torch.randn(3, 6, 2)
        a = consistency_sampler(f, x_T, [80.0, 1.0], generator=torch.Generator().manual_seed(0), **kw)
        b = consistency_sampler(f, x_T, [80.0, 1.0], generator=torch.Generator().manual_seed(0), **kw)
        assert torch.equal(a, b) and torch.equal(a[:, :2], history)
        assert all(torch.equal(s, history) for s in seen)

    def test_bad_times(self):
        with pytest.raises(ValueError, match="times"):
            consistency_sampler(exact_consistency, torch.randn(1, 2, 2), [80.0, 0.001], sigma_min=0.002)
        with pytest.raises(ValueError, match="times"):
            consistency_sampler(exact_consistency, torch.randn(1, 2, 2), [1.0, 80.0])


class TestTemperature:
    """``temperature`` tau scales every noise a plan sampler draws (Decision Diffuser's code samples at 0.5)."""

    @pytest.mark.parametrize("tau", [0.0, 0.5, 1.0])
    def test_heun_sample_std_is_tau_times_the_data_std(self, tau):
        # the exact ODE of N(0, SD^2) maps x_T to x_T SD / sqrt(T^2 + SD^2): from tau T z, a std of tau SD T / ...
        z = torch.randn(20_000, 1, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        out = HeunPlanSampler(64, temperature=tau)(gaussian_denoiser, z)
        expected = tau * SD * 80.0 / math.sqrt(80.0**2 + SD**2)
        assert out.std().item() == pytest.approx(expected, abs=0.01)  # 0.01: ~4 standard errors at tau = 1

    def test_heun_churn_noise_is_scaled(self):
        z, sig = torch.randn(3, 4, 2), karras_sigmas(6).flip(0).tolist()
        sampler = HeunPlanSampler(6, S_churn=5.0, S_noise=1.5, temperature=0.5)
        out = sampler(gaussian_denoiser, z, generator=torch.Generator().manual_seed(4))
        gen = torch.Generator().manual_seed(4)
        by_hand = heun_sampler(gaussian_denoiser, 0.5 * 80.0 * z, sig, S_churn=5.0, S_noise=0.75, generator=gen)
        torch.testing.assert_close(out, by_hand)
        assert "temperature=0.5" in repr(sampler) and "temperature" not in repr(HeunPlanSampler(6))

    @pytest.mark.parametrize("sampler", ["student", "ode"])
    def test_consistency_chain_by_hand(self, sampler):
        eps, times, tau = 0.002, [80.0, 2.0], 0.3
        z = torch.randn(2, 4, 3, dtype=torch.float64)
        if sampler == "student":
            out = ConsistencyPlanSampler(times=times, sigma_min=eps, temperature=tau)(
                exact_consistency, z, generator=torch.Generator().manual_seed(5)
            )
        else:  # the teacher's exact ODE in the student's place: the same chain
            ode = ODEConsistencySampler(gaussian_denoiser, times, ode_steps=256, sigma_min=eps, temperature=tau)
            out = ode(None, z, generator=torch.Generator().manual_seed(5))
        gen = torch.Generator().manual_seed(5)
        x = exact_consistency(tau * 80.0 * z, 80.0)
        x = x + tau * math.sqrt(2.0**2 - eps**2) * torch.randn(x.shape, generator=gen, dtype=x.dtype)
        torch.testing.assert_close(out, exact_consistency(x, 2.0), rtol=1e-3 if sampler == "ode" else 1e-7, atol=1e-5)

    @pytest.mark.parametrize("tau", [-0.5, float("nan"), float("inf")])
    def test_bad_temperature(self, tau):
        for make in (lambda: HeunPlanSampler(4, temperature=tau), lambda: ConsistencyPlanSampler(2, temperature=tau)):
            with pytest.raises(ValueError, match="temperature"):
                make()


class TestODEConsistencySampler:
    """The teacher's ODE as the consistency function (the diagnostic of a perfect student)."""

    def test_ode_steps_match_the_exact_consistency_function(self):
        # deterministic (no re-noising): each "ode" step maps x_t to the ODE's end at 0, x * SD / sqrt(t^2 + SD^2)
        x_T = 80 * torch.randn(4, 6, 2, dtype=torch.float64)
        sampler = ODEConsistencySampler(gaussian_denoiser, [80.0, 2.0], ode_steps=200)
        out = sampler(None, x_T / 80, deterministic=True, validate_args=False)
        exact = x_T * SD / math.sqrt(80.0**2 + SD**2) * SD / math.sqrt(2.0**2 + SD**2)
        torch.testing.assert_close(out, exact, rtol=1e-3, atol=0)  # Heun's error at 200 levels: 6e-4

    def test_one_ode_step_is_the_heun_sampler(self):
        noise = torch.randn(3, 5, 2, dtype=torch.float64)
        sampler = ODEConsistencySampler(gaussian_denoiser, [80.0], ode_steps=7)
        reference = heun_sampler(gaussian_denoiser, 80 * noise, karras_sigmas(7).flip(0))
        torch.testing.assert_close(sampler(None, noise), reference)
        assert sampler.network_calls == 13

    def test_student_steps_call_the_model_with_time_and_guidance(self):
        eps, times = 0.002, [80.0, 2.0]
        history, calls = torch.randn(3, 2, 2), []

        def student(x, t, return_to_go=None, guidance_scale=None):
            assert torch.equal(x[:, :2], history)
            calls.append((t[0].item(), guidance_scale))
            return 0.5 * x

        teacher = CountingDenoiser()
        sampler = ODEConsistencySampler(teacher, times, ["ode", "student"], ode_steps=4, sigma_min=eps)
        assert sampler.network_calls == 7 + 1
        noise, rtg = torch.randn(3, 6, 2), torch.ones(3, 1)
        out = sampler(
            student,
            noise,
            return_to_go=rtg,
            guidance_scale=0.7,
            inpaint=lambda y: inpaint_history(y, history),
            generator=torch.Generator().manual_seed(1),
        )
        assert calls == [(2.0, 0.7)] and torch.equal(out[:, :2], history)
        assert teacher.calls == [6] * 7  # guided: the conditional and unconditional inputs in one forward
        assert all(torch.equal(x[:3, :2], history) for x in teacher.inputs)  # history inpainted into every call
        # the student's input: the ODE's end, re-noised to t = 2 from the generator
        first = heun_sampler(
            teacher,
            80 * noise,
            karras_sigmas(4, eps, 80.0).flip(0),
            return_to_go=rtg,
            guidance_scale=0.7,
            inpaint=lambda y: inpaint_history(y, history),
        )
        z = torch.randn(first.shape, generator=torch.Generator().manual_seed(1))
        expected = inpaint_history(0.5 * inpaint_history(first + math.sqrt(4.0 - eps**2) * z, history), history)
        torch.testing.assert_close(out, expected)

    def test_one_ode_step_is_the_guided_denoiser(self):
        teacher, x = CountingDenoiser(), torch.randn(2, 4, 3)
        rtg = torch.ones(2, 1)
        out = ODEConsistencySampler(teacher, [5.0], ode_steps=1)(None, x, return_to_go=rtg, guidance_scale=0.5)
        torch.testing.assert_close(out, guided_denoise(teacher, 5.0 * x, 5.0, rtg, 0.5))

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="functions"):
            ODEConsistencySampler(gaussian_denoiser, [80.0, 2.0], ["ode"])
        with pytest.raises(ValueError, match="functions"):
            ODEConsistencySampler(gaussian_denoiser, [80.0], ["teacher"])
        with pytest.raises(ValueError, match="ode_steps"):
            ODEConsistencySampler(gaussian_denoiser, [80.0], ode_steps=0)
        with pytest.raises(ValueError, match="times"):
            ODEConsistencySampler(gaussian_denoiser, [2.0, 80.0])


class TestConsistencyTimes:
    def test_default_times(self):
        assert consistency_times(1) == [80.0]
        times = consistency_times(2)
        grid = karras_sigmas(40).flip(0).tolist()
        assert times == [grid[0], grid[20]]
        assert len(consistency_times(5)) == 5
        with pytest.raises(ValueError):
            consistency_times(0)


def test_inpaint_history_shapes():
    x, h = torch.randn(2, 5, 3), torch.randn(2, 2, 3)
    out = inpaint_history(x, h)
    assert torch.equal(out[:, :2], h) and torch.equal(out[:, 2:], x[:, 2:])
    with pytest.raises(ValueError, match="history"):
        inpaint_history(x, torch.randn(2, 2, 4))


@pytest.mark.parametrize(
    "old,names",
    [
        ("torchrl_cplan.modules.samplers", ["heun_sampler", "consistency_sampler", "guided_denoise"]),
        ("torchrl_cplan.modules.planner_samplers", ["HeunPlanSampler", "ConsistencyPlanSampler"]),
    ],
)
def test_moved_modules_are_deprecated_aliases(old, names):
    import importlib
    import sys

    from torchrl_cplan.modules import sampling

    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match="torchrl_cplan.modules.sampling"):
        module = importlib.import_module(old)
    assert all(getattr(module, name) is getattr(sampling, name) for name in names)
