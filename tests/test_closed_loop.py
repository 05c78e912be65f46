import json
import math

import pytest
import torch
from conftest import small_config, small_mapping, small_toml

from torchdrift.cli import main
from torchdrift.control import SolverStatus
from torchdrift.dynamics import NominalModel
from torchdrift.dynamics.belief import ConstantResidual
from torchdrift.errors import ConfigError
from torchdrift.gp import GPTrainer, TrainerSettings
from torchdrift.logs import load_laps
from torchdrift.path.frenet import FrenetTracker, project
from torchdrift.sim.closed_loop import ClosedLoop, MaskedResidual
from torchdrift.sim.metrics import lap_metrics
from torchdrift.sim.report import table_markdown
from torchdrift.sim.scenarios import ExperimentConfig

# Two closed-loop runs that should be equal (a batch and its single runs, an option that
# changes nothing, the nominal twin and the run that never learns) round differently from
# process to process (1e-12 in a solve, presumably with memory alignment), and the short
# ADMM runs amplify that to ~1e-5 N in a 3 kN drive force: compare to solver precision.
# (Two different scenarios differ by 0.07 rad and 20 N.)
SAME_U = {"rtol": 1e-6, "atol": 1e-6}
SAME_X = {"rtol": 1e-7, "atol": 1e-8}


def test_short_batched_closed_loop_equals_per_scenario_runs():
    cfg = small_config(mu=[1.0, 0.95], protocol={"max_steps": 12})
    batched = ClosedLoop(cfg, progress=False).run()
    assert batched.records["x"].shape[:2] == (12, 2)
    assert batched.records["solver_status"].shape == (12, 2)
    for b, mu in enumerate((1.0, 0.95)):
        single = ClosedLoop(small_config(mu=[mu], protocol={"max_steps": 12}),
                            progress=False).run()
        torch.testing.assert_close(batched.records["x"][:, b], single.records["x"][:, 0],
                                   **SAME_X)
        torch.testing.assert_close(batched.records["u"][:, b], single.records["u"][:, 0],
                                   **SAME_U)


def test_stage_references_on_a_circle_equal_one_reference():
    # On a circle the curvature ahead is the curvature here: per-stage equilibria are all
    # the same point, so the run must equal the one-reference run.
    runs = [ClosedLoop(small_config(protocol={"max_steps": 6},
                                    path={"stage_references": flag}), progress=False).run()
            for flag in (False, True)]
    torch.testing.assert_close(runs[1].records["u"], runs[0].records["u"], **SAME_U)
    torch.testing.assert_close(runs[1].records["x_ref"], runs[0].records["x_ref"])


def test_path_error_states_in_a_batch_equal_the_single_runs():
    # The MPC with path-error states gets each row's own preview (and sub-batch of it).
    path = {"ocp": {"horizon": 8, "path_states": True, "path_weights": (0.05, 1.0)}}
    batched = ClosedLoop(small_config(mu=[1.0, 0.95], protocol={"max_steps": 10}, **path),
                         progress=False).run()
    assert batched.failure == [None, None]
    for b, mu in enumerate((1.0, 0.95)):
        single = ClosedLoop(small_config(mu=[mu], protocol={"max_steps": 10}, **path),
                            progress=False).run()
        torch.testing.assert_close(batched.records["u"][:, b], single.records["u"][:, 0],
                                   **SAME_U)
    plain = ClosedLoop(small_config(mu=[1.0], protocol={"max_steps": 10}), progress=False).run()
    assert (plain.records["u"] - batched.records["u"][:, :1]).abs().max() > 1e-4


def test_braking_feed_forward_on_a_circle_changes_nothing():
    # Nothing tighter ahead on a circle: the braking-limited curvature is the circle's own.
    runs = [ClosedLoop(small_config(protocol={"max_steps": 6}, path={
        "braking_deceleration": a, "curvature_preview": 0.0}), progress=False).run()
        for a in (0.0, 1.5)]
    torch.testing.assert_close(runs[1].records["u"], runs[0].records["u"], **SAME_U)
    with pytest.raises(ConfigError, match="braking_deceleration"):
        small_config(path={"braking_deceleration": -1.0})


def test_the_reference_speed_stays_within_reach_of_the_car():
    # window a N T_s = 0.05 * 8 * 0.1 = 0.04 m/s: the reference is either the at-speed
    # drift equilibrium within the window (a fixed point of the model, steering moved) or,
    # where there is none in the box, the steering-fixed one.
    runs = {a: ClosedLoop(small_config(protocol={"max_steps": 20},
                                       path={"reference_acceleration": a}),
                          progress=False).run() for a in (0.0, 0.05, 1e3)}
    torch.testing.assert_close(runs[1e3].records["u"], runs[0.0].records["u"], **SAME_U)
    rec = runs[0.05].records
    x, x_ref, u_ref = rec["x"][:, 0], rec["x_ref"][:, 0], rec["u_ref"][:, 0]
    steering = math.radians(small_config().protocol.steering_deg)
    moved = (u_ref[:, 0] - steering).abs() > 1e-9
    assert moved.sum() >= 5
    assert ((x_ref[moved, 0] - x[moved, 0]).abs() <= 0.04 + 1e-9).all()
    torch.testing.assert_close(NominalModel(small_config().nominal).step(
        x_ref[moved], u_ref[moved]), x_ref[moved], rtol=0, atol=1e-8)
    assert (runs[0.05].records["u"] - runs[0.0].records["u"]).abs().max() > 1e-3
    with pytest.raises(ConfigError, match="reference_acceleration"):
        small_config(path={"reference_acceleration": -1.0})


def test_a_failing_scenario_does_not_stop_the_batch():
    cfg = small_config(mu=[1.0, 0.35], protocol={"max_steps": 40})
    res = ClosedLoop(cfg, progress=False).run()
    alive = res.records["alive"]
    assert res.failure[0] is None
    assert res.failure[1] is not None and "lap 1" in res.failure[1]
    assert bool(alive[-1, 0]) and not bool(alive[-1, 1])
    assert res.records["x"].shape[0] == 40          # the healthy scenario drove on
    status = res.records["solver_status"]
    assert (status[~alive[:, 1], 1] == SolverStatus.SKIPPED).all()   # no work after failing
    assert (status[:, 0] != SolverStatus.SKIPPED).all()


def test_interrupted_run_keeps_its_finished_laps(tmp_path, monkeypatch):
    cfg = small_config(mu=[1.0], protocol={"laps": 3})
    loop = ClosedLoop(cfg, tmp_path, progress=False)
    steps = {"n": 0}
    original_build = loop._build

    def build_then_interrupt_in_lap_2():
        original_build()
        step = loop.plant.step

        def counted(*args, **kwargs):
            steps["n"] += 1
            if loop._laps[0] and loop._laps[0][-1]["lap"] == 1 and steps["n"] > 90:
                raise KeyboardInterrupt
            return step(*args, **kwargs)

        loop.plant.step = counted

    loop._build = build_then_interrupt_in_lap_2
    with pytest.raises(KeyboardInterrupt):
        loop.run()
    laps = load_laps(tmp_path)
    assert [lg.lap for lg in laps] == [1]
    assert laps[0].valid.sum() > 50
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert [m["lap"] for m in metrics["scenarios"][0]["laps"]] == [1]
    assert (tmp_path / "gp_after_lap_01.pt").is_file()
    assert main(["refit", str(tmp_path), "--out", str(tmp_path / "refit.pt"),
                 "--iterations", "10"]) == 0


def test_lap_metrics_on_a_trajectory_with_known_answers():
    T = 100
    e = torch.cat((torch.ones(50), -torch.ones(50) * 3))
    x_ref = torch.tensor([15.0, -0.45, 0.6]).expand(T, 3)
    x = x_ref + torch.tensor([1.0, 0.1, 0.0])
    u_ref = torch.tensor([-0.35, 3000.0]).expand(T, 2)
    u = u_ref + torch.tensor([0.0, 1000.0])
    x[:5, 1] = -0.05                                # 5 steps without drift
    m = lap_metrics(e, x, u, x_ref, u_ref, torch.full((T,), 0.02), torch.full((T,), 0.01))
    assert m["rmse_lateral_m"] == pytest.approx(math.sqrt((50 * 1 + 50 * 9) / 100))
    assert m["max_lateral_m"] == pytest.approx(3.0)
    cost_drift = 0.1 * 1.0 + 1.0 * 0.01 + 1e-7 * 1e6
    cost_grip = 0.1 * 1.0 + 1.0 * 0.4**2 + 1e-7 * 1e6
    assert m["avg_cost"] == pytest.approx((95 * cost_drift + 5 * cost_grip) / 100)
    assert m["avg_prediction_error"] == pytest.approx(0.02)
    assert m["solve_time_ms"]["median"] == pytest.approx(10.0)
    assert m["drifting_fraction"] == pytest.approx(0.95) and m["drifting"]
    assert "grip_fraction" not in m
    # grip sections: the first 10 steps (5 of them without drift) and none else
    grip = torch.arange(T) < 10
    m = lap_metrics(e, x, u, x_ref, u_ref, torch.full((T,), 0.02), torch.full((T,), 0.01),
                    grip=grip)
    assert m["grip_fraction"] == pytest.approx(0.1)
    assert m["corner_drifting_fraction"] == pytest.approx(1.0)
    assert m["drifting_fraction"] == pytest.approx(0.95)


def test_config_errors_name_the_key(tmp_path, capsys):
    with pytest.raises(ConfigError, match=r"protocol\.lapz"):
        ExperimentConfig.from_dict({"protocol": {"lapz": 2}})
    with pytest.raises(ConfigError, match="mu"):
        ExperimentConfig.from_dict({"mu": [1.0, -0.5]})
    with pytest.raises(ConfigError, match="plant_kind"):
        ExperimentConfig.from_dict({"plant_kind": "carsim"})
    bad = tmp_path / "bad.toml"
    bad.write_text("[ocp]\nhorizont = 10\n")
    assert main(["laps", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "ocp.horizont" in capsys.readouterr().err


def test_sweep_command_on_a_short_run(tmp_path):
    cfg = small_toml(tmp_path / "small.toml", "max_steps = 15\n")     # in [protocol]
    # 15 steps finish no lap: exit 1 ("no lap finished"), the table is written all the same
    assert main(["sweep", "--mu", "1.0", "0.9", "--laps", "1", "--config", str(cfg),
                 "--out", str(tmp_path / "sweep")]) == 1
    table = (tmp_path / "sweep" / "table.md").read_text()
    assert "mu = 1.00" in table and "mu = 0.90" in table
    assert json.loads((tmp_path / "sweep" / "table.json").read_text())["mu"] == [1.0, 0.9]


def test_table_layout():
    from torchdrift.sim.closed_loop import RunResult

    lap = {"lap": 1, "rmse_lateral_m": 0.9, "max_lateral_m": 2.0, "avg_cost": 0.08,
           "avg_prediction_error": 0.015, "drifting": False, "steps": 10}
    res = RunResult(mu=[1.1, 1.0], laps=[[lap], []], failure=[None, "lap 1: spun out"],
                    wall_time=1.0, nominal_laps=[[{**lap, "rmse_lateral_m": 1.8}], [lap]],
                    nominal_failure=[None, None])
    md = table_markdown(res)
    assert "| RMSE lateral error (m) | 1 | GP | 0.9000 (no drift) | failed |" in md
    assert "| RMSE lateral error (m) | 1 | nominal | 1.8000 (no drift) | 0.9000 (no drift) |" in md
    assert "| RMSE lateral error (m) | 1 | GP / nominal | 0.50 | - |" in md


def test_masked_residual_masks_values_derivatives_and_selections():
    from torchdrift.sim.closed_loop import MaskedResidual
    from torchdrift.sim.synthetic import lqr_lap

    lap = lqr_lap(torch.tensor([25.0, 35.0]), steps=40, seed=4)
    trainer = GPTrainer(2, TrainerSettings(capacity=10, iterations=10, restarts=0))
    trainer.update(lap.x, lap.u, lap.x_next, lap.valid)
    gp = trainer.posterior()
    masked = MaskedResidual(gp, torch.tensor([True, False]))
    x, u = lap.x[:, :5], lap.u[:, :5]
    both = (*gp.jacobians(x, u), *gp.hessians(x, u))
    for a, b in zip(gp.derivatives(x, u), both, strict=True):      # one call, the same bits
        assert torch.equal(a, b)
    some = gp.derivatives(x, u, rows=torch.tensor([False, True]))  # Hessians of row 1 only
    assert all(torch.equal(a, b) for a, b in zip(some[:4], both[:4]))
    assert all(torch.equal(a[1], b[1]) and (a[0] == 0).all() for a, b in zip(some[4:], both[4:]))
    # the DDP term of the flagged scenario alone: the same bits as of both, masked
    from torchdrift.control.ilqr import linearize
    from torchdrift.dynamics.belief import BeliefDynamics, belief

    dyn, xs = BeliefDynamics(residual=gp), belief(x)
    costates = torch.randn(2, 4, 6, generator=torch.Generator().manual_seed(2))
    flags = torch.tensor([False, True])
    Czz = linearize(dyn, xs, u[:, :4], flags, costates)[2]
    ref = linearize(dyn, xs, u[:, :4], torch.tensor([True, True]), costates)[2]
    assert torch.equal(Czz[1], ref[1]) and (Czz[0] == 0).all() and ref[0].abs().max() > 0
    for full, part in ((gp.jacobians(x, u), masked.jacobians(x, u)),
                       (gp.hessians(x, u), masked.hessians(x, u)), (gp(x, u), masked(x, u)),
                       (both, masked.derivatives(x, u))):
        for f, p in zip(full, part, strict=True):
            torch.testing.assert_close(p[0], f[0])
            assert (p[1] == 0).all()
    one = masked.select(torch.tensor([1]))
    assert (one(x[1:], u[1:])[0] == 0).all()
    # twin rows: row 2 reuses scenario 0 switched off; the CasADi export (IPOPT's residual)
    # agrees with the torch one row by row
    rows = MaskedResidual(gp, torch.tensor([True, False, False]), torch.tensor([0, 1, 0]))
    mean = rows(torch.cat((x, x[:1])), torch.cat((u, u[:1])))[0]
    assert (mean[0] == gp(x, u)[0][0]).all() and (mean[1:] == 0).all()
    # blend weights scale the mean terms only, and follow the tensor (updated in place)
    weight = torch.tensor([0.25, 1.0])
    blended = MaskedResidual(gp, torch.tensor([True, True]), weight=weight)
    for full, part, means in ((gp.jacobians(x, u), blended.jacobians(x, u), (0, 2)),
                              (gp.hessians(x, u), blended.hessians(x, u), (0,)),
                              (both, blended.derivatives(x, u), (0, 2, 4)),
                              (gp(x, u), blended(x, u), (0,))):
        for i, (f, p) in enumerate(zip(full, part)):
            torch.testing.assert_close(p[0], f[0] * (0.25 if i in means else 1.0))
            torch.testing.assert_close(p[1], f[1])
    weight[0] = 0.0
    assert (blended(x, u)[0][0] == 0).all() and (blended.select(torch.tensor([0]))(
        x[:1], u[:1])[1] > 0).any()
    pytest.importorskip("casadi")
    fn, theta = rows.casadi_export()
    for row, b in ((0, 0), (1, 1), (2, 0)):
        m, _ = fn(x[b, 0].numpy(), u[b, 0].numpy(), theta[row])
        torch.testing.assert_close(torch.tensor(m.full()).flatten(), mean[row, 0])


def test_nominal_arm_equals_a_nominal_only_run(tmp_path):
    # Two laps of ~80 steps: the learning arm's GP is switched on after lap 1; its
    # nominal twin must stay exactly the run that never learns.
    proto = {"laps": 2, "max_steps": 110}
    res = ClosedLoop(small_config(protocol={**proto, "nominal_arm": True}), tmp_path,
                     progress=False).run()
    alone = ClosedLoop(small_config(protocol={**proto, "learn": False}), progress=False).run()
    R = res.records
    assert R["x"].shape[1] == 2
    assert (R["gp_var"][:, 0] > 0).any() and (R["gp_var"][:, 1] == 0).all()
    torch.testing.assert_close(R["x"][:, 1], alone.records["x"][:, 0], **SAME_X)
    torch.testing.assert_close(R["u"][:, 1], alone.records["u"][:, 0], **SAME_U)
    assert (R["x"][:, 0] - R["x"][:, 1]).abs().max() > 1e-3     # the GP changed the GP arm
    # The same states to SAME_X give the same lap metric to the same tolerance (the batch of
    # two and the batch of one round differently in the last bits).
    assert res.nominal_laps[0][0]["rmse_lateral_m"] == pytest.approx(
        alone.laps[0][0]["rmse_lateral_m"], rel=SAME_X["rtol"], abs=SAME_X["atol"])
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    scenario = metrics["scenarios"][0]
    assert [m["lap"] for m in scenario["nominal_laps"]] == [1]
    assert scenario["nominal_failure"] is None and "comparison" in scenario
    assert (tmp_path / "lap_01.npz").is_file() and (tmp_path / "nominal_lap_01.npz").is_file()
    assert load_laps(tmp_path)[0].num_scenarios == 1          # refit input: the GP arm only


def test_the_nominal_twin_shares_its_arms_solves_while_the_gp_is_off(monkeypatch):
    from torchdrift.control.admm import ADMMiLQR
    from torchdrift.dynamics.plant import ForceActuatedPlant

    solved, real, plant_step = [], ADMMiLQR.solve, ForceActuatedPlant.step

    def counted(self, *args, active=None, **kwargs):
        solved.append(int(active.sum()))
        return real(self, *args, active=active, **kwargs)

    def rounding_apart(self, state, u, dt):
        # the twin's row one ulp off, as two rows of a batch can round (seen in one CI
        # process): the drift amplifies that unless the twin gets its arm's state
        out = plant_step(self, state, u, dt).clone()
        out[1] = torch.nextafter(out[1], torch.full_like(out[1], math.inf))
        return out

    monkeypatch.setattr(ADMMiLQR, "solve", counted)
    monkeypatch.setattr(ForceActuatedPlant, "step", rounding_apart)
    proto = {"laps": 2, "max_steps": 90, "nominal_arm": True}
    res = ClosedLoop(small_config(protocol=proto), progress=False).run()
    monkeypatch.undo()
    R, lap1 = res.records, res.records["lap"][:, 0] == 1
    steps = int(lap1.sum())
    assert 0 < steps < 90
    assert solved == [1] * steps + [2] * (90 - steps)    # the GP arm differs from lap 2 on
    for key in ("u", "x_next"):          # the shared solve's input, the synced state
        assert torch.equal(R[key][lap1, 0], R[key][lap1, 1])
    # the measured state from the first synced step on (the start's equilibrium solve may
    # round the two rows apart, as one fresh-clone CI process did)
    assert torch.equal(R["x"][1:steps, 0], R["x"][1:steps, 1])
    every = ClosedLoop(small_config(protocol={**proto, "share_twin_solves": False}),
                       progress=False).run()
    torch.testing.assert_close(R["x"], every.records["x"], **SAME_X)
    torch.testing.assert_close(R["u"], every.records["u"], **SAME_U)


def test_the_gp_waits_for_gp_from_lap(tmp_path):
    # refit after lap 1 (a checkpoint is written) but not driven before lap 3: lap 2 of
    # both arms is still nominal, so the arms stay equal to the states' tolerance (two rows
    # of one batch round differently; over 110 closed-loop steps the ~1e-15 grows to ~3e-9
    # on some CPUs; a GP driven would move them by far more than SAME_X)
    proto = {"laps": 2, "max_steps": 110, "nominal_arm": True, "gp_from_lap": 3}
    res = ClosedLoop(small_config(protocol=proto), tmp_path, progress=False).run()
    assert (tmp_path / "gp_after_lap_01.pt").is_file()
    assert (res.records["gp_var"] == 0).all()
    torch.testing.assert_close(res.records["x"][:, 0], res.records["x"][:, 1], **SAME_X)
    with pytest.raises(ConfigError, match="gp_from_lap"):
        small_config(protocol={"gp_from_lap": 1})


def test_the_mpc_without_the_gp_or_with_its_mean_at_the_reference():
    # lap 2 with the GP in the equilibrium, the MPC's model nominal ("off") or nominal plus
    # the GP mean at this step's reference ("offset"): the references move away from the
    # nominal twin's, the GP's variance is still recorded, and with the offset the
    # reference is a fixed point of the MPC's model
    proto = {"laps": 2, "max_steps": 110, "nominal_arm": True}
    loops = {mode: ClosedLoop(small_config(protocol={**proto, "gp_in_mpc": mode}),
                              progress=False) for mode in ("off", "offset")}
    for loop in loops.values():
        rec = loop.run().records
        assert loop.gp_enabled.all()
        lap2 = rec["lap"][:, 0] == 2
        assert lap2.sum() > 10 and (rec["gp_var"][lap2, 0] > 0).all()
        assert (rec["x_ref"][lap2, 0] - rec["x_ref"][lap2, 1]).abs().max() > 1e-3
    assert loops["off"].mpc.residual is None
    offset = loops["offset"].mpc.residual
    x_ref, u_ref = rec["x_ref"][-1], rec["u_ref"][-1]
    gp_mean = loops["offset"]._gp(x_ref, u_ref)[0]
    torch.testing.assert_close(offset.offset, gp_mean)
    assert (gp_mean[0].abs() > 1e-4).any() and (gp_mean[1] == 0).all()   # the twin: none
    torch.testing.assert_close(NominalModel(small_config().nominal).step(x_ref, u_ref)
                               + offset.offset, x_ref, rtol=0, atol=1e-8)
    torch.testing.assert_close(offset(x_ref[:, None].expand(2, 4, 3), u_ref[:, None].expand(
        2, 4, 2))[0], gp_mean[:, None].expand(2, 4, 3))
    assert all((d == 0).all() for d in offset.jacobians(x_ref, u_ref)[1:])
    with pytest.raises(ConfigError, match="gp_in_mpc"):
        small_config(protocol={"gp_in_mpc": "off", "gp_in_equilibrium": False})
    with pytest.raises(ConfigError, match="gp_in_mpc"):
        small_config(protocol={"gp_in_mpc": "maybe"})


def test_online_gp_observations_update_the_dictionary_within_the_lap(tmp_path):
    from torchdrift.gp.checkpoint import load_checkpoint

    # lap 2 is the last: no refit after it, so the dictionary at the end is lap 1's
    # checkpoint plus what the online observations added
    proto = {"laps": 2, "max_steps": 110}
    online = ClosedLoop(small_config(protocol={**proto, "gp_online_every": 5}), tmp_path,
                        progress=False)
    res = online.run()
    after_lap_1 = load_checkpoint(tmp_path / "gp_after_lap_01.pt").dictionary.z
    assert not torch.equal(online.trainer.dictionary.z, after_lap_1)
    # the run without observations, against its own checkpoint (two runs may part at
    # roundoff, and a dictionary's choice of points can follow that)
    plain = ClosedLoop(small_config(protocol=proto), tmp_path / "plain", progress=False)
    plain_records = plain.run().records
    assert torch.equal(plain.trainer.dictionary.z,
                       load_checkpoint(tmp_path / "plain" / "gp_after_lap_01.pt").dictionary.z)
    lap2 = res.records["lap"][:, 0] == 2
    online_var, plain_var = res.records["gp_var"][lap2], plain_records["gp_var"][lap2]
    assert (online_var - plain_var).abs().max() > 1e-6 * plain_var.abs().max()
    with pytest.raises(ConfigError, match="gp_online_every"):
        small_config(protocol={"gp_online_every": -1})


def test_a_blended_gp_starts_at_zero_mean_and_full_variance(tmp_path):
    from torchdrift.gp.checkpoint import save_checkpoint
    from torchdrift.sim.synthetic import lqr_lap

    lap = lqr_lap(torch.tensor([15.0]), steps=60, seed=1)
    trainer = GPTrainer(1, TrainerSettings(capacity=20, iterations=30, restarts=0))
    assert trainer.update(lap.x, lap.u, lap.x_next, lap.valid).accepted
    save_checkpoint(trainer, tmp_path / "gp.pt")
    runs = [ClosedLoop(small_config(protocol={"max_steps": 4, "gp_blend_laps": blend}),
                       gp_checkpoint=tmp_path / "gp.pt", progress=False).run().records
            for blend in (0.0, 1.0)]
    at_once, blended = runs
    assert (blended["gp_mean"][0] == 0).all() and (blended["gp_var"][0] > 0).all()
    # the residual of a 0.1 s step does not fit a run at torchdrift's 0.05 s
    fast = ExperimentConfig.from_dict({**small_mapping(), "design": "torchdrift"})
    with pytest.raises(ConfigError, match=r"residual of a 0\.1 s step, this run steps 0\.05 s"):
        ClosedLoop(fast, gp_checkpoint=tmp_path / "gp.pt", progress=False).run()
    assert (at_once["gp_mean"][0] != 0).any()
    ratio = blended["gp_mean"][1, 0] / at_once["gp_mean"][1, 0]   # about 1 m of ~94 m
    assert 0 < float(ratio.mean()) < 0.05
    with pytest.raises(ConfigError, match="gp_blend_laps"):
        small_config(protocol={"gp_blend_laps": -1.0})


def test_gp_input_support_keeps_the_gp_rows_inputs_in_the_data_range(tmp_path):
    from torchdrift.gp.checkpoint import load_posterior, save_checkpoint
    from torchdrift.sim.synthetic import lqr_lap

    # data of a wider drift than the test track's (R = 40 m): the GP row meets the range
    lap = lqr_lap(torch.tensor([40.0]), steps=60, wander=0.0, seed=1)
    trainer = GPTrainer(1, TrainerSettings(capacity=20, iterations=30, restarts=0))
    assert trainer.update(lap.x, lap.u, lap.x_next, lap.valid).accepted
    save_checkpoint(trainer, tmp_path / "gp.pt")
    margin = 0.5
    lo, hi = load_posterior(tmp_path / "gp.pt").input_support(margin)
    lo, hi = lo[0, 3:], hi[0, 3:]                                  # [delta, F_xr]
    cfg = small_config(protocol={"max_steps": 20, "nominal_arm": True,
                                 "gp_input_support": margin})
    u = ClosedLoop(cfg, gp_checkpoint=tmp_path / "gp.pt", progress=False).run().records["u"]
    gp_row, twin = u[:, 0], u[:, 1]
    assert ((gp_row >= lo - 1e-9) & (gp_row <= hi + 1e-9)).all()
    assert ((twin < lo) | (twin > hi)).any()          # unbounded, the twin leaves the range
    assert (((gp_row - lo).abs() < 1e-6) | ((gp_row - hi).abs() < 1e-6)).any()  # and binds
    with pytest.raises(ConfigError, match="gp_input_support"):
        small_config(protocol={"gp_input_support": -1.0})


def test_a_variance_floor_changes_the_plan_not_the_recorded_variance(tmp_path):
    from torchdrift.gp.checkpoint import load_posterior, save_checkpoint
    from torchdrift.sim.synthetic import lqr_lap

    lap = lqr_lap(torch.tensor([15.0]), steps=60, seed=1)
    trainer = GPTrainer(1, TrainerSettings(capacity=20, iterations=30, restarts=0))
    assert trainer.update(lap.x, lap.u, lap.x_next, lap.valid).accepted
    save_checkpoint(trainer, tmp_path / "gp.pt")
    runs = [ClosedLoop(small_config(protocol={"max_steps": 1, "gp_variance_floor": floor},
                                    ocp={"variance_weight": 100.0}),
                       gp_checkpoint=tmp_path / "gp.pt", progress=False).run().records
            for floor in (None, 0.5)]
    assert (runs[1]["u"] - runs[0]["u"]).abs().max() > 1e-3     # the belief cost changed
    gp = load_posterior(tmp_path / "gp.pt")
    for rec in runs:                              # the records keep the posterior variance
        var = gp(rec["x"][0][:, None], rec["u"][0][:, None])[1][:, 0]
        torch.testing.assert_close(rec["gp_var"][0], var, rtol=1e-10, atol=0)
        assert (var > 0).all()
    with pytest.raises(ConfigError, match="gp_variance_floor"):
        small_config(protocol={"gp_variance_floor": 1.0})


def test_a_failed_arm_does_not_stop_its_twin(tmp_path):
    # A GP that claims a large yaw-rate residual the plant does not have: the GP arm
    # counter-acts it and fails; its nominal twin drives on.
    from torchdrift.gp.checkpoint import save_checkpoint
    from torchdrift.sim.synthetic import lqr_lap

    lap = lqr_lap(torch.tensor([15.0]), steps=60, seed=1)
    trainer = GPTrainer(1, TrainerSettings(capacity=20, iterations=30, restarts=0))
    fake = lap.x_next + torch.tensor([0.0, 0.0, -0.4])
    assert trainer.update(lap.x, lap.u, fake, lap.valid).accepted
    save_checkpoint(trainer, tmp_path / "bad.pt")
    cfg = small_config(protocol={"max_steps": 50, "nominal_arm": True})
    res = ClosedLoop(cfg, gp_checkpoint=tmp_path / "bad.pt", progress=False).run()
    assert res.failure[0] is not None and res.nominal_failure[0] is None
    assert bool(res.records["alive"][-1, 1]) and res.records["x"].shape[0] == 50


def test_arm_comparison_ratios():
    from torchdrift.sim.metrics import arm_comparison

    def lap(n, rmse):
        return {"lap": n, "steps": 10, "rmse_lateral_m": rmse, "max_lateral_m": 2 * rmse,
                "avg_cost": rmse}

    gp = [lap(1, 1.0), lap(2, 0.5), lap(3, 0.7)]
    nominal = [lap(1, 1.0), lap(2, 1.0), lap(3, 1.4)]
    c = arm_comparison(gp, nominal)
    assert c["controlled"]["rmse_lateral_m"] == pytest.approx(0.6 / 1.2)
    assert c["paper"]["rmse_lateral_m"] == pytest.approx(0.6)
    assert [p["rmse_lateral_m"] for p in c["per_lap"]] == pytest.approx([0.5, 0.5])
    assert not c["gp_failed_where_nominal_survived"]
    failed = arm_comparison(gp[:1], nominal)
    assert failed["gp_failed_where_nominal_survived"]
    assert failed["controlled"]["rmse_lateral_m"] is None
    # the nominal arm failed after lap 2: only lap 2 is compared
    nominal_failed = arm_comparison(gp, nominal[:2])
    assert nominal_failed["nominal_failed_where_gp_survived"]
    assert nominal_failed["controlled"]["rmse_lateral_m"] == pytest.approx(0.5)


def test_friction_step_changes_the_plant_at_the_configured_place_only():
    # A one-lap circle of ~94 m: step to 0.8 x mu halfway through lap 1, per scenario.
    cfg = small_config(mu=[1.0, 0.9], protocol={"max_steps": 60},
                       faults={"friction_step_factor": 0.8, "friction_step_lap": 1,
                               "friction_step_fraction": 0.5})
    loop = ClosedLoop(cfg, progress=False)
    res = loop.run()
    mu = res.records["mu"]                                         # [steps, rows]
    for b, mu0 in enumerate((1.0, 0.9)):
        length = float(loop.track.length[b])
        changed = (mu[:, b] != mu0).nonzero().flatten()
        assert len(changed) > 0 and (mu[changed, b] == pytest.approx(0.8 * mu0))
        first = int(changed[0])
        assert (mu[:first, b] == mu0).all() and (mu[first:, b] == mu[-1, b]).all()
        # where: at the first step whose position is past half a lap
        xy = res.records["pose"][:, b, :2]
        tracker, distance = FrenetTracker(loop.scenario_track(b), xy[:1]), []
        for p in xy:
            tracker.update(p[None])
            distance.append(float(tracker.distance))
        assert distance[first] >= 0.5 * length > distance[first - 1]


def test_sensor_noise_reaches_the_controller_not_the_plant():
    sigma = (0.05, 0.3, 0.3)
    cfg = small_config(protocol={"max_steps": 40},
                       faults={"noise_state": list(sigma), "noise_position": 0.05,
                               "noise_heading_deg": 0.3, "noise_seed": 3})
    loop = ClosedLoop(cfg, progress=False)
    noisy = loop.run()
    clean = ClosedLoop(small_config(protocol={"max_steps": 40}), progress=False).run()
    # the measured x_next of step k is the x of step k + 1 (one measurement per period)
    torch.testing.assert_close(noisy.records["x_next"][:-1], noisy.records["x"][1:])
    # the plant itself is noise-free: its true state differs from the measurement by
    # about sigma (checked on the first measurement, where both runs start equal)
    err = noisy.records["x"][0, 0] - clean.records["x"][0, 0]
    assert 0 < err.abs().max() < 5 * math.radians(0.3) + 5 * 0.05
    assert noisy.failure[0] is None
    # both arms of a scenario see the same draw: equal in lap 1, where both are nominal
    twins = ClosedLoop(small_config(protocol={"max_steps": 20, "nominal_arm": True},
                                    faults={"noise_state": list(sigma), "noise_seed": 3}),
                       progress=False).run()
    torch.testing.assert_close(twins.records["x"][:, 0], twins.records["x"][:, 1])


def test_input_excitation_is_applied_logged_shared_by_the_arms_and_kept_in_the_box():
    proto = {"max_steps": 6, "nominal_arm": True}
    excite = {"excitation_steering_deg": 1.0, "excitation_force": 1e5, "excitation_seed": 4}
    plain = ClosedLoop(small_config(mu=[1.0, 0.9], protocol=proto), progress=False).run()
    run = ClosedLoop(small_config(mu=[1.0, 0.9], protocol={**proto, **excite}),
                     progress=False).run()
    # the first step starts from the same state and plan: the logged input is the plan's
    # plus the seeded draw (one per scenario, the same for its twin), the force clamped
    draw = torch.randn(2, 2, generator=torch.Generator().manual_seed(4)).repeat(2, 1)
    u_plan, u = plain.records["u"][0], run.records["u"][0]
    torch.testing.assert_close(u[:, 0], u_plan[:, 0] + math.radians(1.0) * draw[:, 0])
    box = small_config().ocp
    torch.testing.assert_close(u[:, 1], torch.where(draw[:, 1] > 0, box.u_max[1], box.u_min[1]))
    assert (run.records["u"][..., 1].abs() <= 8000.0).all()
    torch.testing.assert_close(run.records["x"][:, :2], run.records["x"][:, 2:])  # twins
    # excitation_laps = 0: no lap excited, the plain run
    off = ClosedLoop(small_config(mu=[1.0, 0.9], protocol={**proto, **excite,
                                                           "excitation_laps": 0}),
                     progress=False).run()
    torch.testing.assert_close(off.records["u"], plain.records["u"], **SAME_U)
    with pytest.raises(ConfigError, match="excitation_force"):
        small_config(protocol={"excitation_force": -1.0})


def test_a_slower_servo_scales_the_plant_steering_rate():
    cfg = small_config(faults={"steering_rate_factor": 0.5})
    assert cfg.plant_params().steering_rate_limit == pytest.approx(
        0.5 * cfg.force_plant.steering_rate_limit)
    wheel = small_config(plant_kind="wheel", faults={"steering_rate_factor": 0.5})
    assert wheel.plant_params().steering_rate_max == pytest.approx(
        0.5 * wheel.wheel_plant.steering_rate_max)
    with pytest.raises(ConfigError, match="steering_rate_factor"):
        small_config(faults={"steering_rate_factor": 0.0})


def test_a_row_that_finished_its_laps_waits_frozen_for_the_others():
    # Two frictions drift at different speeds on the same circle: the row that finishes
    # its lap first must then neither drive on, nor count more laps, nor fail.
    cfg = small_config(mu=[1.0, 0.9], protocol={"laps": 1, "max_steps": 200})
    res = ClosedLoop(cfg, progress=False).run()
    assert [len(laps) for laps in res.laps] == [1, 1] and res.failure == [None, None]
    laps, x = res.records["lap"], res.records["x"]
    waited = [b for b in (0, 1) if (laps[:, b] == 2).any()]
    assert len(waited) == 1                                         # one finished first
    b = waited[0]
    finished = int((laps[:, b] == 2).nonzero()[0])
    assert laps.shape[0] - finished > 1                             # and did wait
    assert (x[finished:, b] == x[finished, b]).all()               # frozen
    assert (res.records["solver_status"][finished:, b] == SolverStatus.SKIPPED).all()


def test_gp_reference_proximity_weighs_the_gp_by_the_cars_nearness_to_its_reference():
    from torchdrift.sim.synthetic import lqr_lap

    lap = lqr_lap(torch.tensor([25.0]), steps=40, seed=4)
    trainer = GPTrainer(1, TrainerSettings(capacity=10, iterations=10, restarts=0))
    trainer.update(lap.x, lap.u, lap.x_next, lap.valid)
    loop = ClosedLoop(small_config(mu=[1.0], protocol={"gp_reference_proximity": True}),
                      progress=False)
    loop._build()
    assert loop._blend is not None                      # the weight the GP rows read
    rows = loop.rows                                     # the scenario and its nominal twin
    loop._gp = MaskedResidual(trainer.posterior(), torch.tensor([True, False]),
                              torch.zeros(rows, dtype=torch.long))
    x_ref, u_ref = lap.x[0, :1].expand(rows, 3), lap.u[0, :1].expand(rows, 2)
    loop._update_proximity(x_ref, x_ref, u_ref)          # at its reference: full weight
    torch.testing.assert_close(loop._proximity, torch.ones(rows, dtype=torch.float64))
    grip = x_ref - torch.tensor([0.0, -0.4, 0.0])          # the slip gone: a grip corner
    loop._update_proximity(grip, x_ref, u_ref)
    expected = trainer.posterior().correlation(grip[:1], u_ref[:1], x_ref[:1], u_ref[:1])
    torch.testing.assert_close(loop._proximity, expected.mean(-1).expand(rows))
    assert float(loop._proximity[0]) < 0.5
    loop._gp = MaskedResidual(ConstantResidual(torch.zeros(1, 3)), torch.tensor([True, False]),
                              torch.zeros(rows, dtype=torch.long))
    with pytest.raises(ConfigError, match="gp_reference_proximity"):
        loop._update_proximity(x_ref, x_ref, u_ref)


def test_gp_drift_gate_weighs_the_gp_by_the_cars_counter_steered_body_slip():
    loop = ClosedLoop(small_config(mu=[1.0], protocol={"gp_drift_gate": 5.0}), progress=False)
    beta = torch.tensor([-0.05, -math.radians(7.5), -0.3, 0.3], dtype=torch.float64)
    x = torch.stack((torch.full_like(beta, 12.0), beta, torch.full_like(beta, 0.6)), -1)
    # grip (2.9 deg), half-way (7.5 of 5-10 deg), a drift, a slip with the yaw rate's sign
    torch.testing.assert_close(loop._drift_weight(x), torch.tensor([0.0, 0.5, 1.0, 0.0],
                                                                   dtype=torch.float64))
    assert ClosedLoop(small_config(mu=[1.0]), progress=False)._drift_weight(x) == 1.0
    for bad in (0.0, -5.0, 90.0):
        with pytest.raises(ConfigError, match="gp_drift_gate"):
            small_config(protocol={"gp_drift_gate": bad})


def test_gp_slip_guard_mutes_the_gp_beyond_the_nominal_laps_body_slip():
    # Two scenarios; lap 1 without a GP at 30 deg of counter-steered body slip at most (a
    # 40 deg slip with the yaw rate's sign does not count), then scenario 0's GP drives.
    loop = ClosedLoop(small_config(mu=[1.0, 0.9], protocol={"gp_slip_guard": 3.0}),
                      progress=False)
    loop._build()
    assert loop._blend is not None                   # the guard weighs the GP mean
    assert ClosedLoop(small_config(mu=[1.0]), progress=False)._slip_weight(None) == 1.0

    def lap(number, deepest_deg):
        beta = -torch.tensor([[10.0, deepest_deg, 20.0], [10.0, 30.0, -40.0]]).deg2rad()
        x = torch.stack((torch.full_like(beta, 12.0), beta, torch.full_like(beta, 0.6)), -1)
        arrays = {"x": x, "valid": torch.tensor([[True, True, True], [True, True, True]])}
        loop._guard_slip(arrays, torch.tensor([True, True]), number)
        return loop._slip_trust.tolist()

    assert lap(1, 30.0) == [1.0, 1.0]
    loop._gp_on_at[0] = float(loop.track.length[0])  # the GP from lap 2 on
    assert lap(2, 32.9) == [1.0, 1.0]                # within 3 deg
    assert lap(3, 33.5) == [0.5, 1.0]                # deeper: halved, and again
    assert lap(4, 40.0) == [0.25, 1.0]
    assert float(loop._nominal_slip[1]) == pytest.approx(math.radians(30.0))
    # within a lap: no GP while the slip is more than 3 deg deeper than lap 1 went
    beta = -torch.tensor([32.0, 33.5]).deg2rad()
    x = torch.stack((torch.full_like(beta, 12.0), beta, torch.full_like(beta, 0.6)), -1)
    assert loop._slip_weight(x).tolist() == [0.25, 0.0]
    for bad in (0.0, 90.0):
        with pytest.raises(ConfigError, match="gp_slip_guard"):
            small_config(protocol={"gp_slip_guard": bad})


def test_gp_force_margin_keeps_the_gp_references_drive_force_near_the_nominal_ones():
    # A GP that says the car accelerates less than the model (0.05 m/s a step, a heavier
    # car) asks for ~20 % more drive force in its drift equilibrium.
    def references(margin):
        protocol = {"gp_force_margin": margin, "nominal_arm": True, "gp_in_equilibrium": True}
        loop = ClosedLoop(small_config(mu=[1.0], protocol=protocol), progress=False)
        loop._build()
        loop._gp = MaskedResidual(ConstantResidual(torch.tensor([[-0.05, 0.0, 0.0]])),
                                  torch.tensor([True, False]), torch.zeros(2, dtype=torch.long))
        k = torch.full((2, 1), 1 / 15.0, dtype=torch.float64)
        guess_x = torch.tensor([[[10.0, -0.4, 0.6]]] * 2, dtype=torch.float64)
        guess_u = torch.tensor([[[-0.3, 3000.0]]] * 2, dtype=torch.float64)
        return loop._equilibria(k, guess_x, guess_u)

    (x_free, u_free), (x_kept, u_kept) = references(None), references(0.1)
    nominal = u_free[1, 0, 1]                                # the twin: no GP
    assert u_free[0, 0, 1] > 1.15 * nominal
    torch.testing.assert_close(u_kept[0, 0, 1], 1.1 * nominal)       # the margin, met
    share = (u_kept[0, 0, 1] - nominal) / (u_free[0, 0, 1] - nominal)
    torch.testing.assert_close(x_kept[0], x_free[1] + share * (x_free[0] - x_free[1]))
    torch.testing.assert_close(x_kept[1], x_free[1])                  # the twin unchanged
    # a GP that asks for less drive force is taken as it is
    gentle = ClosedLoop._gentle(x_free, u_free.flip(0), x_free, u_free,
                                torch.ones(2, 1, 1, dtype=torch.bool), 0.0)
    torch.testing.assert_close(gentle[1][0], u_free[1])            # (row 0: less force)
    with pytest.raises(ConfigError, match="gp_force_margin"):
        small_config(protocol={"gp_force_margin": -0.1})


def test_gp_equilibrium_fallback_takes_the_nominal_equilibrium_where_the_gps_has_none():
    # A GP claiming 2 rad/s more yaw rate every step: no tire force balances it, so its
    # drift equilibrium does not converge. Without the fallback the GP row keeps its last
    # reference (the Newton guess); with it, the nominal model's (its twin's) equilibrium.
    def references(fallback):
        protocol = {"gp_equilibrium_fallback": fallback, "nominal_arm": True,
                    "gp_in_equilibrium": True}
        loop = ClosedLoop(small_config(mu=[1.0], protocol=protocol), progress=False)
        loop._build()
        loop._gp = MaskedResidual(ConstantResidual(torch.tensor([[0.0, 0.0, 2.0]])),
                                  torch.tensor([True, False]), torch.zeros(2, dtype=torch.long))
        k = torch.full((2, 1), 1 / 15.0, dtype=torch.float64)
        guess_x = torch.tensor([[[10.0, -0.4, 0.6]]] * 2, dtype=torch.float64)
        guess_u = torch.tensor([[[-0.3, 3000.0]]] * 2, dtype=torch.float64)
        return loop._equilibria(k, guess_x, guess_u), (guess_x, guess_u)

    (x_held, u_held), (guess_x, guess_u) = references(False)
    torch.testing.assert_close(x_held[0], guess_x[0])              # held: the guess
    torch.testing.assert_close(u_held[0], guess_u[0])
    assert float(x_held[1, 0, 0]) > 11.0                           # the twin's converged
    (x_back, u_back), _ = references(True)
    torch.testing.assert_close(x_back, x_held[1].expand_as(x_back))   # both rows: nominal
    torch.testing.assert_close(u_back, u_held[1].expand_as(u_back))


def test_gp_reference_rate_moves_the_gps_correction_of_the_references_at_a_bounded_rate():
    # The GP's references 1 m/s faster than the nominal model's (and more drive force): at
    # 2 m/s^2 the correction grows by 2 dt m/s a step, its entries in proportion, from
    # none; where an equilibrium did not converge the references and the kept correction
    # stay as they are.
    loop = ClosedLoop(small_config(mu=[1.0], protocol={"gp_reference_rate": 2.0}),
                      progress=False)
    loop._build()
    step = 2.0 * loop.config.protocol.dt
    x_nominal = torch.tensor([[[12.0, -0.45, 0.6]]] * 2, dtype=torch.float64)
    u_nominal = torch.tensor([[[-0.35, 3000.0]]] * 2, dtype=torch.float64)
    shift_x = torch.tensor([1.0, -0.05, 0.04], dtype=torch.float64)
    shift_u = torch.tensor([0.01, 400.0], dtype=torch.float64)
    x, u = x_nominal + shift_x, u_nominal + shift_u
    both = torch.tensor([True, False])[:, None, None]
    for n in (1, 2):
        x_out, u_out = loop._rate_limited(x, u, x_nominal, u_nominal, both, step)
        torch.testing.assert_close(x_out[0], x_nominal[0] + n * step * shift_x)
        torch.testing.assert_close(u_out[0], u_nominal[0] + n * step * shift_u)
        torch.testing.assert_close(x_out[1], x[1])                   # not converged: as is
    assert float(loop._reference_correction[1].abs().max()) == 0.0
    for _ in range(10):                                              # reached, then held
        x_out, _ = loop._rate_limited(x, u, x_nominal, u_nominal, both, step)
    torch.testing.assert_close(x_out[0], x[0])
    for bad in (0.0, -1.0, math.inf):
        with pytest.raises(ConfigError, match="gp_reference_rate"):
            small_config(protocol={"gp_reference_rate": bad})


def test_gp_trust_fades_a_gp_that_predicts_worse_than_the_nominal_model_and_back():
    loop = ClosedLoop(small_config(mu=[1.0, 1.0], protocol={"gp_trust_steps": 2}),
                      progress=False)
    loop._build()
    loop._gp_on_at[:] = 0.0
    x, u = torch.tensor([[12.0, -0.4, 0.6]] * 2), torch.tensor([[-0.3, 2000.0]] * 2)
    model_error = torch.tensor([[0.2, 0.0, 0.0]] * 2)       # the plant minus the nominal step
    driving = torch.ones(2, dtype=torch.bool)
    # row 0's GP predicts that error exactly, row 1's misses it by three times its size
    loop._gp = MaskedResidual(ConstantResidual(torch.tensor(
        [[0.2, 0.0, 0.0], [-0.4, 0.0, 0.0]])), driving)
    for _ in range(3):
        loop._update_trust(x, u, model_error, driving)
    assert loop._trust.tolist() == [1.0, 0.0]
    # row 1's GP refit to the truth: its average error falls below the nominal's, trust returns
    loop._gp = MaskedResidual(ConstantResidual(torch.tensor(
        [[0.2, 0.0, 0.0], [0.2, 0.0, 0.0]])), driving)
    trust = []
    for _ in range(4):
        loop._update_trust(x, u, model_error, driving)
        trust.append(float(loop._trust[1]))
    assert trust[0] < 1.0 and trust[-1] == 1.0
    with pytest.raises(ConfigError, match="gp_trust_steps"):
        small_config(protocol={"gp_trust_steps": -1})


def test_the_ipopt_comparison_names_the_path_state_ocp_it_cannot_build():
    # IPOPT builds the paper's OCP; the default design's path-error states are named, with
    # the way out, before any step runs.
    cfg = ExperimentConfig.from_dict({**small_mapping(), "design": "torchdrift"})
    assert cfg.ocp.path_states
    with pytest.raises(ConfigError, match=r"configs/paper\.toml"):
        ClosedLoop(cfg, compare_ipopt=True, progress=False).run()


def test_curvature_learning_probes_after_lap_two_and_reports_the_gain_per_lap():
    # A short clothoid track (R 15-18 m, ~90 steps a lap): lap 1 teaches nothing, lap 2
    # sets a probe with the sign of its error's slope on the curvature deviation; laps 1-2
    # are those of a run without it, lap 3's references differ.
    track = {"r_min": 15.0, "r_max": 18.0, "transition": 10.0, "tight_arc": 10.0}
    kwargs = dict(mu=[1.0], track=track, protocol={"laps": 3, "max_steps": 400})
    plain = ClosedLoop(small_config(**kwargs), progress=False).run()
    loop = ClosedLoop(small_config(path={"curvature_learning_gain": 0.7}, **kwargs),
                      progress=False)
    res = loop.run()
    assert res.failure == [None] and plain.failure == [None]
    gains = [lap["curvature_gain"] for lap in res.laps[0]]
    lap = res.records["lap"][:, 0]
    two = (lap == 2) & res.records["alive"][:, 0]
    foot = project(loop.scenario_track(0), res.records["pose"][two, 0, :2])
    slope = (res.records["e"][two, 0] * (foot.k_p - loop._mean_curvature[0])).sum()
    assert gains[:2] == [0.0, 0.0] and gains[2] == pytest.approx(0.1 * float(slope.sign()))
    earlier = int((lap <= 2).sum())
    assert int((plain.records["lap"][:, 0] <= 2).sum()) == earlier
    torch.testing.assert_close(res.records["x_ref"][:earlier], plain.records["x_ref"][:earlier],
                               **SAME_X)
    third = res.records["x_ref"][earlier:earlier + 20]
    assert not torch.allclose(third, plain.records["x_ref"][earlier:earlier + 20])


def test_a_car_out_of_its_drift_gets_a_grip_turn_until_it_is_back():
    # path.recovery_slip: a row over-rotating beyond the reference's slip by more than the
    # setting, or yawing against the path, tracks the grip turn of the path's curvature
    # (grip_turn) until its slip is within 5 deg with the yaw rate turning with the path;
    # the other rows keep their drift references; the records say when.
    from torchdrift.path.tracking import grip_turn

    cfg = small_config(mu=[1.0, 1.0, 1.0], path={"recovery_slip": 15.0},
                       protocol={"max_steps": 2})
    loop = ClosedLoop(cfg, progress=False)
    result = loop.run()
    assert result.records["recovering"].shape == (2, 3)
    k = torch.full((3, 1), 1 / 15.0, dtype=torch.float64)
    x_refs = torch.tensor([[[10.0, -0.5, 0.67]]] * 3, dtype=torch.float64)
    u_refs = torch.tensor([[[-0.35, 3000.0]]] * 3, dtype=torch.float64)
    driving = torch.ones(3, dtype=torch.bool)
    x = torch.tensor([[9.0, -0.5 - math.radians(20.0), 0.7],       # over-rotating
                      [10.0, -0.5, 0.67],                           # drifting
                      [12.0, 0.05, -0.5]], dtype=torch.float64)     # yawing against
    xr, ur = loop._grip_turns(x, None, k[:, 0], k, x_refs, u_refs, driving)
    assert loop._recovering.tolist() == [True, False, True]
    x_grip, u_grip = grip_turn(k, x[:, 0], loop.nominal.params.mu * torch.ones(3),
                               loop.nominal.params.vehicle.a, loop.nominal.params.vehicle.b)
    for row in (0, 2):
        torch.testing.assert_close(xr[row], x_grip[row])
        torch.testing.assert_close(ur[row], u_grip[row])
    assert torch.equal(xr[1], x_refs[1]) and torch.equal(ur[1], u_refs[1])
    # back: row 0 within 5 deg and turning with the path; row 2 still against; row 1
    # over-rotating by less than the setting stays in its drift
    x = torch.tensor([[9.0, -0.03, 0.6], [10.0, -0.5 - math.radians(10.0), 0.67],
                      [12.0, 0.03, -0.4]], dtype=torch.float64)
    xr, _ = loop._grip_turns(x, None, k[:, 0], k, x_refs, u_refs, driving)
    assert loop._recovering.tolist() == [False, False, True]
    assert torch.equal(xr[0], x_refs[0])
    loop._grip_turns(x, None, k[:, 0], k, x_refs, u_refs, torch.tensor([True, True, False]))
    assert not loop._recovering.any()                           # a row that stopped


def test_drift_both_ways_asks_for_the_mirrored_drift_in_a_right_hand_corner():
    # path.drift_both_ways: a right-hand reference curvature gets the mirror image of the
    # left-hand drift (V and F_xr the same, beta, r and delta negated), from a left-hand
    # guess; and a right-hand bend tighter than the grip curvature is no grip section
    from torchdrift.equilibrium import solve_drift_equilibrium

    cfg = small_config(mu=[1.0, 1.0], path={"drift_both_ways": True, "grip_curvature": 0.02},
                       protocol={"max_steps": 2, "nominal_arm": False})
    loop = ClosedLoop(cfg, progress=False)
    loop.run()
    assert loop.rows == 2
    left = solve_drift_equilibrium(torch.tensor([0.04, 0.04], dtype=torch.float64),
                                   cfg.protocol.steering, loop.nominal.params)
    x, u = loop._equilibria(torch.tensor([[0.04], [-0.04]], dtype=torch.float64),
                            left.x[:, None], left.u[:, None])
    flip_x = torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)
    flip_u = torch.tensor([-1.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(x[1], x[0] * flip_x, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(u[1], u[0] * flip_u, rtol=1e-9, atol=1e-6)
    assert float(u[1, 0, 0]) > 0 > float(x[1, 0, 2])
    track = loop.scenario_track(0)
    fr = project(track, track.at(torch.zeros(2, dtype=torch.float64))[0])
    k = torch.tensor([0.04, -0.04], dtype=torch.float64)
    refs = (x, u)
    loop._grip_turns(torch.stack((x[0, 0], x[1, 0])), fr, k, k[:, None], *refs,
                     torch.ones(2, dtype=torch.bool))
    assert not loop._in_grip_section.any()


def test_a_car_that_did_not_drift_its_lap_corners_in_grip_from_then_on():
    # path.min_drift_fraction: a lap that drifted less than that share of its drift
    # corners (a road grippier than the controller believes: the rear never breaks loose)
    # puts its row in grip from the next step on, a grip section everywhere; a row that
    # drifted its lap keeps the drift references
    cfg = small_config(mu=[1.6, 1.0], path={"grip_curvature": 0.02, "min_drift_fraction": 0.5},
                       protocol={"laps": 2, "learn": False})
    loop = ClosedLoop(cfg, progress=False)
    result = loop.run()
    assert result.failure == [None, None]
    grippy, nominal = ([m["corner_drifting_fraction"] for m in laps] for laps in loop._laps)
    assert grippy[0] < 0.5 and loop._laps[0][1]["grip_fraction"] == 1.0
    assert nominal[0] >= 0.5 and [m["grip_fraction"] for m in loop._laps[1]] == [0.0, 0.0]
    lap = result.records["lap"][:, 0]
    assert not result.records["grip_section"][lap == 1, 0].any()
    assert result.records["grip_section"][lap == 2, 0].all()
    # the same road without it: drift references in both laps
    plain = ClosedLoop(small_config(mu=[1.6], path={"grip_curvature": 0.02},
                                    protocol={"laps": 2, "learn": False}), progress=False)
    plain.run()
    assert [m["grip_fraction"] for m in plain._laps[0]] == [0.0, 0.0]


def test_references_that_switch_between_drift_and_grip_restart_the_mpc_cold():
    # path.cold_start_at_switch: the driving rows whose references switched between a
    # drift and a grip turn since the last step (a recovery or a grip section begun or
    # ended) are MPC.step's restart rows; off: none
    cfg = small_config(mu=[1.0] * 3, path={"grip_curvature": 0.02, "recovery_slip": 15.0,
                                           "cold_start_at_switch": True},
                       protocol={"max_steps": 1})
    loop = ClosedLoop(cfg, progress=False)
    loop.run()
    driving = torch.ones(3, dtype=torch.bool)
    assert not loop._switched_references(driving).any()          # drift references
    loop._in_grip_section[:] = torch.tensor([True, False, False])
    loop._recovering[:] = torch.tensor([False, True, False])
    assert loop._switched_references(driving).tolist() == [True, True, False]
    assert not loop._switched_references(driving).any()          # still in grip: no switch
    loop._recovering[1] = False
    assert loop._switched_references(torch.tensor([True, False, True])).tolist() == [
        False, False, False]                                      # row 1 not driving
    off = ClosedLoop(small_config(mu=[1.0], path={"grip_curvature": 0.02},
                                  protocol={"max_steps": 1}), progress=False)
    off.run()
    assert off._switched_references(torch.ones(1, dtype=torch.bool)) is None


def test_a_path_too_straight_to_drift_is_driven_in_grip_at_a_speed_it_can_brake_from():
    # path.grip_curvature: where the path's curvature at the preview point is below the
    # setting (rising above 1.15 x it to leave), the references are the grip turn of the
    # path's curvature (a bend the other way included) at the car's speed, at most the
    # speed from which it brakes at grip_braking mu g to the drift speed ahead and at
    # least the tightest drift's in range (no ratchet down with the drag), and out of it
    # (path.drift_entry_braking) a drift no faster than it can brake from for the corner
    # ahead; the other
    # rows keep their drift references; the records and lap metrics say where.
    from torchdrift.path.frenet import project
    from torchdrift.path.tracking import braking_curvature, grip_turn

    cfg = small_config(mu=[1.0] * 4, path={"grip_curvature": 0.02, "grip_braking": 0.3,
                                           "drift_entry_braking": True},
                       protocol={"max_steps": 2})
    loop = ClosedLoop(cfg, progress=False)
    result = loop.run()
    assert result.records["grip_section"].shape == (2, 4)
    assert not result.records["grip_section"].any()        # R = 15 m: a drift all the way
    # a stadium (two R = 15 m half circles, 30 m straights): from the start (the tightest
    # point, at the end of a half circle) into a grip section once the preview is on the
    # straight
    half = torch.linspace(-math.pi / 2, math.pi / 2, 7)[:-1].tolist()
    stadium = ([(x, -15.0) for x in (-15.0, -5.0, 5.0)]
               + [(15 + 15 * math.cos(t), 15 * math.sin(t)) for t in half]
               + [(x, 15.0) for x in (15.0, 5.0, -5.0)]
               + [(-15 - 15 * math.cos(t), -15 * math.sin(t)) for t in half])
    straight = ClosedLoop(small_config(track={"waypoints": stadium},
                                       path={"grip_curvature": 0.02},
                                       protocol={"max_steps": 3}), progress=False).run()
    grip = straight.records["grip_section"][:, 0]
    assert not grip[0] and grip[-1] and straight.failure == [None]
    # the same stadium listed clockwise (its mirror image) is driven as the mirror of
    # that: the same records, in the mirror's frame
    clockwise = ClosedLoop(small_config(track={"waypoints": [(x, -y) for x, y in stadium]},
                                        path={"grip_curvature": 0.02},
                                        protocol={"max_steps": 3}), progress=False)
    mirrored = clockwise.run()
    assert clockwise.scenario_track(0).mirrored
    for name in ("x", "u", "pose", "e", "x_ref", "u_ref", "grip_section"):
        torch.testing.assert_close(mirrored.records[name], straight.records[name],
                                   rtol=1e-9, atol=1e-9)
    track = loop.scenario_track(0)
    fr = project(track, track.at(torch.zeros(4, dtype=torch.float64))[0])
    k_track = torch.tensor([0.01, 0.03, 0.022, -0.01], dtype=torch.float64)
    k = k_track[:, None] + 0.001                                   # with the PID's dk
    x_refs = torch.tensor([[[13.0, -0.5, 0.7]]] * 4, dtype=torch.float64)
    u_refs = torch.tensor([[[-0.35, 3000.0]]] * 4, dtype=torch.float64)
    x = torch.tensor([[25.0, -0.1, 0.2], [13.0, -0.5, 0.7], [20.0, -0.1, 0.3],
                      [10.0, 0.02, -0.1]], dtype=torch.float64)
    driving = torch.ones(4, dtype=torch.bool)
    loop._in_grip_section[2] = True                                # already in one
    xr, ur = loop._grip_turns(x, fr, k_track, k, x_refs, u_refs, driving)
    assert loop._in_grip_section.tolist() == [True, False, True, True]
    mu = loop.nominal.params.mu * torch.ones(4, dtype=torch.float64)
    vehicle = loop.nominal.params.vehicle
    a_y = torch.full((4,), 13.0 * 0.7, dtype=torch.float64)
    k_brake = braking_curvature(track, fr, x[:, 0], a_y, 0.3 * mu * vehicle.g)
    slowest = torch.sqrt(a_y / loop._k_bounds[1][:, 0])     # the tightest drift in range
    speed = torch.minimum(torch.maximum(x[:, 0], slowest), torch.sqrt(a_y / k_brake))
    assert float(speed[0]) < 25.0                                # braking for R = 15 m ahead
    assert 10.0 < float(speed[3]) == float(slowest[3])           # not slower than that drift
    x_grip, u_grip = grip_turn(k, speed, mu, vehicle.a, vehicle.b)
    for row in (0, 2, 3):
        torch.testing.assert_close(xr[row], x_grip[row])
        torch.testing.assert_close(ur[row], u_grip[row])
    assert float(xr[3, 0, 2]) < 0 and float(ur[3, 0, 0]) < 0     # the other way, in grip
    assert torch.equal(xr[1], x_refs[1]) and torch.equal(ur[1], u_refs[1])
    # leaving: row 2 above 1.15 x the setting, row 0 above it but not by 1.15
    k_track = torch.tensor([0.021, 0.03, 0.0235, -0.01], dtype=torch.float64)
    loop._grip_turns(x, fr, k_track, k_track[:, None], x_refs, u_refs, driving)
    assert loop._in_grip_section.tolist() == [True, False, False, True]
    # ... row 2, out of its grip section, enters the drift no faster than it can brake
    # from for the R = 15 m ahead, until nothing ahead needs that (drift_entry_braking)
    assert loop._entering_drift.tolist() == [False, False, True, False]
    k_entry = loop._drift_entry(fr, x, x_refs, k_track[:, None])
    assert float(k_brake[2]) > 0.0235 and loop._entering_drift.tolist()[2]
    torch.testing.assert_close(k_entry[2, 0], k_brake[2])
    assert torch.equal(k_entry[[0, 1, 3]], k_track[[0, 1, 3], None])
    loop._drift_entry(fr, x, x_refs, k_brake[:, None] + 1e-6)
    assert not loop._entering_drift.any()
    loop._grip_turns(x, fr, k_track, k_track[:, None], x_refs, u_refs,
                     torch.tensor([False, True, True, True]))
    assert loop._in_grip_section.tolist() == [False, False, False, True]   # a row that stopped
