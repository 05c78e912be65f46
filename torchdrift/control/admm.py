"""ADMM-based iLQR (paper Sec. IV-B, eqs. 27-33), batched over scenarios.

With the consensus copy ``w`` of the controls, scaled controls ``(.)/s`` and the
scaled dual ``y = lambda / rho``, each iteration does

    w-step  (eq. 32)  iLQR on  L + rho/2 ||(w - u)/s + y||^2         (dynamics only)
    u-step  (eq. 33)  min sum ||u_{i+1} - u_i||^2_P + rho/2 ||(w - u)/s + y||^2  s.t. box
    y-step  (eq. 31)  y += (w - u)/s

and stops when the primal residual ``||(w - u)/s||_inf`` and the dual residual
``rho ||(u - u_prev)/s||_inf`` fall below their tolerances. ``rho`` adapts per scenario
by residual balancing (Boyd et al. 2011, Sec. 3.4.1): every ``rho_update_every``
iterations it doubles when the primal residual exceeds ``rho_balance`` times the dual
one and halves in the opposite case (the scaled dual ``y`` is rescaled to match). On the
drift OCP a too small ``rho`` lets ADMM cycle (the problem is nonconvex through the
dynamics and the GP), a too large one slows it; no single value served every problem.
Over-relaxation (``relaxation``) speeds the consensus up. The returned controls are the
cheaper of the ``u`` iterate and the clamped ``w`` iterate (both inside the box), the
returned beliefs their rollout.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from torchdrift._checks import require_last_dim, require_positive
from torchdrift.control.ilqr import ILQR, ILQRSettings, QuadraticCost
from torchdrift.control.ocp import DriftOCP, stage_references
from torchdrift.control.qp import SmoothingQP
from torchdrift.control.result import SolverResult, SolverStatus
from torchdrift.errors import StateError


@dataclass(frozen=True)
class ADMMSettings:
    """ADMM-iLQR settings.

    Attributes:
        rho: Initial penalty on the scaled consensus ``(w - u)/s``.
        adaptive_rho: Residual balancing of ``rho`` per scenario.
        rho_balance: Residual ratio that triggers a ``rho`` change.
        rho_update_every: Iterations between ``rho`` updates.
        rho_min, rho_max: Range of ``rho``.
        relaxation: Over-relaxation ``alpha`` in ``[1, 2)`` (Boyd et al. 2011, Sec. 3.4.3):
            the u- and y-steps use ``alpha w + (1 - alpha) u_prev`` instead of ``w``.
        max_iterations: ADMM iteration limit.
        ilqr_iterations: iLQR iterations per w-step (an inexact, warm-started w-step).
        eps_primal, eps_dual: Residual tolerances (scaled controls, inf-norm).
        ilqr: Settings of the inner iLQR.
    """

    rho: float = 30.0
    adaptive_rho: bool = True
    rho_balance: float = 5.0
    rho_update_every: int = 5
    rho_min: float = 10.0
    rho_max: float = 1000.0
    relaxation: float = 1.8
    max_iterations: int = 200
    ilqr_iterations: int = 2
    eps_primal: float = 1e-5
    eps_dual: float = 1e-5
    ilqr: ILQRSettings = field(default_factory=ILQRSettings)

    def __post_init__(self):
        for name in ("rho", "eps_primal", "eps_dual"):
            require_positive(f"ADMMSettings.{name}", getattr(self, name))


@dataclass
class WarmStart:
    """ADMM state to restart from.

    Attributes:
        x: ``[B, N+1, 6]`` predicted beliefs of ``u`` (the trajectory the guess tracks).
        u, w: ``[B, N, 2]`` controls and their consensus copy (physical units).
        y: ``[B, N, 2]`` scaled duals.
    """

    x: torch.Tensor
    u: torch.Tensor
    w: torch.Tensor
    y: torch.Tensor

    def shifted(self) -> WarmStart:
        """Shift by one step, repeating the last (the MPC warm start of the paper)."""
        sh = lambda t: torch.cat((t[:, 1:], t[:, -1:]), dim=1)  # noqa: E731
        return WarmStart(sh(self.x), sh(self.u), sh(self.w), sh(self.y))


class ADMMiLQR:
    """Batched ADMM-iLQR solver of a :class:`~torchdrift.control.ocp.DriftOCP`.

    Example:
        >>> solver = ADMMiLQR(DriftOCP(), ADMMSettings())
        >>> res = solver.solve(x0, x_ref, u_ref)           # [B,3], [B,3], [B,2]
        >>> res.u[:, 0]                                    # first controls [B, 2]
    """

    def __init__(self, ocp: DriftOCP | None = None, settings: ADMMSettings | None = None):
        self.ocp = ocp or DriftOCP()
        self.settings = settings or ADMMSettings()
        self.ilqr = ILQR(self.ocp.dynamics, self.settings.ilqr)
        self._qp: SmoothingQP | None = None
        self.last_warm_start: WarmStart | None = None

    def _smoothing_qp(self, w: dict[str, torch.Tensor]) -> SmoothingQP:
        if self._qp is None:
            s = w["scale"]
            self._qp = SmoothingQP(self.ocp.horizon, w["P"] * s**2, w["u_min"] / s,
                                   w["u_max"] / s)
        return self._qp

    def _stabilized_guess(self, xbar0, warm: WarmStart, cost, x_ref, u_ref):
        """Initial w: the warm-start trajectory tracked in closed loop by LQR gains.

        The drift equilibrium is a saddle, so an open-loop rollout of the warm start from a
        new ``x0`` can leave the drift; the time-varying LQR gains of the OCP linearized at
        the references (``x_ref [B, N+1, 3]``, ``u_ref [B, N, 2]``) keep the rollout near
        the warm-start beliefs ``warm.x``.
        """
        w_warm, x_warm = warm.w, warm.x
        N = w_warm.shape[1]
        xbar_ref = torch.cat((x_ref, torch.zeros_like(x_ref)), -1)
        A, Bm = self.ocp.dynamics.linearize(xbar_ref[:, :-1], u_ref)
        mu = xbar0.new_full((xbar0.shape[0],), self.settings.ilqr.mu_init)
        _, K, _, _, _ = self.ilqr.backward(A, Bm, cost, xbar_ref, u_ref, mu)
        xs, us = [xbar0], []
        for i in range(N):
            ui = w_warm[:, i] + (K[:, i] @ (xs[-1] - x_warm[:, i]).unsqueeze(-1)).squeeze(-1)
            us.append(self.ocp.clamp(ui))
            xs.append(self.ocp.dynamics.step(xs[-1], us[-1]))
        return torch.stack(us, 1)

    def _balance(self, rho, y, r_prim, r_dual, frozen):
        """Residual balancing: ``rho`` x2 or /2 per scenario, ``y`` rescaled by 1/factor."""
        st = self.settings
        factor = torch.ones_like(rho)
        factor = torch.where(r_prim > st.rho_balance * r_dual, 2.0 * factor, factor)
        factor = torch.where(r_dual > st.rho_balance * r_prim, 0.5 * factor, factor)
        factor = torch.where(frozen, torch.ones_like(factor), factor)
        new_rho = (rho * factor).clamp(st.rho_min, st.rho_max)
        return new_rho, y * (rho / new_rho)[:, None, None]

    def solve(self, x0: torch.Tensor, x_ref: torch.Tensor, u_ref: torch.Tensor,
              warm_start: WarmStart | None = None,
              sigma0: torch.Tensor | None = None) -> SolverResult:
        """Solve the OCP for a batch.

        Args:
            x0: ``[B, 3]`` initial state ``[V, beta, r]`` (``V > 0``).
            x_ref: ``[B, 3]`` state reference (the drift equilibrium), or ``[B, N+1, 3]``
                per stage.
            u_ref: ``[B, 2]`` input reference, or ``[B, N, 2]`` per stage.
            warm_start: Previous :class:`WarmStart` (e.g. ``self.last_warm_start.shifted()``);
                by default ``u_ref`` over the horizon.
            sigma0: Optional ``[B, 3]`` initial variance (zeros by default).

        Returns:
            :class:`SolverResult`; a scenario whose iterates break down is ``FAILED`` and
            returns its best feasible iterate: its controls are never NaN (its predicted
            beliefs are NaN only where the model itself returns NaN).

        Raises:
            ShapeError: Wrong shapes.
            StateError: Non-finite ``x0``/references or a non-positive speed.
        """
        t0 = time.perf_counter()
        for name, t, n in (("x0", x0, 3), ("x_ref", x_ref, 3), ("u_ref", u_ref, 2)):
            require_last_dim(name, t, n)
            if not torch.isfinite(t).all():
                raise StateError(f"{name} contains NaN or infinite entries")
        if (x0[:, 0] <= 0).any():
            raise StateError("x0: speed V must be > 0 m/s")
        ocp, st = self.ocp, self.settings
        N, B = ocp.horizon, x0.shape[0]
        x_ref, u_ref = stage_references(x_ref, u_ref, N)
        wts = ocp.weights(x0)
        s = wts["scale"]
        xbar0 = torch.cat((x0, x0.new_zeros(B, 3) if sigma0 is None else sigma0), -1)
        zeros3 = x0.new_zeros(3)
        cost = QuadraticCost(
            Q=torch.cat((wts["Q"], zeros3)), q=torch.cat((zeros3, wts["Q"])),
            Qf=torch.cat((wts["Qf"], zeros3)), qf=torch.cat((zeros3, wts["Qf"])),
            x_target=torch.cat((x_ref, torch.zeros_like(x_ref)), -1), R=wts["R"],
            u_target=u_ref)
        if warm_start is None:
            u0 = ocp.clamp(u_ref)
            warm_start = WarmStart(cost.x_target, u0, u0.clone(), torch.zeros_like(u0))
        w = self._stabilized_guess(xbar0, warm_start, cost, x_ref, u_ref)
        # Start the consensus at the stabilized guess: a u far from w (e.g. the open-loop
        # warm start from a new x0) anchors w through rho to a trajectory that loses the drift.
        u = torch.where(torch.isfinite(w), ocp.clamp(w), ocp.clamp(warm_start.u))
        y = warm_start.y.clone()
        qp = self._smoothing_qp(wts)
        rho = x0.new_full((B,), st.rho)
        best_u = u.clone()
        x_w = ocp.rollout(xbar0, w)
        mu = None
        converged = torch.zeros(B, dtype=torch.bool)
        failed = torch.zeros(B, dtype=torch.bool)
        r_prim = r_dual = x0.new_full((B,), float("inf"))
        it = 0
        for it in range(1, st.max_iterations + 1):
            qp.set_rho(rho)
            cost.penalty = rho[:, None, None] / (2 * s**2)
            cost.penalty_target = u - y * s
            inner, mu = self.ilqr.solve(xbar0, w, cost, max_iterations=st.ilqr_iterations,
                                        mu=mu, x_init=x_w)
            # Scenarios that converged or failed stay frozen: a batch equals its single solves.
            active = (~converged & ~failed)[:, None, None]
            broke = ~torch.isfinite(inner.u).all(-1).all(-1) | ~torch.isfinite(inner.cost)
            failed |= broke & active[:, 0, 0]
            take = active & ~broke[:, None, None]
            w = torch.where(take, inner.u, w)
            x_w = torch.where(take, inner.x, x_w)
            w_hat = st.relaxation * w + (1.0 - st.relaxation) * u
            u_new = qp.solve(w_hat / s + y) * s
            ok = torch.isfinite(u_new).all(-1).all(-1)
            failed |= ~ok & active[:, 0, 0]
            active = active & ok[:, None, None]
            u_prev = u
            u = torch.where(active, u_new, u)
            y = torch.where(active, y + (w_hat - u) / s, y)
            r_prim = torch.where(active[:, 0, 0], ((w - u) / s).abs().amax((-1, -2)), r_prim)
            r_dual = torch.where(active[:, 0, 0],
                                 rho * ((u - u_prev) / s).abs().amax((-1, -2)), r_dual)
            best_u = torch.where(active, u, best_u)
            converged |= (r_prim < st.eps_primal) & (r_dual < st.eps_dual) & ~failed
            if st.adaptive_rho and it % st.rho_update_every == 0:
                rho, y = self._balance(rho, y, r_prim, r_dual, converged | failed)
            if bool((converged | failed).all()):
                break
        # Return the cheaper feasible candidate: the QP iterate u, or the clamped iLQR
        # iterate w (dynamically consistent by construction; the two agree at convergence).
        u = ocp.clamp(best_u)
        x = ocp.rollout(xbar0, u)
        J = ocp.cost(x, u, x_ref, u_ref)
        w_c = ocp.clamp(w)
        x_w = ocp.rollout(xbar0, w_c)   # w's own rollout unless the clamp moved it
        J_w = ocp.cost(x_w, w_c, x_ref, u_ref)
        take_w = (J_w < J) & ~failed
        u = torch.where(take_w[:, None, None], w_c, u)
        x = torch.where(take_w[:, None, None], x_w, x)
        J = torch.where(take_w, J_w, J)
        status = torch.full((B,), int(SolverStatus.MAX_ITERATIONS), dtype=torch.long)
        status[converged] = int(SolverStatus.CONVERGED)
        status[failed] = int(SolverStatus.FAILED)
        self.last_warm_start = WarmStart(x, u.clone(), w, torch.where(failed[:, None, None],
                                                                      torch.zeros_like(y), y))
        return SolverResult(x=x, u=u, cost=J, status=status, iterations=it,
                            primal_residual=r_prim, dual_residual=r_dual,
                            solve_time=time.perf_counter() - t0)
