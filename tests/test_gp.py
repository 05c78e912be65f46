import math

import pytest
import torch

from torchdrift.control import MPC, SolverStatus
from torchdrift.control.ilqr import closed_loop_rollout
from torchdrift.dynamics.belief import BeliefDynamics, belief
from torchdrift.dynamics.integrators import rollout
from torchdrift.equilibrium import solve_drift_equilibrium
from torchdrift.errors import CheckpointError, ParameterError, ShapeError
from torchdrift.gp import (
    BatchResidualGP,
    DistanceDictionary,
    GPTrainer,
    Normalization,
    TrainerSettings,
    load_checkpoint,
    load_posterior,
    save_checkpoint,
)
from torchdrift.sim.synthetic import lqr_lap

FAST = TrainerSettings(iterations=60, restarts=0)


def known_residual(x, u):
    return torch.stack((0.03 * torch.tanh(5 * (x[..., 1] + 0.45)), 0.01 * torch.sin(4 * u[..., 0]),
                        -0.02 * (x[..., 2] - 0.55) + 0.001 * (x[..., 0] - 15)), -1)


def random_transitions(B, T, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, T, 3, generator=g) * torch.tensor([1.5, 0.06, 0.06]) + torch.tensor(
        [15.0, -0.45, 0.55])
    u = torch.randn(B, T, 2, generator=g) * torch.tensor([0.04, 400.0]) + torch.tensor(
        [-0.35, 3000.0])
    return x, u


def trainer_on_known_residual(B, T, seed=0, settings=FAST):
    trainer = GPTrainer(B, settings)
    x, u = random_transitions(B, T, seed)
    x_next = trainer.nominal.step(x, u) + known_residual(x, u)
    return trainer, trainer.update(x, u, x_next), (x, u, x_next)


def test_gp_recovers_a_known_residual_and_error_falls_with_data():
    xt, ut = random_transitions(1, 300, seed=9)
    truth = known_residual(xt, ut)
    errors = []
    for capacity in (10, 50):
        trainer, report, _ = trainer_on_known_residual(
            1, 400, settings=TrainerSettings(capacity=capacity, iterations=80, restarts=0))
        assert report.accepted
        mean, _ = trainer.posterior()(xt, ut)
        errors.append(float((mean - truth).norm(dim=-1).mean()))
    assert errors[1] < 0.6 * errors[0]
    assert errors[1] < 0.2 * float(truth.norm(dim=-1).mean())


def test_posterior_matches_gpytorch_and_finite_differences():
    trainer, _, (x, u, _) = trainer_on_known_residual(2, 80)
    post = trainer.posterior()
    xt, ut = x[:, :9] + 0.01, u[:, :9]
    mean, var = post(xt, ut)
    z = trainer.normalization.inputs(torch.cat((xt, ut), -1))
    g_mean, g_var = trainer.model.predict(z)
    ys = trainer.normalization.y_scale[:, None, :]
    torch.testing.assert_close(mean, g_mean * ys, rtol=0, atol=1e-10)
    torch.testing.assert_close(var, g_var * ys**2, rtol=0, atol=1e-10)
    assert (var > 0).all()

    def f(zz):
        m, v = post(zz[..., :3], zz[..., 3:])
        return torch.cat((m, v), -1)

    z0 = torch.cat((xt[:, :2], ut[:, :2]), -1).requires_grad_(True)
    out = f(z0)
    J = torch.stack([torch.autograd.grad(out[..., i].sum(), z0, retain_graph=True)[0]
                     for i in range(6)], -2)
    step = torch.tensor([1e-4, 1e-6, 1e-6, 1e-6, 1e-2])
    for j in range(5):
        d = torch.zeros(5)
        d[j] = step[j]
        fd = (f(z0.detach() + d) - f(z0.detach() - d)) / (2 * step[j])
        torch.testing.assert_close(J[..., j], fd, rtol=1e-5, atol=1e-9)


def test_batch_of_scenario_gps_equals_stacked_single_gps():
    trainer, _, (x, u, _x_next) = trainer_on_known_residual(3, 60)
    batched_mean, batched_var = trainer.posterior()(x[:, :5], u[:, :5])
    for b in range(3):
        single = GPTrainer(1, FAST)
        nm = trainer.normalization
        single.normalization = Normalization(nm.offset[b:b + 1], nm.scale[b:b + 1],
                                             nm.y_scale[b:b + 1])
        single.dictionary.load_state({k: v[b:b + 1] for k, v in trainer.dictionary.state().items()})
        model = single._new_model()
        model.load_state_dict({k: v[b:b + 1] if v.ndim and v.shape[0] == 3 else v
                               for k, v in trainer.model.state_dict().items()})
        single.model = model
        m, v = single.posterior()(x[b:b + 1, :5], u[b:b + 1, :5])
        # the same bits: each GP's posterior is computed alone (torch's batched sigmoid
        # and softplus, GPyTorch's constraint transforms, depend on the position)
        assert torch.equal(m[0], batched_mean[b]) and torch.equal(v[0], batched_var[b]), b


def test_a_posteriors_selected_rows_are_copies_of_its_own():
    # select() keeps the rows it gathers as they are (no second copy: the iLQR selects the
    # rows still being solved at every change of its active set); they are copies, not
    # views, of the parent's buffers, and predict what the parent's rows predict.
    trainer, _, (x, u, _) = trainer_on_known_residual(3, 60)
    post = trainer.posterior()
    rows = torch.tensor([2, 0])
    sub = post.select(rows)
    mean, var = post(x[:, :5], u[:, :5])
    sub_mean, sub_var = sub(x[rows, :5], u[rows, :5])
    torch.testing.assert_close(sub_mean, mean[rows], rtol=0, atol=1e-12)
    torch.testing.assert_close(sub_var, var[rows], rtol=0, atol=1e-12)
    for name in ("Z", "alpha", "K_inv", "y_scale"):
        parent, picked = getattr(post, name), getattr(sub, name)
        assert picked.is_contiguous()
        assert picked.untyped_storage().data_ptr() != parent.untyped_storage().data_ptr()
    before = sub.K_inv.clone()
    post.K_inv.add_(1.0)
    assert torch.equal(sub.K_inv, before)


def test_batch_refits_of_one_scenario_equal_its_run_alone():
    # The sweep's situation: scenario 1 finishes its first lap while scenario 0 has no
    # data yet. The refit must be accepted, and equal a run of scenario 1 alone
    # (normalization, dictionary and random restarts per scenario).
    settings = TrainerSettings(iterations=40, restarts=1)
    x, u = random_transitions(2, 60, seed=3)
    x = x + torch.tensor([[[0.0, 0.0, 0.0]], [[2.0, 0.05, 0.0]]])     # different regions
    batch = GPTrainer(2, settings)
    x_next = batch.nominal.step(x, u) + known_residual(x, u)
    report = batch.update(x, u, x_next, scenarios=torch.tensor([False, True]))
    assert report.accepted and report.points.tolist() == [0, 50]
    alone = GPTrainer(1, settings)
    assert alone.update(x[1:], u[1:], x_next[1:]).accepted
    m_batch, v_batch = batch.posterior()(x[:, :7], u[:, :7])
    m_alone, v_alone = alone.posterior()(x[1:, :7], u[1:, :7])
    torch.testing.assert_close(m_batch[1], m_alone[0], rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(v_batch[1], v_alone[0], rtol=1e-6, atol=1e-9)
    assert m_batch[0].abs().max() == 0          # no data yet: a zero residual
    # Its next lap: only scenario 1 is fitted (a sub-batch), as in its run alone; scenario
    # 0 keeps its parameters to the bit.
    x2, u2 = random_transitions(2, 60, seed=4)
    x2 = x2 + torch.tensor([[[0.0, 0.0, 0.0]], [[2.0, 0.05, 0.0]]])
    x_next2 = batch.nominal.step(x2, u2) + known_residual(x2, u2)
    before = {k: v.clone() for k, v in batch.model.state_dict().items()}
    assert batch.update(x2, u2, x_next2, scenarios=torch.tensor([False, True])).accepted
    assert alone.update(x2[1:], u2[1:], x_next2[1:]).accepted
    for key, value in batch.model.state_dict().items():
        if value.ndim and value.shape[0] == 2:
            assert torch.equal(value[0], before[key][0]), key
    m_batch, v_batch = batch.posterior()(x2[:, :7], u2[:, :7])
    m_alone, v_alone = alone.posterior()(x2[1:, :7], u2[1:, :7])
    torch.testing.assert_close(m_batch[1], m_alone[0], rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(v_batch[1], v_alone[0], rtol=1e-6, atol=1e-9)
    # The other order: scenario 0 ends its lap first (the batch's first fit fits scenario
    # 1 on its placeholder point), scenario 1 later: its first fit on its own data starts
    # where its run alone starts, so the two fits are the same to the bit
    late = GPTrainer(2, settings)
    assert late.update(x, u, x_next, scenarios=torch.tensor([True, False])).accepted
    report = late.update(x, u, x_next, scenarios=torch.tensor([False, True]))
    assert report.accepted and not report.kept_previous[1]
    first = GPTrainer(1, settings)
    assert first.update(x[1:], u[1:], x_next[1:]).accepted
    for key, value in late.model.state_dict().items():
        if value.ndim and value.shape[0] == 2:
            assert torch.equal(value[1], first.model.state_dict()[key][0]), key


def test_dictionary_invariants():
    g = torch.Generator().manual_seed(0)
    z = torch.randn(3, 300, 5, generator=g)
    y = torch.randn(3, 300, 3, generator=g)
    z[0, 10:20] = z[0, 9]                      # duplicates
    z[1, 5] = float("nan")                     # garbage
    d1, d2 = DistanceDictionary(3, capacity=20), DistanceDictionary(3, capacity=20)
    for t in range(0, 300, 50):                # offered in chunks, as laps
        d1.offer(z[:, t:t + 50], y[:, t:t + 50])
    d2.offer(z, y)
    assert (d1.count == 20).all()
    for b in range(3):
        held = d1.z[b, :20]
        assert torch.pdist(held).min() > 1e-6                          # no duplicates
        assert torch.isfinite(held).all()
        assert torch.pdist(held).min() > torch.pdist(z[b, :20].nan_to_num(0)).min()  # spread
    for key, value in d1.state().items():                              # deterministic
        assert torch.equal(value, d2.state()[key])
    with pytest.raises(ParameterError):
        DistanceDictionary(1, capacity=1)


def test_restarts_fitted_side_by_side_keep_the_plain_fit_or_a_better_one():
    # All starts are fitted in one batch: start 0 must be exactly the fit without
    # restarts (first fit and refit), and what is kept explains the data at least as well.
    from dataclasses import replace

    from torchdrift.sim.synthetic import lqr_lap

    base = TrainerSettings(capacity=20, iterations=5, restarts=0)   # short: restarts can win
    plain, restarted = GPTrainer(3, base), GPTrainer(3, replace(base, restarts=2))
    took_a_restart = False
    for seed in (4, 5):
        lap = lqr_lap(torch.tensor([18.0, 26.0, 34.0]), steps=120, seed=seed)
        if seed == 5:                            # a refit starts from the current fit
            restarted.model.load_state_dict(plain.model.state_dict())
        reports = [t.update(lap.x, lap.u, lap.x_next, lap.valid) for t in (plain, restarted)]
        assert (reports[1].neg_mll <= reports[0].neg_mll + 1e-9).all()
        same = (reports[1].neg_mll - reports[0].neg_mll).abs() < 1e-12
        took_a_restart |= bool((~same).any())
        for key, value in plain.model.state_dict().items():
            if value.ndim and value.shape[0] == 3:
                torch.testing.assert_close(restarted.model.state_dict()[key][same], value[same],
                                           rtol=0, atol=1e-12)
    assert took_a_restart


@pytest.mark.parametrize("capacity", [8, 50])
def test_the_compiled_dictionary_rule_equals_the_torch_loop(capacity, monkeypatch):
    # float64 CPU streams run in one compiled call; the torch loop is the reference: a
    # wandering stream (replacements once full), duplicates, a NaN, invalid points, a
    # scenario with none, offered in three chunks.
    from torchdrift.gp import dictionary

    g = torch.Generator().manual_seed(1)
    z = (0.05 * torch.randn(4, 600, 5, generator=g, dtype=torch.float64)).cumsum(1)
    y = torch.randn(4, 600, 3, generator=g, dtype=torch.float64)
    z[0, 100:110] = z[0, 90:100]
    z[1, 7, 2] = float("nan")
    valid = torch.rand(4, 600, generator=g) > 0.1
    valid[3] = False

    def offered():
        d = DistanceDictionary(4, capacity=capacity)
        for part in torch.arange(600).chunk(3):
            d.offer(z[:, part], y[:, part], valid[:, part])
        return d

    compiled = offered()
    monkeypatch.setattr(dictionary, "_offer_kernel", None)
    reference = offered()
    assert compiled.count.tolist() == [capacity] * 3 + [0]
    for key, value in reference.state().items():
        assert torch.equal(compiled.state()[key], value)
    monkeypatch.undo()
    assert dictionary._compiled_offer(compiled.z, compiled.y, compiled.count, z, y, valid, 1e-6)


@pytest.mark.parametrize("bounds", [{}, {"min_lengthscale": 0.05},
                                    {"min_lengthscale": 0.05, "max_lengthscale": 3.0}])
def test_the_compiled_fit_equals_gpytorchs_adam_loop(bounds):
    # The compiled fit must be GPyTorch's loop (its parameters, constraints, likelihood,
    # torch's Adam), not an approximation of it: the same hyperparameters after 60 steps
    # from random starts, on a real lap's dictionary; it declines what it cannot run.
    import copy

    from torchdrift.gp.compiled_fit import compiled_fit
    from torchdrift.gp.trainer import adam_fit

    trainer, _, _ = trainer_on_known_residual(3, 120, settings=TrainerSettings(
        capacity=30, iterations=1, restarts=0, **bounds))
    model = trainer._new_model()
    with torch.no_grad():
        model.covar_module.base_kernel.raw_lengthscale.normal_(
            generator=torch.Generator().manual_seed(2))
    start, reference = copy.deepcopy(model), copy.deepcopy(model)
    assert compiled_fit(model, 60, 0.05)
    adam_fit(reference, 60, 0.05)
    for (name, value), (_, expected), (_, first) in zip(
            model.named_parameters(), reference.named_parameters(), start.named_parameters(),
            strict=True):
        assert (value - first).abs().max() > 0.1, name            # the fit moved them
        torch.testing.assert_close(value, expected, rtol=0, atol=1e-10, msg=name)
    torch.testing.assert_close(trainer._neg_mll(model), trainer._neg_mll(reference),
                               rtol=1e-10, atol=0)
    assert not compiled_fit(copy.deepcopy(model).float(), 1, 0.05)


def test_the_compiled_fit_declines_a_kernel_matrix_it_cannot_factor():
    # Coinciding points, an outputscale of 1e14 and the smallest noise: K's second pivot
    # rounds to zero. The kernel must say so and leave the model as it was (the trainer
    # then runs GPyTorch's loop, which adds jitter or raises NotPSDError).
    import copy

    from torchdrift.gp.compiled_fit import compiled_fit

    model = BatchResidualGP(torch.zeros(1, 6, 5), torch.randn(1, 6, 3))
    with torch.no_grad():
        model.covar_module.raw_outputscale.fill_(1e14)
        model.likelihood.noise_covar.raw_noise.fill_(-20.0)
    before = copy.deepcopy(model.state_dict())
    assert not compiled_fit(model, 3, 0.05)
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key


def test_online_observations_move_the_posterior_to_new_data_with_the_fit_kept():
    trainer, _, _ = trainer_on_known_residual(2, 60)
    x, u = random_transitions(2, 30, seed=5)
    x = x + torch.tensor([6.0, 0.0, 0.0])                 # 4 speed std away from the fit
    x_next = trainer.nominal.step(x, u) + known_residual(x, u)
    x_next[0, 3] = math.nan                                # never enters
    before, hyper = trainer.posterior(), trainer.model.hyperparameters()
    assert not GPTrainer(2, FAST).observe(x, u, x_next)   # nothing fitted yet
    assert trainer.observe(x, u, x_next, scenarios=torch.tensor([True, False]))
    after = trainer.posterior()
    for k, v in trainer.model.hyperparameters().items():
        assert torch.equal(v, hyper[k]), k
    assert torch.isfinite(trainer.dictionary.z).all()
    (m0, v0), (m1, v1) = before(x, u), after(x, u)
    truth = known_residual(x, u)
    assert v1[0].mean() < 0.5 * v0[0].mean()
    assert (m1[0] - truth[0]).norm() < 0.5 * (m0[0] - truth[0]).norm()
    assert torch.equal(m1[1], m0[1]) and torch.equal(v1[1], v0[1])   # not offered


def _scenario_state(trainer, b):
    model = {k: v[b].clone() for k, v in trainer.model.state_dict().items() if v.ndim}
    return model, {k: v[b].clone() for k, v in trainer.dictionary.state().items()}


def _assert_same_state(a, b):
    for part_a, part_b in zip(a, b):
        for k, v in part_a.items():
            assert torch.equal(v, part_b[k]), k


def test_a_poisoned_scenario_is_rolled_back_alone():
    trainer, _, _ = trainer_on_known_residual(2, 60)
    before = [_scenario_state(trainer, b) for b in (0, 1)]
    x2, u2 = random_transitions(2, 40, seed=5)
    poisoned = trainer.nominal.step(x2, u2) + known_residual(x2, u2)
    poisoned[1, 7, 2] = float("nan")
    report = trainer.update(x2, u2, poisoned)
    assert report.accepted and report.rejected.tolist() == [False, True]
    assert "[1]" in report.reason
    _assert_same_state(_scenario_state(trainer, 1), before[1])      # untouched
    assert trainer.fits.tolist() == [2, 1]                           # the clean one refit
    # every selected scenario poisoned: the whole update is rolled back
    snapshot = [_scenario_state(trainer, b) for b in (0, 1)]
    report = trainer.update(x2, u2, poisoned, scenarios=torch.tensor([False, True]))
    assert not report.accepted and "NaN" in report.reason
    for b in (0, 1):
        _assert_same_state(_scenario_state(trainer, b), snapshot[b])


def test_masked_samples_never_enter_the_fit():
    # NaN in the invalid (masked) rows of scenario 1 must not block scenario 0's update,
    # selected alone or not: a stopped scenario's tail.
    trainer, _, _ = trainer_on_known_residual(2, 60)
    x2, u2 = random_transitions(2, 40, seed=5)
    x_next = trainer.nominal.step(x2, u2) + known_residual(x2, u2)
    x2[1, 7:], x_next[1, 7:] = float("nan"), float("nan")
    valid = torch.ones(2, 40, dtype=torch.bool)
    valid[1, 7:] = False
    for scenarios in (torch.tensor([True, False]), None):
        report = trainer.update(x2, u2, x_next, valid, scenarios=scenarios)
        assert report.accepted and not report.rejected.any()
    assert torch.isfinite(trainer.posterior()(x2[:, :7], u2[:, :7])[0]).all()


def test_update_checks_shapes():
    trainer, _, (x, u, x_next) = trainer_on_known_residual(2, 20)
    with pytest.raises(ShapeError, match="holds 2 scenarios"):
        trainer.update(x[:1], u[:1], x_next[:1])
    with pytest.raises(ShapeError, match="u has"):
        trainer.update(x, u[:, :5], x_next)
    with pytest.raises(ShapeError, match=r"x must be \[B, T, 3\]"):
        trainer.update(x[..., :2], u, x_next)


def test_checkpoint_round_trip_is_bit_exact(tmp_path):
    trainer, _, (x, u, _) = trainer_on_known_residual(2, 60)
    path = save_checkpoint(trainer, tmp_path / "gp.pt", config={"mu": [1.0, 0.9]})
    restored = load_checkpoint(path)
    for k, v in trainer.model.state_dict().items():
        assert torch.equal(v, restored.model.state_dict()[k])
    a, av = trainer.posterior()(x, u)
    b, bv = load_posterior(path)(x, u)
    assert torch.equal(a, b) and torch.equal(av, bv)
    assert not list(tmp_path.glob("*.tmp"))
    assert restored.nominal.dt == trainer.nominal.dt == 0.1


def test_a_checkpoint_keeps_the_period_of_the_step_its_residual_is_of(tmp_path):
    from torchdrift.dynamics import NominalModel, NominalParams

    lap = lqr_lap(torch.tensor([20.0]), steps=40, dt=0.05)
    trainer = GPTrainer(1, TrainerSettings(capacity=20, iterations=5, restarts=0),
                        NominalModel(NominalParams(dt=0.05)))
    assert trainer.update(lap.x, lap.u, lap.x_next, lap.valid).accepted
    restored = load_checkpoint(save_checkpoint(trainer, tmp_path / "gp.pt"))
    assert restored.nominal.dt == 0.05
    torch.testing.assert_close(restored.targets(lap.x, lap.u, lap.x_next),
                               trainer.targets(lap.x, lap.u, lap.x_next))
    # its posterior fits a model of its own period only, also as a view of some scenarios
    gp = load_posterior(tmp_path / "gp.pt", num_scenarios=2)
    assert gp.step_dt == gp.select(torch.tensor([1])).guarded().step_dt == 0.05
    fast = NominalModel(NominalParams(dt=0.05))
    MPC(fast, gp)
    eq = solve_drift_equilibrium(torch.tensor([0.05, 0.04]), -0.35, NominalParams(dt=0.05),
                                 residual=gp)
    assert eq.converged.all()
    wrong = r"learnt for 0\.05 s steps, the nominal model steps 0\.1 s"
    with pytest.raises(ParameterError, match=wrong):
        MPC(residual=gp)
    with pytest.raises(ParameterError, match=wrong):
        solve_drift_equilibrium(torch.tensor([0.05, 0.04]), -0.35, residual=gp)


def test_corrupt_checkpoints_raise_the_named_error(tmp_path):
    trainer, _, _ = trainer_on_known_residual(1, 40)
    good = save_checkpoint(trainer, tmp_path / "gp.pt")
    data = good.read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint at all")
    torch.save({"format": "something-else"}, tmp_path / "foreign.pt")
    payload = torch.load(good, weights_only=True)
    payload["format_version"] = 99
    torch.save(payload, tmp_path / "future.pt")
    payload["format_version"] = 1
    payload["model"] = {k: v[..., :1] if v.ndim else v for k, v in payload["model"].items()}
    torch.save(payload, tmp_path / "shapes.pt")
    payload = torch.load(good, weights_only=True)
    raw = next(k for k in payload["model"] if k.endswith("raw_lengthscale"))
    payload["model"][raw] = torch.full_like(payload["model"][raw], float("nan"))
    torch.save(payload, tmp_path / "nan_hyper.pt")
    payload = torch.load(good, weights_only=True)
    payload["normalization"]["scale"] = torch.zeros_like(payload["normalization"]["scale"])
    torch.save(payload, tmp_path / "zero_scale.pt")
    for name, match in (("truncated", "corrupt or truncated"), ("garbage", "corrupt"),
                        ("foreign", "not a torchdrift"), ("future", "format version 99"),
                        ("shapes", "incompatible"), ("missing", "not found"),
                        ("nan_hyper", "raw_lengthscale has NaN"),
                        ("zero_scale", r"normalization.scale must be > 0")):
        with pytest.raises(CheckpointError, match=match):
            load_checkpoint(tmp_path / f"{name}.pt")


def test_checkpoint_loads_into_the_mpc_and_the_equilibrium_solver(tmp_path):
    log = lqr_lap(torch.tensor([25.0, 35.0]), steps=80)
    trainer = GPTrainer(2, FAST)
    assert trainer.update(log.x, log.u, log.x_next, log.valid).accepted
    residual = load_posterior(save_checkpoint(trainer, tmp_path / "gp.pt"))
    k = 1 / torch.tensor([25.0, 35.0])
    eq_nom = solve_drift_equilibrium(k, math.radians(-20))
    eq_gp = solve_drift_equilibrium(k, math.radians(-20), residual=residual)
    assert eq_gp.converged.all()
    assert (eq_gp.x - eq_nom.x).abs().max() > 1e-3
    mpc = MPC(residual=residual)
    res = mpc.step(log.x[:, 0], eq_gp.x, eq_gp.u)
    assert (res.status != SolverStatus.FAILED).all()
    assert (res.x[:, -1, 3:] > res.x[:, 1, 3:]).all()  # the GP variance accumulates


def test_normalization_and_model_shapes():
    z = torch.randn(4, 10, 5)
    with pytest.raises(ShapeError, match=r"\[B, M, 3\]"):
        BatchResidualGP(z, torch.randn(4, 10, 2))
    y = torch.randn(4, 10, 3)
    nm = Normalization.from_data(z, y)
    assert nm.offset.shape == (4, 5) and nm.y_scale.shape == (4, 3)
    torch.testing.assert_close(nm.offset[2], z[2].mean(0))          # per scenario
    torch.testing.assert_close(nm.scale[2], z[2].std(0).clamp(min=nm.scale.new_tensor(
        [0.1, 0.01, 0.01, 0.005, 50.0])))


def test_a_scenarios_normalization_alone_and_padded_in_a_batch_is_the_same_to_the_bit():
    # A batch pads a scenario's lap with invalid samples up to its longest one; torch's sum
    # over all samples reduces in blocks that depend on their number (16 of 50 lap lengths
    # measured gave other last bits), so a scenario's GP alone and in a batch parted.
    g = torch.Generator().manual_seed(0)
    for T in range(200, 250, 7):
        z = torch.randn(1, T, 5, generator=g, dtype=torch.float64) * 10.0 + 3.0
        y = torch.randn(1, T, 3, generator=g, dtype=torch.float64)
        pad = lambda t: torch.cat((t, t.new_zeros(1, 40, t.shape[-1])), 1)  # noqa: E731
        valid = torch.cat((torch.ones(1, T), torch.zeros(1, 40)), 1).bool()
        alone = Normalization.from_data(z, y)
        padded = Normalization.from_data(pad(z).expand(2, -1, -1), pad(y).expand(2, -1, -1),
                                         valid.expand(2, -1))
        for name in ("offset", "scale", "y_scale"):
            assert torch.equal(getattr(padded, name)[1], getattr(alone, name)[0]), (T, name)


def test_shipped_checkpoint_loads_and_replicates():
    from pathlib import Path

    path = Path(__file__).parents[1] / "checkpoints" / "gp_default_track_mu1_lap1.pt"
    trainer = load_checkpoint(path, num_scenarios=3)
    assert trainer.dictionary.count.tolist() == [50, 50, 50]
    assert trainer.nominal.dt == 0.1                   # fit on the paper's 10 Hz lap
    x, u = random_transitions(1, 4, seed=1)
    mean, var = trainer.posterior()(x.expand(3, 4, 3), u.expand(3, 4, 2))
    torch.testing.assert_close(mean[0], mean[2])       # replicated scenarios agree
    assert torch.isfinite(mean).all() and (var >= 0).all()


@pytest.mark.parametrize("variant", ["plain", "variance_guard", "variance_floor"])
def test_casadi_export_matches_the_torch_posterior(variant):
    pytest.importorskip("casadi")
    trainer, _, (x, u, _) = trainer_on_known_residual(2, 40)
    gp = {"plain": trainer.posterior(), "variance_guard": trainer.posterior().guarded(),
          "variance_floor": trainer.posterior().with_variance_floor(0.1)}[variant]
    fn, theta = gp.casadi_export()
    far = x[:, :3] + torch.tensor([3.0, 0.2, 0.2])                # off the data too
    for xs in (x[:, :3], far):
        mean, var = gp(xs, u[:, :3])
        for b in range(2):
            for p in range(3):
                m, v = fn(xs[b, p].numpy(), u[:, :3][b, p].numpy(), theta[b])
                torch.testing.assert_close(torch.tensor(m.full()).flatten(), mean[b, p])
                torch.testing.assert_close(torch.tensor(v.full()).flatten(), var[b, p])


@pytest.mark.parametrize("variant", ["plain", "variance_guard", "variance_floor"])
def test_the_belief_step_with_a_gp_runs_through_numpy_as_in_torch(variant):
    # The solver's rollouts (open and closed loop, candidates as an extra batch dimension)
    # take the GP's NumPy call on the CPU; with a gradient wanted, torch's: both agree.
    trainer, _, (x, u, _) = trainer_on_known_residual(2, 40)
    gp = {"plain": trainer.posterior(), "variance_guard": trainer.posterior().guarded(),
          "variance_floor": trainer.posterior().with_variance_floor(0.1)}[variant]
    dynamics = BeliefDynamics(residual=gp)
    far = x[:, :4] + torch.tensor([3.0, 0.2, 0.2])                    # off the data too
    xbar = belief(torch.stack((x[:, :4], far), 1), torch.full((2, 2, 4, 3), 0.01))
    us = u[:, :4].unsqueeze(1).expand(2, 2, 4, 2)
    assert dynamics.numpy_ready(xbar, us)
    slow = dynamics.step(xbar.clone().requires_grad_(True), us)
    assert slow.requires_grad
    torch.testing.assert_close(dynamics.step(xbar, us), slow.detach(), rtol=1e-12, atol=1e-14)
    plan = u[:, :6].unsqueeze(1).expand(2, 3, 6, 2)                   # [B, S, N, m]
    start = xbar[:, 0, 0].unsqueeze(1).expand(2, 3, 6)
    states = rollout(dynamics.step, start, plan)
    torch.testing.assert_close(states, rollout(dynamics.step, start.clone().requires_grad_(True),
                                               plan).detach(), rtol=1e-12, atol=1e-14)
    gains = 1e-4 * torch.randn(2, 6, 2, 8, generator=torch.Generator().manual_seed(0))
    around = (states[:, 0], plan[:, 0])
    fast = closed_loop_rollout(dynamics.step, start, *around, plan + 0.01, gains)
    with torch.enable_grad():
        slow = closed_loop_rollout(dynamics.step, start.clone().requires_grad_(True), *around,
                                   plan + 0.01, gains)
    for a, b in zip(fast, slow, strict=True):
        torch.testing.assert_close(a, b.detach(), rtol=1e-12, atol=1e-14)


def test_the_variance_guard_keeps_the_mean_at_the_data_and_shrinks_it_away():
    trainer, _, (x, u, _) = trainer_on_known_residual(1, 60)
    gp = trainer.posterior()
    prior = gp.outputscale * gp.y_scale ** 2
    for xs, us in ((x[:, :10], u[:, :10]), (x[:, :10] + torch.tensor([4.0, 0.3, 0.3]), u[:, :10])):
        mean, var = gp(xs, us)
        guarded, _ = gp.guarded()(xs, us)
        torch.testing.assert_close(guarded, mean * (1 - var / prior[:, None]))
    near = (1 - gp(x[:, :10], u[:, :10])[1] / prior[:, None]).min()
    far = (1 - gp(x[:, :10] + torch.tensor([4.0, 0.3, 0.3]), u[:, :10])[1] / prior[:, None]).max()
    assert near > 0.5 and far < near


def test_correlation_is_gpytorchs_kernel_between_two_inputs_over_its_outputscale():
    trainer, _, (x, u, _) = trainer_on_known_residual(2, 60)
    gp = trainer.posterior()
    a, b = (x[:, 3], u[:, 3]), (x[:, 17] + torch.tensor([0.5, 0.05, 0.02]), u[:, 17])
    rows = torch.tensor([1, 0, 1])                    # rows under scenarios 1, 0, 1
    corr = gp.correlation(a[0][rows], a[1][rows], b[0][rows], b[1][rows], rows)
    assert corr.shape == (3, 3)
    kernel = trainer.model.covar_module
    with torch.no_grad():
        for i, scenario in enumerate(rows.tolist()):
            za, zb = (trainer.normalization.inputs(torch.cat(p, -1)[:, None])[scenario, 0]
                      for p in (a, b))
            k = kernel(za.expand(3, 1, 5), zb.expand(3, 1, 5)).to_dense()[scenario, :, 0, 0]
            torch.testing.assert_close(corr[i], k / kernel.outputscale[scenario],
                                       rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(gp.correlation(*a, *a), torch.ones(2, 3))


def test_the_variance_floor_is_zero_at_the_data_and_the_prior_far_from_them():
    trainer, _, (x, u, _) = trainer_on_known_residual(1, 60)
    gp = trainer.posterior()
    floored = gp.with_variance_floor(0.5)
    prior = (gp.outputscale * gp.y_scale ** 2)[:, None]
    at_data = floored(x[:, :10], u[:, :10])[1]
    assert (gp(x[:, :10], u[:, :10])[1] > 0).all() and (at_data == 0).all()
    far = (x[:, :10] + torch.tensor([10.0, 1.0, 1.0]), u[:, :10])
    share = gp(*far)[1] / prior
    assert (share > 0.9).all()                       # far from the data: nearly the prior
    torch.testing.assert_close(floored(*far)[1], prior * ((share - 0.5) / 0.5) ** 2)
    torch.testing.assert_close(floored(*far)[0], gp(*far)[0], rtol=0, atol=0)  # mean as is
    assert floored.select(torch.tensor([0])).variance_floor == 0.5
    with pytest.raises(ParameterError, match="variance_floor"):
        gp.with_variance_floor(1.0)


def test_a_lengthscale_bound_holds_in_the_fit_and_its_checkpoint(tmp_path):
    free, _, (x, u, _) = trainer_on_known_residual(1, 60)
    bounded, _, _ = trainer_on_known_residual(
        1, 60, settings=TrainerSettings(iterations=60, restarts=1, max_lengthscale=1.0))
    assert free.model.hyperparameters()["lengthscale"].min() > 2.0    # the bound binds
    assert bounded.model.hyperparameters()["lengthscale"].max() <= 1.0
    restored = load_checkpoint(save_checkpoint(bounded, tmp_path / "gp.pt"))
    assert restored.settings.max_lengthscale == 1.0
    torch.testing.assert_close(restored.posterior()(x, u), bounded.posterior()(x, u),
                               rtol=0, atol=0)
    # Two standard deviations of the steering away from the data, the bounded GP's
    # variance is most of its prior (the nominal model's turn), the free GP's is not.
    shares = []
    for trainer in (free, bounded):
        gp = trainer.posterior()
        var = gp(x[:, :10], u[:, :10] + torch.tensor([0.08, 0.0]))[1]
        shares.append((var / (gp.outputscale * gp.y_scale ** 2)[:, None]).min())
    assert shares[0] < 0.1 and shares[1] > 0.5


def test_a_lower_lengthscale_bound_holds_in_the_fit_and_its_checkpoint(tmp_path):
    free, _, (x, u, _) = trainer_on_known_residual(1, 60)
    floor = 1.5 * float(free.model.hyperparameters()["lengthscale"].min())
    bounded, _, _ = trainer_on_known_residual(
        1, 60, settings=TrainerSettings(iterations=60, restarts=1, min_lengthscale=floor))
    assert bounded.model.hyperparameters()["lengthscale"].min() >= floor
    restored = load_checkpoint(save_checkpoint(bounded, tmp_path / "gp.pt"))
    assert restored.settings.min_lengthscale == floor
    torch.testing.assert_close(restored.posterior()(x, u), bounded.posterior()(x, u),
                               rtol=0, atol=0)
    both = TrainerSettings(iterations=60, restarts=0, min_lengthscale=0.5, max_lengthscale=1.0)
    ls = trainer_on_known_residual(1, 60, settings=both)[0].model.hyperparameters()["lengthscale"]
    assert ls.min() >= 0.5 and ls.max() <= 1.0


def test_a_lengthscale_bound_must_be_above_its_lower_end():
    for name in ("max_lengthscale", "min_lengthscale"):
        for bad in (0.0, 1e-4, "2", math.inf, True):
            with pytest.raises(ParameterError, match=name):
                TrainerSettings(**{name: bad})
    with pytest.raises(ParameterError, match="min_lengthscale < max_lengthscale"):
        TrainerSettings(min_lengthscale=2.0, max_lengthscale=1.0)
