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
  (90 %) of its steps;
* with grip sections (``path.grip_curvature``): ``grip_fraction``, the share of the steps
  in one, and ``corner_drifting_fraction``, the drifting share of the other steps (where
  the path asks for a drift).

:func:`arm_comparison` sets a learning arm's laps against its nominal twin's.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchdrift.control.ocp import OCPSettings


def tracking_cost(x, u, x_ref, u_ref, Q=OCPSettings.Q, R=OCPSettings.R) -> torch.Tensor:
    """Per-step equilibrium-tracking cost ``||x - x_ref||^2_Q + ||u - u_ref||^2_R``, ``[T]``."""
    Qt, Rt = torch.tensor(Q, dtype=x.dtype), torch.tensor(R, dtype=x.dtype)
    return ((x - x_ref) ** 2 * Qt).sum(-1) + ((u - u_ref) ** 2 * Rt).sum(-1)


def lap_metrics(e: torch.Tensor, x: torch.Tensor, u: torch.Tensor, x_ref: torch.Tensor,
                u_ref: torch.Tensor, prediction_error: torch.Tensor,
                solve_time: torch.Tensor, Q=OCPSettings.Q, R=OCPSettings.R,
                drift_beta_min: float = math.radians(10.0),
                drift_fraction: float = 0.9, grip: torch.Tensor | None = None) -> dict:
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
        grip: Optional ``[T]`` bool, the steps in a grip section.
    """
    if e.numel() == 0:
        return {"steps": 0}
    cost = tracking_cost(x, u, x_ref, u_ref, Q, R)
    beta, r = x[:, 1], x[:, 2]
    drifting_steps = (beta.abs() >= drift_beta_min) & (torch.sign(beta) == -torch.sign(r))
    t_ms = solve_time.double().numpy() * 1e3
    sections = {}
    if grip is not None:
        corners = drifting_steps[~grip]
        sections = {"grip_fraction": float(grip.double().mean()),
                    "corner_drifting_fraction": float(corners.double().mean())
                    if corners.numel() else None}
    return {**sections,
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


def _mean(laps: list[dict], key: str) -> float | None:
    values = [m[key] for m in laps if m.get("steps")]
    return float(np.mean(values)) if values else None


def format_ratio(value: float | None) -> str:
    """A ratio of :func:`arm_comparison` for a table: two decimals, ``-`` when missing."""
    return "-" if value is None else f"{value:.2f}"


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b == 0 else a / b


def arm_comparison(laps: list[dict], nominal_laps: list[dict], first_learning_lap: int = 2,
                   keys=("rmse_lateral_m", "max_lateral_m", "avg_cost")) -> dict:
    """The learning arm against its nominal twin, over the laps from ``first_learning_lap``.

    Two measures of what the GP does:

    * ``controlled``: mean over the laps ``L >= first_learning_lap`` that *both* arms
      finished, learning arm over nominal arm (same laps, same plant and start): below 1
      the GP helps. Which arm failed first is reported beside it;
    * ``paper``: the learning arm's mean over its own laps ``L >= first_learning_lap``
      divided by its lap 1 (paper Sec. V-B), which mixes the GP's effect with how hard
      lap 1 is compared with the others.

    Returns:
        ``{"laps": [common L...], "gp_failed_where_nominal_survived": bool,
        "nominal_failed_where_gp_survived": bool, "controlled": {key: ratio},
        "paper": {key: ratio}, "per_lap": [{lap, key: ratio}]}``; a ratio is ``None``
        where a side has no lap.
    """
    later = lambda ls: {m["lap"]: m for m in ls if m["lap"] >= first_learning_lap}  # noqa: E731
    gp, nom = later(laps), later(nominal_laps)
    common = sorted(gp.keys() & nom.keys())
    lap1 = [m for m in laps if m["lap"] == 1]
    return {
        "laps": common,
        "gp_failed_where_nominal_survived": bool(nom.keys() - gp.keys()),
        "nominal_failed_where_gp_survived": bool(gp.keys() - nom.keys()),
        "controlled": {k: _ratio(_mean([gp[n] for n in common], k),
                                 _mean([nom[n] for n in common], k)) for k in keys},
        "paper": {k: _ratio(_mean(list(gp.values()), k), _mean(lap1, k)) for k in keys},
        "per_lap": [{"lap": n, **{k: _ratio(gp[n].get(k), nom[n].get(k)) for k in keys}}
                    for n in common],
    }
