import dataclasses
import math

import pytest
import torch
from conftest import random_drift_states, small_config

from torchdrift.control.friction import FrictionEstimator, FrictionEstimatorSettings
from torchdrift.dynamics import NominalModel, NominalParams
from torchdrift.dynamics.belief import BeliefDynamics, belief
from torchdrift.dynamics.integrators import rollout
from torchdrift.errors import ConfigError, ShapeError
from torchdrift.params import select_params, stack_params
from torchdrift.sim.closed_loop import ClosedLoop
from torchdrift.sim.report import write_figures


def _transitions(mu: torch.Tensor, steps: int, seed: int = 0, params=None):
    """``steps`` transitions ``[steps, B, *]`` of the nominal model (``params``) with
    friction ``mu [B]`` from random drift states and inputs."""
    B = mu.shape[0]
    x, u = random_drift_states(steps * B, torch.Generator().manual_seed(seed))
    x, u = x.reshape(steps, B, 3), u.reshape(steps, B, 2)
    return x, u, NominalModel(params or NominalParams(), mu=mu.expand(steps, B)).step(x, u)


def test_the_estimate_finds_the_models_friction_and_inactive_rows_keep_theirs():
    truth = torch.tensor([0.8, 1.2, 0.8], dtype=torch.float64)
    est = FrictionEstimator(FrictionEstimatorSettings(enabled=True, bounds=(0.3, 2.0)),
                            torch.ones(3, dtype=torch.float64))
    model = NominalModel()
    active = torch.tensor([True, True, False])
    for x, u, x_next in zip(*_transitions(truth, 100)):
        est.update(model, x, u, x_next, active=active)
    torch.testing.assert_close(est.mu[:2], truth[:2], rtol=0, atol=1e-3)
    assert est.mu[2] == 1.0 and est.variance[2] == 0.5 ** 2      # never updated
    assert (est.variance[:2] < 0.5 ** 2 / 100).all()            # the data count
    with pytest.raises(ShapeError, match="x, u, x_next"):
        est.update(model, x[:2], u, x_next)


def test_the_dead_band_keeps_the_nominal_friction_near_it_and_follows_below():
    # The controller's friction (the tensor a shared model reads) is the estimate plus the
    # band, at most the upper bound: a road 5 % slipperier leaves the model at nominal, one
    # 30 % slipperier gives the estimate + 0.1; the filter's own estimate is unchanged.
    truth = torch.tensor([0.95, 0.7], dtype=torch.float64)
    mu0 = torch.ones(2, dtype=torch.float64)
    plain = FrictionEstimator(FrictionEstimatorSettings(enabled=True), mu0)
    banded = FrictionEstimator(FrictionEstimatorSettings(enabled=True, dead_band=0.1), mu0)
    shared = banded.share_with(NominalModel())
    for x, u, x_next in zip(*_transitions(truth, 60)):
        plain.update(NominalModel(), x, u, x_next)
        banded.update(NominalModel(), x, u, x_next)
    torch.testing.assert_close(banded.mu, plain.mu, rtol=0, atol=0)
    torch.testing.assert_close(plain.applied, plain.mu, rtol=0, atol=0)
    torch.testing.assert_close(banded.mu, truth, rtol=0, atol=1e-3)
    assert banded.applied[0] == 1.0
    torch.testing.assert_close(banded.applied[1], banded.mu[1] + 0.1, rtol=0, atol=1e-15)
    assert shared.params.mu.data_ptr() == banded.applied.data_ptr()
    with pytest.raises(ConfigError, match="dead_band"):
        FrictionEstimatorSettings(dead_band=-0.1)


def test_a_relative_band_runs_a_fraction_of_the_estimate_above_it():
    # relative_band: the band is dead_band times the estimate, so a slippery road's
    # controller friction sits 10 % above its estimate (0.77 for 0.7, not 0.8); near mu0
    # it keeps mu0 as the absolute band does, and the filter's estimate is the same.
    truth = torch.tensor([0.95, 0.7], dtype=torch.float64)
    mu0 = torch.ones(2, dtype=torch.float64)
    absolute = FrictionEstimator(FrictionEstimatorSettings(enabled=True, dead_band=0.1), mu0)
    relative = FrictionEstimator(FrictionEstimatorSettings(enabled=True, dead_band=0.1,
                                                           relative_band=True), mu0)
    for x, u, x_next in zip(*_transitions(truth, 60)):
        absolute.update(NominalModel(), x, u, x_next)
        relative.update(NominalModel(), x, u, x_next)
    torch.testing.assert_close(relative.mu, absolute.mu, rtol=0, atol=0)
    assert relative.applied[0] == 1.0
    torch.testing.assert_close(relative.applied[1], 1.1 * relative.mu[1], rtol=0, atol=1e-15)
    assert relative.applied[1] < absolute.applied[1] - 0.02


def test_above_the_nominal_friction_the_controller_takes_the_estimate_itself():
    # With an upper bound above the nominal friction, a grippier road's estimate is the
    # controller's friction (no band added above mu0); below mu0 the band acts as before;
    # with band_above_nominal the band is added there too.
    truth = torch.tensor([1.2, 0.95, 0.7], dtype=torch.float64)
    est = FrictionEstimator(FrictionEstimatorSettings(enabled=True, dead_band=0.1,
                                                      bounds=(0.3, 1.3)),
                            torch.ones(3, dtype=torch.float64))
    for x, u, x_next in zip(*_transitions(truth, 60)):
        est.update(NominalModel(), x, u, x_next)
    torch.testing.assert_close(est.mu, truth, rtol=0, atol=1e-3)
    torch.testing.assert_close(est.applied, torch.stack((est.mu[0], torch.tensor(1.0,
                               dtype=torch.float64), est.mu[2] + 0.1)), rtol=0, atol=1e-15)
    # band_above_nominal: the band everywhere, up to the upper bound (1.3 for 1.2 + 0.1)
    banded = FrictionEstimator(dataclasses.replace(est.settings, band_above_nominal=True),
                               torch.ones(3, dtype=torch.float64))
    for x, u, x_next in zip(*_transitions(truth, 60)):
        banded.update(NominalModel(), x, u, x_next)
    assert torch.equal(banded.mu, est.mu)
    torch.testing.assert_close(banded.applied, (est.mu + 0.1).clamp(max=1.3), rtol=0,
                               atol=1e-15)
    assert abs(banded.applied[0] - 1.3) < 2e-3 and banded.applied[1] > 1.04


def test_the_estimators_own_rear_ellipse_reads_a_coupled_cars_friction():
    # A car whose rear tire loses lateral grip to the drive force: the uncoupled model
    # reads that as a lower friction; with the same ellipse in the estimator's model the
    # friction is found; coupled=False (a learned residual carries the coupling) is the
    # uncoupled estimate again.
    truth = torch.tensor([0.8, 1.0], dtype=torch.float64)
    data = _transitions(truth, 100, params=NominalParams(friction_ellipse_ratio=1.5))

    def estimate(ratio, coupled=True):
        est = FrictionEstimator(FrictionEstimatorSettings(
            enabled=True, bounds=(0.3, 2.0), rear_ellipse_ratio=ratio), torch.ones(2).double())
        for x, u, x_next in zip(*data):
            est.update(NominalModel(), x, u, x_next, coupled=coupled)
        return est.mu

    torch.testing.assert_close(estimate(1.5), truth, rtol=0, atol=1e-3)
    uncoupled = estimate(None)
    assert ((truth - uncoupled) > 0.02).all()                   # biased low
    torch.testing.assert_close(estimate(1.5, coupled=False), uncoupled, rtol=0, atol=0)


def test_the_mass_estimate_finds_a_heavier_cars_mass_and_its_friction_beside_it():
    # Transitions of cars of 1450 and 900 kg (the model's 1140) at mu 0.8 and 1.0, a rear
    # friction circle with load transfer: over 300 steps the two-state filter finds the
    # mass to 1 % and the friction to 0.005, the model shared with the controller reads
    # the estimate, the filter's mass stays in its bounds, and without estimate_mass it
    # has none.
    truth_mu = torch.tensor([0.8, 1.0], dtype=torch.float64)
    truth_m = torch.tensor([1450.0, 900.0], dtype=torch.float64)
    car = NominalParams(friction_ellipse_ratio=1.0, cg_height=0.5)
    heavier = stack_params([dataclasses.replace(car, vehicle=dataclasses.replace(
        car.vehicle, m=float(m))) for m in truth_m])
    x, u = (t.reshape(300, 2, -1) for t in random_drift_states(600, torch.Generator()
                                                                .manual_seed(0)))
    truth = NominalModel(heavier, mu=truth_mu)
    x_next = torch.stack([truth.step(xk, uk) for xk, uk in zip(x, u)])
    settings = FrictionEstimatorSettings(enabled=True, bounds=(0.3, 2.0), estimate_mass=True)
    m0 = torch.full((2,), car.vehicle.m, dtype=torch.float64)
    est = FrictionEstimator(settings, torch.ones(2, dtype=torch.float64), m0)
    shared = est.share_with(NominalModel(car))
    for xk, uk, xn in zip(x, u, x_next):
        est.update(shared, xk, uk, xn)
    torch.testing.assert_close(est.mu, truth_mu, rtol=0, atol=5e-3)
    torch.testing.assert_close(est.mass, truth_m, rtol=1e-2, atol=0)
    assert shared.params.vehicle.m.data_ptr() == est.mass.data_ptr()
    assert est.variance.shape == (2,) and (est.variance < 0.5 ** 2 / 100).all()
    bounded = FrictionEstimator(dataclasses.replace(settings, mass_bounds=(0.9, 1.1)),
                                torch.ones(2, dtype=torch.float64), m0)
    for xk, uk, xn in zip(x[:20], u[:20], x_next[:20]):
        bounded.update(NominalModel(car), xk, uk, xn)
    assert (bounded.mass <= 1.1 * m0 + 1e-9).all() and (bounded.mass >= 0.9 * m0 - 1e-9).all()
    plain = FrictionEstimator(FrictionEstimatorSettings(enabled=True), m0 / m0)
    assert plain.mass is None and plain.model_mass is None
    # mass_band: the models read the estimate 0.1 m0 (114 kg) closer to m0, the filter's
    # own estimate the same; a car within the band reads m0 itself
    banded = FrictionEstimator(dataclasses.replace(settings, mass_band=0.1),
                               torch.ones(2, dtype=torch.float64), m0)
    near = FrictionEstimator(dataclasses.replace(settings, mass_band=0.3),
                             torch.ones(2, dtype=torch.float64), m0)
    shared_banded = banded.share_with(NominalModel(car))
    for xk, uk, xn in zip(x, u, x_next):
        banded.update(shared, xk, uk, xn)
        near.update(shared, xk, uk, xn)
    assert torch.equal(banded.mass, est.mass) and est.model_mass is est.mass
    torch.testing.assert_close(banded.model_mass, est.mass - torch.sign(est.mass - m0) * 114.0,
                               rtol=0, atol=1e-9)
    assert (near.model_mass == 1140.0).all() and (near.mass != 1140.0).all()  # within 342 kg
    assert shared_banded.params.vehicle.m.data_ptr() == banded.model_mass.data_ptr()
    with pytest.raises(ConfigError, match="mass_band"):
        FrictionEstimatorSettings(mass_band=-0.1)
    with pytest.raises(ShapeError, match="m0"):
        FrictionEstimator(settings, torch.ones(2, dtype=torch.float64))
    with pytest.raises(ConfigError, match="mass_bounds"):
        FrictionEstimatorSettings(mass_bounds=(1.2, 0.8))


def test_a_held_controller_friction_follows_the_estimates_falls_only():
    # hold(): from the controller's friction at the hold, it falls as far as the estimate
    # falls below its highest value since (a road 0.2 slipperier: 0.2 lower) and stays
    # where the road gets grippier; rows not held follow as before, and rows not
    # mass_active keep their mass.
    car = NominalParams(friction_ellipse_ratio=1.0, cg_height=0.5)
    mu0 = torch.ones(3, dtype=torch.float64)
    m0 = torch.full((3,), car.vehicle.m, dtype=torch.float64)
    est = FrictionEstimator(FrictionEstimatorSettings(enabled=True, bounds=(0.3, 2.0),
                                                      estimate_mass=True, dead_band=0.1),
                            mu0, m0)
    model = NominalModel(car)
    for x, u, x_next in zip(*_transitions(torch.full((3,), 0.9, dtype=torch.float64), 100,
                                          params=car)):
        est.update(model, x, u, x_next)
    held = torch.tensor([True, True, False])
    est.hold(held)
    assert torch.isnan(est.peak[2]) and (est.applied == 1.0).all()     # the dead band
    at_hold, mass_at_hold = est.mu.clone(), est.mass.clone()
    road = torch.tensor([0.7, 1.1, 1.1], dtype=torch.float64)          # down, up, up
    for x, u, x_next in zip(*_transitions(road, 200, seed=1, params=car)):
        est.update(model, x, u, x_next, mass_active=~held)
        est.hold(held)                                     # again: the first hold stays
    torch.testing.assert_close(est.mu, road, rtol=0, atol=5e-3)       # the filter runs
    torch.testing.assert_close(est.peak[:2], torch.stack((at_hold[0], est.mu[1])),
                               rtol=0, atol=1e-2)
    torch.testing.assert_close(est.applied[0], 1.0 - (est.peak[0] - est.mu[0]), rtol=0,
                               atol=1e-12)
    assert 0.77 < est.applied[0] < 0.83 and est.applied[1] == 1.0
    assert est.applied[2] == est.mu[2]                     # above mu0: the estimate
    assert (est.mass[:2] == mass_at_hold[:2]).all() and est.mass[2] != mass_at_hold[2]
    with pytest.raises(ConfigError, match="adapt_with_gp"):
        FrictionEstimatorSettings(follow_drop_with_gp=True)


def test_a_gp_that_replaces_the_band_learns_the_estimates_model_and_holds_the_estimate():
    # gp_replaces_band: before the hold a GP's targets come from the model at the estimate
    # (learned) while the controller keeps the band; a held row's controller is the
    # estimate, then follows its falls; a row not held keeps the band. Without the option
    # the GP's model reads the controller's friction tensor itself.
    settings = FrictionEstimatorSettings(enabled=True, dead_band=0.1, adapt_with_gp=True,
                                         follow_drop_with_gp=True, gp_replaces_band=True)
    est = FrictionEstimator(settings, torch.ones(2, dtype=torch.float64))
    learner = NominalModel(est.shared_params(NominalParams(), learned=True))
    model = NominalModel()

    def drive(road, seed):
        for x, u, x_next in zip(*_transitions(torch.full((2,), road, dtype=torch.float64),
                                              100, seed=seed)):
            est.update(model, x, u, x_next)
            est.hold(torch.tensor([held, False]))

    held = False
    drive(0.8, 0)
    torch.testing.assert_close(est.mu, torch.full((2,), 0.8, dtype=torch.float64), rtol=0,
                               atol=1e-3)
    torch.testing.assert_close(est.applied, est.mu + 0.1, rtol=0, atol=1e-15)   # the band
    assert (learner.params.mu == est.mu).all()              # the GP: the estimate's model
    held = True
    est.hold(torch.tensor([True, False]))
    assert est.applied[0] == est.mu[0] == est.learned[0]    # held: the estimate itself
    drive(0.7, 1)                                            # then a fall of 0.1
    torch.testing.assert_close(est.applied[0], est.mu[0], rtol=0, atol=1e-12)  # no band
    assert abs(est.applied[0] - 0.7) < 1e-2 and est.learned[0] == est.applied[0]
    torch.testing.assert_close(est.applied[1], est.mu[1] + 0.1, rtol=0, atol=1e-15)
    assert est.learned[1] == est.mu[1]
    plain = FrictionEstimator(dataclasses.replace(settings, gp_replaces_band=False),
                              torch.ones(2, dtype=torch.float64))
    assert torch.equal(plain.learned, plain.applied)     # without a reserve
    with pytest.raises(ConfigError, match="gp_replaces_band"):
        FrictionEstimatorSettings(gp_replaces_band=True)


def test_a_reserve_plans_with_a_share_of_the_believed_friction_and_the_gp_learns_it():
    # reserve: the controller's friction (the tensor a shared model reads) is 0.9 times
    # the believed one (the estimate with its band; a held row's hold, itself taken at the
    # believed friction), the GP's model reads the believed friction; the filter runs as
    # without it.
    settings = FrictionEstimatorSettings(enabled=True, dead_band=0.1, adapt_with_gp=True,
                                         follow_drop_with_gp=True)
    mu0 = torch.ones(2, dtype=torch.float64)
    plain = FrictionEstimator(settings, mu0)
    kept = FrictionEstimator(dataclasses.replace(settings, reserve=0.1), mu0)
    shared = kept.share_with(NominalModel())
    learner = NominalModel(kept.shared_params(NominalParams(), learned=True))
    for road, seed in ((0.7, 0), (0.6, 1)):
        for x, u, x_next in zip(*_transitions(torch.full((2,), road, dtype=torch.float64),
                                              60, seed=seed)):
            for est in (plain, kept):
                est.update(NominalModel(), x, u, x_next)
                est.hold(torch.tensor([road == 0.6, False]))
    assert torch.equal(kept.mu, plain.mu) and not torch.isnan(kept.held[0])
    torch.testing.assert_close(kept.held, plain.held, rtol=0, atol=0, equal_nan=True)
    assert torch.equal(kept.learned, plain.applied)
    torch.testing.assert_close(kept.applied, 0.9 * plain.applied, rtol=0, atol=1e-15)
    # row 0 held at 0.8 (0.7 + the band) and followed 0.1 down, row 1 0.6 + the band
    assert ((plain.applied - 0.7).abs() < 2e-2).all()
    assert shared.params.mu.data_ptr() == kept.applied.data_ptr()
    assert learner.params.mu.data_ptr() == kept.learned.data_ptr()
    for bad in (1.0, -0.1, math.nan):
        with pytest.raises(ConfigError, match="reserve"):
            FrictionEstimatorSettings(reserve=bad)


def test_a_rise_the_gp_absorbed_is_not_read_as_a_fall():
    # A held row on a road that gets grippier (0.7 -> 0.8) whose GP then learns the rise:
    # the measurement with the new GP mean is the road of the held friction (0.7) again.
    # Without absorb_rises() the estimate's way back from its peak reads as a fall of 0.1;
    # after it the controller's friction stays, and a real fall is still followed.
    est = FrictionEstimator(FrictionEstimatorSettings(enabled=True),
                            torch.ones(3, dtype=torch.float64))
    model = NominalModel()

    def drive(road, seed):
        for x, u, x_next in zip(*_transitions(torch.tensor(road, dtype=torch.float64), 200,
                                              seed=seed)):
            est.update(model, x, u, x_next)

    drive([0.7, 0.7, 0.7], 0)
    est.hold(torch.tensor([True, True, False]))
    drive([0.8, 0.8, 0.8], 1)                                    # grippier: held rows stay
    torch.testing.assert_close(est.applied[:2], torch.full((2,), 0.7, dtype=torch.float64),
                               rtol=0, atol=5e-3)
    assert (est.peak[:2] > 0.79).all()
    est.absorb_rises(torch.tensor([True, False, True]))         # row 2 is not held
    assert est.mu[0] == est.peak[0] == est.held[0] == est.applied[0]
    assert torch.isnan(est.peak[2]) and est.mu[2] > 0.79 and est.peak[1] > 0.79
    drive([0.7, 0.7, 0.7], 2)                                    # the GP learned the rise
    torch.testing.assert_close(est.applied, torch.tensor([0.7, 0.6, 0.7], dtype=torch.float64),
                               rtol=0, atol=1e-2)
    drive([0.6, 0.6, 0.6], 3)                                    # a real fall
    assert abs(est.applied[0] - 0.6) < 1e-2
    est.absorb_rises(torch.ones(3, dtype=torch.bool))            # below its hold: kept
    assert abs(est.applied[0] - 0.6) < 1e-2 and est.held[0] > 0.69


def test_online_observations_absorb_rises_like_a_refit(monkeypatch):
    # With protocol.gp_online_every the GP's posterior changes between refits too; every
    # change calls absorb_rises for the scenarios that drive with their GP.
    cfg = small_config(mu=[1.0], protocol={"laps": 2, "max_steps": 170, "nominal_arm": False,
                                           "gp_in_mpc": "off", "gp_online_every": 10},
                       friction={"enabled": True, "adapt_with_gp": True,
                                 "follow_drop_with_gp": True})
    absorbed = []
    real = FrictionEstimator.absorb_rises
    monkeypatch.setattr(FrictionEstimator, "absorb_rises",
                        lambda self, rows: (absorbed.append(rows.tolist()), real(self, rows)))
    loop = ClosedLoop(cfg, progress=False)
    loop.run()
    assert loop.gp_enabled.all() and len(absorbed) > 2       # lap 1's refit, then online
    assert all(rows == [True] for rows in absorbed)


def test_the_estimate_stays_within_its_bounds_relative_to_the_model():
    # bounds are multiples of each row's nominal friction; by default never above it
    est = FrictionEstimator(FrictionEstimatorSettings(enabled=True, bounds=(0.9, 1.1)),
                            torch.tensor([1.0, 0.8], dtype=torch.float64))
    for x, u, x_next in zip(*_transitions(torch.tensor([0.5, 0.5], dtype=torch.float64), 10)):
        est.update(NominalModel(), x, u, x_next)
    torch.testing.assert_close(est.mu, torch.tensor([0.9, 0.72], dtype=torch.float64))
    capped = FrictionEstimator(FrictionEstimatorSettings(enabled=True),
                               torch.ones(1, dtype=torch.float64))
    for x, u, x_next in zip(*_transitions(torch.tensor([1.3], dtype=torch.float64), 10)):
        capped.update(NominalModel(), x, u, x_next)
    assert capped.mu.item() == 1.0


def test_a_model_sharing_the_estimate_sees_every_update_on_every_path():
    # The MPC's model runs in torch, NumPy or compiled loops and caches its parameters'
    # views; the equilibria select rows of its parameters: all must read the new friction.
    est = FrictionEstimator(FrictionEstimatorSettings(enabled=True),
                            torch.ones(2, dtype=torch.float64))
    shared = est.share_with(NominalModel())
    x, u = random_drift_states(2, torch.Generator().manual_seed(1))
    z = belief(x)[:, None].expand(2, 5, 6).contiguous()
    shared.step(x, u)                                    # fill the views' caches
    rollout(BeliefDynamics(shared).step, z[:, 0], u[:, None].expand(2, 4, 2))
    for xs, us, x_next in zip(*_transitions(torch.tensor([0.7, 0.9], dtype=torch.float64), 5)):
        est.update(shared, xs, us, x_next)
    fresh = NominalModel(NominalParams(), mu=est.mu.clone())
    torch.testing.assert_close(shared.step(x, u), fresh.step(x, u), rtol=0, atol=0)
    x_grad = x.clone().requires_grad_(True)                # the torch path
    torch.testing.assert_close(shared.step(x_grad, u), fresh.step(x, u), rtol=1e-15, atol=0)
    plan = u[:, None].expand(2, 4, 2)
    torch.testing.assert_close(rollout(BeliefDynamics(shared).step, z[:, 0], plan),
                               rollout(BeliefDynamics(fresh).step, z[:, 0], plan),
                               rtol=0, atol=0)
    assert torch.equal(select_params(shared.params, torch.tensor([1, 1, 0])).mu,
                       est.mu[[1, 1, 0]])


def test_bad_estimator_settings_are_named():
    for bad, match in (({"measurement_std": (0.1, 0.0, 0.1)}, "measurement_std"),
                       ({"rear_ellipse_ratio": 0.0}, "rear_ellipse_ratio"),
                       ({"bounds": (1.0, 0.5)}, "bounds"),
                       ({"process_std": -1.0}, "process_std")):
        with pytest.raises(ConfigError, match=match):
            FrictionEstimatorSettings(**bad)


def test_the_closed_loop_learns_the_roads_friction_and_freezes_it_for_the_gp(tmp_path):
    # Two laps on roads of mu 1.0 and 0.9 with a model of 1.0: the estimates part in the
    # road's direction during lap 1; a GP arm's estimate is frozen once its GP drives (the
    # GP's targets are the residual of that model), its nominal twin's goes on.
    cfg = small_config(mu=[1.0, 0.9], protocol={"laps": 2, "max_steps": 110,
                                                "nominal_arm": True},
                       friction={"enabled": True})
    loop = ClosedLoop(cfg, progress=False)
    result = loop.run()
    rec = result.records
    mu_hat, lap = rec["mu_estimate"], rec["lap"]
    end_of_lap1 = int((lap[:, 1] == 1).nonzero().max())
    assert mu_hat[end_of_lap1, 1] < mu_hat[end_of_lap1, 0] - 0.03
    lap2 = (lap[:, 0] == 2).nonzero().flatten()[1:]
    assert loop.gp_enabled.all() and len(lap2) > 5
    assert (mu_hat[lap2, :2] == mu_hat[lap2[0], :2]).all()           # GP arms: frozen
    assert (mu_hat[lap2, 2:] != mu_hat[lap2[0], 2:]).any()           # twins: adapting
    torch.testing.assert_close(loop.trainer.nominal.params.mu, loop.friction.mu[:2])
    figures = {f.name for f in write_figures(result, cfg.track.build(), tmp_path, 1)}
    assert "friction_estimate.png" in figures
    assert (tmp_path / "friction_estimate.png").stat().st_size > 0
    off = dataclasses.replace(cfg, friction=FrictionEstimatorSettings())
    plain = ClosedLoop(off, progress=False).run()
    assert plain.records["mu_estimate"].isnan().all()
    assert "friction_estimate.png" not in {
        f.name for f in write_figures(plain, cfg.track.build(), tmp_path / "off")}


def test_with_adapt_with_gp_the_gp_arms_keep_estimating():
    # Once the GP drives, its arm's estimate follows the error of nominal model + GP mean;
    # the trainer's model reads the believed friction tensor (its next refit: the newer
    # model's residual).
    cfg = small_config(mu=[0.9], protocol={"laps": 2, "max_steps": 110, "nominal_arm": False},
                       friction={"enabled": True, "adapt_with_gp": True})
    loop = ClosedLoop(cfg, progress=False)
    rec = loop.run().records
    lap2 = (rec["lap"][:, 0] == 2).nonzero().flatten()
    assert loop.gp_enabled.all() and len(lap2) > 5
    assert (rec["mu_estimate"][lap2, 0] != rec["mu_estimate"][lap2[0], 0]).any()
    assert loop.trainer.nominal.params.mu.data_ptr() == loop.friction.learned.data_ptr()


def test_a_closed_loop_with_a_reserve_plans_below_its_belief_and_learns_at_it():
    # friction.reserve in the loop: the MPC's model reads 0.8 of the believed friction,
    # the GP's targets and every row's recorded model error the model at the belief.
    cfg = small_config(mu=[0.9], protocol={"laps": 2, "max_steps": 110, "nominal_arm": True},
                       friction={"enabled": True, "adapt_with_gp": True,
                                 "follow_drop_with_gp": True, "dead_band": 0.1,
                                 "reserve": 0.2})
    loop = ClosedLoop(cfg, progress=False)
    rec = loop.run().records
    believed = loop.friction.learned
    assert loop.gp_enabled.all() and (believed > 0.5).all()
    torch.testing.assert_close(loop.mpc.nominal.params.mu, 0.8 * believed, rtol=0, atol=1e-15)
    assert loop.trainer.nominal.params.mu.data_ptr() == believed[:1].data_ptr()
    # (the last step's error, against this step's belief: the filter moved it by < 1e-4)
    x, u, x_next = (rec[k][-1] for k in ("x", "u", "x_next"))
    learned = NominalModel(loop.friction.shared_params(loop.nominal.params, learned=True))
    error = rec["model_error"][-1]
    assert (error - (x_next - learned.step(x, u))).abs().max() < 1e-4
    assert (error - (x_next - loop.nominal.step(x, u))).abs().max() > 1e-3


def test_with_follow_drop_with_gp_a_gp_arm_follows_a_friction_step_down(monkeypatch):
    # A friction step (mu 1.0 -> 0.9 as lap 2 begins): the GP arm's estimate (nominal
    # model + GP mean) follows it, its controller friction falls from its value at the
    # switch-on by as much and stays there through the refit after lap 2 (each refit
    # calls absorb_rises, which leaves an estimate below the hold as it is), and the mass
    # stays frozen once the GP drives.
    cfg = small_config(mu=[1.0], protocol={"laps": 3, "max_steps": 300, "nominal_arm": False,
                                           "gp_in_mpc": "off"},
                       friction={"enabled": True, "adapt_with_gp": True,
                                 "follow_drop_with_gp": True, "estimate_mass": True},
                       faults={"friction_step_factor": 0.9, "friction_step_lap": 2,
                               "friction_step_fraction": 0.0})
    absorbed = []                      # the refits' calls of absorb_rises, then the real one
    real = FrictionEstimator.absorb_rises
    monkeypatch.setattr(FrictionEstimator, "absorb_rises",
                        lambda self, rows: (absorbed.append(rows.tolist()), real(self, rows)))
    loop = ClosedLoop(cfg, progress=False)
    lap1, lap2, _ = loop.run().laps[0]
    est = loop.friction
    assert absorbed == [[True], [True]]                      # after laps 1 and 2
    assert loop.gp_enabled.all() and est.peak[0] >= lap1["mu_estimate"]
    assert est.mu[0] < est.peak[0] - 0.05                   # the road: 0.1 slipperier
    assert est.applied[0] < lap2["mu_estimate"] + 0.05      # where lap 2 fell to
    torch.testing.assert_close(est.applied[0], est.held[0] - (est.peak[0] - est.mu[0]))
    assert est.mass[0] == lap1["mass_estimate"]              # frozen
