"""Batched discrete LQR around drift equilibria (a simple reference controller).

``K = (R + B^T P B)^-1 B^T P A`` with ``P`` from the Riccati iteration
``P <- Q + A^T P A - A^T P B K`` run to convergence for all scenarios at once. Used to
generate synthetic lap data and for the plant diagnostic; the paper's controller is the
ADMM-iLQR MPC.
"""

from __future__ import annotations

import torch

from torchdrift.control.ocp import OCPSettings
from torchdrift.dynamics.nominal import NominalModel


def drift_lqr_gains(model: NominalModel, x_eq: torch.Tensor, u_eq: torch.Tensor,
                    Q=OCPSettings.Q, R=OCPSettings.R, iterations: int = 2000) -> torch.Tensor:
    """Gains ``K [B, 2, 3]`` (``u = u_eq - K (x - x_eq)``) of the model linearized at equilibria.

    Args:
        model: Discrete model with ``step``.
        x_eq, u_eq: ``[B, 3]``, ``[B, 2]`` equilibria.
        Q, R: Diagonal weights (the OCP's, :class:`OCPSettings`, by default).
        iterations: Riccati iterations.
    """
    with torch.enable_grad():
        xr = x_eq.detach().requires_grad_(True)
        ur = u_eq.detach().requires_grad_(True)
        out = model.step(xr, ur)
        rows = [torch.autograd.grad(out[:, i].sum(), (xr, ur), retain_graph=i < 2)
                for i in range(3)]
    A = torch.stack([r[0] for r in rows], 1)
    B = torch.stack([r[1] for r in rows], 1)
    Qm = torch.diag(torch.tensor(Q, dtype=x_eq.dtype, device=x_eq.device))
    Rm = torch.diag(torch.tensor(R, dtype=x_eq.dtype, device=x_eq.device))
    At, Bt = A.transpose(1, 2), B.transpose(1, 2)
    P = Qm.expand_as(A).clone()
    for _ in range(iterations):
        K = torch.linalg.solve(Rm + Bt @ P @ B, Bt @ P @ A)
        P_new = Qm + At @ P @ A - At @ P @ B @ K
        if torch.allclose(P_new, P, rtol=1e-12, atol=0):
            P = P_new
            break
        P = P_new
    return torch.linalg.solve(Rm + Bt @ P @ B, Bt @ P @ A)
