"""Solver results and statuses (one status per scenario)."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import torch


class SolverStatus(enum.IntEnum):
    """Outcome of a solve, per scenario."""

    CONVERGED = 0
    MAX_ITERATIONS = 1
    FAILED = 2


@dataclass
class SolverResult:
    """Result of a batched OCP solve.

    Attributes:
        x: ``[B, N+1, 6]`` belief trajectory rolled out with ``u``.
        u: ``[B, N, 2]`` controls; always finite and within the bounds.
        cost: ``[B]`` OCP cost of ``(x, u)``.
        status: ``[B]`` int tensor of :class:`SolverStatus` values.
        iterations: Outer iterations run (ADMM iterations, or iLQR iterations).
        primal_residual: ``[B]`` final ``||w - u||`` (scaled controls; 0 for plain iLQR).
        dual_residual: ``[B]`` final ``rho ||u - u_prev||`` (scaled controls).
        solve_time: Wall time of the solve in s.
    """

    x: torch.Tensor
    u: torch.Tensor
    cost: torch.Tensor
    status: torch.Tensor
    iterations: int
    primal_residual: torch.Tensor
    dual_residual: torch.Tensor
    solve_time: float

    def statuses(self) -> list[SolverStatus]:
        """Per-scenario statuses as enum members."""
        return [SolverStatus(int(s)) for s in self.status]
