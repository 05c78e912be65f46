"""Per-scenario parameters: one parameter dataclass for a batch of ``B`` scenarios.

Every parameter dataclass of torchdrift (:class:`~torchdrift.dynamics.NominalParams`,
the plants' parameters, ...) holds floats for one car. :func:`stack_params` turns ``B``
of them into one instance of the same class whose fields that differ between the
scenarios are float64 tensors ``[B]`` (equal fields stay as they are, nested dataclasses
are stacked field by field). The model code is written with broadcasting arithmetic, so
such an instance drives a batch whose rows are the scenarios: a tensor field meets the
state's ``[B, *T]`` leading dimensions through :func:`params_like`, and a solver that
drops finished scenarios picks rows with :func:`select_params`.

Fields that steer Python control flow (flags, ``None`` options, integration substeps)
must agree within a batch: a class names them in its ``BATCH_UNIFORM`` tuple, and a
difference there (or in any non-numeric field) is a :class:`~torchdrift.errors.ConfigError`
(a scenario set then runs as several batches).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence
from typing import TypeVar

import numpy as np
import torch

from torchdrift.errors import ConfigError

P = TypeVar("P")


def replace_fields(params: P, values: dict) -> P:
    """``params`` with ``values`` set, bypassing the validation (a stacked dataclass's tensor
    fields would fail its scalar checks; the values must have been checked)."""
    out = copy.copy(params)
    for name, value in values.items():
        object.__setattr__(out, name, value)
    return out


def stack_params(items: Sequence[P], prefix: str = "") -> P:
    """One dataclass of ``B = len(items)`` scenarios.

    Args:
        items: Parameter dataclasses of one type, one per scenario (each validated).
        prefix: Dotted name of ``items`` inside a larger config (for error messages).

    Returns:
        ``items[0]`` where all agree, else a copy whose differing numeric fields are
        float64 tensors ``[B]``.

    Raises:
        ConfigError: Differing non-numeric fields, or differing ``BATCH_UNIFORM`` ones.
    """
    first = items[0]
    if all(item == first for item in items[1:]):
        return first
    uniform = getattr(type(first), "BATCH_UNIFORM", ())
    values = {}
    for f in dataclasses.fields(first):
        column = [getattr(item, f.name) for item in items]
        if all(v == column[0] for v in column[1:]):
            continue
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(column[0]):
            values[f.name] = stack_params(column, prefix=f"{name}.")
        elif f.name in uniform or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                          for v in column):
            raise ConfigError(f"'{name}' differs between the scenarios of one batch "
                              f"({sorted(set(map(repr, column)))}); it must be equal there")
        else:
            values[f.name] = torch.tensor(column, dtype=torch.float64)
    return replace_fields(first, values)


def replace_tensor_fields(params: P, **tensors: torch.Tensor) -> P:
    """``params`` with the fields ``tensors`` (``[B]`` float64 each) shared, not copied: an
    in-place update of one of them is seen by every model built on the result (its cached
    views included, :func:`params_like` and :func:`params_numpy` of float64)."""
    return replace_fields(params, tensors)


def _map_tensors(params: P, fn) -> P:
    """``params`` with ``fn`` applied to every tensor field (nested dataclasses too)."""
    if not dataclasses.is_dataclass(params):
        return params
    values = {}
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if isinstance(value, torch.Tensor):
            values[f.name] = fn(value)
        elif dataclasses.is_dataclass(value):
            mapped = _map_tensors(value, fn)
            if mapped is not value:
                values[f.name] = mapped
    return replace_fields(params, values) if values else params


def tensor_fields(params, prefix: str = "") -> list[str]:
    """Dotted names of the per-scenario (tensor) fields of a stacked dataclass."""
    names = []
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if isinstance(value, torch.Tensor):
            names.append(f"{prefix}{f.name}")
        elif dataclasses.is_dataclass(value):
            names += tensor_fields(value, f"{prefix}{f.name}.")
    return names


def batch_size(params) -> int | None:
    """``B`` of a stacked dataclass, ``None`` when it holds one car for every scenario."""
    sizes = set()
    _map_tensors(params, lambda t: sizes.add(t.shape[0]) or t)
    return sizes.pop() if sizes else None


def select_params(params: P, index: torch.Tensor) -> P:
    """The scenarios ``index [K]`` (long) of a stacked dataclass (a shared one is returned)."""
    return _map_tensors(params, lambda t: t[index.to(t.device)])


def params_like(params: P, like: torch.Tensor) -> P:
    """Tensor fields ``[B]`` viewed as ``[B, 1, ...]`` against ``like [B, *T, n]``, in its dtype.

    ``like``'s last dimension is the state (or input) vector, so ``like[..., i]`` is
    ``[B, *T]`` and meets the viewed fields element-wise.
    """
    trailing = (1,) * max(like.ndim - 2, 0)
    return _map_tensors(params, lambda t: t.to(like).reshape(t.shape[0], *trailing))


def params_numpy(params: P, like: np.ndarray) -> P:
    """:func:`params_like` for NumPy: tensor fields ``[B]`` as arrays ``[B, 1, ...]`` against
    ``like [B, *T, n]``, in its dtype (views of the tensors' memory where that is theirs)."""
    trailing = (1,) * max(like.ndim - 2, 0)
    return _map_tensors(params, lambda t: t.detach().cpu().numpy().astype(
        like.dtype, copy=False).reshape(t.shape[0], *trailing))


def tensors_of(params) -> list[torch.Tensor]:
    """The tensor fields of a stacked dataclass (nested ones too)."""
    found = []
    _map_tensors(params, lambda t: found.append(t) or t)
    return found


def scenario_params(params: P, b: int) -> P:
    """Scenario ``b`` as plain floats (for code that needs numbers, e.g. CasADi)."""
    return _map_tensors(params, lambda t: float(t[b]))
