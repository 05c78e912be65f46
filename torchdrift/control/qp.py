"""The ADMM u-step: the box-constrained smoothing QP (paper eq. 33), per scenario.

In scaled controls ``v = u / s`` the problem separates per control dimension ``j``:

    min_v  sum_i P_j s_j^2 (v_{i+1} - v_i)^2 + rho/2 sum_i (v_i - t_i)^2,  lo_j <= v_i <= hi_j

i.e. ``min 1/2 v^T H_j v + g^T v`` with ``H_j = 2 P_j s_j^2 D^T D + rho I`` (``D`` the
first-difference matrix) and ``g = -rho t``. ``H_j`` depends only on the scenario's
``rho``, so it is factored once per ``rho`` (not per ADMM iteration). All scenarios are
first solved without the box by one batched Cholesky solve; that solution is optimal
wherever it is inside the box (the KKT conditions hold with zero multipliers). The
remaining (scenario, dimension) problems go to ProxSuite dense QPs with native box
constraints, built once and warm-started with ``update(g=...)`` (``solver="proxsuite"``,
the default), or to any solver that ``qpsolvers`` knows, by name (stateless solves).

This is the u-step of the paper's split (``ADMMSettings.split = "paper"``); with the
smoothing in the w-step (the default split) the u-step is the box projection.
"""

from __future__ import annotations

import numpy as np
import proxsuite
import qpsolvers
import torch

from torchdrift.errors import ParameterError, SolverError

WARM_START = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT


class SmoothingQP:
    """Batched box-constrained smoothing QP; the Hessian changes only with ``rho``.

    Args:
        horizon: ``N``.
        smoothing: ``[2]`` scaled smoothing weights ``P_j s_j^2``.
        lower, upper: ``[2]`` scaled bounds.
        eps_abs: Absolute tolerance of the QP solver.
        solver: ``"proxsuite"`` or the name of a ``qpsolvers`` solver (e.g. ``"quadprog"``).

    Raises:
        ParameterError: ``solver`` is neither ProxSuite nor installed for ``qpsolvers``.
    """

    def __init__(self, horizon: int, smoothing: torch.Tensor, lower: torch.Tensor,
                 upper: torch.Tensor, eps_abs: float = 1e-10, solver: str = "proxsuite"):
        if solver != "proxsuite" and solver not in qpsolvers.available_solvers:
            raise ParameterError(f"QP solver {solver!r} is not available; choose 'proxsuite' "
                                 f"or one of {sorted(qpsolvers.available_solvers)}")
        self.N, self.eps_abs, self.solver = horizon, eps_abs, solver
        eye = torch.eye(horizon, dtype=smoothing.dtype, device=smoothing.device)
        D = torch.diff(eye, dim=0)                                             # [N-1, N]
        self.DtD = torch.stack([2 * p * (D.T @ D) for p in smoothing])         # [2, N, N]
        self.eye = eye
        self.lower, self.upper = lower, upper
        self._qps: dict[tuple[int, int], proxsuite.proxqp.dense.QP] = {}
        self._qp_rho: dict[tuple[int, int], float] = {}
        self.proxsuite_solves = 0

    def hessians(self, rho: torch.Tensor) -> torch.Tensor:
        """``H [B, 2, N, N]`` for the per-scenario penalties ``rho [B]``."""
        return self.DtD[None] + rho[:, None, None, None] * self.eye

    def solve(self, target: torch.Tensor, rho: torch.Tensor,
              index: torch.Tensor | None = None) -> torch.Tensor:
        """Minimizer ``v [B, N, 2]`` for targets ``t [B, N, 2]`` (scaled controls).

        Args:
            target: ``[B, N, 2]`` targets ``t``.
            rho: ``[B]`` penalties.
            index: ``[B]`` ids of the scenarios (keys of the warm-started ProxSuite QPs;
                ``0..B-1`` by default).
        """
        H = self.hessians(rho)
        g = -rho[:, None, None] * target.transpose(1, 2)                # [B, 2, N]
        v = torch.cholesky_solve(-g.unsqueeze(-1), torch.linalg.cholesky(H)).squeeze(-1)
        lo, hi = self.lower[None, :, None], self.upper[None, :, None]
        outside = ((v < lo) | (v > hi)).any(-1)                        # [B, 2]
        if outside.any():
            ids = range(len(rho)) if index is None else index.tolist()
            for b, j in outside.nonzero().tolist():
                args = (H[b, j].cpu().numpy(), g[b, j].cpu().numpy(), j)
                x = (self._proxsuite(ids[b], float(rho[b]), *args) if self.solver == "proxsuite"
                     else self._qpsolvers(*args))
                v[b, j] = torch.from_numpy(x).to(v)
        return v.transpose(1, 2)

    def _box(self, j: int):
        return np.full(self.N, float(self.lower[j])), np.full(self.N, float(self.upper[j]))

    def _qpsolvers(self, H: np.ndarray, g: np.ndarray, j: int) -> np.ndarray:
        lo, hi = self._box(j)
        x = qpsolvers.solve_qp(H, g, lb=lo, ub=hi, solver=self.solver)
        if x is None:
            raise SolverError(f"QP solver {self.solver!r} found no solution")
        return x

    def _proxsuite(self, b: int, rho: float, H: np.ndarray, g: np.ndarray,
                   j: int) -> np.ndarray:
        key = (b, j)
        qp = self._qps.get(key)
        if qp is None:
            qp = proxsuite.proxqp.dense.QP(self.N, 0, 0, True)
            qp.settings.eps_abs = self.eps_abs
            qp.settings.eps_rel = 0.0
            qp.init(H, g, None, None, None, None, None, *self._box(j))
            self._qps[key] = qp
        else:
            qp.settings.initial_guess = WARM_START
            if self._qp_rho[key] != rho:
                qp.update(H=H, g=g)
            else:
                qp.update(g=g)
        self._qp_rho[key] = rho
        qp.solve()
        self.proxsuite_solves += 1
        return np.asarray(qp.results.x)
