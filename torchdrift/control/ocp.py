"""The belief-space drift OCP (paper eqs. 23-26).

Notation (one block for the whole control package; batch-first, SI units):

    B   scenarios, N horizon steps, xbar = [mu (3), diag Sigma (3)], u = [delta, F_xr]
    min_u  sum_{i<N} L(xbar_i, u_i) + L_f(xbar_N) + sum_{i<N-1} ||u_{i+1} - u_i||^2_P
    s.t.   xbar_{i+1} = F(xbar_i, u_i),   u_lo <= u_i <= u_hi
    L   = ||mu - x_ref||^2_Q + tr(Q Sigma) + ||u - u_ref||^2_R
    L_f = ||mu - x_ref||^2_Qf + tr(Qf Sigma)

``x_ref``/``u_ref`` are either one equilibrium for the whole horizon (``[B, 3]``,
``[B, 2]``, the paper) or per stage (``[B, N+1, 3]``, ``[B, N, 2]``: the equilibria of the
curvature ahead, see :func:`stage_references`).

``||v||^2_W = v^T W v`` (no factor 1/2). All weights are diagonal. Controls are scaled
by ``control_scale`` (the half-widths of the box) where one penalty must serve both.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torchdrift._checks import require_nonnegative
from torchdrift.control.ilqr import QuadraticCost
from torchdrift.dynamics.belief import MEAN, VAR, BeliefDynamics, belief
from torchdrift.dynamics.integrators import rollout
from torchdrift.errors import ParameterError, ShapeError


@dataclass(frozen=True)
class OCPSettings:
    """OCP settings (defaults: the paper's, Sec. V-A).

    Attributes:
        horizon: ``N`` steps.
        Q, Qf: Diagonal state weights on ``[V, beta, r]``.
        R: Diagonal input weight on ``[delta, F_xr]``.
        P: Diagonal smoothing weight on input increments.
        smooth_from_applied: Also weigh ``||u_0 - u_applied||^2_P``, the increment from the
            input applied at the previous control step (the MPC's; not in the paper, whose
            smoothing runs within the horizon only, so a plan may start with a jump the
            steering servo cannot make).
        variance_weight: Scale of the belief cost ``tr(Q Sigma)`` (1: the paper's); larger
            values keep the plan where the GP has data (its variance is small).
        u_min, u_max: Input box. Steering +-0.6 rad (34 deg, a drift car's lock);
            drive force -6 kN (braking) to +8 kN (traction limit of the rear axle
            with load transfer, about 105 kW at 13 m/s).
    """

    horizon: int = 20
    Q: tuple[float, float, float] = (0.1, 1.0, 1.0)
    Qf: tuple[float, float, float] = (0.1, 1.0, 1.0)
    R: tuple[float, float] = (1.0, 1e-7)
    P: tuple[float, float] = (10.0, 1e-7)
    u_min: tuple[float, float] = (-0.6, -6000.0)
    u_max: tuple[float, float] = (0.6, 8000.0)
    smooth_from_applied: bool = False
    variance_weight: float = 1.0

    def __post_init__(self):
        require_nonnegative("OCPSettings.variance_weight", self.variance_weight)
        if not isinstance(self.horizon, int) or self.horizon < 2:
            raise ParameterError(f"OCPSettings.horizon must be an int >= 2, got {self.horizon!r}")
        for name, n in (("Q", 3), ("Qf", 3), ("R", 2), ("P", 2), ("u_min", 2), ("u_max", 2)):
            if len(getattr(self, name)) != n:
                raise ParameterError(f"OCPSettings.{name} must have {n} entries")
        for name in ("Q", "Qf", "R", "P"):
            for v in getattr(self, name):
                if not v >= 0:
                    raise ParameterError(f"OCPSettings.{name} entries must be >= 0, got {v}")
        for lo, hi in zip(self.u_min, self.u_max):
            if not lo < hi:
                raise ParameterError(f"OCPSettings needs u_min < u_max, got {lo} >= {hi}")


def stage_references(x_ref: torch.Tensor, u_ref: torch.Tensor,
                     horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """References per stage: ``[B, N+1, 3]`` and ``[B, N, 2]``.

    Constant references ``[B, 3]``/``[B, 2]`` are repeated over the horizon; per-stage ones
    are checked and returned as they are.

    Raises:
        ShapeError: Neither form, or a horizon other than ``horizon``.
    """
    out = []
    for name, ref, n, steps in (("x_ref", x_ref, 3, horizon + 1), ("u_ref", u_ref, 2, horizon)):
        if ref.ndim == 2 and ref.shape[-1] == n:       # a copy: one memory layout for all
            ref = ref[:, None].expand(ref.shape[0], steps, n).contiguous()
        elif ref.ndim != 3 or ref.shape[1:] != (steps, n):
            raise ShapeError(f"{name} must be [B, {n}] or [B, {steps}, {n}], "
                             f"got {list(ref.shape)}")
        out.append(ref)
    return out[0], out[1]


class DriftOCP:
    """The OCP of one batch: settings, belief dynamics and the cost (written here once).

    Args:
        dynamics: Belief dynamics (nominal model plus residual).
        settings: Weights, horizon and bounds.
    """

    def __init__(self, dynamics: BeliefDynamics | None = None,
                 settings: OCPSettings | None = None):
        self.dynamics = dynamics or BeliefDynamics()
        self.settings = settings or OCPSettings()
        self.horizon = self.settings.horizon
        self.dt = self.dynamics.dt
        self._weights: dict = {}

    def weights(self, like: torch.Tensor) -> dict[str, torch.Tensor]:
        """The diagonal weights and bounds as tensors of ``like``'s dtype and device."""
        key = (like.dtype, like.device)
        if key not in self._weights:
            s = self.settings
            t = lambda v: torch.tensor(v, dtype=like.dtype, device=like.device)  # noqa: E731
            u_min, u_max = t(s.u_min), t(s.u_max)
            self._weights[key] = {"Q": t(s.Q), "Qf": t(s.Qf), "R": t(s.R), "P": t(s.P),
                                  "u_min": u_min, "u_max": u_max,
                                  "scale": 0.5 * (u_max - u_min),
                                  "variance": t(s.variance_weight)}
        return self._weights[key]

    def with_dynamics(self, dynamics: BeliefDynamics) -> DriftOCP:
        """The same OCP on other dynamics (e.g. a sub-batch of scenarios)."""
        return DriftOCP(dynamics, self.settings)

    def rollout(self, xbar0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Belief trajectory ``[*B, N+1, 6]`` from ``xbar0 [*B, 6]`` under ``u [*B, N, 2]``."""
        return rollout(self.dynamics.step, xbar0, u)

    def quadratic_cost(self, x_ref: torch.Tensor, u_ref: torch.Tensor,
                       smoothing: bool = True,
                       u_applied: torch.Tensor | None = None) -> QuadraticCost:
        """The OCP cost as a :class:`~torchdrift.control.ilqr.QuadraticCost` on beliefs.

        ``||mu - x_ref||^2_Q`` on the mean, ``tr(Q Sigma)`` (times ``variance_weight``) as
        the linear term on the variance entries, ``||u - u_ref||^2_R`` and (``smoothing``)
        ``||du||^2_P``.

        Args:
            x_ref, u_ref: ``[B, 3]``/``[B, 2]`` or per stage (:func:`stage_references`).
            smoothing: Include the smoothing term (the paper's ADMM split leaves it to
                the u-step QP).
            u_applied: ``[B, 2]`` input applied before stage 0 (its increment is weighed
                too; see ``OCPSettings.smooth_from_applied``).
        """
        x_ref, u_ref = stage_references(x_ref, u_ref, self.horizon)
        w = self.weights(x_ref)
        zeros3 = torch.zeros_like(w["Q"])
        return QuadraticCost(
            Q=torch.cat((w["Q"], zeros3)), q=torch.cat((zeros3, w["variance"] * w["Q"])),
            Qf=torch.cat((w["Qf"], zeros3)), qf=torch.cat((zeros3, w["variance"] * w["Qf"])),
            x_target=belief(x_ref), R=w["R"], u_target=u_ref,
            P=w["P"] if smoothing else None, u_prev=u_applied)

    def cost(self, x: torch.Tensor, u: torch.Tensor, x_ref: torch.Tensor,
             u_ref: torch.Tensor, u_applied: torch.Tensor | None = None) -> torch.Tensor:
        """OCP cost ``[B]`` of a trajectory ``x [B, N+1, 6]``, ``u [B, N, 2]``.

        ``x_ref``, ``u_ref``: constant (``[B, 3]``, ``[B, 2]``) or per stage (see
        :func:`stage_references`).
        """
        return self.quadratic_cost(x_ref, u_ref, u_applied=u_applied).total(x, u)

    def casadi_cost(self, X, U, x_ref, u_ref, u_applied=None, applied_weight=1.0):
        """The same cost on CasADi symbols: ``X [6, N+1]``, ``U [2, N]``, refs per stage,
        ``u_applied [2]`` (or ``None``) the input applied before stage 0, its term scaled by
        ``applied_weight`` (a 0/1 parameter turns it off without a second NLP)."""
        import casadi as ca

        s, N = self.settings, self.horizon
        Q, Qf, R, P = (ca.DM(list(v)) for v in (s.Q, s.Qf, s.R, s.P))
        J = 0
        for i in range(N):
            J += ca.dot(Q, (X[MEAN, i] - x_ref[:, i]) ** 2 + s.variance_weight * X[VAR, i])
            J += ca.dot(R, (U[:, i] - u_ref[:, i]) ** 2)
            if i < N - 1:
                J += ca.dot(P, (U[:, i + 1] - U[:, i]) ** 2)
        if u_applied is not None:
            J += applied_weight * ca.dot(P, (U[:, 0] - u_applied) ** 2)
        return J + ca.dot(Qf, (X[MEAN, N] - x_ref[:, N]) ** 2 + s.variance_weight * X[VAR, N])

    def clamp(self, u: torch.Tensor) -> torch.Tensor:
        """``u`` projected onto the box."""
        w = self.weights(u)
        return torch.maximum(torch.minimum(u, w["u_max"]), w["u_min"])

    def violation(self, u: torch.Tensor) -> torch.Tensor:
        """``[B]`` largest bound violation of ``u [B, N, 2]`` in scaled units (0 inside)."""
        w = self.weights(u)
        return (torch.maximum(u - w["u_max"], w["u_min"] - u) / w["scale"]).clamp(
            min=0).amax((-1, -2))
