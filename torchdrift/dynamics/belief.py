"""Belief-space dynamics with a learned residual (paper eqs. 21-22).

Belief ``xbar = [mu, diag(Sigma)]`` (``[*B, 6]``) evolves as

    mu+    = f_n(mu, u) + g_mu(mu, u)
    Sigma+ = Sigma + g_Sigma(mu, u)

where ``g`` is a :class:`Residual`: any differentiable ``(x [*B,3], u [*B,2]) ->
(mean [*B,3], variance [*B,3])`` that treats the leading dimension ``B`` as the
scenario (so that a batch of per-scenario GPs plugs in). :class:`ZeroResidual` is the
nominal model. Jacobians come from reverse-mode autograd, for all points of the horizon at once.
"""

from __future__ import annotations

from typing import Protocol

import torch

from torchdrift.dynamics.nominal import NominalModel


class Residual(Protocol):
    """A learned one-step residual with mean and variance."""

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x [B, *T, 3], u [B, *T, 2] -> (mean [B, *T, 3], variance [B, *T, 3])``."""
        ...


class ZeroResidual:
    """The nominal model's residual: zero mean, zero variance."""

    def __call__(self, x, u):
        zero = torch.zeros_like(x)
        return zero, zero


class BeliefDynamics:
    """Discrete belief dynamics ``F(xbar, u)`` of the nominal model plus a residual.

    Args:
        nominal: The nominal model ``f_n``.
        residual: The residual ``g``; ``None`` means :class:`ZeroResidual`.
    """

    state_dim = 6
    input_dim = 2

    def __init__(self, nominal: NominalModel | None = None, residual: Residual | None = None):
        self.nominal = nominal or NominalModel()
        self.residual = residual or ZeroResidual()
        self.dt = self.nominal.dt

    def moments(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``[f_n(x, u) + g_mu(x, u), g_Sigma(x, u)]`` of shape ``[B, *T, 6]``."""
        mean, var = self.residual(x, u)
        return torch.cat((self.nominal.step(x, u) + mean, var), dim=-1)

    def step(self, xbar: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``xbar+ [B, *T, 6]`` from ``xbar [B, *T, 6]`` and ``u [B, *T, 2]`` (eq. 22)."""
        h = self.moments(xbar[..., :3], u)
        return torch.cat((h[..., :3], xbar[..., 3:] + h[..., 3:]), dim=-1)

    def linearize(self, xbar: torch.Tensor, u: torch.Tensor):
        """Jacobians ``A = dF/dxbar [B, T, 6, 6]`` and ``B = dF/du [B, T, 6, 2]``.

        One reverse-mode pass per output of ``moments`` over the whole batch and horizon
        (each point's output depends on that point's input only, so the gradient of the
        summed output is the per-point Jacobian row).

        Args:
            xbar: ``[B, T, 6]`` beliefs along a trajectory.
            u: ``[B, T, 2]`` inputs.
        """
        with torch.enable_grad():
            z = torch.cat((xbar[..., :3], u), dim=-1).detach().requires_grad_(True)
            h = self.moments(z[..., :3], z[..., 3:])
            rows = [torch.autograd.grad(h[..., i].sum(), z, retain_graph=i < 5,
                                        allow_unused=True)[0] for i in range(6)]
        J = torch.stack([torch.zeros_like(z) if r is None else r for r in rows], dim=-2)
        A = J.new_zeros(*J.shape[:-2], 6, 6)
        A[..., :, :3] = J[..., :3]
        A[..., 3:, 3:] += torch.eye(3, dtype=J.dtype)
        return A, J[..., 3:].contiguous()
