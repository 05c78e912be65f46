import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import random_drift_states

from torchdrift.dynamics import (
    ForceActuatedPlant,
    ForceActuatedPlantParams,
    NominalModel,
    VehicleParams,
    WheelDynamicsPlant,
    WheelDynamicsPlantParams,
    make_plant,
)
from torchdrift.dynamics.plant import std_derivatives
from torchdrift.errors import ConfigError, ParameterError, StateError
from torchdrift.params import stack_params


def test_ideal_force_plant_reduces_to_the_nominal_model():
    x, u = random_drift_states(64)
    plant = ForceActuatedPlant(ForceActuatedPlantParams.ideal())
    state = plant.initial_state(x, u0=u)
    d = plant.derivatives(state, u)
    torch.testing.assert_close(d[:, 3:6], NominalModel().derivatives(x, u), rtol=0, atol=1e-12)
    # and the kinematics close the loop on the pose
    V, beta, r = x.unbind(-1)
    torch.testing.assert_close(d[:, 0], V * torch.cos(beta))
    torch.testing.assert_close(d[:, 2], r)


def test_ideal_force_plant_step_matches_rk4_of_the_nominal_model():
    x, u = random_drift_states(8)
    plant = ForceActuatedPlant(ForceActuatedPlantParams.ideal())
    nxt = plant.measure(plant.step(plant.initial_state(x, u0=u), u, 0.1)).x
    from torchdrift.dynamics import rk4
    ref = rk4(NominalModel().derivatives, 0.1, 10)(x, u)
    torch.testing.assert_close(nxt, ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("effect", [
    {"combined_slip": True}, {"cg_height": 0.5}, {"drag_coefficient": 0.4},
    {"rolling_resistance": 0.012}, {"E": 0.3}])
def test_each_extra_effect_changes_the_dynamics(effect):
    x, u = random_drift_states(16)
    ideal = ForceActuatedPlantParams.ideal()
    d0 = ForceActuatedPlant(ideal).derivatives(torch.cat((torch.zeros(16, 3), x, u), -1), u)
    d1 = ForceActuatedPlant(replace(ideal, **effect)).derivatives(
        torch.cat((torch.zeros(16, 3), x, u), -1), u)
    assert (d1[:, 3:6] - d0[:, 3:6]).abs().max() > 1e-3


def test_actuator_lags_follow_first_order_with_rate_limit():
    params = replace(ForceActuatedPlantParams.ideal(), steering_time_constant=0.05,
                     steering_rate_limit=1.0, drive_time_constant=0.1)
    plant = ForceActuatedPlant(params)
    x = torch.tensor([[15.0, -0.4, 0.5]])
    state = plant.initial_state(x, u0=torch.tensor([[0.0, 1000.0]]))
    d = plant.derivatives(state, torch.tensor([[-0.3, 2000.0]]))
    assert float(d[0, 6]) == pytest.approx(-1.0)            # (-0.3/0.05) limited to -1 rad/s
    assert float(d[0, 7]) == pytest.approx(1000.0 / 0.1)   # (2000 - 1000) / tau


def test_default_plant_batched_equals_stacked_and_per_scenario_mu():
    x, u = random_drift_states(4)
    mu = torch.tensor([0.9, 1.0, 1.05, 1.1])
    plant = ForceActuatedPlant(mu=mu)
    batched = plant.step(plant.initial_state(x, u0=u), u, 0.1)
    for i in range(4):
        single = ForceActuatedPlant(ForceActuatedPlantParams(mu=float(mu[i])))
        s_i = single.step(single.initial_state(x[i:i + 1], u0=u[i:i + 1]), u[i:i + 1], 0.1)
        torch.testing.assert_close(batched[i:i + 1], s_i, rtol=0, atol=1e-12)


def commonroad_params():
    from vehiclemodels.parameters_vehicle2 import parameters_vehicle2

    ours = WheelDynamicsPlantParams()
    p = parameters_vehicle2()
    p.m, p.a, p.b, p.I_z = ours.vehicle.m, ours.vehicle.a, ours.vehicle.b, ours.vehicle.I_z
    p.h_s, p.R_w, p.I_y_w = ours.cg_height, ours.wheel_radius, ours.wheel_inertia
    p.T_sb, p.T_se = ours.brake_split_front, ours.drive_split_front
    p.steering.v_min, p.steering.v_max = ours.steering_rate_min, ours.steering_rate_max
    p.steering.min, p.steering.max = ours.steering_min, ours.steering_max
    p.longitudinal.a_max, p.longitudinal.v_switch = ours.accel_max, ours.v_switch
    p.longitudinal.v_min, p.longitudinal.v_max = ours.v_min, ours.v_max
    return ours, p


def test_the_default_plant_substeps_run_through_numpy_as_in_torch():
    # Per-scenario cars (mass, servo rate) and frictions, combined slip on and off: the
    # NumPy substeps (CPU, no gradient wanted) equal torch's (a gradient wanted).
    x, u = random_drift_states(2)
    for combined in (True, False):
        params = stack_params([ForceActuatedPlantParams(combined_slip=combined),
                               ForceActuatedPlantParams(vehicle=VehicleParams(m=1400.0),
                                                        steering_rate_limit=0.75,
                                                        combined_slip=combined)])
        plant = ForceActuatedPlant(params, mu=torch.tensor([1.0, 0.85]))
        state = plant.initial_state(x, u0=0.9 * u)
        fast = plant.step(state, u, 0.1)
        slow = plant.step(state.clone().requires_grad_(True), u, 0.1)
        assert slow.requires_grad and not fast.requires_grad
        torch.testing.assert_close(fast, slow.detach(), rtol=1e-13, atol=1e-13)
        plant.mu = 0.9 * plant.mu                  # replaced mid-run, as a friction step does
        stepped = plant.step(state, u, 0.1)
        torch.testing.assert_close(stepped, plant.step(state.clone().requires_grad_(True), u,
                                                       0.1).detach(), rtol=1e-13, atol=1e-13)
        assert (stepped - fast).abs().max() > 1e-4


def test_std_model_matches_commonroad_vehicle_models():
    std_ref = pytest.importorskip("vehiclemodels.vehicle_dynamics_std")
    ours, cr = commonroad_params()
    g = torch.Generator().manual_seed(3)
    n = 300
    lo = torch.tensor([-50, -50, -0.6, 0.0, -3, -1.5, -0.8, 0, 0])
    hi = torch.tensor([50, 50, 0.6, 25, 3, 1.5, 0.8, 80, 80])
    x = lo + (hi - lo) * torch.rand(n, 9, generator=g)
    x[:20, 3] = torch.linspace(0.0, 0.6, 20)  # low speeds: the kinematic blend
    u = (torch.rand(n, 2, generator=g) - 0.5) * torch.tensor([4.0, 30.0])
    got = std_derivatives(x, u, ours).numpy()
    ref = np.array([std_ref.vehicle_dynamics_std(list(map(float, xi)), list(map(float, ui)), cr)
                    for xi, ui in zip(x, u)])
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-9)


def test_wheel_plant_rolls_freely_when_unpowered_and_straight():
    plant = WheelDynamicsPlant()
    x0 = torch.tensor([[15.0, 0.0, 0.0]])
    state = plant.initial_state(x0)
    d = plant.derivatives(state, torch.zeros(1, 2))
    assert abs(float(d[0, 3])) < 0.5   # only the MF offsets p_hx1, p_vx1 act at zero slip
    after = plant.step(state, torch.zeros(1, 2), 0.1)
    meas = plant.measure(after)
    free_rolling = float(meas.x[0, 0]) / plant.params.wheel_radius
    assert float(after[0, 8]) == pytest.approx(free_rolling, rel=1e-2)  # wheel slip stays small
    assert meas.x[0, 0] == pytest.approx(15.0, abs=0.05)
    assert meas.pose[0, 0] == pytest.approx(1.5, abs=0.01)


def test_make_plant_and_bad_inputs():
    assert isinstance(make_plant("wheel"), WheelDynamicsPlant)
    with pytest.raises(ConfigError, match="unknown plant kind 'carsim'"):
        make_plant("carsim")
    with pytest.raises(ParameterError, match="mu"):
        ForceActuatedPlant(mu=torch.tensor([0.0]))
    with pytest.raises(StateError, match="speed"):
        ForceActuatedPlant().initial_state(torch.tensor([[0.0, 0.0, 0.0]]))
    with pytest.raises(ParameterError, match="cg_height"):
        ForceActuatedPlantParams(cg_height=-0.1)


def test_default_plant_differs_from_nominal_near_drift():
    """The GP must have something to learn: a clear one-step mismatch near equilibria."""
    from torchdrift.equilibrium import solve_drift_equilibrium
    eq = solve_drift_equilibrium(1 / torch.tensor([20.0, 30.0, 45.0]), math.radians(-20))
    plant = ForceActuatedPlant()
    s = plant.step(plant.initial_state(eq.x, u0=eq.u), eq.u, 0.1)
    err = (plant.measure(s).x - NominalModel().step(eq.x, eq.u)).norm(dim=-1)
    assert (err > 5e-3).all() and (err < 0.5).all()
