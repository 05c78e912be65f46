"""ADMM-based iLQR (paper Sec. IV-B, eqs. 27-33), batched over scenarios.

With the consensus copy ``w`` of the controls, scaled controls ``(.)/s`` and the
scaled dual ``y = lambda / rho``, each iteration does

    w-step  (eq. 32)  iLQR on  J_w(w) + rho/2 ||(w - u)/s + y||^2         (dynamics)
    u-step  (eq. 33)  min J_u(u) + rho/2 ||(w - u)/s + y||^2  s.t. box
    y-step  (eq. 31)  y += (w - u)/s

Two splits of the cost (``ADMMSettings.split``):

* ``"exact"`` (default): the w-step carries the whole cost, the smoothing term included
  (exactly, through the input-augmented Riccati recursion of :mod:`~torchdrift.control.ilqr`),
  so the u-step is the box projection ``u = clamp(w + s y)`` and ADMM only reconciles the
  box.
* ``"paper"``: the smoothing term only in the u-step, a box-constrained QP
  (:class:`~torchdrift.control.qp.SmoothingQP`, ProxSuite by default).

Polishing (as OSQP does for QPs, Stellato et al. 2020): the inputs on a bound whose
duals push outward (``y < 0`` at the lower bound, ``y > 0`` at the upper one) are held and the OCP
solved over the other inputs by iLQR; the result is accepted when it satisfies the KKT
conditions (inside the box, the cost gradient at the held inputs pointing out of the
box) and is then exact. A polish whose iLQR stops at its iteration limit is continued
from where it stopped (within ``polish_refinements``): ADMM iterations in between would
pull it back toward its last iterate by their penalty (a GP scenario with no bound
active spent 24 ADMM iterations and 214 iLQR ones instead of 53). The first w-step is
such a polish with the warm start's active set (empty without active duals: the
unconstrained problem, so a step whose optimum lies inside the box is solved before any
ADMM iteration; ``carry_active_set`` keeps an accepted polish's KKT multipliers as the
duals, so that the next step's first polish holds the inputs its plan held), and ADMM
polishes every
``polish_every`` iterations when its active set changed (or the last polish stopped at its
iteration limit), so a binding box costs a few ADMM iterations to find the active set, not
the many that the consensus needs to reach it.

ADMM stops when the primal residual ``||(w - u)/s||_inf`` and the dual residual
``rho ||(u - u_prev)/s||_inf`` fall below their tolerances. ``rho`` adapts per scenario
by residual balancing (Boyd et al. 2011, Sec. 3.4.1): every ``rho_update_every``
iterations it doubles when the primal residual exceeds ``rho_balance`` times the dual
one and halves in the opposite case (the scaled dual ``y`` is rescaled to match).
Over-relaxation (``relaxation``) speeds the consensus up. The returned controls are the
cheaper of the ``u`` iterate and the clamped ``w`` iterate (both inside the box), the
returned beliefs their rollout. Scenarios that converged leave the batch (when the
dynamics can ``select`` scenarios), so a batch costs what its unfinished scenarios cost.
Warm starts carry the shifted controls, trajectory, feedback gains, duals and ``rho``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import torch

from torchdrift._checks import require_last_dim, require_positive
from torchdrift.control.ilqr import (
    ILQR,
    ILQRSettings,
    SubBatch,
)
from torchdrift.control.kernels import kernel
from torchdrift.control.ocp import DriftOCP, InputBox, stage_references
from torchdrift.control.qp import SmoothingQP
from torchdrift.control.result import Profile, SolverResult, SolverStatus, WarmStart
from torchdrift.dynamics.compiled import models_reused
from torchdrift.errors import ParameterError, StateError

SPLITS = ("exact", "paper")


@dataclass(frozen=True)
class ADMMSettings:
    """ADMM-iLQR settings.

    Attributes:
        split: ``"exact"`` (smoothing in the w-step, box projection as u-step) or
            ``"paper"`` (smoothing only in the u-step QP), see the module docstring.
        rho: Initial penalty on the scaled consensus ``(w - u)/s``.
        adaptive_rho: Residual balancing of ``rho`` per scenario.
        rho_balance: Residual ratio that triggers a ``rho`` change.
        rho_update_every: Iterations between ``rho`` updates.
        rho_min, rho_max: Range of ``rho``.
        relaxation: Over-relaxation ``alpha`` in ``[1, 2)`` (Boyd et al. 2011, Sec. 3.4.3):
            the u- and y-steps use ``alpha w + (1 - alpha) u_prev`` instead of ``w``.
        max_iterations: ADMM iteration limit.
        ilqr_iterations: iLQR iterations per w-step (an inexact, warm-started w-step).
        first_iterations: iLQR iterations of the first, penalty-free w-step (split
            ``"exact"``).
        eps_primal, eps_dual: Residual tolerances (scaled controls, inf-norm).
        polish_every: ADMM iterations between polishing attempts (see the module docstring).
        polish_iterations: iLQR iterations of a polishing solve (a slow one is not worth it).
        polish_refinements: Active-set refinements per polishing attempt.
        ilqr_budget: Optional real-time budget of iLQR iterations per scenario and solve
            (all w-steps and polishes together): a scenario that has spent it stops
            (status ``MAX_ITERATIONS``, its best feasible iterate returned) where it would
            stop alone, whatever the batch around it. ``None``: no budget
            (``max_iterations`` alone bounds the solve). In a batch, the step costs what
            its slowest scenario costs: the budget bounds that tail.
        qp_solver: u-step QP solver of the paper split: ``"proxsuite"`` or any solver
            name ``qpsolvers`` knows.
        cold_restart: In :meth:`~torchdrift.control.MPC.step`, a scenario whose
            warm-started solve stops unconverged (its budget spent, or failed) is solved
            again from the cold start (the references with LQR gains), and the cheaper
            solution kept: the shifted plan of an unstable drift can hold the solver in a
            poorer local optimum than the references lead to.
        carry_active_set: An accepted polish leaves its KKT multipliers as the duals
            (outward on the held inputs, zero elsewhere), and the first w-step of a
            warm-started solve holds the inputs the last plan held (shifted): a binding
            box's warm steps then cost 4-10 iLQR iterations instead of 12-17 (the
            benchmark's binding box 0.59 x IPOPT instead of 1.09 x, the same optima).
            Off by default: in the closed loop the held counter-steer bound carried through
            a drift's saddle lost 6 of the 64-grid's scenarios in lap 1 (both arms; none
            without), where the unconstrained first solve found the plan that keeps the
            car (docs/results.md, thirty-sixth session).
        ilqr: Settings of the inner iLQR.
    """

    split: str = "exact"
    rho: float = 30.0
    adaptive_rho: bool = True
    rho_balance: float = 5.0
    rho_update_every: int = 5
    rho_min: float = 10.0
    rho_max: float = 1000.0
    relaxation: float = 1.8
    max_iterations: int = 200
    ilqr_iterations: int = 2
    first_iterations: int = 50
    eps_primal: float = 1e-5
    eps_dual: float = 1e-5
    polish_every: int = 3
    polish_iterations: int = 15
    polish_refinements: int = 5
    ilqr_budget: int | None = None
    qp_solver: str = "proxsuite"
    cold_restart: bool = False
    carry_active_set: bool = False
    ilqr: ILQRSettings = field(default_factory=ILQRSettings)

    def __post_init__(self):
        if self.split not in SPLITS:
            raise ParameterError(f"ADMMSettings.split must be one of {SPLITS}, "
                                 f"got {self.split!r}")
        for name in ("rho", "rho_balance", "rho_min", "rho_max", "eps_primal", "eps_dual"):
            require_positive(f"ADMMSettings.{name}", getattr(self, name))
        for name in ("rho_update_every", "max_iterations", "ilqr_iterations",
                     "first_iterations", "polish_every", "polish_iterations",
                     "polish_refinements", "ilqr_budget"):
            value = getattr(self, name)
            if name == "ilqr_budget" and value is None:
                continue
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ParameterError(f"ADMMSettings.{name} must be an int >= 1, got {value!r}")
        if not self.rho_min <= self.rho_max:
            raise ParameterError("ADMMSettings needs rho_min <= rho_max")
        if not 1.0 <= self.relaxation < 2.0:
            raise ParameterError(f"ADMMSettings.relaxation must be in [1, 2), "
                                 f"got {self.relaxation!r}")


class ADMMiLQR:
    """Batched ADMM-iLQR solver of a :class:`~torchdrift.control.ocp.DriftOCP`.

    Example:
        >>> solver = ADMMiLQR(DriftOCP(), ADMMSettings())
        >>> res = solver.solve(x0, x_ref, u_ref)           # [B,3], [B,3], [B,2]
        >>> res.u[:, 0]                                    # first controls [B, 2]
        >>> nxt = solver.solve(x1, x_ref, u_ref, warm_start=res.warm_start.shifted())
    """

    def __init__(self, ocp: DriftOCP | None = None, settings: ADMMSettings | None = None):
        self.ocp = ocp or DriftOCP()
        self.settings = settings or ADMMSettings()
        self.ilqr = ILQR(self.ocp.dynamics, self.settings.ilqr)
        self._polish_verdict = kernel(polish_verdict, self.settings.ilqr.compile)
        self._qp: SmoothingQP | None = None

    def _smoothing_qp(self, w: dict[str, torch.Tensor]) -> SmoothingQP:
        if self._qp is None:
            s = w["scale"]
            self._qp = SmoothingQP(self.ocp.horizon, w["P"] * s**2, w["u_min"] / s,
                                   w["u_max"] / s, solver=self.settings.qp_solver)
        return self._qp

    def _cold_start(self, ocp: DriftOCP, cost, x_ref, u_ref, box: InputBox) -> WarmStart:
        """The references with the LQR gains of the OCP linearized along them.

        The drift equilibrium is a saddle: an open-loop rollout of ``u_ref`` from a new
        ``x0`` can leave the drift; the gains keep the initial guess near the references.
        """
        xbar_ref, u0 = ocp.target_belief(x_ref), box.clamp(u_ref)
        A, Bm = ocp.dynamics.linearize(xbar_ref[:, :-1], u0)
        mu = xbar_ref.new_full((xbar_ref.shape[0],), self.settings.ilqr.mu_init)
        K = self.ilqr.lq_backward(A, Bm, cost, xbar_ref, u0, mu)[1]
        return WarmStart(xbar_ref, u0, torch.zeros_like(u0), K)

    def _balance(self, rho, y, r_prim, r_dual):
        """Residual balancing: ``rho`` x2 or /2 per scenario, ``y`` rescaled by 1/factor."""
        st = self.settings
        factor = torch.ones_like(rho)
        factor = torch.where(r_prim > st.rho_balance * r_dual, 2.0 * factor, factor)
        factor = torch.where(r_dual > st.rho_balance * r_prim, 0.5 * factor, factor)
        new_rho = (rho * factor).clamp(st.rho_min, st.rho_max)
        return new_rho, y * (rho / new_rho)[:, None, None]

    def _validate(self, x0, x_ref, u_ref, sigma0):
        named = (("x0", x0, 3), ("x_ref", x_ref, 3), ("u_ref", u_ref, 2))
        for name, t, n in named:
            require_last_dim(name, t, n)
        if x0.ndim != 2:
            raise StateError(f"x0 must be [B, 3], got {list(x0.shape)}")
        # one test on the hot path (a solve per control period), the culprit only on failure
        values = torch.cat((x0.reshape(-1), x_ref.reshape(-1), u_ref.reshape(-1)))
        if not bool(torch.isfinite(values).all() & (x0[:, 0] > 0).all()):
            for name, t, _ in named:
                if not torch.isfinite(t).all():
                    raise StateError(f"{name} contains NaN or infinite entries")
            raise StateError("x0: speed V must be > 0 m/s")
        if sigma0 is not None and (sigma0.shape != x0.shape or (sigma0 < 0).any()):
            raise StateError("sigma0 must be a [B, 3] non-negative variance like x0")

    def solve(self, x0: torch.Tensor, x_ref: torch.Tensor, u_ref: torch.Tensor,
              warm_start: WarmStart | None = None,
              sigma0: torch.Tensor | None = None,
              u_applied: torch.Tensor | None = None,
              active: torch.Tensor | None = None,
              u_bounds: tuple[torch.Tensor, torch.Tensor] | None = None) -> SolverResult:
        """Solve the OCP for a batch.

        Args:
            x0: ``[B, 3]`` initial state ``[V, beta, r]`` (``V > 0``).
            x_ref: ``[B, 3]`` state reference (the drift equilibrium), or ``[B, N+1, 3]``
                per stage.
            u_ref: ``[B, 2]`` input reference, or ``[B, N, 2]`` per stage.
            warm_start: A previous result's ``warm_start`` (shifted, for an MPC); by
                default ``u_ref`` over the horizon with LQR gains.
            sigma0: Optional ``[B, 3]`` initial variance (zeros by default).
            u_applied: Optional ``[B, 2]`` input applied before stage 0: the smoothing term
                then also weighs ``u_0 - u_applied`` (split ``"exact"`` only).
            active: Optional ``[B]`` bool mask; the other scenarios are not solved (status
                ``SKIPPED``, their plan the warm start's as it is, or the references without
                one, cost NaN), so they cost nothing: the active ones are solved as a batch
                of their own (where the dynamics can select scenarios), the same bits.
            u_bounds: Optional per-scenario input box ``(lo [B, 2], hi [B, 2])`` inside the
                settings' box (see :meth:`DriftOCP.box`; split ``"exact"`` only).

        Returns:
            :class:`SolverResult`; a scenario whose iterates break down is ``FAILED`` and
            returns its best feasible iterate: its controls are never NaN (its predicted
            beliefs are NaN only where the model itself returns NaN).

        Raises:
            ShapeError: Wrong shapes.
            StateError: Non-finite ``x0``/references or a non-positive speed.
            ParameterError: ``u_applied`` or ``u_bounds`` with the paper split (its u-step QP
                has neither).
        """
        t0 = time.perf_counter()
        self._validate(x0, x_ref, u_ref, sigma0)
        if u_applied is not None:
            if self.settings.split != "exact":
                raise ParameterError("u_applied needs ADMMSettings.split = 'exact'")
            if u_applied.shape != (x0.shape[0], 2) or not torch.isfinite(u_applied).all():
                raise StateError("u_applied must be a finite [B, 2] input like u_ref")
        if u_bounds is not None and self.settings.split != "exact":
            raise ParameterError("u_bounds needs ADMMSettings.split = 'exact'")
        with models_reused():             # the OCP's parameters are fixed during a solve
            return self._solve_active(x0, x_ref, u_ref, warm_start, sigma0, u_applied, active,
                                      u_bounds, t0)

    def _solve_active(self, x0, x_ref, u_ref, warm_start, sigma0, u_applied, active, u_bounds,
                      t0: float) -> SolverResult:
        """:meth:`solve` after its checks: the ``active`` rows as a batch of their own."""
        B = x0.shape[0]
        rows = None if active is None or bool(active.all()) else active.nonzero().squeeze(1)
        ocp = self.ocp if rows is None or len(rows) == 0 else self.ocp.restricted(rows)
        if rows is None or ocp is None:     # every row solved, or dynamics that cannot select
            return self._solve(self.ocp, torch.arange(B, device=x0.device), x0, x_ref, u_ref,
                               warm_start, sigma0, u_applied, active, u_bounds, t0)
        skipped = self._skipped(x_ref, u_ref, warm_start, self.ocp.box(x0, u_bounds))
        if len(rows) == 0:
            return replace(skipped, solve_time=time.perf_counter() - t0)
        pick = lambda t: None if t is None else t[rows]  # noqa: E731
        part = self._solve(ocp, rows, x0[rows], x_ref[rows], u_ref[rows],
                           None if warm_start is None else warm_start.select(rows),
                           pick(sigma0), pick(u_applied), None,
                           None if u_bounds is None else (u_bounds[0][rows], u_bounds[1][rows]),
                           t0)
        solved = torch.arange(len(rows), device=x0.device)
        return replace(skipped.with_rows_of(part, rows, solved), profile=part.profile)

    def _skipped(self, x_ref, u_ref, warm: WarmStart | None, box: InputBox) -> SolverResult:
        """The result of a solve that skipped every row: the warm start's plan as it is
        (without one, the references with zero gains), its controls in the box, cost NaN,
        status ``SKIPPED``, no iterations."""
        N, st = self.ocp.horizon, self.settings
        x_ref, u_ref = stage_references(x_ref, u_ref, N)
        B = x_ref.shape[0]
        if warm is None:
            x = self.ocp.target_belief(x_ref)
            u = u_ref
            warm = WarmStart(x, u, torch.zeros_like(u),
                             u.new_zeros(B, N, 2, x.shape[-1] + 2))
        zeros = x_ref.new_zeros(B)
        count = torch.zeros(B, dtype=torch.long, device=x_ref.device)
        u = box.clamp(warm.u)
        full = lambda t, v: x_ref.new_full((B,), v) if t is None else t  # noqa: E731
        return SolverResult(
            x=warm.x, u=u, cost=x_ref.new_full((B,), math.nan),
            status=torch.full((B,), int(SolverStatus.SKIPPED), dtype=torch.long,
                              device=x_ref.device),
            iterations=count, primal_residual=zeros, dual_residual=zeros, solve_time=0.0,
            warm_start=WarmStart(warm.x, u, warm.y, warm.K, full(warm.rho, st.rho),
                                 full(warm.mu, st.ilqr.mu_init),
                                 torch.zeros(B, dtype=torch.bool, device=x_ref.device),
                                 warm.x.new_zeros(B, N, warm.x.shape[-1])),
            ilqr_iterations=count)

    def _solve(self, ocp: DriftOCP, ids: torch.Tensor, x0, x_ref, u_ref, warm_start, sigma0,
               u_applied, active, u_bounds, t0: float) -> SolverResult:
        """:meth:`solve` of the OCP ``ocp`` (this solver's, or the one of the rows it
        solves), whose rows are the scenarios ``ids`` (the paper split's QPs are kept per
        scenario); ``active``: ``None`` or the rows to solve where ``ocp`` cannot select."""
        st, prof = self.settings, Profile()
        N, B, dev = ocp.horizon, x0.shape[0], x0.device
        exact = st.split == "exact"
        x_ref, u_ref = stage_references(x_ref, u_ref, N)
        s = ocp.weights(x0)["scale"]
        box = ocp.box(x0, u_bounds)
        xbar0 = ocp.initial_belief(x0, sigma0)
        cost = ocp.quadratic_cost(x_ref, u_ref, smoothing=exact, u_applied=u_applied)
        with prof("guess"):
            warm = self._cold_start(ocp, cost, x_ref, u_ref, box) if warm_start is None \
                else warm_start
            x_w, w = self.ilqr.closed_loop_rollout(ocp.dynamics.step, xbar0, warm.x, warm.u,
                                                   warm.u, warm.K, box=box)
        # A model that breaks down along the guess: fall back to the open-loop warm start.
        w = torch.where(torch.isfinite(w), w, box.clamp(warm.u))
        u = w.clone()
        y = warm.y.clone()
        rho = x0.new_full((B,), st.rho) if warm.rho is None else warm.rho.clone()
        mu = x0.new_full((B,), st.ilqr.mu_init) if warm.mu is None else warm.mu.clone()
        K = warm.K.clone()
        costates = xbar0.new_zeros(B, N, xbar0.shape[-1]) if warm.costates is None \
            else warm.costates.clone()
        skipped = torch.zeros(B, dtype=torch.bool, device=dev) if active is None else ~active
        done = skipped.clone()
        failed = torch.zeros_like(done)
        iterations = torch.zeros(B, dtype=torch.long, device=dev)
        ilqr_iterations = torch.zeros_like(iterations)
        r_prim = x0.new_zeros(B)
        r_dual = x0.new_zeros(B)
        batch = SubBatch(ocp.dynamics, B)

        polish_cost = cost if exact else ocp.quadratic_cost(x_ref, u_ref)
        # The active set of the last polish, and whether its iLQR stopped unconverged (then
        # the next polish continues it even with the same set).
        tried = torch.zeros_like(y, dtype=torch.int8)
        unsettled = torch.zeros_like(done)
        if not bool(skipped.all()):
            # carried: the warm start's active set, whose held inputs were on the bound in
            # the plan it was shifted from (the rollout above moves them by the gains)
            carried = self._active_set(box.clamp(warm.u), y, box) if st.carry_active_set \
                else None
            self._polish(ocp, (~skipped).nonzero().squeeze(1), xbar0, polish_cost, w, x_w, u,
                         y, mu, (K, costates), done, (tried, unsettled), box, ilqr_iterations,
                         prof, st.first_iterations, s / rho[:, None, None], carried,
                         warm.second_order)
        qp = None if exact else self._smoothing_qp(ocp.weights(x0))
        for _ in range(st.max_iterations):
            active = ~(done | failed | self._spent(ilqr_iterations))
            if not bool(active.any()):
                break
            idx = active.nonzero().squeeze(1)
            dyn = batch.dynamics(idx)
            idx = batch.index                  # all scenarios where dyn cannot select
            keep = active[idx]
            us, ys, ws, rhos = u[idx], y[idx], w[idx], rho[idx]
            pen = replace(cost.select(idx), penalty=rhos[:, None, None] / (2 * s**2),
                          penalty_target=us - ys * s)
            inner = self.ilqr.solve(xbar0[idx], ws, pen, max_iterations=st.ilqr_iterations,
                                    mu=mu[idx], x_init=x_w[idx], dynamics=dyn, profile=prof,
                                    limits=self._left(ilqr_iterations[idx]),
                                    costates=costates[idx])
            broke = ~torch.isfinite(inner.u).all(-1).all(-1) | ~torch.isfinite(inner.cost)
            ws = torch.where(broke[:, None, None], ws, inner.u)
            w_hat = st.relaxation * ws + (1.0 - st.relaxation) * us
            with prof("qp"):
                if exact:
                    u_new = box.select(idx).clamp(w_hat + ys * s)
                else:
                    u_new = qp.solve(w_hat / s + ys, rhos, ids[idx]) * s
            ok = torch.isfinite(u_new).all(-1).all(-1) & ~broke
            take = (keep & ok)[:, None, None]
            u_next = torch.where(take, u_new, us)
            y_next = torch.where(take, ys + (w_hat - u_next) / s, ys)
            rp = ((ws - u_next) / s).abs().amax((-1, -2))
            rd = rhos * ((u_next - us) / s).abs().amax((-1, -2))
            conv = (rp < st.eps_primal) & (rd < st.eps_dual)
            iterations[idx] += keep.long()
            ilqr_iterations[idx] += torch.where(keep, inner.iterations, 0)
            new_rho = rhos
            if st.adaptive_rho:
                update = keep & ~conv & (iterations[idx] % st.rho_update_every == 0)
                bal_rho, bal_y = self._balance(rhos, y_next, rp, rd)
                new_rho = torch.where(update, bal_rho, rhos)
                y_next = torch.where(update[:, None, None], bal_y, y_next)
            k3 = keep[:, None, None]
            w[idx] = torch.where(k3, ws, w[idx])
            x_w[idx] = torch.where(k3 & ~broke[:, None, None], inner.x, x_w[idx])
            u[idx], y[idx], rho[idx] = u_next, y_next, new_rho
            mu[idx] = torch.where(keep, inner.warm_start.mu, mu[idx])
            K[idx] = torch.where(k3[..., None], inner.warm_start.K, K[idx])
            costates[idx] = torch.where(k3, inner.warm_start.costates, costates[idx])
            r_prim[idx] = torch.where(keep, rp, r_prim[idx])
            r_dual[idx] = torch.where(keep, rd, r_dual[idx])
            failed[idx] |= keep & ~ok
            done[idx] |= keep & conv & ok
            changed = (self._active_set(u, y, box) != tried).any(-1).any(-1)
            todo = ~(done | failed | self._spent(ilqr_iterations)) & (
                iterations % st.polish_every == 0) & (
                iterations > 0) & (unsettled | changed)
            if bool(todo.any()):
                self._polish(ocp, todo.nonzero().squeeze(1), xbar0, polish_cost, w, x_w, u,
                             y, mu, (K, costates), done, (tried, unsettled), box,
                             ilqr_iterations, prof, st.polish_iterations,
                             s / rho[:, None, None])

        with prof("rollout"):
            x, u, J = self._cheaper(ocp, xbar0, u, w, x_w, done & (u == w).all(-1).all(-1),
                                    x_ref, u_ref, u_applied, box)
        status = torch.full((B,), int(SolverStatus.MAX_ITERATIONS), dtype=torch.long,
                            device=dev)
        status[done] = int(SolverStatus.CONVERGED)
        status[failed] = int(SolverStatus.FAILED)
        status[skipped] = int(SolverStatus.SKIPPED)
        y = torch.where(failed[:, None, None], torch.zeros_like(y), y)
        return SolverResult(x=x, u=u, cost=J, status=status, iterations=iterations,
                            primal_residual=r_prim, dual_residual=r_dual,
                            solve_time=time.perf_counter() - t0,
                            warm_start=WarmStart(x, u, y, K, rho, mu,
                                                 second_order=status == SolverStatus.CONVERGED,
                                                 costates=costates),
                            profile=prof,
                            ilqr_iterations=ilqr_iterations)

    def _left(self, ilqr_iterations: torch.Tensor) -> torch.Tensor | None:
        """``[B]`` iLQR iterations left in each scenario's budget (``None``: no budget)."""
        budget = self.settings.ilqr_budget
        return None if budget is None else budget - ilqr_iterations

    def _spent(self, ilqr_iterations: torch.Tensor) -> torch.Tensor:
        """``[B]`` bool: the scenarios that have spent the iLQR budget (none without one)."""
        left = self._left(ilqr_iterations)
        return torch.zeros_like(ilqr_iterations, dtype=torch.bool) if left is None else left <= 0

    def _active_set(self, u: torch.Tensor, y: torch.Tensor, box: InputBox) -> torch.Tensor:
        """``[B, N, 2]`` -1 / +1 where ``u`` is on its lower / upper bound with the dual
        pushing outward (``y < 0`` / ``y > 0``), 0 elsewhere.

        In the exact split only clipped inputs have non-zero duals; in the paper split the
        duals also carry the smoothing term, so being on the bound is checked too.
        """
        tol = 1e-9 * self.ocp.weights(u)["scale"]
        lo, hi = box.bounds(u)
        lower = (y < 0) & (u <= lo + tol)
        upper = (y > 0) & (u >= hi - tol)
        return upper.to(torch.int8) - lower.to(torch.int8)

    def _polish(self, ocp: DriftOCP, idx, xbar0, cost, w, x_w, u, y, mu, last_pass, done,
                memory, box: InputBox, ilqr_iterations, prof, iterations: int,
                duals: torch.Tensor,
                active: torch.Tensor | None = None,
                second_order: torch.Tensor | None = None) -> None:
        """Solve the scenarios ``idx`` with the active set of ``y`` held; updates in place.

        Accepted (``done``) where the iLQR converged inside the box with the cost gradient
        at the held inputs pointing out of the box; there ``w = u`` is the solution. A
        rejected set is refined (held inputs whose gradient points into the box are freed,
        free inputs outside the box are held at the bound), and an iLQR stopped at its
        limit continued, up to ``polish_refinements`` times.
        The others keep the polished ``w`` when it is finite (a better ADMM iterate).
        ``memory = (tried, unsettled)``: the active set polished last per scenario, and
        whether that iLQR stopped at its iteration limit (updated in place);
        ``last_pass = (K, costates)``: the gains and costates of each scenario's last
        backward pass (the costates start its iLQR, see :class:`WarmStart`).
        ``duals [B, 1, 2]``: ``s / rho``; with ``carry_active_set`` an accepted polish
        sets ``y`` to its KKT multipliers in ADMM's scaled units (``-s Q_u / rho`` on the
        held inputs, zero on the others), so that a warm start from it holds the same
        inputs (shifted).
        ``active``: ``[B, N, 2]`` (-1 / 0 / +1) set to start from instead of the one of
        ``u`` and ``y`` (see :meth:`_active_set`). ``second_order [B]``: the scenarios
        whose first iLQR starts in its second-order phase (a converged warm start's);
        a refinement continues with Gauss-Newton.
        """
        box = box.select(idx)
        whole = len(idx) == len(w)          # the whole batch: no gathers, no scatters
        if active is None:
            active = self._active_set(_rows(u, idx, whole), _rows(y, idx, whole), box)
        else:
            active = _rows(active, idx, whole)
        lower, upper = active < 0, active > 0
        tried, unsettled = memory
        K, costates = last_pass
        _put(tried, idx, whole, active)
        for _ in range(self.settings.polish_refinements):
            dyn = ocp.dynamics if whole else ocp.dynamics.select(idx)
            if dyn is None:
                return
            w_i, x_w_i = _rows(w, idx, whole), _rows(x_w, idx, whole)
            lo, hi = box.bounds(w_i)
            start = box.clamp(torch.where(lower, lo, torch.where(upper, hi, w_i)))
            # x_w is the rollout of w: where the start is w, it saves the iLQR's first one
            x_init = x_w_i if torch.equal(start, w_i) and bool(
                torch.isfinite(x_w_i).all()) else None
            res = self.ilqr.solve(_rows(xbar0, idx, whole), start,
                                  cost if whole else cost.select(idx),
                                  mu=_rows(mu, idx, whole), max_iterations=iterations,
                                  dynamics=dyn, x_init=x_init, profile=prof,
                                  free=~(lower | upper),
                                  limits=self._left(_rows(ilqr_iterations, idx, whole)),
                                  second_order=None if second_order is None
                                  else _rows(second_order, idx, whole),
                                  costates=_rows(costates, idx, whole))
            second_order = None                  # a refinement: Gauss-Newton first
            ilqr_iterations[idx] += res.iterations
            olds = tuple(_rows(t, idx, whole) for t in (w, x_w, u, mu, K, done))
            flags, news = self._polish_verdict(lower, upper, lo, hi, res.gradient, res.x,
                                               res.u, res.cost, res.warm_start.mu,
                                               res.warm_start.K, res.status, *olds)
            retry, lower_next, upper_next, still_unsettled = flags
            if self.settings.carry_active_set:
                accepted = (news[5] & ~olds[5])[:, None, None]
                multipliers = torch.where(lower | upper, -res.gradient, 0.0) * _rows(
                    duals, idx, whole)
                _put(y, idx, whole, torch.where(accepted, multipliers, _rows(y, idx, whole)))
            for t, new in zip((w, x_w, u, mu, K, done, unsettled), (*news, still_unsettled)):
                _put(t, idx, whole, new)
            _put(costates, idx, whole, torch.where(torch.isfinite(res.cost)[:, None, None],
                                                   res.warm_start.costates,
                                                   _rows(costates, idx, whole)))
            retry = retry & ~self._spent(ilqr_iterations[idx])
            if not bool(retry.any()):
                return
            idx, box, whole = idx[retry], box.select(retry), False
            lower, upper = lower_next[retry], upper_next[retry]

    def _cheaper(self, ocp: DriftOCP, xbar0, u, w, x_w, exact_w, x_ref, u_ref, u_applied,
                 box: InputBox):
        """Per scenario the cheaper feasible candidate of ``u`` and ``clamp(w)``, rolled out.

        ``exact_w [B]``: scenarios whose ``w`` is feasible with its rollout ``x_w`` (solved by
        the first w-step); when that is every scenario, no rollout is needed.
        """
        cost = ocp.quadratic_cost(x_ref, u_ref, u_applied=u_applied)
        if bool(exact_w.all()):
            return x_w, w, self.ilqr.total(cost, x_w, w)
        cand = torch.stack((box.clamp(u), box.clamp(w)), 1)                   # [B, 2, N, 2]
        xs = self.ilqr.rollout(ocp.dynamics.step, xbar0[:, None].expand(-1, 2, -1), cand)
        Js = self.ilqr.total(cost, xs, cand)                                  # [B, 2]
        pick = (Js[:, 1] < Js[:, 0]).long()
        rows = torch.arange(len(pick), device=pick.device)
        return xs[rows, pick], cand[rows, pick], Js[rows, pick]


def _rows(t: torch.Tensor, idx: torch.Tensor, whole: bool) -> torch.Tensor:
    """The rows ``idx`` of ``t`` (``t`` itself where they are the whole batch)."""
    return t if whole else t[idx]


def _put(t: torch.Tensor, idx: torch.Tensor, whole: bool, value: torch.Tensor) -> None:
    """``t[idx] = value`` in place (a copy where ``idx`` is the whole batch)."""
    if whole:
        t.copy_(value)
    else:
        t[idx] = value


def polish_verdict(lower, upper, lo, hi, gradient, x_new, u_new, cost, mu_new, K_new, status,
                   w, x_w, u, mu, K, done):
    """The KKT test of a polish and its updates (one kernel when compiled).

    Args:
        lower, upper: ``[B, N, 2]`` bool, the inputs held at their lower / upper bound.
        lo, hi: The box, broadcastable against ``u``.
        gradient, x_new, u_new, cost, mu_new, K_new, status: the polish's iLQR result
            (``gradient``: ``Q_u`` of its last backward pass).
        w, x_w, u, mu, K, done: The ADMM iterates of these scenarios.

    Returns:
        ``(retry, lower, upper, unsettled)``: the scenarios polished again (their active
        set refined: held inputs whose gradient points into the box freed, free inputs
        outside the box held at the bound; or their iLQR continued where it stopped at its
        iteration limit), that set, and whether the iLQR stopped at its limit; and the
        updated ``(w, x_w, u, mu, K, done)``: a finite polish replaces ``w`` (a better ADMM
        iterate), one that satisfies the KKT conditions is the solution ``u = w`` (``done``).
    """
    wrong = (lower & (gradient < -1e-8)) | (upper & (gradient > 1e-8))
    below, above = ~lower & (u_new < lo), ~upper & (u_new > hi)
    finite = torch.isfinite(cost)
    off = (wrong | below | above).any(-1).any(-1)
    at_limit = status == int(SolverStatus.MAX_ITERATIONS)
    kkt = finite & (status == int(SolverStatus.CONVERGED)) & ~off
    retry = finite & ~kkt & (off | at_limit)
    f3 = finite[:, None, None]
    news = (torch.where(f3, u_new, w), torch.where(f3, x_new, x_w),
            torch.where(kkt[:, None, None], u_new, u), torch.where(finite, mu_new, mu),
            torch.where(f3[..., None], K_new, K), done | kkt)
    flags = (retry, (lower & ~wrong) | below, (upper & ~wrong) | above, at_limit)
    return flags, news
