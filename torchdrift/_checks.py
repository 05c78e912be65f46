"""Input validation shared by the public entry points (raises named errors)."""

from __future__ import annotations

import math

import torch

from torchdrift.errors import ParameterError, ShapeError, StateError


def require_positive(name: str, value: float) -> None:
    """Raise :class:`ParameterError` unless ``value`` is a finite number > 0."""
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ParameterError(f"{name} must be a finite number > 0, got {value!r}")


def require_nonnegative(name: str, value: float) -> None:
    """Raise :class:`ParameterError` unless ``value`` is a finite number >= 0."""
    if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
        raise ParameterError(f"{name} must be a finite number >= 0, got {value!r}")


def same_step(a: float, b: float) -> bool:
    """Whether two step lengths (s) are the same period (a GP's residual is of one)."""
    return math.isclose(a, b, rel_tol=1e-6)


def require_last_dim(name: str, tensor: torch.Tensor, size: int) -> None:
    """Raise :class:`ShapeError` unless ``tensor`` has shape ``[*B, size]``."""
    if not isinstance(tensor, torch.Tensor):
        raise ShapeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    if tensor.ndim < 1 or tensor.shape[-1] != size:
        raise ShapeError(f"{name} must have shape [*B, {size}], got {list(tensor.shape)}")


def require_drift_state(name: str, x: torch.Tensor) -> None:
    """Raise unless ``x`` is a finite ``[*B, 3]`` state ``[V, beta, r]`` with ``V > 0``."""
    require_last_dim(name, x, 3)
    if not torch.isfinite(x).all():
        raise StateError(f"{name} contains NaN or infinite entries")
    if (x[..., 0] <= 0).any():
        raise StateError(f"{name}: speed V must be > 0 m/s (the model divides by V), "
                         f"got min V = {x[..., 0].min().item():.4g}")


def require_positive_tensor(name: str, value: torch.Tensor) -> None:
    """Raise :class:`ParameterError` unless every entry of ``value`` is finite and > 0."""
    if not torch.isfinite(value).all() or (value <= 0).any():
        raise ParameterError(f"{name} must be finite and > 0 everywhere, got {value.tolist()}")
