"""The online controller: receding-horizon ADMM-iLQR with warm starts and a swappable residual.

Each :meth:`MPC.step` solves the belief-space OCP for the whole batch from the measured
state, returns the first controls, and keeps the solution shifted by one step as the
next warm start (paper Sec. V-A). :meth:`MPC.set_residual` swaps in a new residual model
(a GP reloaded from a checkpoint between laps) without losing the warm start.
"""

from __future__ import annotations

import dataclasses
from dataclasses import replace

import torch

from torchdrift.control.admm import ADMMiLQR, ADMMSettings
from torchdrift.control.ocp import DriftOCP, OCPSettings
from torchdrift.control.result import SolverResult, SolverStatus, WarmStart
from torchdrift.dynamics.belief import BeliefDynamics, Residual
from torchdrift.dynamics.nominal import NominalModel
from torchdrift.dynamics.path_errors import PathPreview
from torchdrift.errors import ParameterError, ShapeError
from torchdrift.params import tensors_of

# Twins' inputs count as equal to this share of the largest entry of each input's
# component (its last axis: V, beta, r; delta, F_xr; ...) in the row:
# two rows of one batch can round differently in their last bits (torch's vectorized
# loops and their scalar tails), far below what moves a solution at the solver's tolerance.
TWIN_RTOL = 1e-10


class MPC:
    """Batched drift MPC.

    Args:
        nominal: Nominal model of the controller (paper parameters by default).
        residual: Learned residual (``None``: nominal model only).
        ocp_settings: OCP weights, horizon and bounds.
        solver_settings: ADMM-iLQR settings.

    Example:
        >>> mpc = MPC()
        >>> result = mpc.step(x, x_ref, u_ref)        # [B,3], [B,3], [B,2]
        >>> u0 = result.u[:, 0]                        # apply, then step again
    """

    def __init__(self, nominal: NominalModel | None = None, residual: Residual | None = None,
                 ocp_settings: OCPSettings | None = None,
                 solver_settings: ADMMSettings | None = None):
        self.nominal = nominal or NominalModel()
        self.ocp_settings = ocp_settings or OCPSettings()
        self.solver_settings = solver_settings or ADMMSettings()
        self._warm: WarmStart | None = None
        self._applied: torch.Tensor | None = None
        self.set_residual(residual)

    @property
    def residual(self):
        """The residual in use, ``None`` for the nominal model."""
        return self._residual

    def set_residual(self, residual: Residual | None) -> None:
        """Use ``residual`` from the next step on (the warm start is kept)."""
        self._residual = residual
        ocp = DriftOCP(BeliefDynamics(self.nominal, residual), self.ocp_settings)
        self.solver = ADMMiLQR(ocp, self.solver_settings)

    def reset(self) -> None:
        """Forget the warm start and the last applied input (e.g. after a restart)."""
        self._warm = None
        self._applied = None

    def step(self, x: torch.Tensor, x_ref: torch.Tensor, u_ref: torch.Tensor,
             active: torch.Tensor | None = None,
             path: PathPreview | None = None,
             u_bounds: tuple[torch.Tensor, torch.Tensor] | None = None,
             twins: torch.Tensor | None = None,
             restart: torch.Tensor | None = None) -> SolverResult:
        """Solve from the measured ``x [B, 3]`` toward ``(x_ref [B, 3], u_ref [B, 2])``.

        ``active [B]`` (optional): only these scenarios are solved (e.g. the ones still
        driving); the others come back ``SKIPPED`` at no cost. The references may also be
        per stage (``[B, N+1, 3]``, ``[B, N, 2]``). Inputs of different float dtypes are
        promoted to a common one. ``path``: the path ahead and the path errors now, needed
        exactly when ``OCPSettings.path_states`` is on. ``u_bounds = (lo [B, 2], hi [B, 2])``
        (optional): per-scenario input bounds inside the settings' box.

        ``twins [B]`` long (optional; ``-1``: none): row ``i`` has the residual of row
        ``twins[i]`` (the caller vouches for that, e.g. two rows with the residual off);
        where the two rows' states, references, path, bounds, nominal parameters and warm
        starts are equal too (to :data:`TWIN_RTOL`), row ``i`` is not solved but gets row
        ``twins[i]``'s solution, the one it would have computed (e.g. a scenario's nominal
        twin while its learning arm still drives without the GP); the result's ``twin``
        says which rows did.

        ``restart [B]`` bool (optional): these rows are also solved from the cold start
        (the references with LQR gains) after their warm-started solve, and keep the
        cheaper of the two solutions (e.g. references that switched to another kind of
        motion this step: the shifted plan of the last one can hold the solver in its
        local optimum, the counter-steer at its bound through a recovery's grip turn).

        Raises:
            ShapeError: ``x`` is not ``[B, 3]``, the references have another ``B``, or the
                batch size changed without :meth:`reset`.
            StateError: Non-finite or zero-speed state (from the solver).
            ParameterError: ``path`` given without ``path_states`` or missing with it.
        """
        x, x_ref, u_ref = _common_dtype(x, x_ref, u_ref)
        if x.ndim != 2 or x.shape[-1] != 3:
            raise ShapeError(f"x must be [B, 3] (one state per scenario), got {list(x.shape)}")
        for name, ref in (("x_ref", x_ref), ("u_ref", u_ref)):
            if ref.ndim < 2 or ref.shape[0] != x.shape[0]:
                raise ShapeError(f"{name} must have the batch size B = {x.shape[0]} of x first, "
                                 f"got {list(ref.shape)}")
        if self._warm is not None and self._warm.u.shape[0] != x.shape[0]:
            raise ShapeError(f"batch size changed from {self._warm.u.shape[0]} to "
                             f"{x.shape[0]}: call reset() first")
        if self.ocp_settings.path_states != (path is not None):
            raise ParameterError("MPC.step needs path=PathPreview(...) exactly when "
                                 "OCPSettings.path_states is on")
        if path is not None:
            if path.errors.shape[0] != x.shape[0]:
                raise ShapeError(f"path has {path.errors.shape[0]} scenarios, x {x.shape[0]}")
            self.solver.ocp.dynamics.set_preview(path)
        copies = None if twins is None else self._copies(
            twins, active, (x, x_ref, u_ref, path, u_bounds, self._warm, self.applied_input,
                            self.nominal.params))
        if copies is not None:
            active = ~copies if active is None else active & ~copies
        result = self.solver.solve(x, x_ref, u_ref, warm_start=self._warm,
                                   u_applied=self.applied_input, active=active,
                                   u_bounds=u_bounds)
        if (self.solver_settings.cold_restart or restart is not None) and self._warm is not None:
            result = self._cold_restarted(result, x, x_ref, u_ref, active, u_bounds, restart)
        if twins is not None:
            result = replace(result, twin=torch.full_like(twins, -1))
        if copies is not None:
            result = replace(result.with_rows(copies.nonzero().squeeze(1), twins[copies]),
                             twin=torch.where(copies, twins, -1))
        self._warm = result.warm_start.shifted()
        self._applied = result.u[:, 0]
        return result

    def _cold_restarted(self, result: SolverResult, x, x_ref, u_ref, active,
                        u_bounds, restart: torch.Tensor | None) -> SolverResult:
        """The rows of ``result`` that stopped unconverged (``ADMMSettings.cold_restart``)
        and those of ``restart [B]`` solved again from the cold start, each keeping the
        cheaper of its two solutions."""
        retry = torch.zeros_like(result.status, dtype=torch.bool)
        if self.solver_settings.cold_restart:
            retry = (result.status == SolverStatus.MAX_ITERATIONS) | (
                result.status == SolverStatus.FAILED)
        if restart is not None:
            if restart.shape != retry.shape:
                raise ShapeError(f"restart must be [B = {retry.shape[0]}] bool, got "
                                 f"{list(restart.shape)}")
            retry = retry | restart
        if active is not None:
            retry &= active
        if not bool(retry.any()):
            return result
        cold = self.solver.solve(x, x_ref, u_ref, u_applied=self.applied_input, active=retry,
                                 u_bounds=u_bounds)
        better = retry & (cold.cost < result.cost) & (cold.status != SolverStatus.FAILED)
        return result.with_rows_of(cold, better.nonzero().squeeze(1))

    @staticmethod
    def _copies(twins: torch.Tensor, active: torch.Tensor | None, inputs) -> torch.Tensor | None:
        """``[B]`` bool: the rows to copy from their ``twins`` rather than solve (a twin
        that is solved itself, every per-row tensor of ``inputs`` equal); ``None``: none."""
        B = twins.shape[0]
        if twins.shape != (B,) or bool(((twins < -1) | (twins >= B)).any()):
            raise ShapeError(f"twins must be [B = {B}] row indices or -1, got {twins.tolist()}")
        copies = twins >= 0
        source = twins.clamp(min=0)
        copies &= ~copies[source]
        if active is not None:
            copies &= active & active[source]
        if not bool(copies.any()):
            return None
        for t in _row_tensors(inputs, B):        # per row and last-axis component
            a, b = (v.reshape(B, -1, t.shape[-1] if t.ndim > 1 else 1) for v in (t, t[source]))
            if not t.is_floating_point():
                copies &= (a == b).flatten(1).all(-1)
                continue
            gap = torch.where(a == b, 0.0, (a - b).abs()).amax(1)      # inf == inf: no gap
            copies &= (gap <= TWIN_RTOL * torch.maximum(a.abs(), b.abs()).amax(1)).all(-1)
        return copies if bool(copies.any()) else None

    @property
    def applied_input(self) -> torch.Tensor | None:
        """``[B, 2]`` first control of the last step where the OCP weighs its increment
        (``OCPSettings.smooth_from_applied``), else ``None``."""
        return self._applied if self.ocp_settings.smooth_from_applied else None


def _row_tensors(inputs, B: int) -> list[torch.Tensor]:
    """The tensors with ``B`` rows first among ``inputs`` (tensors, tuples of them, stacked
    dataclasses: :func:`~torchdrift.params.tensors_of`; ``None`` skipped)."""
    found = []
    for value in inputs:
        if isinstance(value, tuple):
            found += value
        elif dataclasses.is_dataclass(value):
            found += tensors_of(value)
        elif value is not None:
            found.append(value)
    return [t for t in found if t.ndim > 0 and t.shape[0] == B]


def _common_dtype(*tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    for t in tensors:
        if not isinstance(t, torch.Tensor) or not t.is_floating_point():
            raise ShapeError(f"MPC.step takes float tensors, got {type(t).__name__}"
                             + (f" of {t.dtype}" if isinstance(t, torch.Tensor) else ""))
    dtype = tensors[0].dtype
    for t in tensors[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    return tuple(t.to(dtype) for t in tensors)
