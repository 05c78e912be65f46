"""The solver's models as machine code (numba): one belief step of one row, for compiled
rollouts (:func:`torchdrift.control.native.closed_loop_rollout`).

The models are written once against a math namespace ``xp``; their functions are
:func:`~torchdrift.dynamics.backends.jitable`, so numba compiles the same code with
Python's ``math`` module as ``xp`` and the parameters as named tuples of the dataclasses'
field names (:class:`VehicleRow`, :class:`NominalRow`), built per row from a table
``theta [B, 10]`` (:data:`THETA_COLUMNS`). Covered: :class:`BeliefDynamics` of the nominal
model with no learned residual (:class:`ZeroResidual`) or a GP posterior (a residual whose
``compiled_gp()`` returns its :class:`GPTable`: the plain, guarded and floored
:class:`~torchdrift.gp.GPPosterior`, and the closed loop's per-row switch of one), with or
without the path-error states (:class:`PathErrorDynamics`), in ``float64`` on the CPU;
:func:`compiled_model` says ``None`` for anything else, and the caller keeps its NumPy or
torch path. Results equal those paths' to roundoff. The drift equilibria's damped Newton
runs here too, row by row (:func:`drift_fixed_point`).
"""

from __future__ import annotations

import math
from collections import namedtuple
from contextlib import contextmanager
from dataclasses import fields
from typing import NamedTuple

import numpy as np
import torch

from torchdrift.dynamics.backends import numpy_ready, run_kernel
from torchdrift.dynamics.belief import BeliefDynamics, ZeroResidual
from torchdrift.dynamics.nominal import NominalParams, VehicleParams, nominal_rates
from torchdrift.dynamics.path_errors import (
    PathErrorDynamics,
    midpoint_distance,
    path_error_advance,
    path_error_update,
    path_midpoint,
    step_speed,
    step_turn,
)
from torchdrift.dynamics.scalar_jets import (
    NOMINAL,
    NOMINAL_FIRST,
    PATH,
    chain,
    seeds_like,
)

try:
    import numba
except ImportError:                                   # pragma: no cover - numba is a dependency
    numba = None

VehicleRow = namedtuple("VehicleRow", "m a b I_z g")
"""One scenario's :class:`~torchdrift.dynamics.nominal.VehicleParams` in compiled code."""

NominalRow = namedtuple("NominalRow", "vehicle mu B C dt friction_ellipse_ratio cg_height")
"""One scenario's :class:`~torchdrift.dynamics.nominal.NominalParams` in compiled code."""

THETA_COLUMNS = ("m", "a", "b", "I_z", "g", "mu", "B", "C", "friction_ellipse_ratio",
                 "cg_height")
"""Columns of the parameter table ``theta``: the vehicle's, the friction the model uses (its
per-scenario override included), the tire's, the ellipse ratio and the height of the load
transfer (NaN: none)."""

ROWS_MATCH_PARAMS = (
    VehicleRow._fields == tuple(f.name for f in fields(VehicleParams))
    and NominalRow._fields == tuple(f.name for f in fields(NominalParams)))
"""Whether the rows above carry every field of the parameter dataclasses; a field added
there and not here leaves the compiled paths off (the NumPy and torch ones stay right)."""

# the jet families' helpers and Hessian layouts as globals the kernels read
SEEDS = 5
_nominal_seeds, _path_seeds = NOMINAL.seeds, PATH.seeds
_NOMINAL_I, _NOMINAL_J, _PATH_I, _PATH_J = (NOMINAL.upper_i, NOMINAL.upper_j, PATH.upper_i,
                                            PATH.upper_j)
_nominal_seeds_first = NOMINAL_FIRST.seeds
_X_U_IN_XBAR_U = (0, 1, 2, 9, 10)            # [x; u] in [xbar; u] with the path states


class GPTable(NamedTuple):
    """A GP residual's posterior as a compiled step reads it (arrays ``float64``; see
    :class:`~torchdrift.gp.GPPosterior` for the math): ``P`` cached posteriors, and per row
    the one it uses.

    Attributes:
        Z, alpha, K_inv: ``[P, 3, 5, M]``, ``[P, 3, M]``, ``[P, 3, M, M]`` dictionaries
            (normalized inputs, one row an input: the kernels' sums run along it),
            weights and inverse Gram matrices.
        lengthscale, outputscale: ``[P, 3, 5]``, ``[P, 3]``.
        offset, scale, y_scale: ``[P, 5]``, ``[P, 5]``, ``[P, 3]`` normalization.
        source: ``[B]`` int64 posterior of each row, ``-1``: no residual on that row.
        weight: ``[B]`` factor on each row's mean (a GP blended in; 1: the GP's mean).
        guard: Whether the mean is weighed by the share of the prior the data explain.
        floor: The variance floor's share of the prior (NaN: none).
    """

    Z: np.ndarray
    alpha: np.ndarray
    K_inv: np.ndarray
    lengthscale: np.ndarray
    outputscale: np.ndarray
    offset: np.ndarray
    scale: np.ndarray
    y_scale: np.ndarray
    source: np.ndarray
    weight: np.ndarray
    guard: bool
    floor: float

    @classmethod
    def none(cls, batch: int) -> GPTable:
        """No residual on any of ``batch`` rows."""
        z = np.zeros
        return cls(z((0, 3, 5, 1)), z((0, 3, 1)), z((0, 3, 1, 1)), z((0, 3, 5)), z((0, 3)),
                   z((0, 5)), z((0, 5)), z((0, 3)), np.full(batch, -1, dtype=np.int64),
                   np.ones(batch), False, math.nan)

    def rows(self, source: np.ndarray, weight: np.ndarray | None = None) -> GPTable:
        """The table whose row ``i`` is this table's row ``source[i]`` (``-1``: none),
        its mean further weighed by ``weight[i]``."""
        picked = np.where(source >= 0, self.source[np.maximum(source, 0)], -1)
        w = self.weight[np.maximum(source, 0)] * (1.0 if weight is None else weight)
        return self._replace(source=np.ascontiguousarray(picked, dtype=np.int64),
                             weight=np.ascontiguousarray(w, dtype=np.float64))


class CompiledModel(NamedTuple):
    """The arrays a compiled belief step reads (all ``float64``).

    Attributes:
        theta: ``[B, 10]`` nominal parameters per scenario (:data:`THETA_COLUMNS`).
        dt: Step length in s.
        curvature, spacing, origin: The path preview (``[B, G]``, ``[B]``, ``[B]``; see
            :class:`~torchdrift.dynamics.path_errors.PathPreview`), placeholders without
            path-error states.
        gp: The residual (:class:`GPTable`; :meth:`GPTable.none` for the nominal model).
    """

    theta: np.ndarray
    dt: float
    curvature: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray
    gp: GPTable


_MODELS: dict | None = None
"""While :func:`models_reused` is on: ``(id(dynamics), batch) -> (dynamics, model)``."""


@contextmanager
def models_reused():
    """Within it :func:`compiled_model` builds the compiled twin of a dynamics object once
    per batch size and returns that one again (its parameter table, GP rows and path
    preview: ~0.1 ms of glue a kernel call otherwise); for a span in which no model
    parameter changes, e.g. one solve (:meth:`~torchdrift.control.ADMMiLQR.solve`). Nested
    spans share the outermost one's models."""
    global _MODELS
    outermost = _MODELS is None
    if outermost:
        _MODELS = {}
    try:
        yield
    finally:
        if outermost:
            _MODELS = None


def compiled_model(dynamics, batch: int, *tensors: torch.Tensor) -> CompiledModel | None:
    """The compiled twin of ``dynamics`` for ``batch`` scenarios, or ``None`` where there is
    none (another model or residual, numba missing) or ``tensors`` (and the model's) do not
    allow it (not ``float64``, not :func:`~torchdrift.dynamics.backends.numpy_ready`);
    within :func:`models_reused` built once per dynamics object and batch size."""
    if numba is None or any(t.dtype != torch.float64 for t in tensors):
        return None
    memo, key = _MODELS, (id(dynamics), batch)
    if memo is not None and key in memo:
        return memo[key][1] if numpy_ready(*tensors) else None
    model = _built_model(dynamics, batch, tensors)
    if memo is not None and model is not None:
        memo[key] = (dynamics, model)        # the dynamics held: its id is not reused
    return model


def _built_model(dynamics, batch: int, tensors) -> CompiledModel | None:
    """:func:`compiled_model` built afresh."""
    preview = None
    if isinstance(dynamics, PathErrorDynamics):
        dynamics, preview = dynamics.base, dynamics.preview
        if preview is None:
            return None
    if type(dynamics) is not BeliefDynamics:
        return None
    nominal = dynamics.nominal
    if not nominal.numpy_ready(*tensors):
        return None
    theta, gp = _theta(nominal, batch), gp_table(dynamics.residual, batch)
    if theta is None or gp is None:
        return None
    if preview is None:
        curvature, spacing, origin = np.zeros((batch, 2)), np.ones(batch), np.zeros(batch)
    else:
        tables = (preview.curvature, preview.spacing, preview.origin)
        if preview.curvature.shape[0] != batch or not numpy_ready(*tables):
            return None
        curvature, spacing, origin = (_float64(t) for t in tables)
    return CompiledModel(theta, float(nominal.dt), curvature, spacing, origin, gp)


def gp_table(residual, batch: int) -> GPTable | None:
    """The :class:`GPTable` of ``residual`` on ``batch`` rows: none for
    :class:`ZeroResidual`, else the residual's ``compiled_gp()`` (``None`` where it has
    none, cannot, or has another number of rows: the caller keeps its NumPy or torch
    path)."""
    if type(residual) is ZeroResidual:
        return GPTable.none(batch)
    compiled_gp = getattr(residual, "compiled_gp", None)
    table = None if compiled_gp is None else compiled_gp()
    return table if table is None or len(table.source) == batch else None


def _float64(t: torch.Tensor) -> np.ndarray:
    """``t`` as a contiguous ``float64`` NumPy array (a view where it already is one)."""
    return np.ascontiguousarray(t.detach().numpy(), dtype=np.float64)


def _theta(nominal, batch: int) -> np.ndarray | None:
    """``theta [B, 10]`` of a :class:`~torchdrift.dynamics.nominal.NominalModel` (``None``
    where its friction or parameters are neither shared nor one per scenario)."""
    if not ROWS_MATCH_PARAMS:
        return None
    p, v = nominal.params, nominal.params.vehicle
    mu = p.mu if nominal.mu is None else nominal.mu
    ratio, height = (math.nan if value is None else value
                     for value in (p.friction_ellipse_ratio, p.cg_height))
    theta = np.empty((batch, len(THETA_COLUMNS)))
    for i, value in enumerate((v.m, v.a, v.b, v.I_z, v.g, mu, p.B, p.C, ratio, height)):
        if not isinstance(value, torch.Tensor) or value.ndim == 0:
            theta[:, i] = float(value)
            continue
        column = value.detach().numpy()
        if column.size == batch and column.shape[0] == batch:
            theta[:, i] = column.reshape(batch)             # one per scenario ([B], [B, 1])
        elif column.size == 1:
            theta[:, i] = column.item()
        else:
            return None
    return theta


def _rates(V, beta, r, delta, F_xr, th, dt):
    """:func:`~torchdrift.dynamics.nominal.nominal_rates` of one row, ``th``: its ``theta``."""
    vehicle = VehicleRow(th[0], th[1], th[2], th[3], th[4])
    # each option None or a number: four typed calls (numba prunes the None branches;
    # the rows' types differ, so each branch returns)
    if math.isnan(th[8]) and math.isnan(th[9]):
        params = NominalRow(vehicle, th[5], th[6], th[7], dt, None, None)
        return nominal_rates(V, beta, r, delta, F_xr, params, th[5], math)
    if math.isnan(th[9]):
        params = NominalRow(vehicle, th[5], th[6], th[7], dt, th[8], None)
        return nominal_rates(V, beta, r, delta, F_xr, params, th[5], math)
    if math.isnan(th[8]):
        params = NominalRow(vehicle, th[5], th[6], th[7], dt, None, th[9])
        return nominal_rates(V, beta, r, delta, F_xr, params, th[5], math)
    params = NominalRow(vehicle, th[5], th[6], th[7], dt, th[8], th[9])
    return nominal_rates(V, beta, r, delta, F_xr, params, th[5], math)


def _curvature(table, spacing, origin, s):
    """:meth:`~torchdrift.dynamics.path_errors.PathPreview.curvature_numpy` of one row at
    one distance ``s``: linear between table points, the end values beyond (NaN at NaN)."""
    G = table.shape[0]
    pos = (s - origin) / spacing
    if math.isnan(pos):
        return math.nan
    pos = min(max(pos, 0.0), G - 1.0)
    i = min(math.floor(pos), G - 2.0)
    j = int(i)
    return table[j] + (pos - i) * (table[j + 1] - table[j])


def _gp_residual(V, beta, r, delta, F_xr, gp, p, work, bits, out):
    """Mean ``out[:3]`` and variance ``out[3:]`` of posterior ``p`` of ``gp`` (a
    :class:`GPTable`) at one point: :meth:`~torchdrift.gp.GPPosterior.forward`
    (``work``: ``[M + 5]`` scratch, ``bits``: ``[M]`` int64 scratch of :func:`_exp`)."""
    M = gp.Z.shape[3]
    k, zn = work[:M], work[M:M + 5]
    point = (V, beta, r, delta, F_xr)
    for j in range(5):
        zn[j] = (point[j] - gp.offset[p, j]) / gp.scale[p, j]
    for d in range(3):
        sf2 = gp.outputscale[p, d]
        mean = _kernel_values(zn, gp.Z[p, d], gp.lengthscale[p, d], sf2, gp.alpha[p, d], k,
                              bits)
        latent = sf2 - _quadratic_form(gp.K_inv[p, d], k)
        out[d], out[3 + d] = _gp_output(mean, latent, sf2, gp.y_scale[p, d], gp.guard,
                                        gp.floor)


# exp's argument reduction (Cody and Waite: ``x = n ln 2 + r``, ``ln 2`` in two parts whose
# first has trailing zeros, so that ``n * _LN2_HI`` is exact; ``n`` rounded by adding
# 1.5 * 2^52, whose low mantissa bits then hold it) and the Taylor coefficients of ``exp(r)``,
# ``|r| <= ln(2) / 2``, to degree 12 (truncation ~2e-16 relative)
_LOG2E, _LN2_HI, _LN2_LO = 1.4426950408889634, 0.6931471803691238, 1.9082149292705877e-10
_ROUND = 6755399441055744.0
_ROUND_BITS = int(np.array(_ROUND).view(np.int64))
_C2, _C3, _C4, _C5, _C6, _C7, _C8, _C9, _C10, _C11, _C12 = (
    1.0 / math.factorial(i) for i in range(2, 13))


def _exp(a, bits):
    """``a[m] <- exp(a[m])`` in place for ``a [M] <= 0`` (the kernel's exponents), as
    loops the compiler vectorizes (no float-to-integer conversion: ``math.exp`` is a scalar
    call of ~4 ns, this ~1.3 ns, within 1.5 ulp of it); below ``-700`` the value of ``-700``
    (``1e-304``: a kernel value that weighs nothing), NaN kept. ``bits``: ``[M]`` int64
    scratch (the powers of two ``2^n``)."""
    power = bits.view(np.float64)
    for m in range(a.shape[0]):
        x = max(a[m], -700.0)
        rounded = x * _LOG2E + _ROUND
        n = rounded - _ROUND
        r = (x - n * _LN2_HI) - n * _LN2_LO
        a[m] = 1.0 + r * (1.0 + r * (_C2 + r * (_C3 + r * (_C4 + r * (_C5 + r * (
            _C6 + r * (_C7 + r * (_C8 + r * (_C9 + r * (_C10 + r * (_C11 + r * _C12)))))))))))
        power[m] = rounded
    for m in range(a.shape[0]):
        bits[m] = (bits[m] - _ROUND_BITS + 1023) << 52            # the float 2^n
    for m in range(a.shape[0]):
        a[m] *= power[m]


def _dot(a, b):
    """``a . b`` of two ``[M]`` vectors (a reduction the compiler may reorder)."""
    s = 0.0
    for m in range(a.shape[0]):
        s += a[m] * b[m]
    return s


def _quadratic_form(A, k):
    """``k^T A k`` of a symmetric ``A [M, M]``, ``k [M]`` from its lower triangle (fused,
    reordered: no BLAS call for one vector, ~2 x faster at ``M = 50``; the triangle a
    third faster again)."""
    s = 0.0
    for i in range(k.shape[0]):
        row, below = A[i], 0.0
        for j in range(i):
            below += row[j] * k[j]
        s += k[i] * (2.0 * below + row[i] * k[i])
    return s


def _gp_output(mean, latent, sf2, ys, guard, floor):
    """One output in physical units from its normalized mean and latent variance (``sf2``:
    its outputscale, ``ys``: its scale, ``guard`` and ``floor`` the table's):
    ``(mean, variance)``, the guard and the floor applied."""
    var = max(latent, 0.0) * ys * ys
    prior = sf2 * ys * ys
    share = min(var / prior, 1.0)                      # of the prior: 1 - the guard's weight
    if not math.isnan(floor):
        var = prior * (max(share - floor, 0.0) / (1.0 - floor)) ** 2
    return mean * ys * (1.0 - share if guard else 1.0), var


def _kernel_values(zn, Z, lengthscale, sf2, alpha, k, bits):
    """:func:`_kernel_row` without ``R`` (the posterior's value, no derivatives): ``k [M]``
    filled, the normalized mean ``k . alpha`` returned (``bits``: :func:`_exp`'s
    scratch)."""
    M = k.shape[0]
    k[:] = 0.0
    for j in range(5):
        il2, zj = 1.0 / lengthscale[j] ** 2, zn[j]
        for m in range(M):
            e = zj - Z[j, m]
            k[m] -= 0.5 * e * e * il2
    _exp(k, bits)
    for m in range(M):
        k[m] *= sf2
    return _dot(k, alpha)


def _kernel_row(zn, Z, lengthscale, sf2, alpha, k, R, bits):
    """One output at the normalized point ``zn [5]`` (its dictionary ``Z [5, M]``,
    ``lengthscale [5]``, outputscale ``sf2``, weights ``alpha [M]``): ``k [M]``
    (``k_m = sigma_f^2 exp(-|zn - Z_m|^2_(1/l^2) / 2)``) and ``R [5, M]``
    (column ``m``: ``r_m = (zn - Z_m) / l^2``) filled; returns the normalized mean ``k . alpha``
    (``bits``: :func:`_exp`'s scratch)."""
    for j in range(5):
        il2, zj = 1.0 / lengthscale[j] ** 2, zn[j]
        for m in range(k.shape[0]):
            R[j, m] = (zj - Z[j, m]) * il2
    return _kernel_values(zn, Z, lengthscale, sf2, alpha, k, bits)


def _belief_step(xbar, u, model_row, out):
    """``out [n] = F(xbar [n], u [2])`` of one row (``n = 6``: ``[mean; var]``, ``9``: with
    the path errors); ``model_row``: :func:`model_row`'s."""
    th, dt, table, spacing, origin, gp, p, weight, work, bits = model_row
    V, beta, r = xbar[0], xbar[1], xbar[2]
    dV, dbeta, dr = _rates(V, beta, r, u[0], u[1], th, dt)
    V1, beta1, r1 = V + dt * dV, beta + dt * dbeta, r + dt * dr
    for j in range(3, 6):
        out[j] = xbar[j]
    if p >= 0:
        residual = work[-6:]
        _gp_residual(V, beta, r, u[0], u[1], gp, p, work, bits, residual)
        V1, beta1, r1 = (V1 + weight * residual[0], beta1 + weight * residual[1],
                         r1 + weight * residual[2])
        for j in range(3, 6):
            out[j] += residual[j]
    out[0], out[1], out[2] = V1, beta1, r1
    if xbar.shape[0] == 9:
        now, after, errors = (V, beta, r), (V1, beta1, r1), (xbar[6], xbar[7], xbar[8])
        k = _curvature(table, spacing, origin, path_midpoint(now, after, errors, dt))
        out[6], out[7], out[8] = path_error_update(now, after, errors, k, dt, math)


def rollout(step, x0: torch.Tensor, u: torch.Tensor) -> torch.Tensor | None:
    """:func:`~torchdrift.dynamics.integrators.rollout` compiled where the dynamics of the
    bound ``step`` have a compiled twin (:func:`compiled_model`): ``x0 [B, *S, n]``,
    ``u [B, *S, N, 2]`` -> ``[B, *S, N+1, n]``; ``None`` otherwise (the caller's NumPy or
    torch rollout runs)."""
    if belief_step is None or x0.ndim < 2 or u.shape[-1] != 2 or torch.compiler.is_compiling():
        return None
    model = compiled_model(getattr(step, "__self__", None), x0.shape[0], x0, u)
    if model is None:
        return None
    B, n, N = x0.shape[0], x0.shape[-1], u.shape[-2]
    xs = run_kernel(_open_loop_kernel, np.ascontiguousarray(x0.numpy().reshape(B, -1, n)),
                    np.ascontiguousarray(u.numpy().reshape(B, -1, N, 2)), model)
    return None if xs is None else torch.from_numpy(xs.reshape(*x0.shape[:-1], N + 1, n))


def _model_row(model, b):
    """Row ``b`` of a :class:`CompiledModel`, as :func:`belief_step` reads it (with its
    scratch space)."""
    gp = model.gp
    M = gp.Z.shape[3]
    work, bits = np.empty(M + 11), np.empty(M, dtype=np.int64)
    return (model.theta[b], model.dt, model.curvature[b], model.spacing[b], model.origin[b],
            gp, gp.source[b], gp.weight[b], work, bits)


def _open_loop(x0, u, model):
    """``x0 [B, S, n]``, ``u [B, S, N, 2]`` and a :class:`CompiledModel` ->
    ``xs [B, S, N+1, n]``."""
    B, S, n = x0.shape
    N = u.shape[2]
    xs = np.empty((B, S, N + 1, n))
    for b in range(B):
        row = model_row(model, b)
        for s in range(S):
            xs[b, s, 0] = x0[b, s]
            for i in range(N):
                belief_step(xs[b, s, i], u[b, s, i], row, xs[b, s, i + 1])
    return xs


def step_derivatives(nominal, x: torch.Tensor, u: torch.Tensor, second_order: bool):
    """:meth:`~torchdrift.dynamics.nominal.NominalModel.step_derivatives` compiled (scalar
    jets, :mod:`torchdrift.dynamics.scalar_jets`): ``x [B, *T, 3]``, ``u [B, *T, 2]`` ->
    ``x+``, the Jacobian ``[B, *T, 3, 5]`` and the Hessians ``[B, *T, 3, 5, 5]`` (or
    ``None``); ``None`` where it does not apply (see :func:`compiled_model`)."""
    if (_derivatives_kernel is None or x.ndim < 2 or x.dtype != torch.float64
            or u.dtype != torch.float64 or torch.compiler.is_compiling()
            or not nominal.numpy_ready(x, u)):
        return None
    B, lead = x.shape[0], x.shape[:-1]
    theta = _theta(nominal, B)
    if theta is None:
        return None
    out = run_kernel(_derivatives_kernel, np.ascontiguousarray(x.numpy().reshape(B, -1, 3)),
                     np.ascontiguousarray(u.numpy().reshape(B, -1, 2)), theta,
                     float(nominal.dt), second_order)
    if out is None:
        return None
    value, jacobian, hessians = out
    return (torch.from_numpy(value.reshape(*lead, 3)),
            torch.from_numpy(jacobian.reshape(*lead, 3, SEEDS)),
            torch.from_numpy(hessians.reshape(*lead, 3, SEEDS, SEEDS)) if second_order else None)


def _derivatives(x, u, theta, dt, second_order):
    """``x [B, P, 3]``, ``u [B, P, 2]``, ``theta [B, 10]`` -> ``x+ [B, P, 3]``, the Jacobians
    ``[B, P, 3, 5]`` and (``second_order``, else empty; first-order jets then) the Hessians
    ``[B, P, 3, 5, 5]``."""
    B, P = x.shape[0], x.shape[1]
    value = np.empty((B, P, 3))
    jacobian = np.empty((B, P, 3, SEEDS))
    hessians = np.empty((B, P, 3, SEEDS, SEEDS) if second_order else (0, 0, 0, SEEDS, SEEDS))
    for b in range(B):
        for p in range(P):
            xb, ub = x[b, p], u[b, p]
            if not second_order:
                z = _nominal_seeds_first(xb[0], xb[1], xb[2], ub[0], ub[1])
                rates = _rates(z[0], z[1], z[2], z[3], z[4], theta[b], dt)
                _step_gradients(rates, xb, dt, value[b, p], jacobian[b, p])
                continue
            z = _nominal_seeds(xb[0], xb[1], xb[2], ub[0], ub[1])
            rates = _rates(z[0], z[1], z[2], z[3], z[4], theta[b], dt)
            _step_gradients(rates, xb, dt, value[b, p], jacobian[b, p])
            for o in range(3):
                for k in range(len(_NOMINAL_I)):
                    hessians[b, p, o, _NOMINAL_I[k], _NOMINAL_J[k]] = dt * rates[o].h[k]
                    hessians[b, p, o, _NOMINAL_J[k], _NOMINAL_I[k]] = dt * rates[o].h[k]
    return value, jacobian, hessians


def _step_gradients(rates, x, dt, value, jacobian):
    """``value [3] = x + dt f`` and ``jacobian [3, 5]`` of one point's rate jets."""
    for o in range(3):
        value[o] = x[o] + dt * rates[o].v
        for i in range(SEEDS):
            jacobian[o, i] = (1.0 if i == o else 0.0) + dt * rates[o].g[i]


def _gp_points(kernel, posterior, x: torch.Tensor, u: torch.Tensor):
    """``(table, z [B, P, 5], lead)`` of a compiled call of ``kernel`` on ``posterior`` at
    ``x [B, *T, 3]``, ``u [B, *T, 2]`` (``lead = x.shape[:-1]``), or ``None`` where it does
    not apply (``float64`` CPU tensors wanting no gradient, one scenario per posterior)."""
    if (kernel is None or x.ndim < 2 or x.dtype != torch.float64
            or u.dtype != torch.float64 or torch.compiler.is_compiling()
            or not numpy_ready(x, u) or x.shape[0] != posterior.num_scenarios):
        return None
    table = posterior.compiled_gp()
    if table is None:
        return None
    B, lead = x.shape[0], x.shape[:-1]
    z = np.concatenate((x.numpy().reshape(B, -1, 3), u.numpy().reshape(B, -1, 2)), -1)
    return table, z, lead


def gp_forward(posterior, x: torch.Tensor, u: torch.Tensor):
    """:meth:`~torchdrift.gp.GPPosterior.forward` compiled (:func:`_gp_residual` point by
    point): ``x [B, *T, 3]``, ``u [B, *T, 2]`` -> ``mean, var [B, *T, 3]``; ``None`` where
    it does not apply (see :func:`_gp_points`)."""
    points = _gp_points(_gp_forward_kernel, posterior, x, u)
    if points is None:
        return None
    table, z, lead = points
    out = run_kernel(_gp_forward_kernel, z, table)
    if out is None:
        return None
    return tuple(torch.from_numpy(np.ascontiguousarray(part)).reshape(*lead, 3)
                 for part in (out[..., :3], out[..., 3:]))      # contiguous, as torch's


def _gp_forward(z, gp):
    """The kernel of :func:`gp_forward`: ``[B, P, 6]`` mean and variance at the physical
    ``[x; u]`` points ``z [B, P, 5]``, row ``b`` on posterior ``gp.source[b]`` (per row and
    output the ``P`` quadratic forms ``k K_inv k`` from one matrix product)."""
    B, P, M = z.shape[0], z.shape[1], gp.Z.shape[3]
    out, zn, k = np.empty((B, P, 6)), np.empty((P, 5)), np.empty((P, M))
    means, bits = np.empty(P), np.empty(M, dtype=np.int64)
    for b in range(B):
        p = gp.source[b]
        for t in range(P):
            for j in range(5):
                zn[t, j] = (z[b, t, j] - gp.offset[p, j]) / gp.scale[p, j]
        for d in range(3):
            sf2, ys = gp.outputscale[p, d], gp.y_scale[p, d]
            for t in range(P):
                means[t] = _kernel_values(zn[t], gp.Z[p, d], gp.lengthscale[p, d], sf2,
                                          gp.alpha[p, d], k[t], bits)
            Kk = np.dot(k, gp.K_inv[p, d])             # BLAS: [P, M] (K_inv symmetric)
            for t in range(P):
                out[b, t, d], out[b, t, 3 + d] = _gp_output(
                    means[t], sf2 - _dot(Kk[t], k[t]), sf2, ys, gp.guard, gp.floor)
    return out


def gp_derivatives(posterior, x: torch.Tensor, u: torch.Tensor, second_order: bool,
                   rows: torch.Tensor | None = None):
    """:meth:`~torchdrift.gp.GPPosterior.jacobians` (and, with ``second_order``, its
    :meth:`~torchdrift.gp.GPPosterior.hessians`) compiled, the same closed forms point by
    point: ``x [B, *T, 3]``, ``u [B, *T, 2]`` -> ``mean, var [B, *T, 3]``,
    ``d_mean, d_var [B, *T, 3, 5]`` and ``H_mean, H_var [B, *T, 3, 5, 5]`` (``None``
    without ``second_order``; ``rows``: optional ``[B]`` bool, the rows whose Hessians are
    wanted, zeros on the others); ``None`` where it does not apply (see
    :func:`_gp_points`)."""
    points = _gp_points(_gp_derivatives_kernel, posterior, x, u)
    if points is None:
        return None
    table, z, lead = points
    B = z.shape[0]
    wanted = np.ones(B, dtype=np.bool_) if rows is None else rows.numpy().astype(np.bool_)
    out = run_kernel(_gp_derivatives_kernel, z, table, second_order, wanted)
    if out is None:
        return None
    shapes = ((3,), (3,), (3, 5), (3, 5), (3, 5, 5), (3, 5, 5))[:6 if second_order else 4]
    tensors = [torch.from_numpy(a.reshape(*lead, *shape)) for a, shape in zip(out, shapes)]
    return (*tensors, None, None) if not second_order else tuple(tensors)


def _gp_derivatives(z, gp, second_order, wanted):
    """The kernel of :func:`gp_derivatives`: ``z [B, P, 5]`` physical ``[x; u]``, row ``b``
    on posterior ``gp.source[b]``; the Hessians empty without ``second_order``, zero on
    the rows not ``wanted [B]``. Per row and output the ``P`` points' products with
    ``K_inv`` are two matrix products (``K_inv [k_1 .. k_P]`` and, for the Hessians,
    ``[G_1 .. G_P]^T K_inv``, ``G_t = [k_tm r_tm] [M, 5]``): one BLAS call each instead of
    ``P`` small ones; the sums over the dictionary run along contiguous rows (``R``, ``G``
    and ``K_inv G`` stored transposed)."""
    B, P, M = z.shape[0], z.shape[1], gp.Z.shape[3]
    E = P if second_order else 0
    mean, var = np.empty((B, P, 3)), np.empty((B, P, 3))
    d_mean, d_var = np.empty((B, P, 3, 5)), np.empty((B, P, 3, 5))
    H_mean, H_var = np.empty((B, E, 3, 5, 5)), np.empty((B, E, 3, 5, 5))
    zn, il2, g_mean, g_var = np.empty((P, 5)), np.empty(5), np.empty(5), np.empty(5)
    c, vk, means, bits = np.empty(M), np.empty(M), np.empty(P), np.empty(M, dtype=np.int64)
    k, R, GT = np.empty((P, M)), np.empty((P, 5, M)), np.empty((5 * E, M))
    h_mean, h_var = np.empty((5, 5)), np.empty((5, 5))
    for b in range(B):
        p = gp.source[b]
        hess = second_order and wanted[b]
        if second_order and not hess:
            H_mean[b], H_var[b] = 0.0, 0.0
        for t in range(P):
            for j in range(5):
                zn[t, j] = (z[b, t, j] - gp.offset[p, j]) / gp.scale[p, j]
        for d in range(3):
            sf2, ys, K_inv = gp.outputscale[p, d], gp.y_scale[p, d], gp.K_inv[p, d]
            for j in range(5):
                il2[j] = 1.0 / gp.lengthscale[p, d, j] ** 2
            for t in range(P):
                means[t] = _kernel_row(zn[t], gp.Z[p, d], gp.lengthscale[p, d], sf2,
                                       gp.alpha[p, d], k[t], R[t], bits)
            Kk = np.dot(k, K_inv)                      # BLAS: [P, M] (K_inv symmetric)
            if hess:
                for t in range(P):
                    for j in range(5):
                        for m in range(M):
                            GT[5 * t + j, m] = k[t, m] * R[t, j, m]
                KGT = np.dot(GT, K_inv)                # BLAS: [5 P, M] = (K_inv G)^T
            for t in range(P):
                mu, sigma2, prior, w, positive = _output_gradients(
                    means[t], k[t], Kk[t], R[t], gp.alpha[p, d], sf2, ys, gp.scale[p], c, vk,
                    g_mean, g_var)
                if hess:
                    _gp_hessians(c, vk, R[t], il2, GT[5 * t:5 * t + 5],
                                 KGT[5 * t:5 * t + 5], gp.scale[p], ys, positive,
                                 h_mean, h_var)
                    if gp.guard:                       # H(w mean), from the unguarded terms
                        for i in range(5):
                            for j in range(5):
                                h_mean[i, j] = w * h_mean[i, j] - (
                                    g_mean[i] * g_var[j] + g_var[i] * g_mean[j]
                                    + mu * h_var[i, j]) / prior
                if gp.guard:
                    mu = _guarded(mu, w, prior, g_mean, g_var)
                if not math.isnan(gp.floor):           # prior ((s - tau)+ / (1 - tau))^2
                    tau = gp.floor
                    excess = max(1.0 - w - tau, 0.0) / (1.0 - tau)
                    d1 = 2.0 * excess / (1.0 - tau)
                    d2 = 2.0 / prior / (1.0 - tau) ** 2 if excess > 0 else 0.0
                    sigma2 = prior * excess * excess
                    if hess:
                        for i in range(5):
                            for j in range(5):
                                h_var[i, j] = d1 * h_var[i, j] + d2 * g_var[i] * g_var[j]
                    for j in range(5):
                        g_var[j] *= d1
                mean[b, t, d], var[b, t, d] = mu, sigma2
                d_mean[b, t, d], d_var[b, t, d] = g_mean, g_var
                if hess:
                    H_mean[b, t, d], H_var[b, t, d] = h_mean, h_var
    return mean, var, d_mean, d_var, H_mean, H_var


def _output_gradients(mean, k, Kk, R, alpha, sf2, ys, scale, c, vk, g_mean, g_var):
    """One output at one point from its kernel row (``mean``: the normalized ``k . alpha``,
    ``k [M]``, ``Kk = K_inv k [M]``, ``R [5, M]``, its weights ``alpha [M]``, outputscale
    ``sf2``, scale ``ys``, the inputs' ``scale [5]``): ``(mean, variance, prior, w,
    positive)`` in physical units before the guard and the floor (``w``: the guard's
    weight, the share of the prior the data explain; ``positive``: a latent variance > 0),
    the gradients ``g_mean, g_var [5]`` filled and ``c = k alpha``, ``vk = k Kk [M]``
    (the Hessians' terms) too."""
    for m in range(k.shape[0]):
        c[m] = k[m] * alpha[m]
        vk[m] = k[m] * Kk[m]                           # vk = k (K_inv k)
    latent = sf2 - vk.sum()
    positive = latent > 0.0
    for j in range(5):                                 # -sum c r, 2 sum vk r
        gm, gv = -_dot(c, R[j]), _dot(vk, R[j])
        g_mean[j] = ys * gm / scale[j]
        g_var[j] = ys * ys * 2.0 * gv / scale[j] if positive else 0.0
    mu, sigma2 = ys * mean, ys * ys * max(latent, 0.0)
    prior = sf2 * ys * ys
    return mu, sigma2, prior, min(max(1.0 - sigma2 / prior, 0.0), 1.0), positive


def _guarded(mu, w, prior, g_mean, g_var):
    """The guarded mean ``w mu`` of :func:`_output_gradients`' outputs, its gradient
    ``g_mean`` turned into the guarded mean's in place."""
    for j in range(5):
        g_mean[j] = w * g_mean[j] - mu / prior * g_var[j]
    return w * mu


def _gp_hessians(c, vk, R, il2, GT, KGT, scale, ys, positive, h_mean, h_var):
    """One output's Hessians at one point into ``h_mean, h_var [5, 5]`` (physical units):
    ``sum c_m (r_m r_m^T - diag(1/l^2))`` and ``-2 (G^T K_inv G + sum vk_m (r_m r_m^T -
    diag(1/l^2)))``, ``G = [k_m r_m] [M, 5]``; ``R``, ``GT = G^T`` and ``KGT = (K_inv
    G)^T`` are ``[5, M]`` (the sums over the dictionary along their rows, reordered)."""
    M = c.shape[0]
    c_sum, vk_sum = c.sum(), vk.sum()
    for i in range(5):
        for j in range(i, 5):
            hm, hv, gkg = 0.0, 0.0, 0.0
            for m in range(M):
                rr = R[i, m] * R[j, m]
                hm += c[m] * rr
                hv += vk[m] * rr
                gkg += GT[i, m] * KGT[j, m]
            if i == j:
                hm -= c_sum * il2[i]
                hv -= vk_sum * il2[i]
            s2 = scale[i] * scale[j]
            h_mean[i, j] = h_mean[j, i] = ys * hm / s2
            h_var[i, j] = h_var[j, i] = -2.0 * ys * ys * (gkg + hv) / s2 if positive else 0.0


def drift_fixed_point(nominal, residual, D: torch.Tensor, c: torch.Tensor, z: torch.Tensor,
                      tol: float, max_iterations: int):
    """The damped Newton of :func:`torchdrift.equilibrium._newton` on the drift fixed point
    ``T_s dx/dt(x, u) + g_mean(x, u) = 0``, ``[x; u] = c [B, 5] + D [B, 5, 3] z``, compiled
    row by row (the same iteration: a row stops below ``tol`` or where ten halvings of its
    step do not lower its residual norm) from ``z [B, 3]``; ``nominal``: the
    :class:`~torchdrift.dynamics.nominal.NominalModel` of the ``B`` rows, ``residual``:
    ``None`` or one with a ``compiled_gp()`` of ``B`` rows. Returns ``(z [B, 3], norm [B],
    iterations)``, or ``None`` where it does not apply (not ``float64`` CPU tensors,
    another residual: the caller's torch loop runs)."""
    tensors = (D, c, z)
    if (_fixed_point_kernel is None or torch.compiler.is_compiling() or max_iterations < 1
            or any(t.dtype != torch.float64 for t in tensors)
            or not nominal.numpy_ready(*tensors)):
        return None
    B = z.shape[0]
    gp = GPTable.none(B) if residual is None else gp_table(residual, B)
    theta = _theta(nominal, B)
    if gp is None or theta is None:
        return None
    out = run_kernel(_fixed_point_kernel, _float64(z), _float64(D), _float64(c), theta,
                     float(nominal.dt), gp, float(tol), int(max_iterations))
    if out is None:
        return None
    z, norm, passes = out
    return torch.from_numpy(z), torch.from_numpy(norm), int(passes.max()) if B else 1


def _fixed_point(z0, D, c, theta, dt, gp, tol, max_iterations):
    """The kernel of :func:`drift_fixed_point`: ``z [B, 3]``, the residual norms ``[B]``
    and each row's passes of the batched loop (the loop's iterations: their maximum)."""
    B, M = z0.shape[0], gp.Z.shape[3]
    z, norm = z0.copy(), np.full(B, np.nan)
    passes = np.full(B, max_iterations, dtype=np.int64)
    F, J, step, trial = np.empty(3), np.empty((3, 3)), np.empty(3), np.empty(3)
    scratch = (np.empty(5), np.empty((3, 5)), np.empty(M + 11), np.empty(M, dtype=np.int64),
               np.empty(M), np.empty((5, M)), np.empty(M), np.empty(M), np.empty(5),
               np.empty(5))
    for b in range(B):
        row = (D[b], c[b], theta[b], dt, gp, gp.source[b], gp.weight[b])
        known, stalled = False, False
        for it in range(max_iterations):
            if known and (norm[b] < tol or stalled):
                passes[b] = it + 1
                break
            _fixed_point_jacobian(z[b], row, scratch, F, J)
            norm[b], known = math.sqrt(F[0] ** 2 + F[1] ** 2 + F[2] ** 2), True
            if norm[b] < tol:
                passes[b] = it + 1
                break
            _newton_step(J, F, step)
            alpha, better, trial_norm = 1.0, False, 0.0
            for _ in range(10):             # damped: halve until the residual norm falls
                for i in range(3):
                    trial[i] = z[b, i] + alpha * step[i]
                _fixed_point_value(trial, row, scratch, F)
                trial_norm = math.sqrt(F[0] ** 2 + F[1] ** 2 + F[2] ** 2)
                if trial_norm < norm[b]:
                    better = True
                    break
                alpha *= 0.5
            if better:
                z[b], norm[b] = trial, trial_norm
            else:
                stalled = True
    return z, norm, passes


def _fixed_point_point(z, row, xu):
    """``xu [5] = c + D z`` of one row ``(D, c, ...)`` at ``z [3]``."""
    D, c = row[0], row[1]
    for i in range(5):
        xu[i] = c[i] + D[i, 0] * z[0] + D[i, 1] * z[1] + D[i, 2] * z[2]


def _fixed_point_value(z, row, scratch, F):
    """``F [3]``: the fixed point's residual ``T_s dx/dt + weight g_mean`` at ``z``."""
    _, _, th, dt, gp, p, weight = row
    xu, work, bits = scratch[0], scratch[2], scratch[3]
    _fixed_point_point(z, row, xu)
    rates = _rates(xu[0], xu[1], xu[2], xu[3], xu[4], th, dt)
    for o in range(3):
        F[o] = dt * rates[o]
    if p >= 0:
        residual = work[-6:]
        _gp_residual(xu[0], xu[1], xu[2], xu[3], xu[4], gp, p, work, bits, residual)
        for o in range(3):
            F[o] += weight * residual[o]


def _fixed_point_jacobian(z, row, scratch, F, J):
    """``F [3]`` (as :func:`_fixed_point_value`) and ``J = dF/dz [3, 3]`` at ``z``: the
    nominal rates' first-order jets and the GP mean's gradient (:func:`_output_gradients`,
    guarded as the table says) over ``[x; u]``, times ``D``."""
    D, _, th, dt, gp, p, weight = row
    xu, J5, work, bits, Kk, R, c, vk, g_mean, g_var = scratch
    _fixed_point_point(z, row, xu)
    s = _nominal_seeds_first(xu[0], xu[1], xu[2], xu[3], xu[4])
    rates = _rates(s[0], s[1], s[2], s[3], s[4], th, dt)
    for o in range(3):
        F[o] = dt * rates[o].v
        for i in range(SEEDS):
            J5[o, i] = dt * rates[o].g[i]
    if p >= 0:
        M = gp.Z.shape[3]
        k, zn = work[:M], work[M:M + 5]
        for j in range(5):
            zn[j] = (xu[j] - gp.offset[p, j]) / gp.scale[p, j]
        for d in range(3):
            sf2, ys, K_inv = gp.outputscale[p, d], gp.y_scale[p, d], gp.K_inv[p, d]
            mean = _kernel_row(zn, gp.Z[p, d], gp.lengthscale[p, d], sf2, gp.alpha[p, d], k,
                               R, bits)
            for m in range(M):
                Kk[m] = _dot(K_inv[m], k)
            mu, _, prior, w, _ = _output_gradients(mean, k, Kk, R, gp.alpha[p, d], sf2, ys,
                                                   gp.scale[p], c, vk, g_mean, g_var)
            if gp.guard:
                mu = _guarded(mu, w, prior, g_mean, g_var)
            F[d] += weight * mu
            for j in range(5):
                J5[d, j] += weight * g_mean[j]
    for o in range(3):
        for a in range(3):
            J[o, a] = J5[o, 0] * D[0, a] + J5[o, 1] * D[1, a] + J5[o, 2] * D[2, a] + (
                J5[o, 3] * D[3, a] + J5[o, 4] * D[4, a])


def _newton_step(J, F, step):
    """``step [3]``: the solution of ``J step = -F`` (``J [3, 3]``), by Cramer's rule where
    ``J`` is well conditioned (its determinant above ``1e-12`` of the product of its rows'
    norms, Hadamard's bound), else the minimum-norm least-squares one (LAPACK's ``gelsd``,
    as the torch loop's); zero where it is not finite."""
    a, b, c = J[0], J[1], J[2]
    cof0 = b[1] * c[2] - b[2] * c[1]
    cof1 = b[2] * c[0] - b[0] * c[2]
    cof2 = b[0] * c[1] - b[1] * c[0]
    det = a[0] * cof0 + a[1] * cof1 + a[2] * cof2
    bound = math.sqrt((a[0] ** 2 + a[1] ** 2 + a[2] ** 2) * (b[0] ** 2 + b[1] ** 2 + b[2] ** 2)
                      * (c[0] ** 2 + c[1] ** 2 + c[2] ** 2))
    if abs(det) > 1e-12 * bound:
        r0, r1, r2 = -F[0], -F[1], -F[2]
        step[0] = (r0 * cof0 + r1 * (a[2] * c[1] - a[1] * c[2])
                   + r2 * (a[1] * b[2] - a[2] * b[1])) / det
        step[1] = (r0 * cof1 + r1 * (a[0] * c[2] - a[2] * c[0])
                   + r2 * (a[2] * b[0] - a[0] * b[2])) / det
        step[2] = (r0 * cof2 + r1 * (a[1] * c[0] - a[0] * c[1])
                   + r2 * (a[0] * b[1] - a[1] * b[0])) / det
    else:
        rhs = np.empty((3, 1))
        for i in range(3):
            rhs[i, 0] = -F[i]
        solution = np.linalg.lstsq(np.ascontiguousarray(J), rhs)[0]
        for i in range(3):
            step[i] = solution[i, 0]
    for i in range(3):
        if not math.isfinite(step[i]):
            step[i] = 0.0


def path_jets(preview, dt: float, q: torch.Tensor, second_order: bool):
    """The jets of the path-error step (:func:`~torchdrift.dynamics.path_errors.path_error_step`)
    over ``q = [mu; mu+; e, chi, s] [B, T, 9]``, compiled (scalar jets of nine seeds): per
    output ``(v [B, T], g [B, T, 9], h [B, T, 9, 9] or None)``; ``None`` where it does not
    apply (``float64`` CPU tensors wanting no gradient)."""
    tables = (preview.curvature, preview.spacing, preview.origin)
    if (_path_jets_kernel is None or q.ndim != 3 or q.dtype != torch.float64
            or torch.compiler.is_compiling() or not numpy_ready(q, *tables)
            or preview.curvature.shape[0] != q.shape[0]):
        return None
    out = run_kernel(_path_jets_kernel, np.ascontiguousarray(q.numpy()),
                     *(_float64(t) for t in tables), float(dt), second_order)
    if out is None:
        return None
    v, g, h = (torch.from_numpy(a) for a in out)
    return [(v[..., p], g[..., p, :], h[..., p, :, :] if second_order else None)
            for p in range(3)]


def _curvature_jet(table, spacing, origin, s):
    """:meth:`~torchdrift.dynamics.path_errors.PathPreview.curvature_at` of a jet ``s``:
    the table's value, its segment's slope inside the table, zero outside."""
    G = table.shape[0]
    pos = (s.v - origin) / spacing
    slope = 0.0
    if 0.0 <= pos <= G - 1.0:
        j = int(min(math.floor(pos), G - 2.0))
        slope = (table[j + 1] - table[j]) / spacing
    return chain(s, _curvature(table, spacing, origin, s.v), slope, 0.0)


def _path_jets(q, curvature, spacing, origin, dt, second_order):
    """The kernel of :func:`path_jets`: ``v [B, T, 3]``, ``g [B, T, 3, 9]`` and (else
    empty) ``h [B, T, 3, 9, 9]``."""
    B, T = q.shape[0], q.shape[1]
    v, g = np.empty((B, T, 3)), np.empty((B, T, 3, 9))
    h = np.empty((B, T, 3, 9, 9) if second_order else (0, 0, 3, 9, 9))
    for b in range(B):
        for t in range(T):
            z = _path_seeds(q[b, t, 0], q[b, t, 1], q[b, t, 2], q[b, t, 3], q[b, t, 4],
                            q[b, t, 5], q[b, t, 6], q[b, t, 7], q[b, t, 8])
            now, after, errors = (z[0], z[1], z[2]), (z[3], z[4], z[5]), (z[6], z[7], z[8])
            k = _curvature_jet(curvature[b], spacing[b], origin[b],
                               path_midpoint(now, after, errors, dt))
            out = path_error_update(now, after, errors, k, dt, math)
            for p in range(3):
                jet = out[p]
                v[b, t, p] = jet.v
                for i in range(9):
                    g[b, t, p, i] = jet.g[i]
                if second_order:
                    for e in range(len(_PATH_I)):
                        h[b, t, p, _PATH_I[e], _PATH_J[e]] = jet.h[e]
                        h[b, t, p, _PATH_J[e], _PATH_I[e]] = jet.h[e]
    return v, g, h


def path_linearization(dynamics, xbar: torch.Tensor, u: torch.Tensor,
                       weights: torch.Tensor | None):
    """:meth:`~torchdrift.dynamics.path_errors.PathErrorDynamics.linearize` (``weights``
    ``None``) or its ``linearize_with_hessian`` (``weights [B, T, 9]``) of the nominal model
    with no learned residual, compiled in one pass (:func:`_path_point`). ``xbar [B, T,
    9]``, ``u [B, T, 2]`` -> ``A [B, T, 9, 9]``, ``B [B, T, 9, 2]`` and ``H [B, T, 11, 11]``
    over ``[xbar; u]`` (or ``None``); ``None`` where it does not apply (another residual,
    not ``float64`` CPU tensors, see :func:`compiled_model`)."""
    base = getattr(dynamics, "base", None)
    if (_path_linearization_kernel is None or type(base) is not BeliefDynamics
            or type(base.residual) is not ZeroResidual or xbar.ndim != 3
            or torch.compiler.is_compiling()):
        return None
    extra = () if weights is None else (weights,)
    model = compiled_model(dynamics, xbar.shape[0], xbar, u, *extra)
    if model is None:
        return None
    second_order = weights is not None
    w = np.ascontiguousarray(weights.numpy()) if second_order else np.zeros((0, 0, 9))
    out = run_kernel(_path_linearization_kernel, np.ascontiguousarray(xbar.numpy()),
                     np.ascontiguousarray(u.numpy()), w, model.theta, model.dt,
                     model.curvature, model.spacing, model.origin, second_order)
    if out is None:
        return None
    A, Bm, H = (torch.from_numpy(a) for a in out)
    return A, Bm, H if second_order else None


def _path_linearization(xbar, u, w, theta, dt, curvature, spacing, origin, second_order):
    """The kernel of :func:`path_linearization`: ``A [B, T, 9, 9]``, ``B [B, T, 9, 2]`` and
    (else empty) ``H [B, T, 11, 11]``, ``H = sum_k w_k d2F_k`` (the variances' rows are
    constant: no residual); first-order jets where no Hessian is wanted (also on the rows
    whose weights are all zero: their ``H`` is zero; the same Jacobians to the bit)."""
    B, T = xbar.shape[0], xbar.shape[1]
    A, Bm = np.zeros((B, T, 9, 9)), np.zeros((B, T, 9, 2))
    H = np.zeros((B, T, 11, 11) if second_order else (0, 0, 11, 11))
    for b in range(B):
        row = (theta[b], dt, curvature[b], spacing[b], origin[b])
        weighted = second_order and np.any(w[b] != 0.0)
        for t in range(T):
            x, ub = xbar[b, t], u[b, t]
            if not weighted:
                point = _path_point(_nominal_seeds_first(x[0], x[1], x[2], ub[0], ub[1]), x,
                                    row)
                _path_jacobians(point, A[b, t], Bm[b, t])
                continue
            point = _path_point(_nominal_seeds(x[0], x[1], x[2], ub[0], ub[1]), x, row)
            _path_jacobians(point, A[b, t], Bm[b, t])
            _path_hessian(point, w[b, t], H[b, t])
    return A, Bm, H


def _path_point(zn, x, row):
    """One point's jets: ``mu+`` and the step's speed and turn over ``[x; u]`` from the
    nominal seeds ``zn``, and ``[e+, chi+, s+]`` over ``p = [speed, turn, e, chi, s]`` (the
    path step depends on the car's motion through those two alone:
    :func:`~torchdrift.dynamics.path_errors.path_error_advance`), of ``zn``'s order;
    ``x``: the point's belief, ``row``: its scenario's ``(theta, dt,
    curvature, spacing, origin)``. Five seeds each instead of the eight of ``[mu; e, chi,
    s; u]``: the chain rule (:func:`_path_jacobians`, :func:`_path_hessian`) costs less than
    the three seeds more in every operation."""
    th, dt, table, spacing, origin = row
    rates = _rates(zn[0], zn[1], zn[2], zn[3], zn[4], th, dt)
    now = (zn[0], zn[1], zn[2])
    after = (zn[0] + dt * rates[0], zn[1] + dt * rates[1], zn[2] + dt * rates[2])
    speed, turn = step_speed(now, after), step_turn(now, after, dt)
    p = seeds_like(zn[0], (speed.v, turn.v, x[6], x[7], x[8]))
    k = _curvature_jet(table, spacing, origin, midpoint_distance(p[4], p[0], dt))
    return after, speed, turn, path_error_advance(p[0], p[1], (p[2], p[3], p[4]), k, dt, math)


def _path_jacobians(point, A, Bm):
    """Rows of ``A [9, 9]`` and ``B [9, 2]`` from :func:`_path_point`'s jets (the path
    errors' chained through the speed and turn; the variances' rows: the identity)."""
    after, speed, turn, path = point
    for o in range(3):
        g = after[o].g
        for i in range(3):
            A[o, i] = g[i]
        Bm[o, 0], Bm[o, 1] = g[3], g[4]
        g = path[o].g
        for i in range(3):
            A[6 + o, i] = g[0] * speed.g[i] + g[1] * turn.g[i]
            A[6 + o, 6 + i] = g[2 + i]
        Bm[6 + o, 0] = g[0] * speed.g[3] + g[1] * turn.g[3]
        Bm[6 + o, 1] = g[0] * speed.g[4] + g[1] * turn.g[4]
    for j in range(3, 6):
        A[j, j] = 1.0


def _path_hessian(point, wb, H):
    """``H [11, 11] = sum_k wb_k d2F_k`` over ``[xbar; u]`` from :func:`_path_point`'s
    second-order jets, ``wb [9]``: the ``mu+`` weights and the path step's gradient in the
    speed and turn weigh the Hessians over ``[x; u]``, and the path step's own Hessian over
    ``p`` (``W``) comes in as ``J^T W J``, ``J = dp/d[xbar; u]`` (the speed's and turn's
    gradients, and the unit rows of ``e, chi, s``)."""
    after, speed, turn, path = point
    g_speed = wb[6] * path[0].g[0] + wb[7] * path[1].g[0] + wb[8] * path[2].g[0]
    g_turn = wb[6] * path[0].g[1] + wb[7] * path[1].g[1] + wb[8] * path[2].g[1]
    W = np.empty((5, 5))
    for e in range(len(_NOMINAL_I)):
        i, j = _NOMINAL_I[e], _NOMINAL_J[e]
        h = (wb[0] * after[0].h[e] + wb[1] * after[1].h[e] + wb[2] * after[2].h[e]
             + g_speed * speed.h[e] + g_turn * turn.h[e])
        r, c = _X_U_IN_XBAR_U[i], _X_U_IN_XBAR_U[j]
        H[r, c] = h
        H[c, r] = h
        W[i, j] = W[j, i] = wb[6] * path[0].h[e] + wb[7] * path[1].h[e] + wb[8] * path[2].h[e]
    WJ = np.empty((5, 5))                   # W J over [x; u]: J's speed and turn rows
    for j in range(5):
        for m in range(5):
            WJ[j, m] = W[j, 0] * speed.g[m] + W[j, 1] * turn.g[m]
    for m in range(5):
        r = _X_U_IN_XBAR_U[m]
        for n in range(m, 5):
            c = _X_U_IN_XBAR_U[n]
            h = H[r, c] + speed.g[m] * WJ[0, n] + turn.g[m] * WJ[1, n]
            H[r, c] = h
            H[c, r] = h
        for q in range(3):
            H[r, 6 + q] = H[6 + q, r] = WJ[2 + q, m]
    for q in range(3):
        for q2 in range(3):
            H[6 + q, 6 + q2] = W[2 + q, 2 + q2]


def weighted_belief_hessian(weights: torch.Tensor, H_nominal: torch.Tensor,
                            H_mean: torch.Tensor | None, H_var: torch.Tensor | None):
    """:meth:`~torchdrift.dynamics.belief.BeliefDynamics.weighted_hessian`'s sums and layout
    compiled: ``weights [B, T, 6]``, the nominal step's Hessians ``H_nominal [B, T, 3, 5,
    5]`` and the residual's (``None``: none) -> ``[B, T, 8, 8]`` over ``[mean; var; u]`` (the
    same arithmetic); ``None`` where it does not apply (``float64`` CPU tensors)."""
    tensors = (weights, H_nominal, H_mean, H_var)
    if (_weighted_hessian_kernel is None or not numpy_ready(*tensors)
            or any(t is not None and t.dtype != torch.float64 for t in tensors)):
        return None
    lead = weights.shape[:-1]
    flat = lambda t, *shape: np.ascontiguousarray(  # noqa: E731
        t.numpy().reshape(-1, *shape))
    residual = H_mean is not None
    empty = np.zeros((0, 3, SEEDS, SEEDS))
    out = run_kernel(_weighted_hessian_kernel, flat(weights, 6),
                     flat(H_nominal, 3, SEEDS, SEEDS),
                     flat(H_mean, 3, SEEDS, SEEDS) if residual else empty,
                     flat(H_var, 3, SEEDS, SEEDS) if residual else empty, residual)
    return None if out is None else torch.from_numpy(out.reshape(*lead, 8, 8))


def _weighted_hessian(w, Hn, Hm, Hv, residual):
    """The kernel of :func:`weighted_belief_hessian` over ``P`` flattened points: each sum
    over the three outputs in their order, the residual's mean and variance terms added
    after the nominal's, as the torch expression adds them."""
    P = w.shape[0]
    full = np.zeros((P, 8, 8))
    slot = (0, 1, 2, 6, 7)                             # [x; u] -> [mean; var; u]
    for p in range(P):
        for i in range(SEEDS):
            for j in range(SEEDS):
                h = w[p, 0] * Hn[p, 0, i, j] + w[p, 1] * Hn[p, 1, i, j] + w[p, 2] * Hn[p, 2, i, j]
                if residual:
                    hm = w[p, 0] * Hm[p, 0, i, j] + w[p, 1] * Hm[p, 1, i, j] + (
                        w[p, 2] * Hm[p, 2, i, j])
                    hv = w[p, 3] * Hv[p, 0, i, j] + w[p, 4] * Hv[p, 1, i, j] + (
                        w[p, 5] * Hv[p, 2, i, j])
                    h = h + hm + hv
                full[p, slot[i], slot[j]] = h
    return full


if numba is not None:
    _jit = numba.njit(cache=True, error_model="numpy")   # IEEE division and NaNs, as NumPy
    _rates, _curvature, _kernel_row, _gp_output, _gp_residual = (
        _jit(f) for f in (_rates, _curvature, _kernel_row, _gp_output, _gp_residual))
    _kernel_values = _jit(_kernel_values)
    # the vectorized exp keeps its order of operations (no reassociation: within 1.5 ulp);
    # the reductions may be reordered (SIMD), NaNs and infinities kept
    _exp = numba.njit(cache=True, error_model="numpy", fastmath={"contract"})(_exp)
    _dot, _quadratic_form = (numba.njit(cache=True, error_model="numpy",
                                        fastmath={"reassoc", "contract"})(f)
                             for f in (_dot, _quadratic_form))
    _gp_hessians = numba.njit(cache=True, error_model="numpy",
                              fastmath={"reassoc", "contract"})(_gp_hessians)
    _output_gradients, _guarded = _jit(_output_gradients), _jit(_guarded)
    _fixed_point_point, _fixed_point_value, _fixed_point_jacobian, _newton_step = (
        _jit(f) for f in (_fixed_point_point, _fixed_point_value, _fixed_point_jacobian,
                          _newton_step))
    _fixed_point_kernel = _jit(_fixed_point)
    _curvature_jet = _jit(_curvature_jet)
    belief_step, model_row = _jit(_belief_step), _jit(_model_row)
    _open_loop_kernel, _derivatives_kernel = _jit(_open_loop), _jit(_derivatives)
    _path_jets_kernel, _gp_derivatives_kernel = _jit(_path_jets), _jit(_gp_derivatives)
    _gp_forward_kernel = _jit(_gp_forward)
    _weighted_hessian_kernel = _jit(_weighted_hessian)
    _path_point, _path_jacobians, _path_hessian = (
        _jit(f) for f in (_path_point, _path_jacobians, _path_hessian))
    _step_gradients = _jit(_step_gradients)
    _path_linearization_kernel = _jit(_path_linearization)
else:                                                  # pragma: no cover
    belief_step = model_row = _open_loop_kernel = _derivatives_kernel = None
    _gp_derivatives_kernel = _gp_forward_kernel = _path_jets_kernel = None
    _weighted_hessian_kernel = None
    _path_linearization_kernel = _fixed_point_kernel = None
