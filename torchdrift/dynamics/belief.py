"""Belief-space dynamics with a learned residual (paper eqs. 21-22).

Belief ``xbar = [mu, diag(Sigma)]`` (``[*B, 6]``; the layout is written here once:
:func:`belief`, :data:`MEAN`, :data:`VAR`) evolves as

    mu+    = f_n(mu, u) + g_mu(mu, u)
    Sigma+ = Sigma + g_Sigma(mu, u)

where ``g`` is a :class:`Residual`: any differentiable ``(x [*B,3], u [*B,2]) ->
(mean [*B,3], variance [*B,3])`` that treats the leading dimension ``B`` as the
scenario (so that a batch of per-scenario GPs plugs in). :class:`ZeroResidual` is the
nominal model.

Jacobians (:meth:`BeliefDynamics.linearize`) are taken for all points of the horizon in
one call: the residual's own closed form where it offers ``jacobians`` (the GP
posterior does), else one batched reverse-mode pass over its five inputs; the nominal
model's in closed form by forward-mode jets through its own code
(:meth:`~torchdrift.dynamics.nominal.NominalModel.step_derivatives`).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch

from torchdrift._checks import same_step
from torchdrift.dynamics.nominal import NominalModel
from torchdrift.errors import ParameterError

MEAN = slice(0, 3)
"""Belief entries of the mean ``[V, beta, r]``."""
VAR = slice(3, 6)
"""Belief entries of the variance ``diag(Sigma)``."""


def belief(x: torch.Tensor, variance: torch.Tensor | None = None) -> torch.Tensor:
    """Belief ``[*B, 6]`` of a mean ``x [*B, 3]`` and a variance (zeros by default)."""
    return torch.cat((x, torch.zeros_like(x) if variance is None else variance), -1)


class Residual(Protocol):
    """A learned one-step residual with mean and variance.

    Optional methods a residual may add: ``jacobians(x, u) -> (mean, var, d_mean, d_var)``
    (``d_* [B, *T, 3, 5]`` with respect to ``[x; u]``; used instead of autograd),
    ``hessians(x, u) -> (h_mean, h_var)`` (``[B, *T, 3, 5, 5]``, likewise) and
    ``select(index) -> Residual`` (the residual of some scenarios; lets a solver drop
    converged scenarios from its batch) and ``forward_numpy(x: ndarray, u: ndarray) ->
    (mean, variance)`` (its call in NumPy: the forward steps then run there, see
    :mod:`torchdrift.dynamics.backends`; ``tensors``: the tensors it reads). ``step_dt``:
    the length (s) of the step it is the residual of, where it knows it (the GP posterior
    of a checkpoint does); a model of another step is then an error.
    """

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x [B, *T, 3], u [B, *T, 2] -> (mean [B, *T, 3], variance [B, *T, 3])``."""
        ...


def check_residual_step(residual, dt: float) -> None:
    """Raise :class:`~torchdrift.errors.ParameterError` where ``residual`` is the residual of
    a step of another length than the model's ``dt`` (s): a GP learns ``x_next - f_n(x,
    u)`` of one control period and means nothing at another."""
    step = getattr(residual, "step_dt", None)
    if step is not None and not same_step(step, dt):
        raise ParameterError(f"the residual was learnt for {step} s steps, the nominal model "
                             f"steps {dt} s: use a model of its period (NominalParams(dt="
                             f"{step})) or a GP fit at {dt} s")


class ZeroResidual:
    """The nominal model's residual: zero mean, zero variance."""

    def __call__(self, x, u):
        zero = torch.zeros_like(x)
        return zero, zero

    def jacobians(self, x, u):
        zero = torch.zeros_like(x)
        dzero = x.new_zeros(*x.shape, 5)
        return zero, zero, dzero, dzero

    def hessians(self, x, u):
        zero = x.new_zeros(*x.shape, 5, 5)
        return zero, zero

    def select(self, index: torch.Tensor) -> ZeroResidual:
        return self

    def forward_numpy(self, x: np.ndarray, u: np.ndarray) -> tuple[float, float]:
        return 0.0, 0.0


class ConstantResidual:
    """A residual that is one offset per scenario: mean ``offset [B, 3]`` at every ``(x,
    u)``, zero variance and zero derivatives (a disturbance estimate, as in offset-free
    MPC). The tensor is read at every call, so its owner may update it in place.

    Args:
        offset: ``[B, 3]`` one-step offset of ``[V, beta, r]`` (m/s, rad, rad/s).
    """

    def __init__(self, offset: torch.Tensor):
        self.offset = offset

    def _mean(self, x):
        B = x.shape[0]
        return self.offset.to(x).reshape(B, *([1] * (x.ndim - 2)), 3).expand_as(x)

    def __call__(self, x, u):
        return self._mean(x), torch.zeros_like(x)

    def jacobians(self, x, u):
        _, zero, dzero, _ = ZeroResidual().jacobians(x, u)
        return self._mean(x), zero, dzero, dzero

    def hessians(self, x, u):
        return ZeroResidual().hessians(x, u)

    def select(self, index: torch.Tensor) -> ConstantResidual:
        return ConstantResidual(self.offset[index])

    @property
    def tensors(self) -> tuple[torch.Tensor, ...]:
        return (self.offset,)

    def forward_numpy(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, float]:
        return self.offset.numpy().astype(x.dtype).reshape(
            x.shape[0], *([1] * (x.ndim - 2)), 3), 0.0


def select_residual(residual, index: torch.Tensor):
    """``residual.select(index)``, or ``None`` when the residual cannot select scenarios."""
    select = getattr(residual, "select", None)
    return None if select is None else select(index)


class BeliefDynamics:
    """Discrete belief dynamics ``F(xbar, u)`` of the nominal model plus a residual.

    Args:
        nominal: The nominal model ``f_n``.
        residual: The residual ``g``; ``None`` means :class:`ZeroResidual`.
    """

    state_dim = 6
    input_dim = 2

    def __init__(self, nominal: NominalModel | None = None, residual: Residual | None = None):
        self.nominal = nominal or NominalModel()
        self.residual = residual or ZeroResidual()
        self.dt = self.nominal.dt
        check_residual_step(self.residual, self.dt)

    def step(self, xbar: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``xbar+ [B, *T, 6]`` from ``xbar [B, *T, 6]`` and ``u [B, *T, 2]`` (eq. 22); through
        NumPy where the residual has a NumPy call and the tensors allow it
        (:meth:`step_numpy`)."""
        if self.numpy_ready(xbar, u):
            return torch.from_numpy(self.step_numpy(xbar.numpy(), u.numpy()))
        mean, var = self.residual(xbar[..., MEAN], u)
        return torch.cat((self.nominal.step(xbar[..., MEAN], u) + mean, xbar[..., VAR] + var),
                         dim=-1)

    def numpy_ready(self, *tensors: torch.Tensor) -> bool:
        """Whether :meth:`step` may run in NumPy: a residual with ``forward_numpy`` (the
        nominal model's, a constant offset and the GP posterior have one) and the tensors
        (with the residual's) allow it."""
        return (getattr(self.residual, "forward_numpy", None) is not None
                and self.nominal.numpy_ready(*tensors, *getattr(self.residual, "tensors", ())))

    def step_numpy(self, xbar: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`step` on NumPy arrays (where :meth:`numpy_ready`)."""
        x = xbar[..., MEAN]
        mean, var = self.residual.forward_numpy(x, u)
        return np.concatenate((self.nominal.step_numpy(x, u) + mean, xbar[..., VAR] + var), -1)

    def select(self, index: torch.Tensor) -> BeliefDynamics | None:
        """The dynamics of the scenarios ``index`` (``None`` if the residual cannot select)."""
        residual = select_residual(self.residual, index)
        if residual is None:
            return None
        return BeliefDynamics(self.nominal.select(index), residual)

    def weighted_hessian(self, xbar: torch.Tensor, u: torch.Tensor,
                         weights: torch.Tensor, nominal: tuple | None = None,
                         residual: tuple | None = None) -> torch.Tensor:
        """``sum_k w_k d2F_k`` ``[B, T, 8, 8]`` w.r.t. ``[xbar; u]`` for weights ``[B, T, 6]``.

        The second-order term of DDP (``w``: the costate of the next belief). The variance
        entries of ``xbar`` enter ``F`` linearly (their rows and columns are zero). The
        nominal model's part in closed form (its jets; ``nominal``: its second-order
        ``step_derivatives`` here, if computed already); the residual's in its closed form
        where it offers ``hessians`` (``residual``: its ``(H_mean, H_var)``, if computed
        already), else by one double backward of the weighted sum.
        """
        x = xbar[..., MEAN]
        nominal = self.nominal.step_derivatives(x, u, True) if nominal is None else nominal
        closed = getattr(self.residual, "hessians", None)
        if closed is not None:                        # compiled where it can be
            from torchdrift.dynamics.compiled import weighted_belief_hessian

            if isinstance(self.residual, ZeroResidual):
                residual = None
            elif residual is None or residual[0] is None:
                residual = closed(x, u)
            fast = weighted_belief_hessian(weights, nominal[2], *(residual or (None, None)))
            if fast is not None:
                return fast
        H = (weights[..., :3, None, None] * nominal[2]).sum(-3)          # [B, T, 5, 5]
        if closed is not None:
            if residual is not None:
                H_mean, H_var = residual
                H = H + (weights[..., :3, None, None] * H_mean).sum(-3) + (
                    weights[..., 3:, None, None] * H_var).sum(-3)
        else:
            with torch.enable_grad():
                z = torch.cat((x, u), -1).detach().requires_grad_(True)
                h = (weights * torch.cat(self.residual(z[..., :3], z[..., 3:]), -1)).sum()
                if h.requires_grad:                       # else a constant residual
                    (g,) = torch.autograd.grad(h, z, create_graph=True)
                    H = H + _rows(g, z).detach()
        full = H.new_zeros(*H.shape[:-2], 8, 8)                           # [mean; var; u]
        full[..., :3, :3], full[..., :3, 6:] = H[..., :3, :3], H[..., :3, 3:]
        full[..., 6:, :3], full[..., 6:, 6:] = H[..., 3:, :3], H[..., 3:, 3:]
        return full

    def linearize(self, xbar: torch.Tensor, u: torch.Tensor):
        """Jacobians ``A = dF/dxbar [B, T, 6, 6]`` and ``B = dF/du [B, T, 6, 2]``.

        Each point's output depends on that point's input only, so the gradient of an
        output summed over all points is the per-point Jacobian row; the rows of all outputs
        come from one batched backward pass.

        Args:
            xbar: ``[B, T, 6]`` beliefs along a trajectory.
            u: ``[B, T, 2]`` inputs.
        """
        return self.linearize_with_mean(xbar, u)[1:]

    def linearize_with_hessian(self, xbar: torch.Tensor, u: torch.Tensor,
                               weights: torch.Tensor):
        """:meth:`linearize` and :meth:`weighted_hessian` from one pass of the nominal
        model's second-order jets (which carry the first-order ones): ``(A, B, H)``."""
        nominal = self.nominal.step_derivatives(xbar[..., MEAN], u, True)
        residual = self.residual_derivatives(xbar, u, weights)
        return (*self.linearize_with_mean(xbar, u, nominal, residual[:4])[1:],
                self.weighted_hessian(xbar, u, weights, nominal, residual[4:]))

    def residual_derivatives(self, xbar: torch.Tensor, u: torch.Tensor,
                             weights: torch.Tensor) -> tuple:
        """The residual's ``(mean, var, d_mean, d_var, H_mean, H_var)`` at the means of
        ``xbar``, from its ``derivatives`` (one call) where it has one, else ``None``
        entries (:meth:`linearize_with_mean` and :meth:`weighted_hessian` then ask it);
        Hessians only for the scenarios whose ``weights [B, T, k]`` are not all zero (the
        others' are not needed: zero weights weigh them out)."""
        derivatives = getattr(self.residual, "derivatives", None)
        if derivatives is None:
            return (None,) * 6
        wanted = weights.reshape(len(weights), -1).ne(0).any(1)
        return derivatives(xbar[..., MEAN], u, rows=wanted)

    def linearize_with_mean(self, xbar: torch.Tensor, u: torch.Tensor,
                            nominal: tuple | None = None, residual: tuple | None = None):
        """:meth:`linearize` with the next mean ``mu+ [B, T, 3]`` it evaluates on the way:
        ``(mu+, A, B)`` (a path-error layer on top needs both, see
        :mod:`torchdrift.dynamics.path_errors`); ``nominal``: the nominal model's
        ``step_derivatives`` here, ``residual``: the residual's ``jacobians``, if computed
        already."""
        x = xbar[..., MEAN]
        x_n, J_n = (self.nominal.step_derivatives(x, u) if nominal is None
                    else nominal)[:2]                                       # [B, T, 3, 5]
        jacobians = getattr(self.residual, "jacobians", None)
        if residual is not None and residual[0] is not None:
            mean, _, d_mean, d_var = residual
        elif jacobians is not None:
            mean, _, d_mean, d_var = jacobians(x, u)
        else:
            mean = self.residual(x, u)[0]
            J_g = _batched_jacobian(lambda a, b: torch.cat(self.residual(a, b), -1), x, u)
            d_mean, d_var = J_g[..., :3, :], J_g[..., 3:, :]
        top = J_n + d_mean
        A = xbar.new_zeros(*xbar.shape[:-1], 6, 6)
        A[..., :3, :3] = top[..., :3]
        A[..., 3:, :3] = d_var[..., :3]
        A[..., 3:, 3:] = torch.eye(3, dtype=xbar.dtype, device=xbar.device)
        return x_n + mean, A, torch.cat((top[..., 3:], d_var[..., 3:]), -2)


def _rows(h: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Per-point Jacobian ``[*P, k, n]`` of ``h [*P, k]`` w.r.t. ``z [*P, n]``, in one pass."""
    k = h.shape[-1]
    if not h.requires_grad:                               # a constant function
        return z.new_zeros(*z.shape[:-1], k, z.shape[-1])
    eye = torch.eye(k, dtype=h.dtype, device=h.device)
    seeds = eye.reshape(k, *([1] * (h.ndim - 1)), k).expand(k, *h.shape)
    (rows,) = torch.autograd.grad(h, z, seeds, is_grads_batched=True, allow_unused=True)
    if rows is None:
        return z.new_zeros(*z.shape[:-1], k, z.shape[-1])
    return rows.movedim(0, -2)


def _batched_jacobian(f, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Per-point Jacobian ``[*P, k, 5]`` of ``f(x [*P,3], u [*P,2]) -> [*P, k]`` in ``[x; u]``."""
    with torch.enable_grad():
        z = torch.cat((x, u), -1).detach().requires_grad_(True)
        return _rows(f(z[..., :3], z[..., 3:]), z)
