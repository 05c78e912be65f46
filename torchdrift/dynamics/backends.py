"""A NumPy path for the forward steps of the solver's models on the CPU.

The iLQR's rollouts (every line-search candidate, every iteration) call the model's step
thousands of times per closed-loop second on tensors of a few dozen numbers, where eager
torch pays ~4-6 us of dispatch per op and NumPy ~1 us: the path-error belief step
(``~130`` ops) runs ~4 x faster through NumPy. The models are written once against a math
namespace ``xp`` (as for CasADi and the jets); :data:`numpy_math` is NumPy's, and
:func:`numpy_ready` says when the NumPy path applies: CPU tensors, none that wants a
gradient, not inside ``torch.compile``. Results equal the torch path's to roundoff.
"""

from __future__ import annotations

import numpy as np
import torch


class _NumpyMath:
    """The ``xp`` namespace of NumPy arrays (torch's names)."""

    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    atan = staticmethod(np.arctan)
    sqrt = staticmethod(np.sqrt)
    exp = staticmethod(np.exp)
    log = staticmethod(np.log)
    sign = staticmethod(np.sign)
    minimum = staticmethod(np.minimum)
    maximum = staticmethod(np.maximum)
    where = staticmethod(np.where)
    zeros_like = staticmethod(np.zeros_like)
    concat = staticmethod(np.concatenate)

    @staticmethod
    def clamp(a, min=None, max=None):
        """``torch.clamp``."""
        return np.clip(a, min, max)

    @staticmethod
    def stack(arrays, axis: int = 0):
        """``np.stack``; along the last axis of equally shaped arrays by ``concatenate``
        (~3 us against ~8)."""
        if axis != -1:
            return np.stack(arrays, axis)
        return np.concatenate([a[..., None] for a in arrays], -1)


numpy_math = _NumpyMath()


def numpy_ready(*tensors: torch.Tensor | None) -> bool:
    """Whether a forward step of these tensors (``None`` entries ignored) may run in NumPy:
    plain CPU tensors of a dtype NumPy has (not ``torch.func``'s wrapped ones), none
    requiring a gradient, not while ``torch.compile`` traces."""
    if torch.compiler.is_compiling():
        return False
    return all(t is None or (t.device.type == "cpu" and not t.requires_grad
                             and t.dtype in _NUMPY_DTYPES and not _wrapped(t))
               for t in tensors)


# dtypes NumPy reads (bfloat16 it does not)
_NUMPY_DTYPES = frozenset((torch.float64, torch.float32, torch.float16, torch.int64,
                           torch.int32, torch.bool))


def _wrapped(t: torch.Tensor) -> bool:
    """A ``torch.func`` (vmap / grad) tensor, which has no storage NumPy could read."""
    check = getattr(torch._C._functorch, "is_functorch_wrapped_tensor", None)
    return check is not None and check(t)


def numpy_step(step, *tensors: torch.Tensor | None):
    """The NumPy twin ``step_numpy(x, u)`` of a dynamics' bound ``step`` where the
    dynamics' ``numpy_ready(*tensors)`` holds (so that a whole rollout stays in NumPy);
    ``None`` otherwise (a plain function, a GP residual, a GPU, autograd, compiling)."""
    owner = getattr(step, "__self__", None)
    ready = getattr(owner, "numpy_ready", None)
    if ready is None or getattr(owner, "step_numpy", None) is None or not ready(*tensors):
        return None
    return owner.step_numpy


def unbind(a, dim: int) -> list:
    """``a.unbind(dim)`` for a tensor or a NumPy array (views)."""
    if isinstance(a, torch.Tensor):
        return list(a.unbind(dim))
    lead = (slice(None),) * (dim % a.ndim)          # basic indexing: ~10 x np.moveaxis
    return [a[(*lead, i)] for i in range(a.shape[dim])]
