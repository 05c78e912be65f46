"""Nominal single-track drift model (paper Sec. III-A, eqs. 13-18).

State ``x = [V, beta, r]`` (m/s, rad, rad/s), input ``u = [delta, F_xr]`` (rad, N)::

    dV/dt    = (-F_yf sin(delta - beta) + F_yr sin(beta) + F_xr cos(beta)) / m
    dbeta/dt = ( F_yf cos(delta - beta) + F_yr cos(beta) - F_xr sin(beta)) / (m V) - r
    dr/dt    = (a F_yf cos(delta) - b F_yr) / I_z

with ``F_y{f,r} = -mu F_z{f,r} sin(C atan(B alpha_{f,r}))`` and static axle loads
``F_zf = m g b / (a + b)``, ``F_zr = m g a / (a + b)``. The discrete model
``f_n`` (eq. 18) is explicit Euler with ``T_s = 0.1 s``.

Options beyond the paper: ``NominalParams.friction_ellipse_ratio``, the rear tire's
friction ellipse, ``F_yr * sqrt(1 - (F_xr / (k mu F_zr))^2)`` (smoothly floored), the
coupling that makes drive force cost rear lateral grip; ``NominalParams.cg_height``, the
longitudinal load transfer ``h F_xr / (a + b)`` from the front axle to the rear one, which
gives the rear tire back grip as the drive force grows. The paper's model has neither.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch

from torchdrift._checks import (
    require_drift_state,
    require_last_dim,
    require_positive,
    require_positive_tensor,
)
from torchdrift.dynamics.backends import jitable, numpy_math, numpy_ready
from torchdrift.dynamics.jets import Jet, jet_math
from torchdrift.dynamics.tires import simplified_pacejka, slip_angles
from torchdrift.params import (
    batch_size,
    params_like,
    params_numpy,
    select_params,
    tensors_of,
)


@dataclass(frozen=True)
class VehicleParams:
    """Rigid-body parameters of the car (paper Sec. III-C).

    Attributes:
        m: Mass in kg.
        a: CG to front axle in m.
        b: CG to rear axle in m.
        I_z: Yaw moment of inertia in kg m^2.
        g: Gravity in m/s^2.
    """

    m: float = 1140.0
    a: float = 1.165
    b: float = 1.165
    I_z: float = 1020.0
    g: float = 9.81

    def __post_init__(self):
        for name in ("m", "a", "b", "I_z", "g"):
            require_positive(f"VehicleParams.{name}", getattr(self, name))

    @property
    def wheelbase(self) -> float:
        return self.a + self.b

    def static_axle_loads(self) -> tuple[float, float]:
        """Static vertical loads ``(F_zf, F_zr)`` in N."""
        return static_axle_loads(self)


@jitable
def static_axle_loads(vehicle):
    """Static vertical loads ``(F_zf, F_zr)`` in N of a :class:`VehicleParams` (or a named
    tuple of its fields)."""
    L = vehicle.a + vehicle.b
    return vehicle.m * vehicle.g * vehicle.b / L, vehicle.m * vehicle.g * vehicle.a / L


@dataclass(frozen=True)
class NominalParams:
    """Parameters of the nominal model (defaults: the paper's).

    Attributes:
        vehicle: Mass, geometry and inertia.
        mu: Friction coefficient ``mu_f`` assumed by the model.
        B, C: Simplified-Pacejka stiffness and shape factors.
        dt: Sampling time ``T_s`` of the discrete model in s.
        friction_ellipse_ratio: ``k``, the longitudinal/lateral semi-axis ratio of a rear
            friction ellipse (1: the friction circle); ``None``: the paper's uncoupled model.
        cg_height: ``h`` in m, the centre of gravity's height: the drive force's
            acceleration ``F_xr / m`` moves ``h F_xr / (a + b)`` of load from the front axle
            to the rear (no drag or rolling resistance in this model); ``None``: the
            paper's static loads.
    """

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    mu: float = 1.0
    B: float = 12.55
    C: float = 1.494
    dt: float = 0.1
    friction_ellipse_ratio: float | None = None
    cg_height: float | None = None

    # equal within one batch of scenarios (one model step per control period)
    BATCH_UNIFORM: ClassVar[tuple[str, ...]] = ("dt",)

    def __post_init__(self):
        for name in ("mu", "B", "C", "dt"):
            require_positive(f"NominalParams.{name}", getattr(self, name))
        if self.friction_ellipse_ratio is not None:
            require_positive("NominalParams.friction_ellipse_ratio", self.friction_ellipse_ratio)
        if self.cg_height is not None:
            require_positive("NominalParams.cg_height", self.cg_height)


@jitable
def single_track_rates(V, beta, r, delta, F_xr, F_yf, F_yr, vehicle: VehicleParams, xp=torch):
    """Rigid-body equations (eqs. 13-15) given the tire forces, component-wise.

    Args:
        V, beta, r: ``[*B]`` state components (m/s, rad, rad/s).
        delta, F_xr, F_yf, F_yr: ``[*B]`` steering (rad) and forces (N).
        xp: Math namespace (``torch``, ``casadi``, jets, NumPy's or, compiled, ``math``).

    Returns:
        ``(dV/dt, dbeta/dt, dr/dt)``.
    """
    m = vehicle.m
    dV = (-F_yf * xp.sin(delta - beta) + F_yr * xp.sin(beta) + F_xr * xp.cos(beta)) / m
    dbeta = (F_yf * xp.cos(delta - beta) + F_yr * xp.cos(beta)
             - F_xr * xp.sin(beta)) / (m * V) - r
    dr = (vehicle.a * F_yf * xp.cos(delta) - vehicle.b * F_yr) / vehicle.I_z
    return dV, dbeta, dr


@jitable
def nominal_rates(V, beta, r, delta, F_xr, params: NominalParams, mu, xp=torch):
    """Nominal continuous dynamics component-wise (eqs. 13-17), for any math namespace."""
    veh = params.vehicle
    alpha_f, alpha_r = slip_angles(V, beta, r, delta, veh.a, veh.b, xp)
    F_yf, F_yr = _lateral_forces(alpha_f, alpha_r, F_xr, params, mu,
                                 params.friction_ellipse_ratio, params.cg_height, xp)
    return single_track_rates(V, beta, r, delta, F_xr, F_yf, F_yr, veh, xp)


@jitable
def _lateral_forces(alpha_f, alpha_r, F_xr, params, mu, ratio, height, xp):
    """``(F_yf, F_yr)`` on the static axle loads or, with a ``height``, with ``height
    F_xr / (a + b)`` of load moved to the rear; the rear one within its friction ellipse
    of ``ratio``. (Each branch returns the tire forces, of one type in compiled code.)"""
    veh = params.vehicle
    F_zf, F_zr = static_axle_loads(veh)
    if height is None:
        F_yr = simplified_pacejka(alpha_r, F_zr, mu, params.B, params.C, xp)
        return (simplified_pacejka(alpha_f, F_zf, mu, params.B, params.C, xp),
                _friction_ellipse(F_yr, F_xr, ratio, mu, F_zr, xp))
    shift = F_xr * (height / (veh.a + veh.b))
    F_zr_loaded = F_zr + shift
    F_yr = simplified_pacejka(alpha_r, F_zr_loaded, mu, params.B, params.C, xp)
    return (simplified_pacejka(alpha_f, F_zf - shift, mu, params.B, params.C, xp),
            _friction_ellipse(F_yr, F_xr, ratio, mu, F_zr_loaded, xp))


@jitable
def _friction_ellipse(F_yr, F_xr, ratio, mu, F_zr, xp):
    """``F_yr`` within the rear friction ellipse of semi-axis ratio ``ratio`` (``None``: the
    paper's uncoupled tire, ``F_yr`` unchanged)."""
    if ratio is None:
        return F_yr
    used = (F_xr / (ratio * mu * F_zr)) ** 2
    return F_yr * xp.sqrt(_soft_floor(1 - used, xp))


@jitable
def _soft_floor(value, xp, floor: float = 0.01, sharpness: float = 100.0):
    """``max(value, floor)``, smooth (a softplus that cannot overflow), in any namespace."""
    z = sharpness * (value - floor)
    return floor + ((z + abs(z)) / 2 + xp.log(1 + xp.exp(-abs(z)))) / sharpness


def _step_jets(x, u, params, mu, dt: float, second_order: bool, xp, select):
    """:meth:`NominalModel.step_derivatives` in the namespace ``xp`` (torch's or NumPy's);
    ``select``: ``d x / d [x; u]`` ``[3, 5]``."""
    seeds = Jet.seeds(xp.concat((x, u), -1), second_order)
    rates = nominal_rates(*seeds, params, mu, xp=jet_math)
    value = x + dt * xp.stack([r.v for r in rates], -1)
    jacobian = select + dt * xp.stack([r.g for r in rates], -2)
    hessians = dt * xp.stack([r.h for r in rates], -3) if second_order else None
    return value, jacobian, hessians


class NominalModel:
    """The nominal drift model, batched over any leading dimensions.

    Args:
        params: Model parameters; a :func:`~torchdrift.params.stack_params` instance
            gives every scenario (the first dimension of ``x``) its own car.
        mu: Optional per-scenario friction ``[*B]`` (tensor) overriding ``params.mu``;
            it broadcasts against the leading dimensions of ``x``.

    Example:
        >>> model = NominalModel()
        >>> x_next = model.step(x, u)          # x [B, 3], u [B, 2]
    """

    state_dim = 3
    input_dim = 2

    def __init__(self, params: NominalParams | None = None, mu: torch.Tensor | None = None):
        self.params = params or NominalParams()
        if mu is not None:
            require_positive_tensor("mu", torch.as_tensor(mu))
        self.mu = mu
        self.dt = self.params.dt
        self.batch_size = batch_size(self.params)
        self._param_tensors = tensors_of(self.params)
        self._views: dict = {}

    def _params(self, like: torch.Tensor) -> NominalParams:
        """The parameters against ``like [B, *T, n]`` (per-scenario fields viewed to fit)."""
        if self.batch_size is None:
            return self.params
        key = (like.ndim, like.dtype, like.device)
        if key not in self._views:
            self._views[key] = params_like(self.params, like)
        return self._views[key]

    def _mu(self, like: torch.Tensor, params: NominalParams):
        return params.mu if self.mu is None else self.mu.to(like)

    def select(self, index: torch.Tensor) -> NominalModel:
        """The model of the scenarios ``index`` (per-scenario ``mu`` and parameters indexed)."""
        if self.batch_size is None and (self.mu is None or self.mu.ndim == 0):
            return self
        mu = self.mu if self.mu is None or self.mu.ndim == 0 else self.mu[index]
        return NominalModel(select_params(self.params, index), mu)

    def derivatives(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Continuous dynamics ``dx/dt [*B, 3]`` for ``x [*B, 3]``, ``u [*B, 2]`` (no checks)."""
        params = self._params(x)
        return torch.stack(nominal_rates(*x.unbind(-1), *u.unbind(-1), params,
                                         self._mu(x, params)), dim=-1)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Discrete nominal model ``f_n`` (Euler, eq. 18): ``x + T_s dx/dt``, shape ``[*B, 3]``
        (through NumPy where :func:`~torchdrift.dynamics.backends.numpy_ready`)."""
        if self.numpy_ready(x, u):
            return torch.from_numpy(self.step_numpy(x.numpy(), u.numpy()))
        return x + self.dt * self.derivatives(x, u)

    def numpy_ready(self, *tensors: torch.Tensor) -> bool:
        """Whether :meth:`step` of ``tensors`` may run in NumPy (its parameters too)."""
        return numpy_ready(*tensors, self.mu, *self._param_tensors)

    def step_numpy(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`step` on NumPy arrays ``x [*B, 3]``, ``u [*B, 2]`` (no checks)."""
        params, mu = self._numpy_arguments(x)
        rates = nominal_rates(x[..., 0], x[..., 1], x[..., 2], u[..., 0], u[..., 1], params,
                              mu, xp=numpy_math)
        return x + self.dt * numpy_math.stack(rates, -1)

    def _numpy_arguments(self, x: np.ndarray):
        """The parameters and the friction as NumPy arrays against ``x`` (the friction read
        at every call: its owner may replace it)."""
        key = ("numpy", x.ndim, x.dtype)
        if key not in self._views:
            self._views[key] = params_numpy(self.params, x)
        params = self._views[key]
        return params, params.mu if self.mu is None else self.mu.numpy().astype(x.dtype)

    def step_derivatives(self, x: torch.Tensor, u: torch.Tensor, second_order: bool = False):
        """:meth:`step` with its derivatives with respect to ``[x; u]``, in closed form.

        Forward-mode jets (:mod:`torchdrift.dynamics.jets`) through the same model code: no
        autograd graph, so it also runs inside ``torch.compile`` (compiled by numba, as
        scalar jets, for ``float64`` CPU tensors where :meth:`numpy_ready`; see
        :func:`torchdrift.dynamics.compiled.step_derivatives`; else in NumPy there).

        Returns:
            ``x+ [*B, 3]``, the Jacobian ``[*B, 3, 5]`` and, with ``second_order``, the
            Hessians ``[*B, 3, 5, 5]`` of the three outputs (else ``None``).
        """
        from torchdrift.dynamics import compiled  # (it imports this module)

        fast = compiled.step_derivatives(self, x, u, second_order)
        if fast is not None:
            return fast
        if self.numpy_ready(x, u):
            x_np = x.numpy()
            params, mu = self._numpy_arguments(x_np)
            out = _step_jets(x_np, u.numpy(), params, mu, self.dt, second_order, numpy_math,
                             np.eye(3, 5, dtype=x_np.dtype))
            return tuple(None if o is None else torch.from_numpy(o) for o in out)
        params = self._params(x)
        return _step_jets(x, u, params, self._mu(x, params), self.dt, second_order, torch,
                          torch.eye(3, 5, dtype=x.dtype, device=x.device))

    def checked_step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """:meth:`step` after validating shapes and the state's domain (``V > 0``, finite).

        Raises:
            ShapeError: ``x`` is not ``[*B, 3]`` or ``u`` not ``[*B, 2]``.
            StateError: NaN/inf entries or a non-positive speed.
        """
        require_drift_state("x", x)
        require_last_dim("u", u, 2)
        return self.step(x, u)
