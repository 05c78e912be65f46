"""The belief-space drift OCP (paper eqs. 23-26).

Notation (one block for the whole control package; batch-first, SI units):

    B   scenarios, N horizon steps, xbar = [mu (3), diag Sigma (3)], u = [delta, F_xr]
    min_u  sum_{i<N} L(xbar_i, u_i) + L_f(xbar_N) + sum_{i<N-1} ||u_{i+1} - u_i||^2_P
    s.t.   xbar_{i+1} = F(xbar_i, u_i),   u_lo <= u_i <= u_hi
    L   = ||mu - x_ref||^2_Q + tr(Q Sigma) + ||u - u_ref||^2_R
    L_f = ||mu - x_ref||^2_Qf + tr(Qf Sigma)

With ``OCPSettings.path_states`` the belief also carries the path errors ``[e, chi, s]``
(:mod:`torchdrift.dynamics.path_errors`; not in the paper) and ``L`` gains
``Q_e e^2 + Q_chi chi^2`` (``path_weights``, stage and terminal).

``x_ref``/``u_ref`` are either one equilibrium for the whole horizon (``[B, 3]``,
``[B, 2]``, the paper) or per stage (``[B, N+1, 3]``, ``[B, N, 2]``: the equilibria of the
curvature ahead, see :func:`stage_references`).

``||v||^2_W = v^T W v`` (no factor 1/2). All weights are diagonal. Controls are scaled
by ``control_scale`` (the half-widths of the box) where one penalty must serve both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from torchdrift._checks import require_nonnegative
from torchdrift.control.ilqr import QuadraticCost
from torchdrift.dynamics.belief import MEAN, VAR, BeliefDynamics, belief
from torchdrift.dynamics.integrators import rollout
from torchdrift.dynamics.path_errors import PathErrorDynamics
from torchdrift.errors import ParameterError, ShapeError, StateError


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
        path_states: Predict and weigh the lateral and course-angle errors along the
            horizon (:mod:`torchdrift.dynamics.path_errors`, after Goh et al. 2020; not in
            the paper, whose MPC sees the path only through its references). Each solve
            then needs the path ahead (``MPC.step(..., path=PathPreview)``).
        path_weights: ``(Q_e, Q_chi)``: weights of the lateral error (1/m^2) and the course
            error (1/rad^2) at every stage and the terminal one (``path_states`` only).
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
    path_states: bool = False
    path_weights: tuple[float, float] = (0.02, 1.0)

    def __post_init__(self):
        require_nonnegative("OCPSettings.variance_weight", self.variance_weight)
        if not isinstance(self.horizon, int) or self.horizon < 2:
            raise ParameterError(f"OCPSettings.horizon must be an int >= 2, got {self.horizon!r}")
        for name, n in (("Q", 3), ("Qf", 3), ("R", 2), ("P", 2), ("u_min", 2), ("u_max", 2),
                        ("path_weights", 2)):
            if len(getattr(self, name)) != n:
                raise ParameterError(f"OCPSettings.{name} must have {n} entries")
        for name in ("Q", "Qf", "R", "P", "path_weights"):
            for v in getattr(self, name):
                if not v >= 0:
                    raise ParameterError(f"OCPSettings.{name} entries must be >= 0, got {v}")
        for lo, hi in zip(self.u_min, self.u_max):
            if not lo < hi:
                raise ParameterError(f"OCPSettings needs u_min < u_max, got {lo} >= {hi}")


@dataclass(frozen=True)
class InputBox:
    """Input bounds ``lo, hi`` (``[delta, F_xr]``, rad and N): ``[B, 2]`` per scenario, or
    ``[2]`` shared by all (no per-scenario views or copies on the solver's hot path)."""

    lo: torch.Tensor
    hi: torch.Tensor

    def _view(self, bound: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        if bound.ndim == 1:
            return bound
        return bound.view(bound.shape[0], *([1] * (u.ndim - 2)), 2)

    def bounds(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``lo, hi`` broadcastable against ``u [B, ..., 2]``."""
        return self._view(self.lo, u), self._view(self.hi, u)

    def clamp(self, u: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
        """``u [B, ..., 2]`` projected onto each scenario's box (a NumPy array as well, for
        the solver's NumPy rollouts)."""
        lo, hi = self.bounds(u)
        if isinstance(u, np.ndarray):
            return np.maximum(np.minimum(u, hi.numpy()), lo.numpy())
        return torch.maximum(torch.minimum(u, hi), lo)

    def select(self, index: torch.Tensor) -> InputBox:
        if self.lo.ndim == 1:
            return self
        return InputBox(self.lo[index], self.hi[index])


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
        dynamics: Belief dynamics (nominal model plus residual); with
            ``settings.path_states`` wrapped in a :class:`PathErrorDynamics` (if not already).
        settings: Weights, horizon and bounds.
    """

    def __init__(self, dynamics: BeliefDynamics | PathErrorDynamics | None = None,
                 settings: OCPSettings | None = None):
        self.settings = settings or OCPSettings()
        dynamics = dynamics or BeliefDynamics()
        if self.settings.path_states and not isinstance(dynamics, PathErrorDynamics):
            dynamics = PathErrorDynamics(dynamics)
        elif not self.settings.path_states and isinstance(dynamics, PathErrorDynamics):
            raise ParameterError("PathErrorDynamics needs OCPSettings.path_states = True")
        self.dynamics = dynamics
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
            w = {"Q": t(s.Q), "Qf": t(s.Qf), "R": t(s.R), "P": t(s.P),
                 "path": t((*s.path_weights, 0.0)),   # [e, chi, s]
                 "u_min": u_min, "u_max": u_max, "scale": 0.5 * (u_max - u_min),
                 "variance": t(s.variance_weight)}
            # The weights on the belief [mean; var] (+ the path errors [e, chi, s]:
            # quadratic weights, no linear term) of :meth:`quadratic_cost`.
            zeros3 = torch.zeros_like(w["Q"])
            path, no_path = ((w["path"],), (zeros3,)) if s.path_states else ((), ())
            w["belief"] = {
                "Q": torch.cat((w["Q"], zeros3, *path)),
                "q": torch.cat((zeros3, w["variance"] * w["Q"], *no_path)),
                "Qf": torch.cat((w["Qf"], zeros3, *path)),
                "qf": torch.cat((zeros3, w["variance"] * w["Qf"], *no_path))}
            self._weights[key] = w
        return self._weights[key]

    def with_dynamics(self, dynamics: BeliefDynamics) -> DriftOCP:
        """The same OCP on other dynamics (e.g. a sub-batch of scenarios)."""
        return DriftOCP(dynamics, self.settings)

    def restricted(self, index: torch.Tensor) -> DriftOCP | None:
        """The OCP of the scenarios ``index`` (``None`` where the dynamics cannot select
        scenarios)."""
        select = getattr(self.dynamics, "select", None)
        dynamics = None if select is None else select(index)
        if dynamics is None:
            return None
        ocp = self.with_dynamics(dynamics)
        ocp._weights = self._weights                  # the settings' tensors, shared
        return ocp

    def box(self, like: torch.Tensor,
            bounds: tuple[torch.Tensor, torch.Tensor] | None = None) -> InputBox:
        """The input box of the ``B = like.shape[0]`` scenarios: the settings' box (``[2]``),
        or per scenario narrowed to ``bounds = (lo [B, 2], hi [B, 2])`` (a wider bound is
        cut to the settings' box).

        Raises:
            ShapeError: ``bounds`` of another shape.
            StateError: A bound that is not finite or ``lo >= hi`` after narrowing.
        """
        w = self.weights(like)
        B = like.shape[0]
        if bounds is None:
            return InputBox(w["u_min"], w["u_max"])
        lo, hi = w["u_min"].expand(B, 2), w["u_max"].expand(B, 2)
        b_lo, b_hi = bounds
        for name, b in (("lower", b_lo), ("upper", b_hi)):
            if tuple(b.shape) != (B, 2):
                raise ShapeError(f"the {name} input bounds must be [B, 2] = [{B}, 2], "
                                 f"got {list(b.shape)}")
        lo, hi = torch.maximum(lo, b_lo.to(lo)), torch.minimum(hi, b_hi.to(hi))
        if not (torch.isfinite(lo).all() and torch.isfinite(hi).all() and (lo < hi).all()):
            raise StateError("input bounds must be finite with lower < upper inside the "
                             "settings' box (OCPSettings.u_min, u_max)")
        return InputBox(lo, hi)

    def initial_belief(self, x0: torch.Tensor, sigma0: torch.Tensor | None = None):
        """The OCP's initial state ``[B, 6]`` (``[B, 9]`` with path states, their values from
        the dynamics' preview) of the measured ``x0 [B, 3]`` and a variance."""
        xbar0 = belief(x0, sigma0)
        if self.settings.path_states:
            xbar0 = torch.cat((xbar0, self.dynamics.initial(x0)), -1)
        return xbar0

    def target_belief(self, x_ref: torch.Tensor) -> torch.Tensor:
        """The OCP state target ``[..., 6]`` (or ``[..., 9]``: path errors 0) of ``x_ref``."""
        target = belief(x_ref)
        if self.settings.path_states:
            target = torch.cat((target, torch.zeros_like(x_ref)), -1)
        return target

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
        return QuadraticCost(**w["belief"], x_target=self.target_belief(x_ref), R=w["R"],
                             u_target=u_ref, P=w["P"] if smoothing else None,
                             u_prev=u_applied)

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
        if s.path_states:
            raise ParameterError("the CasADi/IPOPT OCP has no path-error states "
                                 "(OCPSettings.path_states)")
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
