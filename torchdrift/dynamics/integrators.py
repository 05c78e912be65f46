"""Discretization wrappers: a continuous model ``f(x, u) -> dx/dt`` becomes ``step(x, u) -> x+``.

The continuous model is written once; every discrete variant is one of these
wrappers around it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from torchdrift.dynamics import compiled
from torchdrift.dynamics.backends import numpy_step

Dynamics = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def euler(f: Dynamics, dt: float) -> Dynamics:
    """Explicit Euler: ``x+ = x + dt * f(x, u)`` (the paper's discretization, eq. 18).

    Args:
        f: Continuous dynamics, ``x [*B, n], u [*B, m] -> dx/dt [*B, n]``.
        dt: Step length in s.
    """

    def step(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x + dt * f(x, u)

    return step


def rk4(f: Dynamics, dt: float, substeps: int = 1) -> Dynamics:
    """Classical Runge-Kutta 4 with ``substeps`` equal substeps over ``dt`` (input held).

    Args:
        f: Continuous dynamics, ``x [*B, n], u [*B, m] -> dx/dt [*B, n]``.
        dt: Total step length in s.
        substeps: Number of RK4 substeps of length ``dt / substeps``.
    """
    h = dt / substeps

    def step(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        for _ in range(substeps):
            k1 = f(x, u)
            k2 = f(x + 0.5 * h * k1, u)
            k3 = f(x + 0.5 * h * k2, u)
            k4 = f(x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    return step


def rollout(step: Dynamics, x0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Trajectory ``[*B, N+1, n]`` of ``step`` from ``x0 [*B, n]`` under ``u [*B, N, m]``
    (compiled where the dynamics have a compiled twin, see
    :mod:`~torchdrift.dynamics.compiled`, else in NumPy throughout where the dynamics' NumPy
    step applies, see :func:`~torchdrift.dynamics.backends.numpy_step`)."""
    fast = compiled.rollout(step, x0, u)
    if fast is not None:
        return fast
    step_numpy = numpy_step(step, x0, u)
    if step_numpy is not None:
        return torch.from_numpy(_rollout(step_numpy, x0.numpy(), u.numpy(), np))
    return _rollout(step, x0, u, torch)


def _rollout(step, x0, u, xp):
    xs = [x0]
    for i in range(u.shape[-2]):
        xs.append(step(xs[-1], u[..., i, :]))
    return xp.stack(xs, -2)
