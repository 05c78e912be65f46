"""Optional ``torch.compile`` of the solver's hot kernels, with an eager fallback.

The iLQR spends its time in a few functions of fixed structure called thousands of times
per run on tiny tensors (the closed-loop rollout of the line-search candidates, the
Riccati recursion): eager torch pays ~3 us of dispatch per op, a compiled kernel fuses
the horizon's few thousand ops into a handful of C++ loops (measured on a 20-step,
6-candidate nominal rollout: 2.2 -> 0.25 ms; with a 50-point GP: 12 -> 1.2 ms).

``ILQRSettings.compile`` (``[admm.ilqr] compile = true``, ``--compile``) switches it on.
The first call of each kernel compiles it (0.5-3 min per kernel on one core of a 2-core
machine, most of it gcc; shapes that change, such as the batch size when scenarios leave
it, recompile once with dynamic shapes); the compiled code is cached on disk by inductor
(``TORCHINDUCTOR_CACHE_DIR``, by default under the system's temporary folder), so a second
process skips the C++ compile; it still traces every kernel once per batch-size class
(seconds each: ~10 s for a single closed-loop run, ~45 s for a 64-scenario grid).
Where compiling fails (no C++ compiler, an unsupported construct) the kernel warns once
and runs eagerly: same results, eager speed.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch

# Every recompile (a new batch size, GP dictionary size or set of GP rows) is one entry;
# dynamo's default of 8 per kernel would fall back to eager within a long closed-loop run.
RECOMPILE_LIMIT = 64

# A C++ wrapper calls the generated loops directly (the default Python wrapper pays a few us
# per loop): measured 0.60 -> 0.29 ms for a 20-stage Riccati recursion, at twice the
# compile time.
INDUCTOR_OPTIONS = {"cpp_wrapper": True}


class CompiledKernel:
    """``fn`` under ``torch.compile`` (inductor), eager once compiling has failed.

    Results equal the eager function's to roundoff (the fused kernels reorder sums).
    ``backend``: ``torch.compile``'s backend (inductor by default).
    """

    def __init__(self, fn: Callable, backend="inductor"):
        self.fn, self.backend = fn, backend
        self.failed: str | None = None
        self._compiled = None

    def __call__(self, *args, **kwargs):
        if self.failed is not None:
            return self.fn(*args, **kwargs)
        if self._compiled is None:
            import torch._dynamo

            cfg = torch._dynamo.config
            cfg.cache_size_limit = max(cfg.cache_size_limit, RECOMPILE_LIMIT)
            cfg.accumulated_cache_size_limit = max(cfg.accumulated_cache_size_limit,
                                                   4 * RECOMPILE_LIMIT)
            # The GP posterior is an nn.Module: with dynamo's defaults the shapes of its
            # buffers are static, so every sub-batch size (scenarios leaving the batch)
            # would recompile.
            cfg.force_nn_module_property_static_shapes = False
            cfg.force_parameter_static_shapes = False
            options = INDUCTOR_OPTIONS if self.backend == "inductor" else None
            self._compiled = torch.compile(self.fn, backend=self.backend, options=options)
        try:
            return self._compiled(*args, **kwargs)
        except torch._dynamo.exc.TorchDynamoException as err:   # the backend, not the data
            self.failed = f"{type(err).__name__}: {' '.join(str(err).split())[:300]}"
            warnings.warn(f"torch.compile of {self.fn.__name__} failed, running it eagerly "
                          f"({self.failed})", RuntimeWarning, stacklevel=2)
            return self.fn(*args, **kwargs)


_KERNELS: dict[Callable, CompiledKernel] = {}


def kernel(fn: Callable, compile: bool) -> Callable:
    """``fn`` itself, or (``compile``) its shared :class:`CompiledKernel`."""
    if not compile:
        return fn
    if fn not in _KERNELS:
        _KERNELS[fn] = CompiledKernel(fn)
    return _KERNELS[fn]


def matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b``; while compiling, as a broadcast product and sum, which inductor fuses with
    the ops around it (it calls an extern GEMM for every small ``@``)."""
    if torch.compiler.is_compiling():
        return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)
    return a @ b


def solve_spd(M: torch.Tensor, H: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``M^-1 H`` for symmetric ``M [B, m, m]``, ``H [B, m, k]``, and a flag ``[B]`` (int,
    > 0 where ``M`` is not positive definite).

    Cholesky in eager mode; while compiling and for ``m = 2`` the closed form
    ``[[d, -b], [-b, a]] / (a d - b^2)``, which fuses with the ops around it (an extern
    Cholesky call per stage would not).
    """
    if torch.compiler.is_compiling() and M.shape[-1] == 2:
        a, b, d = M[..., 0, 0], M[..., 0, 1], M[..., 1, 1]
        det = a * d - b * b
        inv = torch.stack((torch.stack((d, -b), -1), torch.stack((-b, a), -1)), -2)
        return matmul(inv / det[..., None, None], H), ((a <= 0) | (det <= 0)).to(torch.int32)
    L, info = torch.linalg.cholesky_ex(M)
    return torch.cholesky_solve(H, L), info
