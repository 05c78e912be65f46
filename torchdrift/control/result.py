"""Solver results, statuses (one per scenario), warm starts and a time breakdown."""

from __future__ import annotations

import enum
import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, replace

import torch


class SolverStatus(enum.IntEnum):
    """Outcome of a solve, per scenario."""

    CONVERGED = 0
    MAX_ITERATIONS = 1
    FAILED = 2
    SKIPPED = 3           # not solved: the caller marked the scenario inactive


@dataclass
class WarmStart:
    """Solver state to restart from (the previous solution of the same scenarios).

    Attributes:
        x: ``[B, N+1, 6]`` predicted beliefs of ``u``.
        u: ``[B, N, 2]`` controls (physical units).
        y: ``[B, N, 2]`` scaled ADMM duals (zeros: no bound was active).
        K: ``[B, N, 2, 8]`` feedback gains on ``[xbar - x; u_prev - u_prev]`` of the last
            backward pass (the new initial guess tracks ``x`` with them), or ``None``.
        rho: ``[B]`` ADMM penalties, or ``None``.
        mu: ``[B]`` Levenberg-Marquardt regularization of the iLQR, or ``None``.
        second_order: ``[B]`` bool, the scenarios whose plan converged (their next solve,
            from it shifted, starts the iLQR in its second-order phase), or ``None``.
        costates: ``[B, N, n]`` the cost-to-go gradients ``V_x'`` of the last backward pass
            (``n``: the belief's size), or ``None``: a second-order start weighs the
            dynamics' Hessians in its first iteration with them (shifted), where without
            them that iteration is Gauss-Newton's.
    """

    x: torch.Tensor
    u: torch.Tensor
    y: torch.Tensor
    K: torch.Tensor | None = None
    rho: torch.Tensor | None = None
    mu: torch.Tensor | None = None
    second_order: torch.Tensor | None = None
    costates: torch.Tensor | None = None

    def shifted(self) -> WarmStart:
        """Shift the trajectories by one step, repeating the last (the MPC warm start)."""
        sh = lambda t: None if t is None else torch.cat((t[:, 1:], t[:, -1:]), 1)  # noqa: E731
        return WarmStart(sh(self.x), sh(self.u), sh(self.y), sh(self.K), self.rho, self.mu,
                         self.second_order, sh(self.costates))

    def select(self, index: torch.Tensor) -> WarmStart:
        """The warm start of the scenarios ``index``."""
        return WarmStart(**{f.name: None if getattr(self, f.name) is None
                            else getattr(self, f.name)[index] for f in fields(self)})

    def with_rows(self, rows: torch.Tensor, source: torch.Tensor) -> WarmStart:
        """A copy with the scenarios ``rows [k]`` replaced by the scenarios ``source [k]``."""
        return _with_rows(self, rows, source)


class Profile:
    """Accumulated wall time (s) and call counts of named solver components."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)
        self.counts: dict[str, int] = defaultdict(int)

    @contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t0
            self.counts[name] += 1

    def as_dict(self) -> dict[str, dict[str, float]]:
        return {k: {"seconds": v, "calls": self.counts[k]} for k, v in self.seconds.items()}


@dataclass
class SolverResult:
    """Result of a batched OCP solve (iLQR and ADMM-iLQR alike).

    Attributes:
        x: ``[B, N+1, 6]`` belief trajectory rolled out with ``u``.
        u: ``[B, N, 2]`` controls; always finite (ADMM: within the bounds).
        cost: ``[B]`` OCP cost of ``(x, u)``.
        status: ``[B]`` int tensor of :class:`SolverStatus` values.
        iterations: ``[B]`` outer iterations per scenario (ADMM iterations after the
            first w-step, 0 when that step was feasible; iLQR: iLQR iterations).
        primal_residual: ``[B]`` final ``||(w - u)/s||_inf`` (0 for plain iLQR).
        dual_residual: ``[B]`` final ``rho ||(u - u_prev)/s||_inf`` (0 for plain iLQR).
        solve_time: Wall time of the solve in s.
        warm_start: The state to restart the next solve from (shift it for an MPC).
        profile: Time per component (``linearize``, ``backward``, ``rollout``, ``qp``, ...).
        ilqr_iterations: ``[B]`` iLQR iterations spent per scenario in total.
        gradient: ``[B, N, 2]`` cost gradient with respect to the controls (iLQR: ``Q_u``
            of the last backward pass), or ``None``.
        twin: ``[B]`` long, the row whose solution each row got instead of its own solve
            (:meth:`~torchdrift.control.MPC.step`'s ``twins``; ``-1``: solved), or ``None``.
    """

    x: torch.Tensor
    u: torch.Tensor
    cost: torch.Tensor
    status: torch.Tensor
    iterations: torch.Tensor
    primal_residual: torch.Tensor
    dual_residual: torch.Tensor
    solve_time: float
    warm_start: WarmStart | None = None
    profile: Profile = field(default_factory=Profile, repr=False)
    ilqr_iterations: torch.Tensor | None = None
    gradient: torch.Tensor | None = None
    twin: torch.Tensor | None = None

    def with_rows(self, rows: torch.Tensor, source: torch.Tensor) -> SolverResult:
        """A copy with the scenarios ``rows [k]`` replaced by the scenarios ``source [k]``
        (every per-scenario tensor, the warm start's too; e.g. rows not solved because
        they equal others)."""
        out = _with_rows(self, rows, source)
        return out if self.warm_start is None else replace(
            out, warm_start=self.warm_start.with_rows(rows, source))

    def with_rows_of(self, other: SolverResult, rows: torch.Tensor,
                     source: torch.Tensor | None = None) -> SolverResult:
        """A copy with the scenarios ``rows [k]`` taken from the scenarios ``source [k]`` of
        ``other`` (default: the same rows, ``other`` a solve of the same batch; every
        per-scenario tensor, the warm start's too), its solve time added."""
        source = rows if source is None else source
        out = _with_rows(self, rows, source, other)
        if self.warm_start is not None:
            out = replace(out, warm_start=_with_rows(self.warm_start, rows, source,
                                                     other.warm_start))
        return replace(out, solve_time=self.solve_time + other.solve_time)

    def statuses(self) -> list[SolverStatus]:
        """Per-scenario statuses as enum members."""
        return [SolverStatus(int(s)) for s in self.status]


def _with_rows(result, rows: torch.Tensor, source: torch.Tensor, other=None):
    """``result`` (a dataclass) with rows ``rows`` of its tensor fields replaced by rows
    ``source`` of ``other``'s (default: its own; the others shared, not copied)."""
    other = result if other is None else other
    values = {}
    for f in fields(result):
        t = getattr(result, f.name)
        if isinstance(t, torch.Tensor):
            values[f.name] = t.index_copy(0, rows, getattr(other, f.name)[source])
    return replace(result, **values)
