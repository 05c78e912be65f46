"""Path-error states on top of the belief dynamics (an option beyond the paper).

The paper's MPC sees the path only through its references (the drift equilibrium of the
curvature the look-ahead PID asks for). With path-error states the MPC also predicts where
the car goes relative to the path over its horizon and weighs the lateral error there, as
in drift controllers on general paths (Goh, Goel & Gerdes 2020, with the lateral and
course errors as states). The belief grows by three entries::

    xbar = [mu (3), diag Sigma (3), e, chi, s]            [*B, 9]

``e`` the lateral error (m, positive left of the path), ``chi = psi + beta - phi_p`` the
course-angle error (rad; the direction of the velocity against the path's tangent) and
``s`` the distance along the path (m, the closed loop's cumulative distance). In continuous
time ``e' = V sin chi``, ``s' = V cos chi / (1 - k e)``, ``chi' = r + beta' - k s'`` with
``k = k(s)`` the path curvature; one step of length ``T_s`` uses the step's mean speed and
yaw rate and the exact change of ``beta`` (from ``mu -> mu+``), the sine and cosine at the
step's middle course error (:func:`path_error_step`). The curvature ahead comes with each
solve as a table (:class:`PathPreview`), linearly interpolated in ``s``.

Jacobians and the DDP term in closed form by forward-mode jets through
:func:`path_error_step`, chained with the belief dynamics' own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from torchdrift.dynamics.backends import jitable, numpy_math, unbind
from torchdrift.dynamics.belief import BeliefDynamics
from torchdrift.dynamics.jets import Jet, jet_math
from torchdrift.errors import ShapeError

PATH = slice(6, 9)
"""Belief entries of the path errors ``[e, chi, s]``."""

Z_IN_XBAR_U = (0, 1, 2, 6, 7, 8, 9, 10)
"""Where ``z = [mu; e, chi, s; u]`` (8) sits in ``[xbar; u] = [mu; var; e, chi, s; u]`` (11)."""


@dataclass(frozen=True)
class PathPreview:
    """The path ahead of each scenario, for one solve.

    Attributes:
        curvature: ``[B, G]`` path curvature (1/m) at the distances ``origin + j spacing``,
            ``j = 0..G-1`` (beyond the last point the last value holds).
        spacing: ``[B]`` distance between table points (m, > 0).
        origin: ``[B]`` distance ``s`` of the table's first point (m).
        errors: ``[B, 3]`` the path-error states now: ``[e (m), chi (rad), s (m)]``.
    """

    curvature: torch.Tensor
    spacing: torch.Tensor
    origin: torch.Tensor
    errors: torch.Tensor

    def __post_init__(self):
        B = self.curvature.shape[0]
        if (self.curvature.ndim != 2 or self.curvature.shape[1] < 2 or self.spacing.shape != (B,)
                or self.origin.shape != (B,) or self.errors.shape != (B, 3)):
            raise ShapeError("PathPreview needs curvature [B, G >= 2], spacing [B], origin [B] "
                             f"and errors [B, 3]; got {list(self.curvature.shape)}, "
                             f"{list(self.spacing.shape)}, {list(self.origin.shape)}, "
                             f"{list(self.errors.shape)}")

    def masked(self, keep: torch.Tensor) -> PathPreview:
        """The preview where ``keep [B]``, finite placeholders elsewhere (e.g. rows that
        stopped driving, whose pose may be NaN; a solver skips them anyway)."""
        rows = keep[:, None]
        return PathPreview(torch.where(rows, self.curvature, 0.0),
                           torch.where(keep, self.spacing, 1.0),
                           torch.where(keep, self.origin, 0.0),
                           torch.where(rows, self.errors, 0.0))

    def select(self, index: torch.Tensor) -> PathPreview:
        """The preview of the scenarios ``index``."""
        return PathPreview(self.curvature[index], self.spacing[index], self.origin[index],
                           self.errors[index])

    def curvature_at(self, s):
        """Curvature at distances ``s [B, *T]`` (a tensor, or a :class:`Jet` of one; NumPy
        arrays too).

        Linear between table points, so its derivative is the segment's slope (zero where
        ``s`` lies outside the table).
        """
        value = s.v if isinstance(s, Jet) else s
        if isinstance(value, np.ndarray):
            if not isinstance(s, Jet):
                return self.curvature_numpy(s)
            k, slope = self._lookup_numpy(value, slope=True)
            return s._chain(k, slope, np.zeros_like(k))
        B, G = self.curvature.shape
        view = (B,) + (1,) * (value.ndim - 1)
        spacing = self.spacing.view(view)
        pos = (value - self.origin.view(view)) / spacing
        inside = (pos >= 0) & (pos <= G - 1)
        pos = pos.nan_to_num(0.0).clamp(0, G - 1)   # a NaN state (a failed candidate) stays its own
        i = pos.floor().clamp(max=G - 2)
        frac = pos - i
        flat = i.long().reshape(B, -1)
        k0 = self.curvature.gather(1, flat).reshape(value.shape)
        k1 = self.curvature.gather(1, flat + 1).reshape(value.shape)
        k = k0 + frac * (k1 - k0)
        if not isinstance(s, Jet):
            return k
        slope = torch.where(inside, (k1 - k0) / spacing, torch.zeros_like(k))
        return s._chain(k, slope, torch.zeros_like(k))

    def curvature_numpy(self, s: np.ndarray) -> np.ndarray:
        """:meth:`curvature_at` of a NumPy array ``s [B, *T]`` (values only)."""
        return self._lookup_numpy(s)[0]

    def _lookup_numpy(self, s: np.ndarray, slope: bool = False):
        """The curvature at ``s [B, *T]`` and (``slope``) its slope in s (zero outside the
        table; else ``None``), in NumPy."""
        table = self.curvature.numpy()
        B, G = table.shape
        view = (B,) + (1,) * (s.ndim - 1)
        spacing = self.spacing.numpy().reshape(view)
        raw = (s - self.origin.numpy().reshape(view)) / spacing
        pos = np.clip(np.nan_to_num(raw), 0, G - 1)
        i = np.minimum(np.floor(pos), G - 2)
        # indices into the flat table: row b's segment i is b G + i
        flat = i.astype(np.intp) + (G * np.arange(B, dtype=np.intp)).reshape(view)
        k0, k1 = table.ravel().take(flat), table.ravel().take(flat + 1)
        k = k0 + (pos - i) * (k1 - k0)
        if not slope:
            return k, None
        inside = (raw >= 0) & (raw <= G - 1)
        return k, np.where(inside, (k1 - k0) / spacing, 0.0)


def path_error_step(x, x_next, errors, curvature, dt: float, xp=torch):
    """One step of the path errors ``[e, chi, s]`` (see the module docstring).

    Args:
        x, x_next: ``(V, beta, r)`` now and after the step (tensors ``[*P]`` or jets).
        errors: ``(e, chi, s)`` now.
        curvature: ``s -> k(s)`` (e.g. :meth:`PathPreview.curvature_at`).
        dt: Step length in s.
        xp: Math namespace (``torch`` or :data:`~torchdrift.dynamics.jets.jet_math`).

    Returns:
        ``(e+, chi+, s+)``.
    """
    k = curvature(path_midpoint(x, x_next, errors, dt))
    return path_error_update(x, x_next, errors, k, dt, xp)


@jitable
def path_midpoint(x, x_next, errors, dt: float):
    """The distance ``s`` at the step's middle, where :func:`path_error_step` reads the
    curvature."""
    return midpoint_distance(errors[2], step_speed(x, x_next), dt)


@jitable
def midpoint_distance(s, speed, dt: float):
    """:func:`path_midpoint` from the distance ``s`` now and the :func:`step_speed`."""
    return s + 0.5 * dt * speed


@jitable
def step_speed(x, x_next):
    """The step's mean speed (m/s) from ``(V, beta, r)`` now and after it."""
    return 0.5 * (x[0] + x_next[0])


@jitable
def step_turn(x, x_next, dt: float):
    """The step's change of the course angle ``psi + beta`` (rad): its mean yaw rate's
    turn plus the change of ``beta``."""
    return dt * (0.5 * (x[2] + x_next[2])) + (x_next[1] - x[1])


@jitable
def path_error_update(x, x_next, errors, k, dt: float, xp=torch):
    """:func:`path_error_step` given the curvature ``k`` at :func:`path_midpoint`."""
    return path_error_advance(step_speed(x, x_next), step_turn(x, x_next, dt), errors, k, dt,
                              xp)


@jitable
def path_error_advance(speed, turn, errors, k, dt: float, xp=torch):
    """:func:`path_error_update` from the step's :func:`step_speed` and :func:`step_turn`
    (all it takes of the car's motion)."""
    e, chi, s = errors
    stretch = 1 / (1 - k * e)                      # path distance per distance at offset e
    chi_mid = chi + 0.5 * (turn - k * dt * speed * xp.cos(chi) * stretch)
    ds = dt * speed * xp.cos(chi_mid) * stretch
    return e + dt * speed * xp.sin(chi_mid), chi + turn - k * ds, s + ds


class PathErrorDynamics:
    """Belief dynamics with the path-error states ``[e, chi, s]`` appended (``[*B, 9]``).

    Args:
        base: The belief dynamics of ``[mu; diag Sigma]``.
        preview: The path ahead (:meth:`set_preview` replaces it before each solve).
    """

    state_dim = 9
    input_dim = 2

    def __init__(self, base: BeliefDynamics, preview: PathPreview | None = None):
        self.base, self.preview = base, preview
        self.dt = base.dt
        self.nominal, self.residual = base.nominal, base.residual

    def set_preview(self, preview: PathPreview) -> None:
        """Use ``preview`` (curvature table and initial errors) from the next solve on."""
        self.preview = preview

    def _require_preview(self) -> PathPreview:
        if self.preview is None:
            raise ShapeError("PathErrorDynamics has no PathPreview: pass the path ahead "
                             "(MPC.step(..., path=PathPreview(...)))")
        return self.preview

    def initial(self, like: torch.Tensor) -> torch.Tensor:
        """``[B, 3]`` path errors of the current preview, in ``like``'s dtype."""
        return self._require_preview().errors.to(like)

    def step(self, xbar: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``xbar+ [B, *T, 9]`` from ``xbar [B, *T, 9]`` and ``u [B, *T, 2]`` (through NumPy
        where the belief dynamics' step may, see :mod:`torchdrift.dynamics.backends`)."""
        if self.numpy_ready(xbar, u):
            return torch.from_numpy(self.step_numpy(xbar.numpy(), u.numpy()))
        preview = self._require_preview()
        head = self.base.step(xbar[..., :6], u)
        path = path_error_step(xbar[..., :3].unbind(-1), head[..., :3].unbind(-1),
                               xbar[..., PATH].unbind(-1), preview.curvature_at, self.dt)
        return torch.cat((head, torch.stack(path, -1)), -1)

    def step_numpy(self, xbar: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`step` on NumPy arrays (where :meth:`numpy_ready`)."""
        head = self.base.step_numpy(xbar[..., :6], u)
        path = path_error_step(unbind(xbar[..., :3], -1), unbind(head[..., :3], -1),
                               unbind(xbar[..., PATH], -1),
                               self._require_preview().curvature_numpy, self.dt, numpy_math)
        return np.concatenate((head, numpy_math.stack(path, -1)), -1)

    def numpy_ready(self, *tensors: torch.Tensor) -> bool:
        """Whether :meth:`step` may run in NumPy (the belief dynamics' may, the preview's
        tensors allow it)."""
        p = self._require_preview()
        return self.base.numpy_ready(*tensors, p.curvature, p.spacing, p.origin)

    def _path_jets(self, xbar: torch.Tensor, mean_next: torch.Tensor, second_order: bool):
        """Jets of ``[e+, chi+, s+]`` over ``q = [mu; mu+; e, chi, s]`` (9 seeds: ``mu+``
        taken as a variable of its own, chained below); compiled (scalar jets,
        :func:`torchdrift.dynamics.compiled.path_jets`) or through NumPy where
        :meth:`numpy_ready`, the jets' parts returned as tensors."""
        from torchdrift.dynamics import compiled  # (it imports this module)

        q = torch.cat((xbar[..., :3], mean_next, xbar[..., PATH]), -1)
        preview = self._require_preview()
        fast = compiled.path_jets(preview, self.dt, q, second_order)
        if fast is not None:
            return [Jet(*parts) for parts in fast]
        if not self.numpy_ready(q):
            seeds = Jet.seeds(q, second_order)
            return path_error_step(seeds[:3], seeds[3:6], seeds[6:], preview.curvature_at,
                                   self.dt, jet_math)
        seeds = Jet.seeds(q.numpy(), second_order)
        path = path_error_step(seeds[:3], seeds[3:6], seeds[6:], preview.curvature_at,
                               self.dt, jet_math)
        tensor = lambda a: None if a is None else torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
        return [Jet(tensor(p.v), tensor(p.g), tensor(p.h)) for p in path]

    def _chain(self, xbar, u, nominal=None, residual=None):
        """``mu+ [B, T, 3]`` and ``M = dq/dz [B, T, 9, 8]``, ``z = [mu; e, chi, s; u]``
        (``nominal``, ``residual``: the nominal model's ``step_derivatives`` and the
        residual's ``jacobians``, if computed already)."""
        mean_next, A6, B6 = self.base.linearize_with_mean(xbar[..., :6], u, nominal, residual)
        M = A6.new_zeros(*A6.shape[:-2], 9, 8)
        M[..., :3, :3] = torch.eye(3, dtype=A6.dtype, device=A6.device)
        M[..., 3:6, :3], M[..., 3:6, 6:] = A6[..., :3, :3], B6[..., :3, :]
        M[..., 6:, 3:6] = torch.eye(3, dtype=A6.dtype, device=A6.device)
        return mean_next, A6, B6, M

    def linearize(self, xbar: torch.Tensor, u: torch.Tensor):
        """Jacobians ``A [B, T, 9, 9]`` and ``B [B, T, 9, 2]`` along ``xbar [B, T, 9]``,
        ``u [B, T, 2]``: the belief's, and the path errors' by jets chained with it (one
        compiled pass of the jets over ``z`` where there is no learned residual)."""
        from torchdrift.dynamics import compiled  # (it imports this module)

        fast = compiled.path_linearization(self, xbar, u, None)
        if fast is not None:
            return fast[:2]
        mean_next, A6, B6, M = self._chain(xbar, u)
        return self._jacobians(A6, B6, M, self._path_jets(xbar, mean_next, second_order=False))

    def _jacobians(self, A6, B6, M, path):
        """``A``, ``B`` of :meth:`linearize` from the belief's Jacobians and the path jets."""
        G = torch.stack([p.g for p in path], -2) @ M                       # [B, T, 3, 8]
        A = A6.new_zeros(*A6.shape[:-2], 9, 9)
        A[..., :6, :6] = A6
        A[..., 6:, :3], A[..., 6:, 6:] = G[..., :3], G[..., 3:6]
        return A, torch.cat((B6, G[..., 6:]), -2)

    def weighted_hessian(self, xbar: torch.Tensor, u: torch.Tensor,
                         weights: torch.Tensor) -> torch.Tensor:
        """``sum_k w_k d2F_k`` ``[B, T, 11, 11]`` over ``[xbar; u]`` for weights
        ``[B, T, 9]`` (DDP's term). With ``h`` the path step over ``q`` and ``M = dq/dz``:
        ``sum_p w_p d2h_p = M^T (sum_p w_p H_p) M + sum_k (sum_p w_p dh_p/dmu+_k) d2mu+_k``,
        the last sum the belief dynamics' own weighted Hessian with added weights."""
        return self.linearize_with_hessian(xbar, u, weights)[2]

    def linearize_with_hessian(self, xbar: torch.Tensor, u: torch.Tensor,
                               weights: torch.Tensor):
        """:meth:`linearize` and :meth:`weighted_hessian` from one set of jets (the
        second-order ones carry the first-order ones): ``(A, B, H)``; one compiled pass of
        the jets over ``z`` where there is no learned residual (measured: the 64-scenario
        grid's big iterations spent more in the torch chaining than in the jets)."""
        from torchdrift.dynamics import compiled  # (it imports this module)

        fast = compiled.path_linearization(self, xbar, u, weights)
        if fast is not None:
            return fast
        nominal = self.base.nominal.step_derivatives(xbar[..., :3], u, True)
        residual = self.base.residual_derivatives(xbar[..., :6], u, weights)
        mean_next, A6, B6, M = self._chain(xbar, u, nominal, residual[:4])
        path = self._path_jets(xbar, mean_next, second_order=True)
        w = weights[..., PATH]
        Hq = sum(w[..., p, None, None] * path[p].h for p in range(3))       # [B, T, 9, 9]
        through = sum(w[..., p, None] * path[p].g[..., 3:6] for p in range(3))
        head = weights[..., :6] + torch.cat((through, torch.zeros_like(through)), -1)
        H = self.base.weighted_hessian(xbar[..., :6], u, head, nominal,    # [B, T, 8, 8]
                                       residual[4:])
        full = H.new_zeros(*H.shape[:-2], 11, 11)
        full[..., :6, :6], full[..., :6, 9:] = H[..., :6, :6], H[..., :6, 6:]
        full[..., 9:, :6], full[..., 9:, 9:] = H[..., 6:, :6], H[..., 6:, 6:]
        Hz = M.transpose(-1, -2) @ Hq @ M                          # [B, T, 8, 8] over z
        at = torch.tensor(Z_IN_XBAR_U, device=Hz.device)           # z -> [xbar; u]
        full[..., at[:, None], at] += Hz
        return (*self._jacobians(A6, B6, M, path), full)

    def select(self, index: torch.Tensor) -> PathErrorDynamics | None:
        """The dynamics of the scenarios ``index`` (``None`` if the base cannot select)."""
        base = self.base.select(index)
        if base is None:
            return None
        return PathErrorDynamics(base, None if self.preview is None
                                 else self.preview.select(index))
