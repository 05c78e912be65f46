"""Drift equilibria (paper Sec. III-C).

For a fixed steering angle ``delta_eq`` and path curvature ``k = 1/R`` the drift
equilibrium solves, for the unknowns ``z = (V, beta, F_xr)`` with ``r = V k``,

    x_eq = f_n(x_eq, u_eq) + g(x_eq, u_eq),   x_eq = [V, beta, V k], u_eq = [delta_eq, F_xr],

i.e. ``T_s dx/dt(x_eq, u_eq) + g(x_eq, u_eq) = 0`` for the Euler model ``f_n``. ``g`` is
the mean of an optional differentiable residual (a
:class:`~torchdrift.dynamics.belief.Residual` such as the GP posterior: ``(mean, var)``). The system
is solved by a batched damped Newton method with closed-form Jacobians (the nominal model's
jets and the residual's own, the GP posterior's; autograd for a residual without them);
each scenario has its own convergence flag. On ``float64`` CPU tensors with no residual or
a GP's the same iteration runs compiled, row by row
(:func:`~torchdrift.dynamics.compiled.drift_fixed_point`).

:func:`solve_drift_equilibrium_at_speed` solves the same fixed point at a given speed with
the steering free, ``z = (delta, beta, F_xr)``. Along the family of drift equilibria of one
arc the speed has a minimum (the nominal model: at ``delta`` -14 to -16 deg for R = 20-45 m,
only ~0.1 m/s below the paper's ``delta_eq = -20 deg`` equilibrium); below it there is no
drift on that arc, above it the body slip grows fast with the speed (R = 30 m: -26 deg at
16.8 m/s, -41 deg at 17.8 m/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchdrift._checks import require_positive
from torchdrift.dynamics.belief import Residual, check_residual_step
from torchdrift.dynamics.nominal import NominalModel, NominalParams
from torchdrift.errors import ParameterError, ShapeError, StateError

# Newton works on (V, beta, F_xr / FORCE_SCALE) so that all unknowns are O(1).
FORCE_SCALE = 1000.0


@dataclass
class EquilibriumResult:
    """Drift equilibria of a batch.

    Attributes:
        x: ``[B, 3]`` equilibrium state ``[V, beta, r]``.
        u: ``[B, 2]`` equilibrium input ``[delta_eq, F_xr]``.
        converged: ``[B]`` bool, residual below tolerance with ``V > 0`` on a curve (``k != 0``).
        residual_norm: ``[B]`` final residual ``||x_eq - f(x_eq, u_eq)||``.
        iterations: Newton iterations run.
        reason: Per scenario ``""`` (converged) or why there is no drift equilibrium.
    """

    x: torch.Tensor
    u: torch.Tensor
    converged: torch.Tensor
    residual_norm: torch.Tensor
    iterations: int
    reason: list[str]


def _reasons(k, delta, z, norm, tol, converged) -> list[str]:
    """Why each scenario has no drift equilibrium (``""`` where it converged)."""
    out = []
    for kb, db, (V, beta, _), nb, ok in zip(k.tolist(), delta.tolist(), z.tolist(),
                                            norm.tolist(), converged.tolist()):
        if ok:
            out.append("")
        elif kb == 0:
            out.append("curvature 0: a straight line has no drift equilibrium")
        elif db * kb > 0:
            out.append("the steering turns into the curve: a drift equilibrium counter-steers "
                       "(delta_eq and the curvature of opposite signs)")
        elif not nb < tol:
            out.append(f"no equilibrium found (residual {nb:.3g} > tol {tol:.3g}): the tires "
                       "cannot hold this curvature at this steering angle")
        else:
            out.append(f"the solution is not a drift (V = {V:.3g} m/s, beta = {beta:.3g} rad)")
    return out


def solve_drift_equilibrium(
    curvature,
    steering,
    params: NominalParams | None = None,
    residual: Residual | None = None,
    initial_guess: torch.Tensor | None = None,
    mu: torch.Tensor | None = None,
    tol: float | None = None,
    max_iterations: int = 50,
) -> EquilibriumResult:
    """Batched drift equilibria for curvatures ``k = 1/R`` and a fixed steering angle.

    Args:
        curvature: ``[B]`` (or scalar) path curvature in 1/m; its sign is the turning
            direction (positive: left, with negative ``steering``, i.e. counter-steer).
        steering: ``delta_eq`` in rad, scalar or ``[B]``.
        params: Nominal model parameters (paper defaults).
        residual: Optional one-step :class:`~torchdrift.dynamics.belief.Residual`
            ``g(x [B,3], u [B,2]) -> (mean [B, 3], var [B, 3])``; its mean enters.
        initial_guess: Optional ``[B, 3]`` starting ``(V, beta, F_xr)``; by default a
            guess from the steady-state geometry (or the previous solution in a loop).
        mu: Optional per-scenario friction ``[B]`` of the nominal model.
        tol: Convergence tolerance on the residual norm (default 1e-10 in float64,
            1e-5 in float32).
        max_iterations: Newton iteration limit.

    Returns:
        :class:`EquilibriumResult`; scenarios without an equilibrium (e.g. ``k = 0``,
        or a curvature the tires cannot sustain) have ``converged = False``.

    Raises:
        ParameterError: Non-finite curvature or steering.
        ShapeError: ``steering``, ``mu`` or ``initial_guess`` do not fit ``[B]``/``[B, 3]``.
        StateError: A non-finite ``initial_guess``.
    """
    params = params or NominalParams()
    k, delta, tol, guess = _batch(curvature, steering, "steering", mu, initial_guess,
                                  "(V, beta, F_xr)", tol)
    # [x; u] = [V, beta, V k, delta, F_xr] = c + D z of z = (V, beta, F_xr / FORCE_SCALE)
    D, c = k.new_zeros(len(k), 5, 3), k.new_zeros(len(k), 5)
    D[:, 0, 0], D[:, 1, 1], D[:, 2, 0], D[:, 4, 2] = 1.0, 1.0, k, FORCE_SCALE
    c[:, 3] = delta
    equations = _FixedPoint(params, mu, residual, D, c)

    if guess is None:
        # Geometric guess: a speed whose lateral acceleration V^2 k is ~0.9 g at R = 20 m
        # and falls slowly with R; body slip ~ counter-steer; drive force ~ 3 kN.
        k_abs = k.abs().clamp(min=1e-3)
        V0 = torch.sqrt(0.9 * 9.81 / k_abs) * (20.0 * k_abs) ** 0.1
        guess = torch.stack((V0.clamp(3.0, 40.0), -torch.sign(k) * 0.45,
                             torch.full_like(k, 3.0)), dim=-1)

    z, norm, iterations = _newton(equations, guess, tol, max_iterations)
    V, beta, F = z.unbind(-1)
    converged = ((norm < tol) & (V > 0) & torch.isfinite(z).all(-1)
                 & (beta.abs() < math.pi / 2) & (k != 0))   # k = 0: Newton runs off, V -> inf
    x = torch.stack((V, beta, V * k), dim=-1)
    u = torch.stack((delta, F * FORCE_SCALE), dim=-1)
    return EquilibriumResult(x=x, u=u, converged=converged, residual_norm=norm,
                             iterations=iterations,
                             reason=_reasons(k, delta, z, norm, tol, converged))


def solve_drift_equilibrium_at_speed(
    curvature,
    speed,
    params: NominalParams | None = None,
    residual: Residual | None = None,
    initial_guess: torch.Tensor | None = None,
    mu: torch.Tensor | None = None,
    tol: float | None = None,
    max_iterations: int = 50,
) -> EquilibriumResult:
    """Batched drift equilibria for curvatures ``k`` at given speeds, the steering free.

    The same fixed point as :func:`solve_drift_equilibrium` with the unknowns
    ``(delta, beta, F_xr)`` at a fixed ``V`` (``r = V k``): the member of the family of
    drift equilibria through ``k`` that runs at ``V`` (a faster drift on the same arc
    counter-steers more). Used for a reference the car can reach from its speed now
    (:attr:`~torchdrift.path.tracking.PathTrackingParams.reference_acceleration`).

    Args:
        curvature: ``[B]`` (or scalar) path curvature in 1/m.
        speed: ``[B]`` (or scalar) ``V`` in m/s (> 0).
        params, residual, mu, tol, max_iterations: As in :func:`solve_drift_equilibrium`.
        initial_guess: Optional ``[B, 3]`` starting ``(delta, beta, F_xr)`` (rad, rad, N),
            e.g. the steering-fixed equilibrium nearby; by default a counter-steered guess.

    Returns:
        :class:`EquilibriumResult`; ``converged`` also needs a counter-steer
        (``delta k < 0``, ``|delta| < pi / 2``): below the family's lowest speed on an arc
        the only fixed point is grip cornering, which is not a drift.

    Raises:
        ParameterError: Non-finite curvature or speed, or a speed <= 0.
        ShapeError: ``speed``, ``mu`` or ``initial_guess`` do not fit ``[B]``/``[B, 3]``.
        StateError: A non-finite ``initial_guess``.
    """
    params = params or NominalParams()
    k, V, tol, guess = _batch(curvature, speed, "speed", mu, initial_guess,
                              "(delta, beta, F_xr)", tol)
    if not (V > 0).all():
        raise ParameterError("speed must be > 0")
    # [x; u] = [V, beta, V k, delta, F_xr] = c + D z of z = (delta, beta, F_xr / FORCE_SCALE)
    D, c = k.new_zeros(len(k), 5, 3), k.new_zeros(len(k), 5)
    D[:, 1, 1], D[:, 3, 0], D[:, 4, 2] = 1.0, 1.0, FORCE_SCALE
    c[:, 0], c[:, 2] = V, V * k
    equations = _FixedPoint(params, mu, residual, D, c)

    if guess is None:
        sign = torch.sign(k)
        guess = torch.stack((-sign * 0.35, -sign * 0.45, torch.full_like(k, 3.0)), dim=-1)
    z, norm, iterations = _newton(equations, guess, tol, max_iterations)
    delta, beta, F = z.unbind(-1)
    converged = ((norm < tol) & torch.isfinite(z).all(-1) & (beta.abs() < math.pi / 2)
                 & (delta.abs() < math.pi / 2) & (delta * k < 0))
    return EquilibriumResult(
        x=torch.stack((V, beta, V * k), dim=-1), u=torch.stack((delta, F * FORCE_SCALE), -1),
        converged=converged, residual_norm=norm, iterations=iterations,
        reason=_reasons(k, delta, torch.stack((V, beta, F), -1), norm, tol, converged))


def _batch(curvature, fixed, fixed_name: str, mu, initial_guess, unknowns: str, tol):
    """Validated ``k [B]``, the fixed quantity ``[B]`` (``steering`` or ``speed``, a scalar
    broadcast), the tolerance and the Newton start from ``initial_guess`` (its drive force
    in kN, as Newton works; ``None`` without one)."""
    dtype = torch.get_default_dtype() if not isinstance(curvature, torch.Tensor) else None
    k = torch.as_tensor(curvature, dtype=dtype).reshape(-1)
    tol = (1e-10 if k.dtype == torch.float64 else 1e-5) if tol is None else tol
    require_positive("tol", tol)
    fixed = torch.as_tensor(fixed, dtype=k.dtype)
    if fixed.numel() not in (1, k.numel()):
        raise ShapeError(f"{fixed_name} must be a scalar or [B] = [{k.numel()}], "
                         f"got {list(fixed.shape)}")
    fixed = fixed.reshape(-1).expand_as(k).clone()
    if not (torch.isfinite(k).all() and torch.isfinite(fixed).all()):
        raise ParameterError(f"curvature and {fixed_name} must be finite")
    if mu is not None and torch.as_tensor(mu).numel() not in (1, k.numel()):
        raise ShapeError(f"mu must be a scalar or [B] = [{k.numel()}]")
    if initial_guess is not None:
        if tuple(initial_guess.shape) != (k.numel(), 3):
            raise ShapeError(f"initial_guess must be [B, 3] = [{k.numel()}, 3] {unknowns}, "
                             f"got {list(initial_guess.shape)}")
        if not torch.isfinite(initial_guess).all():
            raise StateError("initial_guess contains NaN or infinite entries")
        initial_guess = initial_guess.to(k).clone()
        initial_guess[..., 2] = initial_guess[..., 2] / FORCE_SCALE
    return k, fixed, tol, initial_guess


class _FixedPoint:
    """The drift fixed point ``T_s dx/dt(x, u) + g_mean(x, u) = 0`` on the unknowns
    ``z [B, 3]``, ``[x; u] = c + D z`` (``D [B, 5, 3]``, ``c [B, 5]``: which of ``V, beta,
    delta, F_xr`` are unknown, ``r = V k``), and its Jacobian ``[B, 3, 3]`` in ``z``: in
    closed form (the nominal model's jets, the residual's ``jacobians`` where it offers
    them; through NumPy on the CPU), else by autograd."""

    def __init__(self, params: NominalParams, mu, residual: Residual | None,
                 embedding: torch.Tensor, offset: torch.Tensor):
        self.model = NominalModel(params, mu=mu)
        self.residual, self.D, self.c = residual, embedding, offset
        self.dt = params.dt
        check_residual_step(residual, self.dt)

    def _inputs(self, z: torch.Tensor):
        xu = self.c + (self.D @ z[..., None])[..., 0]
        return xu[..., :3], xu[..., 3:]

    def __call__(self, z: torch.Tensor) -> torch.Tensor:
        x, u = self._inputs(z)
        out = self.dt * self.model.derivatives(x, u)
        return out if self.residual is None else out + self.residual(x, u)[0]

    def compiled_newton(self, z: torch.Tensor, tol: float, max_iterations: int):
        """:func:`_newton` compiled (:func:`~torchdrift.dynamics.compiled.drift_fixed_point`:
        the nominal model with no residual or a GP's), or ``None`` where it does not
        apply."""
        from torchdrift.dynamics import compiled

        return compiled.drift_fixed_point(self.model, self.residual, self.D, self.c, z, tol,
                                          max_iterations)

    def with_jacobian(self, z: torch.Tensor):
        """``(F [B, 3], dF/dz [B, 3, 3])`` at ``z``."""
        closed = None if self.residual is None else getattr(self.residual, "jacobians", None)
        if self.residual is not None and closed is None:
            zr = z.detach().requires_grad_(True)
            F = self(zr)
            rows = [torch.autograd.grad(F[..., i].sum(), zr, retain_graph=i < 2)[0]
                    for i in range(3)]
            return F.detach(), torch.stack(rows, dim=-2)
        x, u = self._inputs(z)
        F = self.dt * self.model.derivatives(x, u)
        J = self.model.step_derivatives(x, u)[1] - torch.eye(3, 5, dtype=z.dtype,
                                                              device=z.device)
        if closed is not None:                   # the residual's mean from the same call
            mean, _, d_mean, _ = closed(x, u)
            F, J = F + mean, J + d_mean
        return F, J @ self.D


def _least_squares_step(J: torch.Tensor, F: torch.Tensor) -> torch.Tensor:
    """Newton's step ``[B, 3]``: the minimum-norm least-squares solution of ``J step = -F``
    (``J [B, 3, 3]``, ``F [B, 3]``), zero where it is not finite.

    On the CPU through the SVD-based driver ``gelsd``: with torch's default there,
    ``gelsy``, the last bits for the same input depend on what the freed memory it is
    given held (pytorch/pytorch#71222, #187411; here ~1 call in 4 after freeing a small
    integer tensor), which made runs of one scenario differ between processes. Elsewhere
    torch's only driver.
    """
    driver = "gelsd" if J.device.type == "cpu" else None
    step = torch.linalg.lstsq(J, -F.unsqueeze(-1), driver=driver).solution.squeeze(-1)
    return torch.nan_to_num(step)


def _newton(equations: _FixedPoint, z: torch.Tensor, tol: float, max_iterations: int):
    """Batched damped Newton on ``equations(z [B, 3]) -> [B, 3]`` from ``z``.

    Returns ``(z, residual norm [B], iterations)``; each row stops once its norm is below
    ``tol`` (the step is the least-squares one, so a singular row does not stop the rest),
    or where ten halvings of its step do not lower its norm: a local minimum of the norm
    that is no root (no equilibrium nearby), left where it is, unconverged. Compiled row
    by row where :meth:`_FixedPoint.compiled_newton` applies (the same iteration; its
    steps by Cramer's rule where the Jacobian is well conditioned: the same iterates to
    roundoff).
    """
    fast = equations.compiled_newton(z, tol, max_iterations)
    if fast is not None:
        return fast
    iterations, stalled = 0, torch.zeros(z.shape[0], dtype=torch.bool, device=z.device)
    norm = None                   # the norms at z, once a step's trials have given them
    for _ in range(max_iterations):
        iterations += 1
        if norm is not None and not (~(norm < tol) & ~stalled).any():
            return z, norm, iterations              # converged: no Jacobian needed
        F, J = equations.with_jacobian(z)
        norm = F.norm(dim=-1)
        active = ~(norm < tol) & ~stalled
        if not active.any():
            return z, norm, iterations
        step = _least_squares_step(J, F)
        # Damped step: halve until the residual norm falls (per scenario).
        alpha = torch.ones_like(norm)
        for _ in range(10):
            trial = z + alpha.unsqueeze(-1) * step
            with torch.no_grad():
                trial_norm = equations(trial).norm(dim=-1)
            better = (trial_norm < norm) | ~active
            if better.all():
                break
            alpha = torch.where(better, alpha, 0.5 * alpha)
        stalled = stalled | ~better
        moved = active & better          # its last trial is its step: its norm the new one
        z = torch.where(moved.unsqueeze(-1), z + alpha.unsqueeze(-1) * step, z)
        norm = torch.where(moved, trial_norm, norm)
    with torch.no_grad():
        norm = equations(z).norm(dim=-1)
    return z, norm, iterations
