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

from torchdrift.dynamics.belief import BeliefDynamics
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

    def __post_init__(self):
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
        if ref.ndim == 2 and ref.shape[-1] == n:
            ref = ref[:, None].expand(ref.shape[0], steps, n)
        elif ref.ndim != 3 or ref.shape[1:] != (steps, n):
            raise ShapeError(f"{name} must be [B, {n}] or [B, {steps}, {n}], "
                             f"got {list(ref.shape)}")
        out.append(ref)
    return out[0], out[1]


class DriftOCP:
    """The OCP of one batch: settings, belief dynamics and the cost.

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

    def weights(self, like: torch.Tensor) -> dict[str, torch.Tensor]:
        """The diagonal weights and bounds as tensors of ``like``'s dtype."""
        s = self.settings
        t = lambda v: torch.tensor(v, dtype=like.dtype, device=like.device)  # noqa: E731
        u_min, u_max = t(s.u_min), t(s.u_max)
        return {"Q": t(s.Q), "Qf": t(s.Qf), "R": t(s.R), "P": t(s.P), "u_min": u_min,
                "u_max": u_max, "scale": 0.5 * (u_max - u_min)}

    def rollout(self, xbar0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Belief trajectory ``[*B, N+1, 6]`` from ``xbar0 [*B, 6]`` under ``u [*B, N, 2]``."""
        return rollout(self.dynamics.step, xbar0, u)

    def cost(self, x: torch.Tensor, u: torch.Tensor, x_ref: torch.Tensor,
             u_ref: torch.Tensor) -> torch.Tensor:
        """OCP cost ``[B]`` of a trajectory ``x [B, N+1, 6]``, ``u [B, N, 2]``.

        ``x_ref``, ``u_ref``: constant (``[B, 3]``, ``[B, 2]``) or per stage (see
        :func:`stage_references`).
        """
        w = self.weights(x)
        x_ref, u_ref = stage_references(x_ref, u_ref, u.shape[-2])
        dx = x[..., :, :3] - x_ref
        stage = (w["Q"] * (dx[..., :-1, :] ** 2 + x[..., :-1, 3:])).sum((-1, -2))
        terminal = (w["Qf"] * (dx[..., -1, :] ** 2 + x[..., -1, 3:])).sum(-1)
        effort = (w["R"] * (u - u_ref) ** 2).sum((-1, -2))
        smooth = (w["P"] * u.diff(dim=-2) ** 2).sum((-1, -2))
        return stage + terminal + effort + smooth

    def clamp(self, u: torch.Tensor) -> torch.Tensor:
        """``u`` projected onto the box."""
        w = self.weights(u)
        return torch.maximum(torch.minimum(u, w["u_max"]), w["u_min"])

