"""Batched iterative LQR (Tassa, Erez & Todorov 2012; paper Sec. II-B, eqs. 8-12).

Solves, for ``B`` independent scenarios at once,

    min_u  sum_{i<N} l(x_i, u_i) + l_f(x_N),   x_{i+1} = f(x_i, u_i),

with the diagonal quadratic cost of :class:`QuadraticCost`. Backward pass with the
full Q-function expansions (the paper abbreviates them)::

    Q_x  = l_x  + A^T V_x          Q_u  = l_u  + B^T V_x
    Q_xx = l_xx + A^T V_xx A       Q_ux = B^T V_xx A      Q_uu = l_uu + B^T V_xx B
    k = -(Q_uu + mu I)^-1 Q_u      K = -(Q_uu + mu I)^-1 Q_ux
    V_x  = Q_x  + K^T Q_uu k + K^T Q_u + Q_ux^T k
    V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K

(second-order dynamics terms dropped, as in iLQR), Levenberg-Marquardt ``mu`` per
scenario, and a backtracking line search whose candidate step sizes are rolled out in
parallel (an extra batch dimension). Jacobians of ``f`` come from the dynamics'
``linearize`` (autograd) for the whole horizon in one call.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from torchdrift.control.result import SolverResult, SolverStatus
from torchdrift.dynamics.integrators import rollout


@dataclass
class QuadraticCost:
    """Diagonal quadratic cost with per-stage targets, batch-first.

    ``l_i(x, u) = sum Q (x - x_t,i)^2 + q.x + sum R (u - u_t,i)^2 + sum R_p (u - c_i)^2`` and
    ``l_f(x) = sum Q_f (x - x_t,N)^2 + q_f.x``.

    Attributes:
        Q, q, Qf, qf: ``[n]`` state weights (quadratic, linear; stage and terminal).
        x_target: ``[B, N+1, n]`` state targets (stage ``N``: the terminal one).
        R: ``[m]`` input weight; ``u_target``: ``[B, N, m]`` input targets.
        penalty: Optional ``[m]`` or per-scenario ``[B, 1, m]`` extra input weight toward
            ``penalty_target [B, N, m]`` (the ADMM augmented-Lagrangian term).
    """

    Q: torch.Tensor
    q: torch.Tensor
    Qf: torch.Tensor
    qf: torch.Tensor
    x_target: torch.Tensor
    R: torch.Tensor
    u_target: torch.Tensor
    penalty: torch.Tensor | None = None
    penalty_target: torch.Tensor | None = None

    def _extra(self, x):
        return (slice(None),) + (None,) * (x.ndim - self.x_target.ndim)

    def total(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Cost ``[B, *S]`` of ``x [B, *S, N+1, n]``, ``u [B, *S, N, m]`` (``S``: candidates)."""
        e = self._extra(x)
        dx = x - self.x_target[e]
        stage = (self.Q * dx[..., :-1, :] ** 2 + self.q * x[..., :-1, :]).sum((-1, -2))
        term = (self.Qf * dx[..., -1, :] ** 2 + self.qf * x[..., -1, :]).sum(-1)
        effort = (self.R * (u - self.u_target[e]) ** 2).sum((-1, -2))
        if self.penalty is not None:
            pen = self.penalty[e] if self.penalty.ndim == 3 else self.penalty
            effort = effort + (pen * (u - self.penalty_target[e]) ** 2).sum((-1, -2))
        return stage + term + effort

    def derivatives(self, x: torch.Tensor, u: torch.Tensor):
        """``l_x [B,N,n], l_u [B,N,m], l_uu diag [m or B,N,m]``, terminal ``V_x [B,n]``."""
        lx = 2 * self.Q * (x[:, :-1] - self.x_target[:, :-1]) + self.q
        lu = 2 * self.R * (u - self.u_target)
        luu = 2 * self.R
        if self.penalty is not None:
            lu = lu + 2 * self.penalty * (u - self.penalty_target)
            luu = luu + 2 * self.penalty
        vx = 2 * self.Qf * (x[:, -1] - self.x_target[:, -1]) + self.qf
        return lx, lu, luu, vx


@dataclass(frozen=True)
class ILQRSettings:
    """iLQR settings.

    Attributes:
        max_iterations: Iteration limit.
        tol: Relative cost-decrease tolerance for convergence.
        mu_init, mu_min, mu_max, mu_factor: Levenberg-Marquardt schedule on ``Q_uu``.
        step_sizes: Line-search candidates, rolled out in parallel.
        accept_ratio: Minimal actual/expected decrease for a step to be accepted.
    """

    max_iterations: int = 50
    tol: float = 1e-9
    mu_init: float = 1e-6
    mu_min: float = 1e-9
    mu_max: float = 1e10
    mu_factor: float = 10.0
    step_sizes: tuple[float, ...] = field(default=(1.0, 0.5, 0.25, 0.1, 0.03, 0.01))
    accept_ratio: float = 1e-4


class ILQR:
    """Batched iLQR on a dynamics object with ``step(x, u)`` and ``linearize(x, u)``.

    Args:
        dynamics: ``step(x [B,*,n], u [B,*,m]) -> [B,*,n]`` and
            ``linearize(x [B,N,n], u [B,N,m]) -> (A [B,N,n,n], B [B,N,n,m])``.
        settings: :class:`ILQRSettings`.
    """

    def __init__(self, dynamics, settings: ILQRSettings | None = None):
        self.dynamics = dynamics
        self.settings = settings or ILQRSettings()

    def backward(self, A, Bm, cost: QuadraticCost, x, u, mu):
        """Gains ``k [B,N,m]``, ``K [B,N,m,n]``, expected-decrease terms ``[B]`` and a
        per-scenario flag of a non-positive-definite ``Q_uu``.

        Per step the expansions are taken jointly over ``z = [x; u]`` with
        ``F = [A B]``: ``Q_z = l_z + F^T V_x`` and ``Q_zz = l_zz + F^T V_xx F``.
        """
        lx, lu, luu, vx = cost.derivatives(x, u)
        Bsz, N, m = u.shape
        n = x.shape[-1]
        F = torch.cat((A, Bm), -1)                                  # [B, N, n, n+m]
        Ft = F.transpose(-1, -2)
        lz = torch.cat((lx, lu), -1)                                # [B, N, n+m]
        lzz = torch.diag_embed(torch.cat((2 * cost.Q.expand(Bsz, N, n), luu.expand(Bsz, N, m)),
                                         -1))
        Vx = vx
        Vxx = torch.diag_embed(2 * cost.Qf).expand(Bsz, n, n)
        reg = mu[:, None, None] * torch.eye(m, dtype=x.dtype)
        ks, Ks = [None] * N, [None] * N
        dV1 = x.new_zeros(Bsz)
        dV2 = x.new_zeros(Bsz)
        bad = torch.zeros(Bsz, dtype=torch.bool)
        for i in reversed(range(N)):
            Qz = lz[:, i] + (Ft[:, i] @ Vx.unsqueeze(-1)).squeeze(-1)
            Qzz = lzz[:, i] + Ft[:, i] @ Vxx @ F[:, i]
            Qx, Qu = Qz[:, :n], Qz[:, n:]
            Qxx, Qux, Quu = Qzz[:, :n, :n], Qzz[:, n:, :n], Qzz[:, n:, n:]
            L, info = torch.linalg.cholesky_ex(Quu + reg)
            bad |= info > 0
            sol = -torch.cholesky_solve(torch.cat((Qu.unsqueeze(-1), Qux), -1), L)
            k, K = sol[..., 0], sol[..., 1:]
            # Full updates (Tassa et al. 2012, eq. 11): exact also when mu > 0.
            Kt, Quxt = K.transpose(-1, -2), Qux.transpose(-1, -2)
            Quu_k = (Quu @ k.unsqueeze(-1)).squeeze(-1)
            Vx = Qx + (Kt @ (Quu_k + Qu).unsqueeze(-1)).squeeze(-1) + (
                Quxt @ k.unsqueeze(-1)).squeeze(-1)
            KtQux = Kt @ Qux
            Vxx = Qxx + Kt @ Quu @ K + KtQux + KtQux.transpose(-1, -2)
            Vxx = 0.5 * (Vxx + Vxx.transpose(-1, -2))
            dV1 = dV1 + (k * Qu).sum(-1)
            dV2 = dV2 + 0.5 * (k * Quu_k).sum(-1)
            ks[i], Ks[i] = k, K
        k, K = torch.stack(ks, 1), torch.stack(Ks, 1)
        return torch.nan_to_num(k), torch.nan_to_num(K), dV1, dV2, bad

    def forward(self, x, u, k, K, alphas):
        """Roll out all step sizes at once: ``x [B,S,N+1,n]``, ``u [B,S,N,m]``."""
        S = alphas.shape[0]
        xs = [x[:, None, 0].expand(-1, S, -1)]
        us = []
        a = alphas[None, :, None]
        for i in range(u.shape[1]):
            dx = xs[-1] - x[:, None, i]
            ui = u[:, None, i] + a * k[:, None, i] + (K[:, None, i] @ dx.unsqueeze(-1)).squeeze(-1)
            us.append(ui)
            xs.append(self.dynamics.step(xs[-1], ui))
        return torch.stack(xs, 2), torch.stack(us, 2)

    def solve(self, x0: torch.Tensor, u_init: torch.Tensor, cost: QuadraticCost,
              max_iterations: int | None = None, mu: torch.Tensor | None = None,
              x_init: torch.Tensor | None = None):
        """Minimize ``cost`` from ``x0 [B, n]``, starting at ``u_init [B, N, m]``.

        ``x_init [B, N+1, n]``, if given, must be the rollout of ``u_init`` from ``x0``
        (it saves that rollout when the caller has it, e.g. between ADMM iterations).

        Returns:
            :class:`SolverResult` (``primal_residual``/``dual_residual`` are zeros) and
            the final regularization ``mu [B]`` (to continue a warm solve).
        """
        st = self.settings
        t0 = time.perf_counter()
        max_iterations = st.max_iterations if max_iterations is None else max_iterations
        Bsz = x0.shape[0]
        alphas = torch.tensor(st.step_sizes, dtype=x0.dtype)
        mu = torch.full((Bsz,), st.mu_init, dtype=x0.dtype) if mu is None else mu.clone()
        u = u_init.clone()
        x = rollout(self.dynamics.step, x0, u) if x_init is None else x_init
        J = cost.total(x, u)
        failed = ~torch.isfinite(J)
        converged = torch.zeros(Bsz, dtype=torch.bool)
        it = 0
        while it < max_iterations and not bool((converged | failed).all()):
            it += 1
            A, Bm = self.dynamics.linearize(x[:, :-1], u)
            k, K, dV1, dV2, bad = self.backward(A, Bm, cost, x, u, mu)
            if bad.any():
                mu = torch.where(bad, (mu * st.mu_factor).clamp(max=st.mu_max), mu)
                continue
            xn, un = self.forward(x, u, k, K, alphas)
            Jn = cost.total(xn, un)                                     # [B, S]
            expected = -(alphas * dV1[:, None] + alphas**2 * dV2[:, None])
            ratio = (J[:, None] - Jn) / expected.clamp(min=1e-300)
            ok = torch.isfinite(Jn) & (Jn < J[:, None]) & (ratio > st.accept_ratio)
            any_ok = ok.any(1) & ~converged & ~failed
            first = ok.float().argmax(1)                                # largest accepted step
            sel = first[:, None]
            x_new = xn.gather(1, sel[:, :, None, None].expand(-1, 1, *xn.shape[2:]))[:, 0]
            u_new = un.gather(1, sel[:, :, None, None].expand(-1, 1, *un.shape[2:]))[:, 0]
            J_new = Jn.gather(1, sel)[:, 0]
            scale = st.tol * J.abs().clamp(min=1e-12)
            # Converged: the model predicts no decrease, or the accepted step gained nothing.
            stationary = (-expected[:, 0]).abs() <= scale
            small_step = any_ok & (J - J_new <= scale)
            x = torch.where(any_ok[:, None, None], x_new, x)
            u = torch.where(any_ok[:, None, None], u_new, u)
            J = torch.where(any_ok, J_new, J)
            converged |= (stationary | small_step) & ~failed
            mu = torch.where(any_ok, (mu / st.mu_factor).clamp(min=st.mu_min),
                             (mu * st.mu_factor).clamp(max=st.mu_max))
            failed |= ~any_ok & (mu >= st.mu_max)
        status = torch.full((Bsz,), int(SolverStatus.MAX_ITERATIONS), dtype=torch.long)
        status[converged] = int(SolverStatus.CONVERGED)
        status[failed & ~converged] = int(SolverStatus.FAILED)
        zeros = x0.new_zeros(Bsz)
        return SolverResult(x=x, u=u, cost=J, status=status, iterations=it,
                            primal_residual=zeros, dual_residual=zeros,
                            solve_time=time.perf_counter() - t0), mu
