"""Input checks shared by the modules, samplers and losses.

Every check raises an error that names the tensor or key and the shapes expected and found, so that nothing
broadcasts silently.
"""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey


class ValidateArgs:
    """The ``validate_args`` switch of the losses, as ``torch.distributions`` has it.

    Shape and key checks are Python-side and always run (nothing may broadcast silently). The VALUE checks (NaN or
    inf in an input or a loss) read a tensor back to the host, a device sync on every call: they run when
    ``validate_args`` is on, which is the default. ``Class.set_default_validate_args(False)`` turns them off for
    one class, ``ValidateArgs.set_default_validate_args(False)`` for every class that has not set its own; the
    constructor's ``validate_args`` decides for one instance.
    """

    _validate_args_default = True

    @classmethod
    def set_default_validate_args(cls, value: bool) -> None:
        cls._validate_args_default = bool(value)

    def _init_validate_args(self, validate_args: bool | None) -> None:
        self.validate_args = type(self)._validate_args_default if validate_args is None else bool(validate_args)


def check_trailing_shape(name: str, tensor: torch.Tensor, expected: Sequence[int | None]) -> None:
    """Raises ``ValueError`` unless ``tensor.shape`` ends with ``expected`` (``None`` matches any size)."""
    expected = tuple(expected)
    found = tuple(tensor.shape)
    ok = len(found) >= len(expected) and all(
        e is None or e == f for e, f in zip(expected, found[len(found) - len(expected) :])
    )
    if not ok:
        pretty = ", ".join("*" if e is None else str(e) for e in expected)
        raise ValueError(f"{name} must have shape [*B, {pretty}], found {list(found)}.")


def check_finite(name: str, tensor: torch.Tensor) -> None:
    """Raises ``ValueError`` if ``tensor`` holds a NaN or an infinity (skipped under ``torch.compile``)."""
    if torch.compiler.is_compiling() or not tensor.is_floating_point():
        return
    if not bool(torch.isfinite(tensor).all()):
        raise ValueError(f"{name} contains NaN or inf values (shape {list(tensor.shape)}).")


def check_positive(name: str, tensor: torch.Tensor) -> None:
    """Raises ``ValueError`` unless every entry of ``tensor`` is finite and strictly positive."""
    if torch.compiler.is_compiling():
        return
    if not bool((torch.isfinite(tensor) & (tensor > 0)).all()):
        raise ValueError(
            f"{name} must be finite and strictly positive, found {tensor.detach().flatten()[:8].tolist()}."
        )


def get_entry(tensordict: TensorDictBase, key: NestedKey, hint: str = "") -> torch.Tensor:
    """Reads ``key`` from ``tensordict``, raising a ``KeyError`` that names the key and what is there."""
    value = tensordict.get(key, default=None)
    if value is None:
        keys = sorted(str(k) for k in tensordict.keys(include_nested=True, leaves_only=True))
        msg = f"Key {key!r} is missing from the input tensordict (found keys: {keys})."
        if hint:
            msg += " " + hint
        raise KeyError(msg)
    return value


def append_dims(x: torch.Tensor, target_dims: int) -> torch.Tensor:
    """Appends trailing singleton dimensions to ``x`` until it has ``target_dims`` dimensions."""
    missing = target_dims - x.ndim
    if missing < 0:
        raise ValueError(f"Cannot append dims to a {x.ndim}-d tensor to reach {target_dims} dims.")
    return x.reshape(*x.shape, *(1,) * missing)


def broadcast_sigma(sigma: torch.Tensor | float, x: torch.Tensor, name: str = "sigma") -> torch.Tensor:
    """Returns ``sigma`` as a tensor of shape ``x.shape[:-2]`` (the batch shape of ``x: [*B, L, D]``).

    A scalar is expanded; a tensor must already have the batch shape (no silent broadcasting otherwise).
    """
    sigma = torch.as_tensor(sigma, dtype=x.dtype, device=x.device)
    batch_shape = x.shape[:-2]
    if sigma.ndim == 0:
        sigma = sigma.expand(batch_shape)
    elif sigma.shape != batch_shape:
        raise ValueError(
            f"{name} must be a scalar or have the batch shape {list(batch_shape)} of x {list(x.shape)}, "
            f"found {list(sigma.shape)}."
        )
    check_positive(name, sigma)
    return sigma
