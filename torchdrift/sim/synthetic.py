"""Synthetic lap data: the plant under an LQR around drift equilibria, logged as a lap.

For tests and quick experiments with the residual learning before a closed-loop run
exists: the reference radius wanders slowly so the data cover a band of equilibria.
"""

from __future__ import annotations

import math

import torch

from torchdrift.control.lqr import drift_lqr_gains
from torchdrift.control.ocp import DriftOCP
from torchdrift.dynamics.nominal import NominalModel
from torchdrift.dynamics.plant import Plant, make_plant
from torchdrift.equilibrium import solve_drift_equilibrium
from torchdrift.logs import LapLog


def lqr_lap(radius: torch.Tensor, steps: int = 150, plant: Plant | None = None,
            steering_deg: float = -20.0, wander: float = 0.15, lap: int = 1,
            seed: int = 0, dt: float = 0.1) -> LapLog:
    """Roll ``plant`` under LQR around equilibria of radius ``radius [B]`` (m) for ``steps``.

    The reference radius varies as ``R (1 + wander sin(2 pi t / 8 s + phase))``; a small
    random steering dither (0.01 rad) excites the dynamics. Deterministic for ``seed``.
    """
    B = radius.shape[0]
    plant = plant or make_plant("force")
    box = DriftOCP()                                   # the OCP's input box
    model = NominalModel()
    g = torch.Generator().manual_seed(seed)
    phase = 2 * math.pi * torch.rand(B, generator=g, dtype=radius.dtype)
    eq0 = solve_drift_equilibrium(1 / radius, math.radians(steering_deg))
    state = plant.initial_state(eq0.x, u0=eq0.u)
    rec = {k: [] for k in ("x", "u", "x_next", "pose", "x_ref", "u_ref")}
    guess = torch.cat((eq0.x[:, :2], eq0.u[:, 1:]), -1)
    for i in range(steps):
        R_t = radius * (1 + wander * torch.sin(2 * math.pi * i * dt / 8.0 + phase))
        eq = solve_drift_equilibrium(1 / R_t, math.radians(steering_deg), initial_guess=guess)
        guess = torch.cat((eq.x[:, :2], eq.u[:, 1:]), -1)
        K = drift_lqr_gains(model, eq.x, eq.u)
        meas = plant.measure(state)
        u = eq.u - (K @ (meas.x - eq.x).unsqueeze(-1)).squeeze(-1)
        u = u + torch.stack((0.01 * torch.randn(B, generator=g, dtype=u.dtype),
                             torch.zeros(B, dtype=u.dtype)), -1)
        u = box.clamp(u)
        state = plant.step(state, u, dt)
        for key, value in (("x", meas.x), ("u", u), ("x_next", plant.measure(state).x),
                           ("pose", meas.pose), ("x_ref", eq.x), ("u_ref", eq.u)):
            rec[key].append(value)
    data = {k: torch.stack(v, 1) for k, v in rec.items()}
    valid = torch.isfinite(data["x_next"]).all(-1) & (data["x_next"][..., 0] > 1.0)
    valid = valid.cumprod(1).bool()
    mu = plant.mu if plant.mu is not None else torch.full((B,), plant.params.mu,
                                                          dtype=radius.dtype)
    return LapLog(lap=lap, t=torch.arange(steps, dtype=radius.dtype) * dt, valid=valid,
                  mu=mu.to(radius.dtype), **data)
