import pytest
import torch

from torchrl_cplan.data import Normalizer


@pytest.fixture
def data():
    g = torch.Generator().manual_seed(0)
    return torch.randn(500, 4, generator=g) * torch.tensor([1.0, 10.0, 0.1, 3.0]) + torch.tensor([0.0, -5.0, 2.0, 7.0])


class TestNormalizer:
    def test_gaussian_statistics(self, data):
        norm = Normalizer.fit(data, method="gaussian")
        torch.testing.assert_close(norm.loc, data.double().mean(0).float())
        torch.testing.assert_close(norm.scale, data.double().std(0, unbiased=False).float())
        z = norm.normalize(data)
        torch.testing.assert_close(z.mean(0), torch.zeros(4), atol=1e-5, rtol=0)
        torch.testing.assert_close(z.std(0, unbiased=False), torch.ones(4), atol=1e-5, rtol=0)

    def test_minmax_maps_range_to_unit_interval(self, data):
        norm = Normalizer.fit(data, method="minmax")
        z = norm.normalize(data)
        torch.testing.assert_close(z.min(0).values, -torch.ones(4))
        torch.testing.assert_close(z.max(0).values, torch.ones(4))

    @pytest.mark.parametrize("method", ["gaussian", "minmax"])
    def test_round_trip_over_leading_dims(self, data, method):
        norm = Normalizer.fit(data, method=method)
        x = data[:30].reshape(2, 3, 5, 4)
        torch.testing.assert_close(norm.unnormalize(norm.normalize(x)), x, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(norm.normalize(x), (x - norm.loc) / norm.scale)

    def test_constant_dimension_floored_by_eps(self):
        x = torch.stack([torch.arange(10.0), torch.full((10,), 3.0)], -1)
        for method in ("gaussian", "minmax"):
            norm = Normalizer.fit(x, method=method, eps=1e-3)
            assert norm.scale[1] == pytest.approx(1e-3)
            assert torch.isfinite(norm.normalize(x)).all()

    @pytest.mark.parametrize("method", ["gaussian", "minmax"])
    def test_state_dict_round_trip(self, data, method):
        norm = Normalizer.fit(data, method=method)
        sd = norm.state_dict()
        rebuilt = Normalizer.from_state_dict(sd)
        assert rebuilt.method == method
        torch.testing.assert_close(rebuilt.loc, norm.loc)
        torch.testing.assert_close(rebuilt.scale, norm.scale)
        other = Normalizer.identity(4)
        other.load_state_dict(sd)
        assert other.method == method
        torch.testing.assert_close(other.normalize(data), norm.normalize(data))

    def test_state_dict_inside_a_parent_module(self, data):
        parent = torch.nn.Module()
        parent.normalizer = Normalizer.fit(data, method="minmax")
        rebuilt = Normalizer.from_state_dict(parent.state_dict(), prefix="normalizer.")
        assert rebuilt.method == "minmax"
        torch.testing.assert_close(rebuilt.loc, parent.normalizer.loc)

    def test_wrong_size_names_shapes(self, data):
        norm = Normalizer.fit(data)
        with pytest.raises(ValueError, match=r"\[\*B, 4\].*\(2, 3\)"):
            norm.normalize(torch.zeros(2, 3))
        with pytest.raises(ValueError, match="4"):
            norm.unnormalize(torch.zeros(5))

    def test_bad_arguments(self, data):
        with pytest.raises(ValueError, match="method"):
            Normalizer.fit(data, method="zscore")
        with pytest.raises(ValueError, match=r"\[N, D\]"):
            Normalizer.fit(torch.zeros(5))
        with pytest.raises(ValueError, match="positive"):
            Normalizer(torch.zeros(2), torch.tensor([1.0, 0.0]))

    def test_buffers_follow_module_moves(self, data):
        norm = Normalizer.fit(data).to(torch.float64)
        assert norm.loc.dtype == torch.float64
        assert {name for name, _ in norm.named_buffers()} == {"loc", "scale"}
