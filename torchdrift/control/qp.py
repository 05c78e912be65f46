"""The ADMM u-step: the box-constrained smoothing QP (paper eq. 33), per scenario.

In scaled controls ``v = u / s`` the problem separates per control dimension ``j``:

    min_v  sum_i P_j s_j^2 (v_{i+1} - v_i)^2 + rho/2 sum_i (v_i - t_i)^2,  lo_j <= v_i <= hi_j

i.e. ``min 1/2 v^T H_j v + g^T v`` with ``H_j = 2 P_j s_j^2 D^T D + rho I`` (``D`` the
first-difference matrix) and ``g = -rho t``. ``H_j`` depends only on the scenario's
``rho``, so it is factored once per ``rho`` (not per ADMM iteration). All scenarios are
first solved without the box by one batched Cholesky solve; that solution is optimal
wherever it is inside the box (the KKT conditions hold with zero multipliers). The
remaining (scenario, dimension) problems go to ProxSuite dense QPs with native box
constraints, built once and warm-started with ``update(g=...)``.
"""

from __future__ import annotations

import numpy as np
import proxsuite
import torch

WARM_START = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT


class SmoothingQP:
    """Batched box-constrained smoothing QP; the Hessian changes only with ``rho``.

    Args:
        horizon: ``N``.
        smoothing: ``[2]`` scaled smoothing weights ``P_j s_j^2``.
        lower, upper: ``[2]`` scaled bounds.
        eps_abs: ProxSuite absolute tolerance.
    """

    def __init__(self, horizon: int, smoothing: torch.Tensor, lower: torch.Tensor,
                 upper: torch.Tensor, eps_abs: float = 1e-10):
        self.N, self.eps_abs = horizon, eps_abs
        D = torch.diff(torch.eye(horizon, dtype=smoothing.dtype), dim=0)       # [N-1, N]
        self.DtD = torch.stack([2 * p * (D.T @ D) for p in smoothing])         # [2, N, N]
        self.eye = torch.eye(horizon, dtype=smoothing.dtype)
        self.lower, self.upper = lower, upper
        self.rho: torch.Tensor | None = None
        self._qps: dict[tuple[int, int], proxsuite.proxqp.dense.QP] = {}
        self._qp_rho: dict[tuple[int, int], float] = {}
        self.proxsuite_solves = 0

    def set_rho(self, rho: torch.Tensor) -> None:
        """Per-scenario penalties ``rho [B]``: rebuild the Hessians ``[B, 2, N, N]``."""
        if self.rho is not None and self.rho.shape == rho.shape and torch.equal(self.rho, rho):
            return
        self.rho = rho.clone()
        self.H = self.DtD[None] + rho[:, None, None, None] * self.eye
        self.L = torch.linalg.cholesky(self.H)

    def solve(self, target: torch.Tensor) -> torch.Tensor:
        """Minimizer ``v [B, N, 2]`` for targets ``t [B, N, 2]`` (scaled controls)."""
        g = -self.rho[:, None, None] * target.transpose(1, 2)           # [B, 2, N]
        v = torch.cholesky_solve(-g.unsqueeze(-1), self.L).squeeze(-1)
        lo, hi = self.lower[None, :, None], self.upper[None, :, None]
        outside = ((v < lo) | (v > hi)).any(-1)                        # [B, 2]
        if outside.any():
            for b, j in outside.nonzero().tolist():
                v[b, j] = torch.from_numpy(self._proxsuite(b, j, g[b, j].numpy())).to(v)
        return v.transpose(1, 2)

    def _proxsuite(self, b: int, j: int, g: np.ndarray) -> np.ndarray:
        key, rho = (b, j), float(self.rho[b])
        qp = self._qps.get(key)
        if qp is None:
            qp = proxsuite.proxqp.dense.QP(self.N, 0, 0, True)
            qp.settings.eps_abs = self.eps_abs
            qp.settings.eps_rel = 0.0
            lo = np.full(self.N, float(self.lower[j]))
            hi = np.full(self.N, float(self.upper[j]))
            qp.init(self.H[b, j].numpy(), g, None, None, None, None, None, lo, hi)
            self._qps[key] = qp
        else:
            qp.settings.initial_guess = WARM_START
            if self._qp_rho[key] != rho:
                qp.update(H=self.H[b, j].numpy(), g=g)
            else:
                qp.update(g=g)
        self._qp_rho[key] = rho
        qp.solve()
        self.proxsuite_solves += 1
        return np.asarray(qp.results.x)
