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

import functools
import hashlib
import warnings
from pathlib import Path

import numpy as np
import torch

try:
    from numba.core import caching
    from numba.extending import register_jitable
except ImportError:                                   # pragma: no cover - numba is a dependency
    caching = register_jitable = None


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


def jitable(fn):
    """``fn`` unchanged for Python callers and also callable from numba-compiled code (with
    Python's ``math`` module as its ``xp`` and named tuples for its parameters), so that a
    model written once against ``xp`` compiles into the solver's kernels
    (:mod:`torchdrift.dynamics.compiled`)."""
    if register_jitable is None:
        return fn
    return register_jitable(error_model="numpy")(fn)     # IEEE division, as NumPy


_PACKAGE = Path(__file__).resolve().parents[1]
_KERNEL_SOURCES = ("dynamics/*.py", "control/native.py")


@functools.lru_cache(maxsize=8)
def _sources_digest(stamps: tuple) -> bytes:
    """SHA-256 of the files of ``stamps`` (``(path, mtime, size)``: re-read when they change)."""
    return hashlib.sha256(b"".join(Path(path).read_bytes() for path, _, _ in stamps)).digest()


def kernel_sources_digest() -> bytes:
    """One digest of every source a compiled kernel of torchdrift may inline (the models'
    :func:`jitable` functions, the scalar jets, the kernels)."""
    files = sorted(f for pattern in _KERNEL_SOURCES for f in _PACKAGE.glob(pattern))
    return _sources_digest(tuple((str(f), f.stat().st_mtime, f.stat().st_size) for f in files))


def _install_kernel_cache_locator() -> None:
    """Key numba's disk cache of torchdrift's kernels on :func:`kernel_sources_digest`.

    numba keys a cached kernel on its own file only, so an edited model function it inlines
    (say the tire model) would keep serving the old machine code; with these locators (first
    in numba's list, for files of this package only; the cache where numba would put it:
    ``NUMBA_CACHE_DIR``, beside the sources, or the user's cache where those are read-only)
    any change recompiles. Without the locator API (another
    numba), numba's own keying stays.
    """
    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    bases = [getattr(caching, name, None) for name in (
        "UserProvidedCacheLocator", "InTreeCacheLocator", "UserWideCacheLocator")]
    if None in bases or not isinstance(getattr(impl, "_locator_classes", None), list):
        return

    def keyed(base):
        class Locator(base):
            @classmethod
            def from_function(cls, py_func, py_file):
                if not Path(py_file).resolve().is_relative_to(_PACKAGE):
                    return None
                return super().from_function(py_func, py_file)

            def get_source_stamp(self):
                return kernel_sources_digest()

        Locator.__name__ = Locator.__qualname__ = f"KernelSources{base.__name__}"
        return Locator

    names = {c.__name__ for c in impl._locator_classes}
    impl._locator_classes[:0] = [keyed(b) for b in bases
                                 if f"KernelSources{b.__name__}" not in names]


if caching is not None:
    _install_kernel_cache_locator()


_FAILED_KERNELS: set[str] = set()


def run_kernel(kernel, *args):
    """``kernel(*args)`` of a numba kernel, or ``None`` where numba cannot compile it (a
    numba release whose typing differs from the one tested): a warning, once per kernel,
    and the callers' NumPy or torch path runs instead, so a run is never lost to it."""
    name = getattr(kernel, "__name__", None) or repr(kernel)
    if name in _FAILED_KERNELS:
        return None
    try:
        return kernel(*args)
    except Exception as error:                         # numba's errors, not the math's
        from numba.core.errors import NumbaError

        if not isinstance(error, NumbaError):
            raise
        _FAILED_KERNELS.add(name)
        warnings.warn(f"the compiled kernel {name} did not compile with this numba "
                      f"({type(error).__name__}); its NumPy/torch path runs instead",
                      RuntimeWarning, stacklevel=2)
        return None


def numpy_ready(*tensors: torch.Tensor | None) -> bool:
    """Whether a forward step of these tensors (``None`` entries ignored) may run in NumPy:
    plain CPU tensors of a dtype NumPy has (not ``torch.func``'s wrapped ones), none
    requiring a gradient, not while ``torch.compile`` traces."""
    if torch.compiler.is_compiling():
        return False
    for t in tensors:                # a loop, not all(): ~4,000 calls a batched GP step
        if t is not None and not (t.is_cpu and not t.requires_grad
                                  and t.dtype in _NUMPY_DTYPES and not _wrapped(t)):
            return False
    return True


# dtypes NumPy reads (bfloat16 it does not)
_NUMPY_DTYPES = frozenset((torch.float64, torch.float32, torch.float16, torch.int64,
                           torch.int32, torch.bool))


_IS_WRAPPED = getattr(torch._C._functorch, "is_functorch_wrapped_tensor", None)


def _wrapped(t: torch.Tensor) -> bool:
    """A ``torch.func`` (vmap / grad) tensor, which has no storage NumPy could read."""
    return _IS_WRAPPED is not None and _IS_WRAPPED(t)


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
