import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import random_drift_states

from torchdrift.dynamics import NominalModel, NominalParams, VehicleParams, euler, rk4
from torchdrift.dynamics.belief import BeliefDynamics, ConstantResidual, belief
from torchdrift.dynamics.path_errors import PathErrorDynamics, PathPreview
from torchdrift.errors import ParameterError, ShapeError, StateError
from torchdrift.params import stack_params


def paper_equations_numpy(x, u, mu=1.0, m=1140.0, a=1.165, b=1.165, Iz=1020.0,
                          B=12.55, C=1.494, g=9.81):
    """Eqs. 13-17 written out independently in numpy, one state at a time."""
    V, beta, r = x
    delta, Fx = u
    Fzf, Fzr = m * g * b / (a + b), m * g * a / (a + b)
    af = math.atan((V * math.sin(beta) + a * r) / (V * math.cos(beta))) - delta
    ar = math.atan((V * math.sin(beta) - b * r) / (V * math.cos(beta)))
    Fyf = -mu * Fzf * math.sin(C * math.atan(B * af))
    Fyr = -mu * Fzr * math.sin(C * math.atan(B * ar))
    dV = (-Fyf * math.sin(delta - beta) + Fyr * math.sin(beta) + Fx * math.cos(beta)) / m
    db = (Fyf * math.cos(delta - beta) + Fyr * math.cos(beta) - Fx * math.sin(beta)) / (m * V) - r
    dr = (a * Fyf * math.cos(delta) - b * Fyr) / Iz
    return np.array([dV, db, dr])


def test_derivatives_match_the_paper_equations():
    x, u = random_drift_states(50)
    model = NominalModel()
    ours = model.derivatives(x, u).numpy()
    ref = np.stack([paper_equations_numpy(xi, ui) for xi, ui in zip(x.numpy(), u.numpy())])
    np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-12)


def test_discrete_model_is_euler_with_paper_sampling_time():
    x, u = random_drift_states(5)
    model = NominalModel()
    assert model.dt == 0.1
    torch.testing.assert_close(model.step(x, u), x + 0.1 * model.derivatives(x, u))
    torch.testing.assert_close(model.step(x, u), euler(model.derivatives, 0.1)(x, u))


def test_autograd_jacobians_match_finite_differences():
    x, u = random_drift_states(4)
    model = NominalModel()
    assert torch.autograd.gradcheck(model.step, (x.requires_grad_(), u.requires_grad_()),
                                    eps=1e-6, atol=1e-5, rtol=1e-4)


def test_batched_equals_stacked_and_any_leading_dims():
    x, u = random_drift_states(12)
    model = NominalModel()
    batched = model.step(x, u)
    stacked = torch.stack([model.step(xi, ui) for xi, ui in zip(x, u)])
    torch.testing.assert_close(batched, stacked, rtol=0, atol=1e-14)
    grid = model.step(x.reshape(3, 4, 3), u.reshape(3, 4, 2))
    torch.testing.assert_close(grid.reshape(12, 3), batched, rtol=0, atol=0)


def test_per_scenario_friction():
    x, u = random_drift_states(3)
    mu = torch.tensor([0.9, 1.0, 1.1])
    per = NominalModel(mu=mu).derivatives(x, u)
    for i in range(3):
        single = NominalModel(NominalParams(mu=float(mu[i]))).derivatives(x[i], u[i])
        torch.testing.assert_close(per[i], single, rtol=1e-13, atol=1e-13)
    ref = paper_equations_numpy(x[2].numpy(), u[2].numpy(), mu=1.1)
    np.testing.assert_allclose(per[2].numpy(), ref, rtol=1e-12)


def test_the_forward_steps_run_through_numpy_on_the_cpu_as_in_torch():
    # The solver's rollouts take the NumPy path (CPU tensors, no gradient wanted); the
    # same steps with a gradient wanted take torch's: both agree to roundoff, per-scenario
    # cars and frictions, a constant residual and the path-error states included.
    x, u = random_drift_states(8)
    x, u = x.reshape(2, 4, 3), u.reshape(2, 4, 2)
    params = stack_params([NominalParams(), NominalParams(vehicle=VehicleParams(m=1400.0))])
    model = NominalModel(params, mu=torch.tensor([[0.9], [1.1]]))
    offset = ConstantResidual(torch.tensor([[0.1, -0.01, 0.02], [0.0, 0.03, -0.01]]))
    preview = PathPreview(torch.tensor([[0.02, 0.05, 0.04], [0.03, 0.01, 0.0]]),
                          torch.tensor([2.0, 3.0]), torch.tensor([0.0, 1.0]),
                          torch.zeros(2, 3))
    path_state = torch.tensor([0.5, 0.1, 2.0]).expand(2, 4, 3)
    cases = [(model, x), (BeliefDynamics(model, offset), belief(x, 0.01 * x.abs())),
             (PathErrorDynamics(BeliefDynamics(model), preview),
              torch.cat((belief(x), path_state), -1))]
    for dynamics, state in cases:
        assert dynamics.numpy_ready(state, u)
        fast = dynamics.step(state, u)
        wanted = state.clone().requires_grad_(True)
        slow = dynamics.step(wanted, u)
        assert slow.requires_grad and not fast.requires_grad    # torch's path kept the graph
        torch.testing.assert_close(fast, slow.detach(), rtol=1e-14, atol=1e-14)
    model.mu = 0.9 * model.mu                       # replaced after the first NumPy step
    torch.testing.assert_close(model.step(x, u), model.step(x.clone().requires_grad_(True),
                                                            u).detach(), rtol=1e-14, atol=1e-14)
    gp_like = BeliefDynamics(model, lambda x, u: (0.1 * x, 0.01 * x.abs()))
    assert not gp_like.numpy_ready(belief(x), u)              # no NumPy mean: torch
    one_car = NominalModel()                                  # torch.func's tensors: torch
    assert not one_car.numpy_ready(x.bfloat16(), u.bfloat16())    # a dtype NumPy lacks
    torch.testing.assert_close(torch.func.vmap(one_car.step)(x[0], u[0]),
                               one_car.step(x[0], u[0]), rtol=1e-14, atol=1e-14)


def test_float32_follows_the_inputs():
    x, u = random_drift_states(6)
    out32 = NominalModel().step(x.float(), u.float())
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), NominalModel().step(x, u), rtol=1e-4, atol=1e-4)


def test_rk4_integrates_a_linear_system_to_fourth_order():
    f = lambda x, u: -x + u  # noqa: E731
    x0, u = torch.tensor([1.0]), torch.tensor([0.0])
    exact = math.exp(-1.0)
    err10 = abs(float(rk4(f, 1.0, 10)(x0, u)) - exact)
    err20 = abs(float(rk4(f, 1.0, 20)(x0, u)) - exact)
    assert 14 < err10 / err20 < 18  # halving h divides the error by ~2^4


@pytest.mark.parametrize("field, value", [("m", -1140.0), ("I_z", 0.0), ("a", float("nan"))])
def test_bad_vehicle_parameters_raise(field, value):
    with pytest.raises(ParameterError, match=field):
        VehicleParams(**{field: value})


def test_bad_friction_raises():
    with pytest.raises(ParameterError, match="mu"):
        NominalParams(mu=0.0)
    with pytest.raises(ParameterError, match="mu"):
        NominalModel(mu=torch.tensor([1.0, -0.5]))


def test_zero_speed_and_bad_shapes_raise_in_checked_step():
    model = NominalModel()
    with pytest.raises(StateError, match="speed"):
        model.checked_step(torch.tensor([[0.0, 0.1, 0.2]]), torch.zeros(1, 2))
    with pytest.raises(StateError, match="NaN"):
        model.checked_step(torch.tensor([[10.0, float("nan"), 0.2]]), torch.zeros(1, 2))
    with pytest.raises(ShapeError, match=r"\[\*B, 2\]"):
        model.checked_step(torch.tensor([[10.0, 0.1, 0.2]]), torch.zeros(1, 3))


def test_the_optional_rear_friction_ellipse_costs_lateral_grip_for_drive_force():
    from torchdrift.dynamics.nominal import nominal_rates, single_track_rates
    from torchdrift.dynamics.tires import simplified_pacejka, slip_angles

    x, u = random_drift_states(50)
    paper, ellipse = NominalParams(), NominalParams(friction_ellipse_ratio=1.0)
    V, beta, r = x.unbind(-1)
    delta, F_xr = u.unbind(-1)
    veh = paper.vehicle
    F_zf, F_zr = veh.static_axle_loads()
    alpha_f, alpha_r = slip_angles(V, beta, r, delta, veh.a, veh.b)
    F_yf = simplified_pacejka(alpha_f, F_zf, 1.0, paper.B, paper.C)
    share = (F_xr / F_zr).abs()
    moderate = share < 0.9                        # away from the smooth floor
    derated = simplified_pacejka(alpha_r, F_zr, 1.0, paper.B, paper.C) * torch.sqrt(
        (1 - share**2).clamp(min=0.01))
    expected = torch.stack(single_track_rates(V, beta, r, delta, F_xr, F_yf, derated, veh), -1)
    got = NominalModel(ellipse).derivatives(x, u)
    torch.testing.assert_close(got[moderate], expected[moderate], rtol=1e-6, atol=1e-6)
    assert not torch.allclose(got, NominalModel(paper).derivatives(x, u))
    assert torch.isfinite(NominalModel(ellipse).derivatives(x, u * 10)).all()   # saturated
    casadi = pytest.importorskip("casadi")
    s = casadi.SX.sym("s", 5)
    fn = casadi.Function("f", [s], [casadi.vertcat(*nominal_rates(*[s[i] for i in range(5)],
                                                                   ellipse, 1.0, xp=casadi))])
    for i in range(5):
        z = torch.cat((x[i], u[i])).tolist()
        torch.testing.assert_close(torch.tensor(fn(z).full()).flatten(), got[i])


def test_the_optional_load_transfer_moves_axle_load_to_the_rear_with_drive_force():
    from torchdrift.dynamics.nominal import single_track_rates
    from torchdrift.dynamics.tires import simplified_pacejka, slip_angles

    x, u = random_drift_states(50)
    loaded = NominalParams(cg_height=0.5, friction_ellipse_ratio=1.0)
    V, beta, r = x.unbind(-1)
    delta, F_xr = u.unbind(-1)
    veh = loaded.vehicle
    shift = 0.5 * F_xr / (veh.a + veh.b)
    F_zf, F_zr = (load + sign * shift for load, sign in zip(veh.static_axle_loads(), (-1, 1)))
    alpha_f, alpha_r = slip_angles(V, beta, r, delta, veh.a, veh.b)
    F_yf = simplified_pacejka(alpha_f, F_zf, 1.0, loaded.B, loaded.C)
    share = (F_xr / F_zr).abs()
    moderate = share < 0.9                        # away from the ellipse's smooth floor
    F_yr = simplified_pacejka(alpha_r, F_zr, 1.0, loaded.B, loaded.C) * torch.sqrt(
        (1 - share**2).clamp(min=0.01))
    expected = torch.stack(single_track_rates(V, beta, r, delta, F_xr, F_yf, F_yr, veh), -1)
    got = NominalModel(loaded).derivatives(x, u)
    torch.testing.assert_close(got[moderate], expected[moderate], rtol=1e-6, atol=1e-6)
    coasting = torch.stack((u[:, 0], torch.zeros(50)), -1)          # no drive force: static
    torch.testing.assert_close(NominalModel(loaded).derivatives(x, coasting),
                               NominalModel(replace(loaded, cg_height=None)).derivatives(
                                   x, coasting), rtol=0, atol=1e-12)
    with pytest.raises(ParameterError, match="cg_height"):
        NominalParams(cg_height=-0.1)


@pytest.mark.parametrize("options", [{}, {"friction_ellipse_ratio": 1.2},
                                     {"friction_ellipse_ratio": 1.2, "cg_height": 0.5}],
                         ids=["paper", "friction_ellipse", "load_transfer"])
@pytest.mark.parametrize("path", ["compiled", "numpy", "torch"])
def test_closed_form_derivatives_match_autograd(options, path):
    # The jets (forward mode through the model's own code: compiled scalar jets, NumPy's
    # and torch's array jets) against reverse-mode autograd, for two cars stacked in one
    # batch; the rear tire's friction ellipse near its floor in one point.
    from torchdrift.dynamics import compiled
    from torchdrift.dynamics.backends import numpy_math
    from torchdrift.dynamics.nominal import _step_jets
    from torchdrift.params import stack_params

    cars = [NominalParams(**options),
            NominalParams(mu=0.8, vehicle=VehicleParams(m=1400.0, I_z=1300.0), **options)]
    model = NominalModel(stack_params(cars))
    x, u = random_drift_states(6)
    x, u = x.double().reshape(2, 3, 3), u.double().reshape(2, 3, 2)
    u[1, 2, 1] = 0.99 * 1.2 * 0.8 * 9.81 * 1400.0 / 2           # F_xr at the ellipse's edge
    fast = compiled.step_derivatives(model, x, u, True)
    assert fast is not None
    assert compiled.step_derivatives(model, x.float(), u.float(), True) is None
    if path == "compiled":
        value, jac, hess = fast
        torch.testing.assert_close(compiled.step_derivatives(model, x, u, False)[1], jac,
                                   rtol=0, atol=0)
    elif path == "numpy":
        params, mu = model._numpy_arguments(x.numpy())
        value, jac, hess = (torch.from_numpy(a) for a in _step_jets(
            x.numpy(), u.numpy(), params, mu, model.dt, True, numpy_math, np.eye(3, 5)))
    else:
        with torch.enable_grad():
            value, jac, hess = (t.detach() for t in model.step_derivatives(
                x.clone().requires_grad_(True), u, second_order=True))
    torch.testing.assert_close(value, model.step(x, u), rtol=0, atol=1e-12)
    for b, car in enumerate(cars):
        f = lambda z, car=car: NominalModel(car).step(z[:3], z[3:])  # noqa: E731
        for p in range(3):
            z0 = torch.cat((x[b, p], u[b, p]))
            torch.testing.assert_close(jac[b, p], torch.autograd.functional.jacobian(f, z0),
                                       rtol=1e-10, atol=1e-12)
            for o in range(3):
                ref = torch.autograd.functional.hessian(lambda z, o=o, f=f: f(z)[o], z0)
                torch.testing.assert_close(hess[b, p, o], ref, rtol=1e-9, atol=1e-12)
