"""An affine normaliser of states, fitted on a dataset and shared by the windows and the planner.

The same module normalises the training windows (:mod:`torchrl_cplan.data.windows`) and the observations the
planner sees in the environment, and it is saved inside every checkpoint: ``state_dict()`` carries ``loc``,
``scale`` and the fitting method, and :meth:`Normalizer.from_state_dict` rebuilds it.
"""

from __future__ import annotations

from typing import Any, Mapping

import torch
from torch import Tensor, nn

__all__ = ["Normalizer"]

_METHODS = ("gaussian", "minmax")


class Normalizer(nn.Module):
    """Affine map ``x -> (x - loc) / scale`` over the last dimension.

    Two fitting methods:

    * ``"gaussian"``: ``loc`` is the mean and ``scale`` the standard deviation (floored by ``eps``), so the data has
      zero mean and unit variance per dimension;
    * ``"minmax"``: ``loc = (max + min) / 2`` and ``scale = (max - min) / 2`` (floored by ``eps``), so the range of
      the data maps onto ``[-1, 1]``.

    Args:
        loc (Tensor): offset, shape ``[D]``.
        scale (Tensor): positive divisor, shape ``[D]``.
        method (str, optional): the method that produced ``loc`` and ``scale`` (``"gaussian"``, ``"minmax"``) or
            ``"identity"``. Stored with the state dict. Defaults to ``"gaussian"``.

    Examples:
        >>> import torch
        >>> x = torch.randn(100, 3) * 5 + 2
        >>> norm = Normalizer.fit(x, method="gaussian")
        >>> torch.allclose(norm.unnormalize(norm.normalize(x)), x, atol=1e-5)
        True
        >>> rebuilt = Normalizer.from_state_dict(norm.state_dict())
        >>> rebuilt.method
        'gaussian'
    """

    loc: Tensor
    scale: Tensor

    def __init__(self, loc: Tensor, scale: Tensor, method: str = "gaussian") -> None:
        super().__init__()
        loc = torch.as_tensor(loc, dtype=torch.float32)
        scale = torch.as_tensor(scale, dtype=torch.float32)
        if loc.ndim != 1 or loc.shape != scale.shape:
            raise ValueError(
                f"loc and scale must both have shape [D]; found {tuple(loc.shape)} and {tuple(scale.shape)}."
            )
        if not bool((scale > 0).all()):
            raise ValueError("scale must be strictly positive.")
        if method not in _METHODS + ("identity",):
            raise ValueError(f"Unknown normalisation method {method!r}; expected one of {_METHODS}.")
        self.method = method
        self.register_buffer("loc", loc.clone())
        self.register_buffer("scale", scale.clone())

    @classmethod
    def fit(cls, x: Tensor, method: str = "gaussian", eps: float = 1e-6) -> "Normalizer":
        """Fits a normaliser on data.

        Args:
            x (Tensor): data, shape ``[N, D]`` (any float dtype; statistics are computed in float64).
            method (str, optional): ``"gaussian"`` or ``"minmax"``. Defaults to ``"gaussian"``.
            eps (float, optional): lower bound of ``scale`` (constant dimensions). Defaults to ``1e-6``.

        Returns:
            Normalizer: with ``loc`` and ``scale`` of shape ``[D]`` in float32.

        Examples:
            >>> norm = Normalizer.fit(torch.tensor([[0.0, 1.0], [2.0, 5.0]]), method="minmax")
            >>> norm.normalize(torch.tensor([[0.0, 1.0], [2.0, 5.0]]))
            tensor([[-1., -1.],
                    [ 1.,  1.]])
        """
        x = torch.as_tensor(x)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"Normalizer.fit expects data of shape [N, D] with N > 0; found {tuple(x.shape)}.")
        x = x.detach().to(torch.float64)
        if method == "gaussian":
            loc = x.mean(0)
            scale = x.std(0, unbiased=False)
        elif method == "minmax":
            lo, hi = x.min(0).values, x.max(0).values
            loc = (hi + lo) / 2
            scale = (hi - lo) / 2
        else:
            raise ValueError(f"Unknown normalisation method {method!r}; expected one of {_METHODS}.")
        return cls(loc.float(), scale.clamp_min(eps).float(), method=method)

    @classmethod
    def identity(cls, dim: int) -> "Normalizer":
        """A normaliser that leaves ``[*B, dim]`` data unchanged (``loc = 0``, ``scale = 1``)."""
        return cls(torch.zeros(dim), torch.ones(dim), method="identity")

    @classmethod
    def from_state_dict(cls, state_dict: Mapping[str, Any], prefix: str = "") -> "Normalizer":
        """Rebuilds a normaliser from the output of :meth:`state_dict` (``prefix`` selects a sub-module's keys)."""
        try:
            loc = state_dict[prefix + "loc"]
            scale = state_dict[prefix + "scale"]
        except KeyError as err:
            raise ValueError(f"State dict has no normaliser entry {err.args[0]!r}.") from None
        extra = state_dict.get(prefix + "_extra_state", {"method": "gaussian"})
        return cls(loc, scale, method=extra["method"])

    @property
    def dim(self) -> int:
        """The size ``D`` of the last dimension."""
        return self.loc.shape[0]

    def _check(self, x: Tensor) -> None:
        if x.ndim == 0 or x.shape[-1] != self.dim:
            raise ValueError(f"Normalizer expects data of shape [*B, {self.dim}]; found shape {tuple(x.shape)}.")

    def normalize(self, x: Tensor) -> Tensor:
        """Returns ``(x - loc) / scale`` for ``x`` of shape ``[*B, D]``."""
        self._check(x)
        return (x - self.loc) / self.scale

    def unnormalize(self, x: Tensor) -> Tensor:
        """Returns ``x * scale + loc`` for ``x`` of shape ``[*B, D]``."""
        self._check(x)
        return x * self.scale + self.loc

    def forward(self, x: Tensor) -> Tensor:
        """Same as :meth:`normalize`."""
        return self.normalize(x)

    def get_extra_state(self) -> dict:
        return {"method": self.method}

    def set_extra_state(self, state: dict) -> None:
        self.method = state["method"]

    def extra_repr(self) -> str:
        return f"dim={self.dim}, method={self.method!r}"
