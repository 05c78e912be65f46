"""Per-lap metrics of the closed-loop experiment (paper Sec. V-B, Table I).

For one lap of one scenario (the steps where it was running):

* ``rmse_lateral_m``, ``max_lateral_m``: RMS and largest ``|e|`` of the lateral error;
* ``avg_cost``: mean of ``||x - x_ref||^2_Q + ||u - u_ref||^2_R`` (equilibrium tracking);
* ``avg_prediction_error``: mean of ``||x_{i+1} - f_n(x_i, u_i) - g_mu(x_i, u_i)||`` with
  the model the controller used in that lap (``g = 0`` in the nominal lap);
* ``solve_time_ms``: median, p95 and max MPC solve time;
* ``drifting``: the lap counts as a drift when ``|beta| >= drift_beta_min`` (10 deg by
  default) with the sign opposite to the yaw rate (the counter-steered drift of
  ``delta_eq < 0`` in a left turn has ``beta < 0 < r``) on at least ``drift_fraction``
  (90 %) of its steps.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def tracking_cost(x, u, x_ref, u_ref, Q=(0.1, 1.0, 1.0), R=(1.0, 1e-7)) -> torch.Tensor:
    """Per-step equilibrium-tracking cost ``||x - x_ref||^2_Q + ||u - u_ref||^2_R``, ``[T]``."""
    Qt, Rt = torch.tensor(Q, dtype=x.dtype), torch.tensor(R, dtype=x.dtype)
    return ((x - x_ref) ** 2 * Qt).sum(-1) + ((u - u_ref) ** 2 * Rt).sum(-1)


def lap_metrics(e: torch.Tensor, x: torch.Tensor, u: torch.Tensor, x_ref: torch.Tensor,
                u_ref: torch.Tensor, prediction_error: torch.Tensor,
                solve_time: torch.Tensor, Q=(0.1, 1.0, 1.0), R=(1.0, 1e-7),
                drift_beta_min: float = math.radians(10.0),
                drift_fraction: float = 0.9) -> dict:
    """Metrics of one lap of one scenario.

    Args:
        e: ``[T]`` lateral errors in m.
        x, x_ref: ``[T, 3]`` states and references.
        u, u_ref: ``[T, 2]`` inputs and references.
        prediction_error: ``[T]`` one-step model errors.
        solve_time: ``[T]`` MPC solve times in s.
        Q, R: Diagonal weights of the tracking cost.
        drift_beta_min: Smallest drift body slip in rad.
        drift_fraction: Fraction of drifting steps for a drifting lap.
    """
    if e.numel() == 0:
        return {"steps": 0}
    cost = tracking_cost(x, u, x_ref, u_ref, Q, R)
    beta, r = x[:, 1], x[:, 2]
    drifting_steps = (beta.abs() >= drift_beta_min) & (torch.sign(beta) == -torch.sign(r))
    t_ms = solve_time.double().numpy() * 1e3
    return {
        "steps": int(e.numel()),
        "rmse_lateral_m": float(e.pow(2).mean().sqrt()),
        "max_lateral_m": float(e.abs().max()),
        "avg_cost": float(cost.mean()),
        "avg_prediction_error": float(prediction_error.mean()),
        "solve_time_ms": {"median": float(np.median(t_ms)), "p95": float(np.percentile(t_ms, 95)),
                          "max": float(t_ms.max())},
        "drifting_fraction": float(drifting_steps.double().mean()),
        "drifting": bool(drifting_steps.double().mean() >= drift_fraction),
    }
