"""Baseline: the same belief-space OCP solved by CasADi + IPOPT (optional dependency).

Multiple shooting: decision variables ``U [N, 2]`` and ``X [N+1, 6]``, equality
constraints ``X_0 = xbar_0``, ``X_{i+1} = F(X_i, U_i)`` with the same nominal equations
(:func:`~torchdrift.dynamics.nominal.nominal_rates` evaluated on CasADi symbols), the
same cost and bounds. A residual that offers ``casadi_export()`` (the GP posterior) enters
as a CasADi function of ``(x, u, theta)`` whose data ``theta`` (dictionary, weights,
hyperparameters) are NLP parameters, so one NLP serves every scenario. Warm start: the
previous solution of the same scenario, shifted by one step.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from torchdrift.control.ocp import DriftOCP, stage_references
from torchdrift.control.result import SolverResult, SolverStatus
from torchdrift.dynamics.nominal import nominal_rates
from torchdrift.errors import ConfigError
from torchdrift.params import scenario_params, tensor_fields

IPOPT_OPTIONS = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                 "expand": True, "record_time": True}


class IpoptSolver:
    """CasADi/IPOPT solver of a :class:`DriftOCP`, one scenario at a time.

    Args:
        ocp: The OCP (its dynamics' residual may provide ``casadi_export()``).
        options: IPOPT/CasADi options (quiet defaults).
    """

    def __init__(self, ocp: DriftOCP, options: dict | None = None):
        import casadi as ca

        self.ca, self.ocp = ca, ocp
        st = ocp.settings
        N = ocp.horizon
        dyn = ocp.dynamics
        export = getattr(dyn.residual, "casadi_export", None)
        self.gp_function, self.theta = export() if export is not None else (None, None)
        n_theta = 0 if self.theta is None else self.theta.shape[1]

        X = ca.SX.sym("X", 6, N + 1)
        U = ca.SX.sym("U", 2, N)
        x0 = ca.SX.sym("x0", 6)
        x_ref = ca.SX.sym("x_ref", 3, N + 1)     # per stage
        u_ref = ca.SX.sym("u_ref", 2, N)
        mu = ca.SX.sym("mu")
        theta = ca.SX.sym("theta", n_theta)
        u_applied, applied_on = ca.SX.sym("u_applied", 2), ca.SX.sym("applied_on")
        params = dyn.nominal.params
        per_scenario = [k for k in tensor_fields(params) if k != "mu"]
        if per_scenario:
            raise ConfigError("the IPOPT comparison builds one nominal car for the batch; "
                              f"nominal.{per_scenario[0]} differs between its scenarios")
        params = scenario_params(params, 0)                  # mu is a parameter of the NLP

        def step(xb, u):
            rates = nominal_rates(xb[0], xb[1], xb[2], u[0], u[1], params, mu, xp=ca)
            mean = xb[:3] + dyn.dt * ca.vertcat(*rates)
            var = ca.DM.zeros(3)
            if self.gp_function is not None:
                g_mean, g_var = self.gp_function(xb[:3], u, theta)
                mean, var = mean + g_mean, g_var
            return ca.vertcat(mean, xb[3:] + var)

        g = [X[:, 0] - x0] + [X[:, i + 1] - step(X[:, i], U[:, i]) for i in range(N)]
        J = ocp.casadi_cost(X, U, x_ref, u_ref, u_applied, applied_on)
        w = ca.vertcat(ca.vec(X), ca.vec(U))
        p = ca.vertcat(x0, ca.vec(x_ref), ca.vec(u_ref), mu, theta, u_applied, applied_on)
        nlp = {"x": w, "p": p, "f": J, "g": ca.vertcat(*g)}
        self.solver = ca.nlpsol("drift_ocp", "ipopt", nlp, {**IPOPT_OPTIONS, **(options or {})})
        n_x = 6 * (N + 1)
        inf = np.inf
        self.lbw = np.concatenate((np.full(n_x, -inf), np.tile(st.u_min, N)))
        self.ubw = np.concatenate((np.full(n_x, inf), np.tile(st.u_max, N)))
        self.n_x, self.N = n_x, N
        self._previous: dict[int, np.ndarray] = {}

    def _mu(self, b: int) -> float:
        nominal = self.ocp.dynamics.nominal
        mu = nominal.params.mu if nominal.mu is None else nominal.mu
        return float(mu[b] if isinstance(mu, torch.Tensor) else mu)

    def solve(self, x0: torch.Tensor, x_ref: torch.Tensor, u_ref: torch.Tensor,
              warm_start: bool = True, u_applied: torch.Tensor | None = None) -> SolverResult:
        """Solve every scenario of the batch (``x0 [B,3]``; references constant, ``[B,3]``
        and ``[B,2]``, or per stage, ``[B,N+1,3]`` and ``[B,N,2]``; ``u_applied [B,2]``:
        the input applied before stage 0, whose increment is then weighed as well).

        Returns:
            :class:`SolverResult`; ``solve_time`` is the total IPOPT wall time (CasADi's
            ``t_wall_total``) summed over scenarios, ``iterations`` IPOPT's per scenario.
        """
        t0 = time.perf_counter()
        B, N = x0.shape[0], self.N
        x_ref, u_ref = stage_references(x_ref, u_ref, N)
        xs, us, costs, status, iters = [], [], [], [], []
        wall = 0.0
        for b in range(B):
            xbar0 = np.concatenate((x0[b].tolist(), [0.0, 0.0, 0.0]))
            if warm_start and b in self._previous:
                prev = self._previous[b]
                X = prev[: self.n_x].reshape(N + 1, 6)
                U = prev[self.n_x:].reshape(N, 2)
                X = np.concatenate((X[1:], X[-1:]))
                U = np.concatenate((U[1:], U[-1:]))
                X[0] = xbar0
                w0 = np.concatenate((X.ravel(), U.ravel()))
            else:
                X = np.tile(xbar0, (N + 1, 1))
                U = np.clip(u_ref[b].numpy(), self.lbw[-2:], self.ubw[-2:])
                w0 = np.concatenate((X.ravel(), U.ravel()))
            theta = [] if self.theta is None else self.theta[b].tolist()
            # ca.vec stacks columns (stages): the row-major ravel of [N+1, 3] matches.
            applied = [0.0, 0.0, 0.0] if u_applied is None else [*u_applied[b].tolist(), 1.0]
            p = np.concatenate((xbar0, x_ref[b].numpy().ravel(), u_ref[b].numpy().ravel(),
                                [self._mu(b)], theta, applied))
            sol = self.solver(x0=w0, p=p, lbx=self.lbw, ubx=self.ubw, lbg=0, ubg=0)
            stats = self.solver.stats()
            wall += stats.get("t_wall_total", 0.0)
            wopt = np.asarray(sol["x"]).ravel()
            self._previous[b] = wopt
            xs.append(wopt[: self.n_x].reshape(N + 1, 6))
            us.append(np.clip(wopt[self.n_x:].reshape(N, 2), self.lbw[-2:], self.ubw[-2:]))
            costs.append(float(sol["f"]))
            ok = stats.get("success", False)
            status.append(int(SolverStatus.CONVERGED if ok else SolverStatus.FAILED))
            iters.append(int(stats.get("iter_count", 0)))
        t = lambda a: torch.as_tensor(np.stack(a), dtype=x0.dtype)  # noqa: E731
        zeros = x0.new_zeros(B)
        return SolverResult(x=t(xs), u=t(us), cost=torch.tensor(costs, dtype=x0.dtype),
                            status=torch.tensor(status), iterations=torch.tensor(iters),
                            primal_residual=zeros, dual_residual=zeros,
                            solve_time=wall if wall > 0 else time.perf_counter() - t0)
