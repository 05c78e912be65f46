"""High-fidelity vehicle plants: the "real car" that stands in for the paper's CarSim.

Two members of one family, both batched in torch over a leading scenario dimension,
both taking the controller's command ``u = [delta_cmd (rad), F_xr_cmd (N)]`` and
both measuring ``x = [V, beta, r]`` plus the pose ``[X, Y, psi]`` (m, m, rad).

:class:`ForceActuatedPlant` (the default) — state ``[X, Y, psi, V, beta, r, delta, F_x]``:

* Magic Formula lateral tires with their own ``B, C, E`` (not the nominal's);
* rear combined slip by the friction ellipse: with ``F_x,max = mu_x/mu_y mu F_zr``, ``F_x``
  is limited to ``0.99 F_x,max`` and ``F_yr = F_yr0 sqrt(1 - (F_x / F_x,max)^2)``;
* longitudinal load transfer ``dF_z = m h a_x / L`` with ``a_x = (F_x - F_res) / m``;
* aerodynamic drag ``c_d V^2`` and rolling resistance ``c_rr m g`` along the velocity;
* a rate-limited first-order steering servo and a first-order traction loop
  ``dF_x/dt = (F_xr_cmd - F_x) / tau_F``.

With all those effects switched off (:meth:`ForceActuatedPlantParams.ideal`) its
``[V, beta, r]`` derivatives are exactly the nominal model's (eqs. 13-17).

:class:`WheelDynamicsPlant` — the CommonRoad "STD" single-track drift model (Althoff &
Würsching, "CommonRoad: Vehicle Models", 2020): wheel spin states, longitudinal slip,
MF 5.2 combined slip, load transfer through the acceleration input, blending with a
kinematic model below ``v_s = 0.2 m/s``. State (CommonRoad order)
``[X, Y, delta, V, psi, r, beta, omega_f, omega_r]``; its inputs are the steering rate
(from the same servo) and the longitudinal acceleration ``F_xr_cmd / m``.

Both integrate with RK4 substeps shorter than their fastest mode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import ClassVar, NamedTuple

import numpy as np
import torch

from torchdrift._checks import (
    require_drift_state,
    require_last_dim,
    require_nonnegative,
    require_positive,
    require_positive_tensor,
)
from torchdrift.dynamics.backends import numpy_math, numpy_ready
from torchdrift.dynamics.integrators import rk4
from torchdrift.dynamics.nominal import (
    NominalParams,
    VehicleParams,
    single_track_rates,
)
from torchdrift.dynamics.tires import (
    CommonRoadTireParams,
    commonroad_lateral,
    commonroad_lateral_combined,
    commonroad_longitudinal,
    commonroad_longitudinal_combined,
    magic_formula_lateral,
    slip_angles,
)
from torchdrift.errors import ConfigError, ParameterError
from torchdrift.params import params_like, params_numpy, tensors_of


class Measurement(NamedTuple):
    """What the controller sees of the plant.

    Attributes:
        x: ``[B, 3]`` drift state ``[V (m/s), beta (rad), r (rad/s)]``.
        pose: ``[B, 3]`` pose ``[X (m), Y (m), psi (rad)]``.
    """

    x: torch.Tensor
    pose: torch.Tensor


@dataclass(frozen=True)
class ForceActuatedPlantParams:
    """Parameters of :class:`ForceActuatedPlant` (the documented default plant).

    Attributes:
        vehicle: Mass, geometry, inertia (the paper's car).
        mu: Default friction scale (per-scenario values are passed to the plant).
        B, C, E: Magic Formula lateral coefficients of both axles.
        combined_slip: Friction-ellipse derating of the rear lateral force.
        longitudinal_friction_ratio: Semi-axis ratio of the friction ellipse,
            ``mu_x / mu_y`` (tires grip more longitudinally than laterally).
        cg_height: CG height in m for longitudinal load transfer (0: none).
        drag_coefficient: ``0.5 rho c_d A`` in kg/m (0: no drag).
        rolling_resistance: Rolling-resistance coefficient ``c_rr`` (0: none).
        steering_time_constant: Servo time constant in s (0: ideal steering).
        steering_rate_limit: Servo rate limit in rad/s (``inf``: none).
        drive_time_constant: Traction-loop time constant in s (0: ideal drive force).
        max_substep: Longest RK4 substep in s.
    """

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    mu: float = 1.0
    B: float = 11.0
    C: float = 1.5
    E: float = -0.2
    combined_slip: bool = True
    longitudinal_friction_ratio: float = 1.0
    cg_height: float = 0.5
    drag_coefficient: float = 0.4
    rolling_resistance: float = 0.012
    steering_time_constant: float = 0.04
    steering_rate_limit: float = 1.5
    drive_time_constant: float = 0.05
    max_substep: float = 0.01

    # equal within one batch of scenarios (they choose code paths; see torchdrift.params)
    BATCH_UNIFORM: ClassVar[tuple[str, ...]] = (
        "max_substep", "steering_time_constant", "drive_time_constant")

    def __post_init__(self):
        for name in ("mu", "B", "C", "max_substep", "longitudinal_friction_ratio"):
            require_positive(f"ForceActuatedPlantParams.{name}", getattr(self, name))
        if not self.steering_rate_limit > 0:
            raise ParameterError("ForceActuatedPlantParams.steering_rate_limit must be > 0 "
                                 f"(inf: no limit), got {self.steering_rate_limit!r}")
        for name in ("cg_height", "drag_coefficient", "rolling_resistance",
                     "steering_time_constant", "drive_time_constant"):
            require_nonnegative(f"ForceActuatedPlantParams.{name}", getattr(self, name))

    @classmethod
    def ideal(cls, nominal: NominalParams | None = None) -> ForceActuatedPlantParams:
        """Every extra effect off and the nominal tires: the plant equals the nominal model."""
        nominal = nominal or NominalParams()
        return cls(vehicle=nominal.vehicle, mu=nominal.mu, B=nominal.B, C=nominal.C, E=0.0,
                   combined_slip=False, cg_height=0.0, drag_coefficient=0.0,
                   rolling_resistance=0.0, steering_time_constant=0.0,
                   steering_rate_limit=math.inf, drive_time_constant=0.0)


@dataclass(frozen=True)
class WheelDynamicsPlantParams:
    """Parameters of :class:`WheelDynamicsPlant` (CommonRoad STD with the paper's car).

    Attributes:
        vehicle: Mass, geometry, inertia (the paper's car).
        mu: Default friction scale (MF ``lambda_mu``).
        tire: CommonRoad MF 5.2 coefficients.
        cg_height: Sprung-mass CG height ``h_s`` in m.
        wheel_radius: ``R_w`` in m.
        wheel_inertia: ``I_y_w`` in kg m^2.
        brake_split_front: ``T_sb``, share of brake torque on the front axle.
        drive_split_front: ``T_se``, share of drive torque on the front axle (0: RWD).
        steering_min, steering_max: Steering-angle limits in rad.
        steering_rate_min, steering_rate_max: Steering-rate limits in rad/s.
        accel_max: Largest absolute acceleration in m/s^2.
        v_switch: Above this speed in m/s the positive acceleration limit falls as 1/V.
        v_min, v_max: Speed range in m/s outside of which acceleration is cut.
        steering_time_constant: Servo time constant in s turning ``delta_cmd`` into a rate.
        max_substep: Longest RK4 substep in s (the wheel modes have ~2 ms time constants).
    """

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    mu: float = 1.0
    tire: CommonRoadTireParams = field(default_factory=CommonRoadTireParams)
    cg_height: float = 0.5
    wheel_radius: float = 0.344
    wheel_inertia: float = 1.7
    brake_split_front: float = 0.66
    drive_split_front: float = 0.0
    steering_min: float = -1.066
    steering_max: float = 1.066
    steering_rate_min: float = -1.5
    steering_rate_max: float = 1.5
    accel_max: float = 11.5
    v_switch: float = 7.319
    v_min: float = -13.9
    v_max: float = 50.8
    steering_time_constant: float = 0.04
    max_substep: float = 0.001

    BATCH_UNIFORM: ClassVar[tuple[str, ...]] = ("max_substep",)

    def __post_init__(self):
        for name in ("mu", "wheel_radius", "wheel_inertia", "accel_max", "v_switch",
                     "steering_time_constant", "max_substep"):
            require_positive(f"WheelDynamicsPlantParams.{name}", getattr(self, name))


class Plant:
    """Common machinery of the plants: per-scenario friction, RK4 substeps, measurement.

    Subclasses define ``state_dim``, :meth:`derivatives`, :meth:`initial_state`,
    :meth:`measure` and may override :meth:`_after_step` for algebraic actuators.

    Args:
        params: The plant's parameter dataclass.
        mu: Optional per-scenario friction ``[B]`` overriding ``params.mu``.
    """

    state_dim: int

    def __init__(self, params, mu: torch.Tensor | None = None):
        self.params = params
        if mu is not None:
            mu = torch.as_tensor(mu)
            require_positive_tensor("mu", mu)
        self.mu = mu
        self._param_tensors = tensors_of(params)
        self._views: dict = {}

    def _params(self, like: torch.Tensor):
        """The parameters against ``like [B, n]`` (per-scenario fields viewed to fit)."""
        key = (like.ndim, like.dtype, like.device)
        if key not in self._views:
            self._views[key] = params_like(self.params, like)
        return self._views[key]

    def _mu(self, like: torch.Tensor):
        return self._params(like).mu if self.mu is None else self.mu.to(like)

    def derivatives(self, state: torch.Tensor, u_cmd: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _after_step(self, state: torch.Tensor, u_cmd: torch.Tensor) -> torch.Tensor:
        return state

    def step(self, state: torch.Tensor, u_cmd: torch.Tensor, dt: float) -> torch.Tensor:
        """Advance ``state [B, n]`` by ``dt`` seconds under the held command ``u_cmd [B, 2]``
        (the substeps in NumPy where the plant has :meth:`derivatives_numpy` and the
        tensors allow it, :func:`~torchdrift.dynamics.backends.numpy_ready`)."""
        require_last_dim("u_cmd", u_cmd, 2)
        substeps = max(1, math.ceil(dt / self.params.max_substep - 1e-9))
        if self.derivatives_numpy is not None and numpy_ready(state, u_cmd, self.mu,
                                                              *self._param_tensors):
            state = torch.from_numpy(rk4(self.derivatives_numpy, dt, substeps)(
                state.numpy(), u_cmd.numpy()))
        else:
            state = rk4(self.derivatives, dt, substeps)(state, u_cmd)
        return self._after_step(state, u_cmd)

    derivatives_numpy = None
    """``derivatives`` on NumPy arrays, where a plant offers it (the default plant does)."""

    def initial_state(self, x0: torch.Tensor, pose0: torch.Tensor | None = None,
                      u0: torch.Tensor | None = None) -> torch.Tensor:
        raise NotImplementedError

    def measure(self, state: torch.Tensor) -> Measurement:
        raise NotImplementedError


def _initial_inputs(x0, pose0, u0):
    require_drift_state("x0", x0)
    pose0 = x0.new_zeros(x0.shape) if pose0 is None else pose0
    u0 = x0.new_zeros((*x0.shape[:-1], 2)) if u0 is None else u0
    require_last_dim("pose0", pose0, 3)
    require_last_dim("u0", u0, 2)
    return pose0, u0


class ForceActuatedPlant(Plant):
    """The default plant (see the module docstring). State ``[B, 8]``."""

    state_dim = 8

    def __init__(self, params: ForceActuatedPlantParams | None = None,
                 mu: torch.Tensor | None = None):
        super().__init__(params or ForceActuatedPlantParams(), mu)

    def initial_state(self, x0, pose0=None, u0=None):
        """Plant state ``[B, 8]`` from ``x0 [B, 3]``, pose ``[B, 3]`` and actuator state ``u0``."""
        pose0, u0 = _initial_inputs(x0, pose0, u0)
        return torch.cat((pose0, x0, u0), dim=-1)

    def measure(self, state):
        return Measurement(x=state[..., 3:6], pose=state[..., 0:3])

    @staticmethod
    def _actuator(actual, command, time_constant, rate_limit=math.inf):
        """Effective actuator output and its rate for a (rate-limited) first-order lag."""
        if time_constant == 0.0:
            return command, 0.0 * actual
        return actual, ((command - actual) / time_constant).clip(-rate_limit, rate_limit)

    def derivatives(self, state, u_cmd):
        """``d state / dt [B, 8]`` for ``state [B, 8]`` and ``u_cmd [B, 2]``."""
        return self._rates(state, u_cmd, self._params(state), self._mu(state), torch)

    def derivatives_numpy(self, state: np.ndarray, u_cmd: np.ndarray) -> np.ndarray:
        """:meth:`derivatives` on NumPy arrays."""
        key = ("numpy", state.ndim, state.dtype)
        if key not in self._views:
            self._views[key] = params_numpy(self.params, state)
        p = self._views[key]
        # self.mu is read at every call: a friction step replaces it mid-run
        mu = p.mu if self.mu is None else self.mu.numpy().astype(state.dtype).reshape(
            -1, *(1,) * (state.ndim - 2))
        return self._rates(state, u_cmd, p, mu, numpy_math)

    def _rates(self, state, u_cmd, p, mu, xp):
        """:meth:`derivatives` with the parameters ``p`` and friction ``mu`` viewed against
        ``state``, in the namespace ``xp`` (``torch`` or :data:`numpy_math`)."""
        veh = p.vehicle
        psi, V, beta, r = state[..., 2], state[..., 3], state[..., 4], state[..., 5]
        delta, d_delta = self._actuator(state[..., 6], u_cmd[..., 0],
                                        p.steering_time_constant, p.steering_rate_limit)
        F_drive, d_F = self._actuator(state[..., 7], u_cmd[..., 1], p.drive_time_constant)

        F_res = p.drag_coefficient * V**2 + p.rolling_resistance * veh.m * veh.g
        a_x = (F_drive - F_res) / veh.m
        L = veh.wheelbase
        F_zf = veh.m * (veh.g * veh.b - p.cg_height * a_x) / L
        F_zr = veh.m * (veh.g * veh.a + p.cg_height * a_x) / L

        alpha_f, alpha_r = slip_angles(V, beta, r, delta, veh.a, veh.b, xp)
        F_yf = magic_formula_lateral(alpha_f, F_zf, mu, p.B, p.C, E=p.E, xp=xp)
        F_yr = magic_formula_lateral(alpha_r, F_zr, mu, p.B, p.C, E=p.E, xp=xp)
        F_x = F_drive
        if p.combined_slip:
            F_x_max = p.longitudinal_friction_ratio * mu * F_zr
            F_x = xp.minimum(xp.maximum(F_drive, -0.99 * F_x_max), 0.99 * F_x_max)
            F_yr = F_yr * xp.sqrt(1.0 - (F_x / F_x_max) ** 2)

        dV, dbeta, dr = single_track_rates(V, beta, r, delta, F_x, F_yf, F_yr, veh, xp)
        return xp.stack((V * xp.cos(psi + beta), V * xp.sin(psi + beta), r,
                         dV - F_res / veh.m, dbeta, dr, d_delta, d_F), -1)

    def _after_step(self, state, u_cmd):
        """Ideal actuators (zero time constant) follow the command at once."""
        p = self.params
        if p.steering_time_constant == 0.0 or p.drive_time_constant == 0.0:
            state = state.clone()
            if p.steering_time_constant == 0.0:
                state[..., 6] = u_cmd[..., 0]
            if p.drive_time_constant == 0.0:
                state[..., 7] = u_cmd[..., 1]
        return state


def std_derivatives(x: torch.Tensor, u: torch.Tensor, p: WheelDynamicsPlantParams,
                    mu=1.0) -> torch.Tensor:
    """CommonRoad STD right-hand side, written from the model's published equations.

    Args:
        x: ``[B, 9]`` state ``[X, Y, delta, V, psi, r, beta, omega_f, omega_r]``.
        u: ``[B, 2]`` inputs ``[steering rate (rad/s), longitudinal acceleration (m/s^2)]``
            (limited here by the steering and acceleration constraints).
        p: Parameters.
        mu: Friction scale (MF ``lambda_mu``), float or ``[B]``.

    Returns:
        ``dx/dt`` of shape ``[B, 9]``.
    """
    g, veh, tire = p.vehicle.g, p.vehicle, p.tire
    lf, lr, m = veh.a, veh.b, veh.m
    lwb = lf + lr
    v_s, v_b = 0.2, 0.05
    v_min = v_s / 2
    _X, _Y, delta, V, psi, r, beta, om_f, om_r = x.unbind(-1)

    # Steering constraints: stop at the angle limits, clamp the rate.
    steer_rate = u[..., 0]
    at_limit = ((delta <= p.steering_min) & (steer_rate <= 0)) | (
        (delta >= p.steering_max) & (steer_rate >= 0))
    steer_rate = torch.where(at_limit, torch.zeros_like(steer_rate),
                             steer_rate.clamp(p.steering_rate_min, p.steering_rate_max))
    # Acceleration constraints: positive limit falls as 1/V above v_switch.
    acc = u[..., 1]
    pos_limit = torch.where(V > p.v_switch, p.accel_max * p.v_switch / V,
                            p.accel_max * torch.ones_like(V))
    acc_cut = ((V <= p.v_min) & (acc <= 0)) | ((V >= p.v_max) & (acc >= 0))
    acc = torch.where(acc_cut, torch.zeros_like(acc),
                      torch.minimum(torch.maximum(acc, -p.accel_max * torch.ones_like(acc)),
                                    pos_limit))

    moving = V > v_min
    V_safe = torch.where(moving, V, torch.ones_like(V))
    vx, vy = V_safe * torch.cos(beta), V_safe * torch.sin(beta)
    zero = torch.zeros_like(V)
    alpha_f = torch.where(moving, torch.atan((vy + r * lf) / vx) - delta, zero)
    alpha_r = torch.where(moving, torch.atan((vy - r * lr) / vx), zero)

    F_zf = m * (-acc * p.cg_height + g * lr) / lwb
    F_zr = m * (acc * p.cg_height + g * lf) / lwb

    u_wf = (V * torch.cos(beta) * torch.cos(delta)
            + (V * torch.sin(beta) + lf * r) * torch.sin(delta)).clamp(min=0.0)
    u_wr = (V * torch.cos(beta)).clamp(min=0.0)
    s_f = 1 - p.wheel_radius * om_f / u_wf.clamp(min=v_min)
    s_r = 1 - p.wheel_radius * om_r / u_wr.clamp(min=v_min)

    F0_xf = commonroad_longitudinal(s_f, 0.0, F_zf, tire, mu)
    F0_xr = commonroad_longitudinal(s_r, 0.0, F_zr, tire, mu)
    F0_yf, mu_yf = commonroad_lateral(alpha_f, 0.0, F_zf, tire, mu)
    F0_yr, mu_yr = commonroad_lateral(alpha_r, 0.0, F_zr, tire, mu)
    F_xf = commonroad_longitudinal_combined(s_f, alpha_f, F0_xf, tire)
    F_xr = commonroad_longitudinal_combined(s_r, alpha_r, F0_xr, tire)
    F_yf = commonroad_lateral_combined(s_f, alpha_f, 0.0, mu_yf, F_zf, F0_yf, tire)
    F_yr = commonroad_lateral_combined(s_r, alpha_r, 0.0, mu_yr, F_zr, F0_yr, tire)

    T_B = torch.where(acc > 0, zero, m * p.wheel_radius * acc)
    T_E = torch.where(acc > 0, m * p.wheel_radius * acc, zero)

    d_v = (-F_yf * torch.sin(delta - beta) + F_yr * torch.sin(beta) + F_xr * torch.cos(beta)
           + F_xf * torch.cos(delta - beta)) / m
    dd_psi = (F_yf * torch.cos(delta) * lf - F_yr * lr + F_xf * torch.sin(delta) * lf) / veh.I_z
    d_beta = torch.where(moving, -r + (F_yf * torch.cos(delta - beta) + F_yr * torch.cos(beta)
                                       - F_xr * torch.sin(beta)
                                       + F_xf * torch.sin(delta - beta)) / (m * V_safe), zero)
    Rw, Iw = p.wheel_radius, p.wheel_inertia
    d_om_f = torch.where(om_f >= 0, (-Rw * F_xf + p.brake_split_front * T_B
                                     + p.drive_split_front * T_E) / Iw, zero)
    d_om_r = torch.where(om_r >= 0, (-Rw * F_xr + (1 - p.brake_split_front) * T_B
                                     + (1 - p.drive_split_front) * T_E) / Iw, zero)

    # Kinematic single-track model (reference point: CG), blended in at low speed.
    beta_ks = torch.atan(torch.tan(delta) * lr / lwb)
    d_psi_ks = V * torch.cos(beta_ks) * torch.tan(delta) / lwb
    d_beta_ks = (lr * steer_rate) / (lwb * torch.cos(delta) ** 2
                                     * (1 + (torch.tan(delta) ** 2 * lr / lwb) ** 2))
    dd_psi_ks = (acc * torch.cos(beta) * torch.tan(delta)
                 - V * torch.sin(beta) * d_beta_ks * torch.tan(delta)
                 + V * torch.cos(beta) * steer_rate / torch.cos(delta) ** 2) / lwb
    d_om_f_ks = (u_wf / Rw - om_f.clamp(min=0.0)) / 0.02
    d_om_r_ks = (u_wr / Rw - om_r.clamp(min=0.0)) / 0.02

    w_std = 0.5 * (torch.tanh((V - v_s) / v_b) + 1)
    w_ks = 1 - w_std
    return torch.stack((
        V * torch.cos(beta + psi),
        V * torch.sin(beta + psi),
        steer_rate,
        w_std * d_v + w_ks * acc,
        w_std * r + w_ks * d_psi_ks,
        w_std * dd_psi + w_ks * dd_psi_ks,
        w_std * d_beta + w_ks * d_beta_ks,
        w_std * d_om_f + w_ks * d_om_f_ks,
        w_std * d_om_r + w_ks * d_om_r_ks,
    ), dim=-1)


class WheelDynamicsPlant(Plant):
    """The CommonRoad STD wheel-dynamics plant (see the module docstring). State ``[B, 9]``."""

    state_dim = 9

    def __init__(self, params: WheelDynamicsPlantParams | None = None,
                 mu: torch.Tensor | None = None):
        super().__init__(params or WheelDynamicsPlantParams(), mu)

    def initial_state(self, x0, pose0=None, u0=None):
        """Plant state ``[B, 9]`` with free-rolling wheels from ``x0``, pose and steering ``u0``."""
        pose0, u0 = _initial_inputs(x0, pose0, u0)
        V, beta, r = x0.unbind(-1)
        delta = u0[..., 0]
        p = self._params(x0)
        Rw, lf = p.wheel_radius, p.vehicle.a
        u_wf = (V * torch.cos(beta) * torch.cos(delta)
                + (V * torch.sin(beta) + lf * r) * torch.sin(delta))
        u_wr = V * torch.cos(beta)
        return torch.stack((pose0[..., 0], pose0[..., 1], delta, V, pose0[..., 2], r, beta,
                            u_wf / Rw, u_wr / Rw), dim=-1)

    def measure(self, state):
        x = torch.stack((state[..., 3], state[..., 6], state[..., 5]), dim=-1)
        pose = torch.stack((state[..., 0], state[..., 1], state[..., 4]), dim=-1)
        return Measurement(x=x, pose=pose)

    def derivatives(self, state, u_cmd):
        """``d state / dt [B, 9]``: servo rate from ``delta_cmd``, acceleration ``F_xr_cmd / m``."""
        p = self._params(state)
        steer_rate = (u_cmd[..., 0] - state[..., 2]) / p.steering_time_constant
        acc = u_cmd[..., 1] / p.vehicle.m
        return std_derivatives(state, torch.stack((steer_rate, acc), dim=-1), p, self._mu(state))


PLANTS = {"force": (ForceActuatedPlant, ForceActuatedPlantParams),
          "wheel": (WheelDynamicsPlant, WheelDynamicsPlantParams)}


def make_plant(kind: str = "force", params=None, mu: torch.Tensor | None = None,
               vehicle: VehicleParams | None = None) -> Plant:
    """Build a plant by name.

    Args:
        kind: ``"force"`` (default, :class:`ForceActuatedPlant`) or ``"wheel"``
            (:class:`WheelDynamicsPlant`).
        params: That plant's parameter dataclass (its defaults if ``None``).
        mu: Optional per-scenario friction ``[B]``.
        vehicle: Optional vehicle parameters replacing those in ``params``.

    Raises:
        ConfigError: Unknown ``kind``.
    """
    if kind not in PLANTS:
        raise ConfigError(f"unknown plant kind '{kind}' (choose one of {sorted(PLANTS)})")
    cls, params_cls = PLANTS[kind]
    params = params or params_cls()
    if vehicle is not None:
        params = replace(params, vehicle=vehicle)
    return cls(params, mu)
