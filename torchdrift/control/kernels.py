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

A call through ``torch.compile``'s wrapper costs ~70-90 us of Python on top of the compiled
code (measured on the nominal kernels, one thread), ~1 ms of a 7 ms nominal MPC step with
its 13 kernel calls. A :class:`CompiledKernel` therefore checks dynamo's own guards for the
graphs it has compiled (the same guard managers, ~10-15 us) and runs the matching graph's
transformed bytecode directly; where none matches it calls through the wrapper (which
compiles a new graph as usual). Without those dynamo internals (another torch version) it
always calls through the wrapper.
"""

from __future__ import annotations

import types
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
        self._graphs = _CompiledGraphs(fn)

    def __call__(self, *args, **kwargs):
        if self.failed is not None:
            return self.fn(*args, **kwargs)
        graph = self._graphs.match(args, kwargs)
        if graph is not None:
            return graph(*args, **kwargs)
        if self._compiled is None:
            self._compiled = self._compile()
        before = self._graphs.entries()
        try:
            out = self._compiled(*args, **kwargs)
        except torch._dynamo.exc.TorchDynamoException as err:   # the backend, not the data
            self.failed = f"{type(err).__name__}: {' '.join(str(err).split())[:300]}"
            warnings.warn(f"torch.compile of {self.fn.__name__} failed, running it eagerly "
                          f"({self.failed})", RuntimeWarning, stacklevel=2)
            return self.fn(*args, **kwargs)
        self._graphs.refresh(before)
        return out

    def _compile(self) -> Callable:
        import torch._dynamo  # binds torch._dynamo, which the except clause above names

        cfg = torch._dynamo.config
        cfg.cache_size_limit = max(cfg.cache_size_limit, RECOMPILE_LIMIT)
        cfg.accumulated_cache_size_limit = max(cfg.accumulated_cache_size_limit,
                                               4 * RECOMPILE_LIMIT)
        # The GP posterior is an nn.Module: with dynamo's defaults the shapes of its
        # buffers are static, so every sub-batch size (scenarios leaving the batch) would
        # recompile.
        cfg.force_nn_module_property_static_shapes = False
        cfg.force_parameter_static_shapes = False
        options = INDUCTOR_OPTIONS if self.backend == "inductor" else None
        return torch.compile(self.fn, backend=self.backend, options=options)


class _CompiledGraphs:
    """The graphs dynamo has compiled for ``fn`` with this kernel's backend, each as its
    guard manager and its transformed bytecode as a function, to be called without
    ``torch.compile``'s wrapper.

    ``match(args, kwargs)`` returns the first graph whose guards pass (dynamo's order:
    the most recently compiled first), ``None`` when none does or the internals it reads
    (``torch._C._dynamo.eval_frame._debug_get_cache_entry_list``) are missing. Dynamo
    keeps the graphs of every ``torch.compile`` of a function in one cache and also checks
    the backend; the backend of this kernel is that of the first graph its own call added.
    """

    def __init__(self, fn: Callable):
        code = fn.__code__
        self.fn = fn
        self.names = code.co_varnames[:code.co_argcount + code.co_kwonlyargcount]
        defaults = fn.__defaults__ or ()
        self.defaults = dict(zip(code.co_varnames[code.co_argcount - len(defaults):
                                                  code.co_argcount], defaults))
        self.defaults.update(fn.__kwdefaults__ or {})
        self.graphs: list[tuple] = []
        self.backend = None
        self._made: dict = {}          # id(transformed code) -> (its code, its function)

    def entries(self) -> list:
        """Dynamo's cache entries of ``fn`` (empty without the internals)."""
        try:
            from torch._C._dynamo.eval_frame import _debug_get_cache_entry_list

            return [(e.backend, e.guard_manager, e.code)
                    for e in _debug_get_cache_entry_list(self.fn.__code__)]
        except (ImportError, AttributeError, TypeError):
            return []

    def refresh(self, before: list) -> None:
        """Re-read the graphs after a call through the wrapper; ``before``: the
        :meth:`entries` before that call."""
        entries = self.entries()
        if self.backend is None:
            seen = {id(code) for *_, code in before}
            added = [backend for backend, _, code in entries if id(code) not in seen]
            self.backend = added[0] if added else None
        fn, made = self.fn, {}
        for backend, _, code in entries:        # keep the functions of graphs already made
            if backend is not self.backend:
                continue
            old = self._made.get(id(code))
            if old is None or old[0] is not code:
                old = (code, types.FunctionType(code, fn.__globals__, fn.__name__,
                                                fn.__defaults__, fn.__closure__))
                old[1].__kwdefaults__ = fn.__kwdefaults__
            made[id(code)] = old
        self._made = made
        self.graphs = [(guards, made[id(code)][1]) for backend, guards, code in entries
                       if backend is self.backend]

    def match(self, args: tuple, kwargs: dict) -> Callable | None:
        if not self.graphs:
            return None
        frame_locals = {**self.defaults, **dict(zip(self.names, args)), **kwargs}
        for guards, function in self.graphs:
            if guards.check(frame_locals):
                return function
        return None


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
