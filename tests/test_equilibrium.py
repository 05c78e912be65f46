import math

import pytest
import torch

from torchdrift.dynamics import NominalModel
from torchdrift.equilibrium import solve_drift_equilibrium, solve_drift_equilibrium_at_speed
from torchdrift.errors import ParameterError, ShapeError, StateError

DELTA = math.radians(-20.0)


def test_paper_equilibrium_at_20_m():
    res = solve_drift_equilibrium(torch.tensor([1 / 20.0]), DELTA)
    assert bool(res.converged[0])
    V, beta, r = res.x[0].tolist()
    assert V == pytest.approx(13.7, abs=0.05)
    assert beta == pytest.approx(-0.478, abs=1e-3)
    assert r == pytest.approx(0.686, abs=1e-3)
    assert float(res.u[0, 1]) == pytest.approx(3200, abs=50)
    assert V / r == pytest.approx(20.0, rel=1e-12)


def test_equilibrium_is_a_fixed_point_of_the_nominal_model():
    R = torch.linspace(20, 45, 6)
    res = solve_drift_equilibrium(1 / R, DELTA)
    assert res.converged.all()
    torch.testing.assert_close(NominalModel().step(res.x, res.u), res.x, rtol=0, atol=1e-9)


def test_batched_equals_stacked():
    k = 1 / torch.tensor([20.0, 27.0, 45.0])
    batched = solve_drift_equilibrium(k, DELTA)
    for i in range(3):
        single = solve_drift_equilibrium(k[i:i + 1], DELTA)
        torch.testing.assert_close(batched.x[i], single.x[0], rtol=0, atol=1e-8)
        torch.testing.assert_close(batched.u[i], single.u[0], rtol=0, atol=1e-6)


def test_residual_aware_equilibrium():
    """x = f_n(x, u) + g(x, u) with a known differentiable g."""
    def g(x, u):
        return torch.stack((0.01 * torch.ones_like(x[..., 0]), 0.004 * x[..., 1],
                            -0.002 * x[..., 0] / 10), -1)

    k = 1 / torch.tensor([25.0, 35.0])
    res = solve_drift_equilibrium(k, DELTA, residual=lambda x, u: (g(x, u), torch.zeros_like(x)))
    nominal = solve_drift_equilibrium(k, DELTA)
    assert res.converged.all()
    torch.testing.assert_close(NominalModel().step(res.x, res.u) + g(res.x, res.u), res.x,
                               rtol=0, atol=1e-9)
    assert (res.x - nominal.x).abs().max() > 1e-3


def test_no_equilibrium_is_flagged_with_the_reason():
    res = solve_drift_equilibrium(torch.tensor([0.0, 1.0, 1 / 30.0]), DELTA)
    assert res.converged.tolist() == [False, False, True]
    assert "straight line" in res.reason[0] and "cannot hold" in res.reason[1]
    assert res.reason[2] == ""
    wrong_sign = solve_drift_equilibrium(torch.tensor([1 / 30.0]), -DELTA)
    assert not wrong_sign.converged[0] and "counter-steers" in wrong_sign.reason[0]


def test_a_row_without_equilibrium_stops_where_its_newton_stalls():
    # A curvature the tires cannot hold has a local minimum of the residual norm that is no
    # root: its damped Newton stops there (not at the iteration limit, which would hold
    # the whole batch), and the other rows are what they are alone.
    k = torch.tensor([1.0, 1 / 30.0], dtype=torch.float64)
    both = solve_drift_equilibrium(k, DELTA, max_iterations=50)
    alone = solve_drift_equilibrium(k[1:], DELTA)
    assert both.converged.tolist() == [False, True]
    assert both.iterations < 10
    assert torch.equal(both.x[1:], alone.x) and torch.equal(both.u[1:], alone.u)


def test_bad_inputs_raise_named_errors():
    k = torch.tensor([0.05, 0.04])
    with pytest.raises(ParameterError, match="finite"):
        solve_drift_equilibrium(torch.tensor([float("nan")]), DELTA)
    with pytest.raises(ShapeError, match="steering"):
        solve_drift_equilibrium(k, torch.tensor([DELTA] * 3))
    with pytest.raises(ShapeError, match="initial_guess"):
        solve_drift_equilibrium(k, DELTA, initial_guess=torch.zeros(3, 3))
    with pytest.raises(StateError, match="initial_guess"):
        solve_drift_equilibrium(k, DELTA, initial_guess=torch.full((2, 3), float("nan")))


def test_float32():
    res = solve_drift_equilibrium(torch.tensor([1 / 20.0], dtype=torch.float32), DELTA)
    assert res.x.dtype == torch.float32 and bool(res.converged[0])
    assert float(res.x[0, 0]) == pytest.approx(13.715, abs=5e-3)


def _unknowns_at_speed(res):
    """``(delta, beta, F_xr) [B, 3]`` of a result: the at-speed solver's unknowns."""
    return torch.stack((res.u[:, 0], res.x[:, 1], res.u[:, 1]), -1)


def test_equilibrium_at_the_steering_fixed_speed_gives_back_its_steering():
    k = 1 / torch.tensor([20.0, 30.0, 45.0])
    fixed = solve_drift_equilibrium(k, DELTA)
    at_speed = solve_drift_equilibrium_at_speed(k, fixed.x[:, 0])
    assert at_speed.converged.all()
    torch.testing.assert_close(at_speed.u[:, 0], torch.full((3,), DELTA), rtol=0, atol=1e-8)
    torch.testing.assert_close(at_speed.x, fixed.x, rtol=0, atol=1e-8)


def test_a_faster_drift_on_the_same_arc_counter_steers_more_and_slower_is_no_drift():
    k = 1 / torch.tensor([20.0, 30.0])
    fixed = solve_drift_equilibrium(k, DELTA)
    residual = lambda x, u: (torch.stack((0.01 + 0 * x[..., 0], 0.004 * x[..., 1],  # noqa: E731
                                          -0.0002 * x[..., 0]), -1), torch.zeros_like(x))
    for g in (None, residual):
        faster = solve_drift_equilibrium_at_speed(k, fixed.x[:, 0] + 0.5, residual=g,
                                                  initial_guess=_unknowns_at_speed(fixed))
        assert faster.converged.all()
        step = NominalModel().step(faster.x, faster.u)
        if g is not None:
            step = step + g(faster.x, faster.u)[0]
        torch.testing.assert_close(step, faster.x, rtol=0, atol=1e-9)
        torch.testing.assert_close(faster.x[:, 2], faster.x[:, 0] * k)
    plain = solve_drift_equilibrium_at_speed(k, fixed.x[:, 0] + 0.5,
                                             initial_guess=_unknowns_at_speed(fixed))
    assert (plain.u[:, 0] < DELTA - 0.02).all() and (plain.x[:, 1] < fixed.x[:, 1]).all()
    # 2 m/s below the family's lowest speed there is only grip cornering: no drift
    slower = solve_drift_equilibrium_at_speed(k, fixed.x[:, 0] - 2.0,
                                              initial_guess=_unknowns_at_speed(fixed))
    assert not slower.converged.any()
    assert all("counter-steers" in r or "cannot hold" in r for r in slower.reason)


def test_bad_speeds_raise_named_errors():
    k = torch.tensor([0.05, 0.04])
    with pytest.raises(ParameterError, match="speed"):
        solve_drift_equilibrium_at_speed(k, torch.tensor([10.0, 0.0]))
    with pytest.raises(ParameterError, match="finite"):
        solve_drift_equilibrium_at_speed(k, float("inf"))
    with pytest.raises(ShapeError, match="speed"):
        solve_drift_equilibrium_at_speed(k, torch.ones(3))
    with pytest.raises(ShapeError, match="delta, beta, F_xr"):
        solve_drift_equilibrium_at_speed(k, 12.0, initial_guess=torch.zeros(3, 3))


def _three_scenario_gp(k: torch.Tensor, guarded: bool = False):
    from torchdrift.gp import GPTrainer, TrainerSettings
    from torchdrift.sim.synthetic import lqr_lap

    lap = lqr_lap(1 / k, steps=60, seed=3)
    trainer = GPTrainer(len(k), TrainerSettings(capacity=15, iterations=20, restarts=0))
    trainer.update(lap.x, lap.u, lap.x_next, lap.valid)
    gp = trainer.posterior()
    return gp.guarded() if guarded else gp


def _torch_newton(monkeypatch):
    """Newton's loop in torch (the path of float32, GPUs, residuals without a compiled
    table), not the compiled kernel."""
    from torchdrift.equilibrium import _FixedPoint

    monkeypatch.setattr(_FixedPoint, "compiled_newton", lambda self, z, tol, it: None)


def test_compiled_and_closed_form_newton_find_the_equilibria_autograd_finds_with_a_gp(
        monkeypatch):
    # The compiled kernel (the default on float64 CPU tensors), the torch loop with the GP
    # posterior's own Jacobians and the nominal model's jets, and autograd through the same
    # GP (a residual that offers no Jacobians): the same Newton iterates, for the
    # steering-fixed and the speed-fixed fixed points.
    k = 1 / torch.tensor([22.0, 30.0, 40.0])
    gp = _three_scenario_gp(k)
    opaque = lambda x, u: gp(x, u)  # noqa: E731  (no jacobians: autograd)
    speed = solve_drift_equilibrium(k, DELTA, residual=gp).x[:, 0] + 0.5     # a faster drift
    fixed_points = ((solve_drift_equilibrium, DELTA), (solve_drift_equilibrium_at_speed, speed))
    compiled = [solve(k, fixed, residual=gp) for solve, fixed in fixed_points]
    _torch_newton(monkeypatch)
    for (solve, fixed), fast in zip(fixed_points, compiled):
        closed, reference = (solve(k, fixed, residual=g) for g in (gp, opaque))
        for result in (fast, closed):
            assert result.converged.all() and result.iterations == reference.iterations
            torch.testing.assert_close(result.x, reference.x, rtol=0, atol=1e-10)
            torch.testing.assert_close(result.u, reference.u, rtol=0, atol=1e-7)
        assert (closed.x - solve(k, fixed).x).abs().max() > 1e-4         # the GP moved it


def test_compiled_newton_equals_the_torch_loop_per_row(monkeypatch):
    """Rows of other cars and frictions, a guarded GP on some rows only, blended in by
    per-row weights, the closed loop's per-stage layout of ``[B*S]`` rows, and rows with
    no equilibrium: the compiled kernel gives the torch loop's equilibria, flags and
    iteration count."""
    from torchdrift.dynamics import NominalParams, VehicleParams
    from torchdrift.params import select_params, stack_params
    from torchdrift.sim.closed_loop import MaskedResidual, _PerStage

    B, S = 3, 2
    k_scenario = 1 / torch.tensor([22.0, 30.0, 40.0])
    gp = _three_scenario_gp(k_scenario, guarded=True)
    residual = _PerStage(MaskedResidual(gp, torch.tensor([True, False, True]),
                                        weight=torch.tensor([0.6, 1.0, 1.0])), B, S)
    per_row = torch.arange(B).repeat_interleave(S)
    k = torch.tensor([1 / 22.0, 1 / 25.0, 1 / 30.0, 1.0, 1 / 40.0, -1 / 35.0])
    params = select_params(stack_params([NominalParams(vehicle=VehicleParams(m=m))
                                         for m in (1140.0, 1300.0, 1500.0)]), per_row)
    mu = torch.tensor([1.0, 0.9, 0.8])[per_row]
    steering = torch.full((B * S,), DELTA) * torch.sign(k)
    speed = solve_drift_equilibrium(k, steering, params, mu=mu).x[:, 0].nan_to_num(12.0) + 0.5
    for solve, fixed in ((solve_drift_equilibrium, steering),
                         (solve_drift_equilibrium_at_speed, speed.clamp(5.0, 30.0))):
        for g in (None, residual):
            fast = solve(k, fixed, params, residual=g, mu=mu)
            with monkeypatch.context() as patch:
                _torch_newton(patch)
                reference = solve(k, fixed, params, residual=g, mu=mu)
            assert fast.converged.tolist() == reference.converged.tolist()
            assert fast.iterations == reference.iterations
            ok = reference.converged
            assert ok.sum() >= 3 and not ok.all()       # some rows without an equilibrium
            torch.testing.assert_close(fast.x[ok], reference.x[ok], rtol=0, atol=1e-10)
            torch.testing.assert_close(fast.u[ok], reference.u[ok], rtol=0, atol=1e-7)


def test_newton_step_is_the_same_whatever_memory_it_is_given():
    """The step is the least-squares solution, bit for bit the same on every call: with
    torch's default CPU driver ``gelsy`` about one call in four after a freed integer
    tensor gave other last bits (runs of one scenario then differed between processes)."""
    from torchdrift.equilibrium import _least_squares_step

    g = torch.Generator().manual_seed(0)
    J = torch.randn(2, 3, 3, generator=g, dtype=torch.float64)
    F = torch.randn(2, 3, generator=g, dtype=torch.float64)
    first = _least_squares_step(J, F)
    torch.testing.assert_close(J @ first[..., None], -F[..., None], rtol=0, atol=1e-12)
    for i in range(200):
        torch.full((6,), i % 3 + 1, dtype=torch.int64)     # freed at once: memory not zero
        assert torch.equal(_least_squares_step(J, F), first), f"call {i}"
    singular = J.clone()
    singular[:, 2] = singular[:, 0]                     # rank 2: the minimum-norm step
    expected = torch.linalg.pinv(singular) @ -F[..., None]
    torch.testing.assert_close(_least_squares_step(singular, F), expected[..., 0])
