"""Scenarios as data: per-scenario cars and tracks in one batch, grids, CSV sets, Ray."""

import csv
import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import small_config, small_mapping, small_toml

from torchdrift.cli import main
from torchdrift.dynamics import NominalModel, NominalParams
from torchdrift.dynamics.nominal import VehicleParams
from torchdrift.dynamics.plant import ForceActuatedPlantParams, make_plant
from torchdrift.errors import ConfigError
from torchdrift.params import select_params, stack_params
from torchdrift.path import Track, clothoid_track
from torchdrift.path.frenet import project
from torchdrift.path.track import TrackSet
from torchdrift.sim.closed_loop import ClosedLoop
from torchdrift.sim.report import rows_match
from torchdrift.sim.scenario_set import ScenarioSet, describe
from torchdrift.sim.scenarios import ScenarioBatch
from torchdrift.sim.sweep import run_scenario_set

HEAVY = VehicleParams(m=1400.0, I_z=1300.0, a=1.1, b=1.25)


def test_stacked_parameters_drive_each_row_like_its_own_car():
    cars = [ForceActuatedPlantParams(),
            replace(ForceActuatedPlantParams(), vehicle=HEAVY, B=9.0, steering_rate_limit=0.8)]
    plant = make_plant("force", stack_params(cars), mu=torch.tensor([1.0, 0.8]))
    x0 = torch.tensor([[12.0, -0.3, 0.5], [11.0, -0.2, 0.4]])
    u = torch.tensor([[-0.35, 2500.0], [-0.1, 1500.0]])
    state = plant.step(plant.initial_state(x0, u0=u.flip(0)), u, 0.1)
    for b, (car, mu) in enumerate(zip(cars, (1.0, 0.8))):
        alone = make_plant("force", car, mu=torch.tensor([mu]))
        own = alone.step(alone.initial_state(x0[b:b + 1], u0=u.flip(0)[b:b + 1]), u[b:b + 1], 0.1)
        torch.testing.assert_close(state[b:b + 1], own, rtol=0, atol=1e-12)

    models = [NominalParams(), NominalParams(mu=0.8, vehicle=HEAVY)]
    nominal = NominalModel(stack_params(models))
    x = x0[:, None].expand(2, 4, 3).clone()           # [B, T, 3]: per-scenario fields broadcast
    out = nominal.step(x, u[:, None].expand(2, 4, 2))
    for b, p in enumerate(models):
        torch.testing.assert_close(out[b], NominalModel(p).step(x[b], u[b].expand(4, 2)))
    heavy = nominal.select(torch.tensor([1]))
    torch.testing.assert_close(heavy.step(x[1:], u[1:, None].expand(1, 4, 2)), out[1:])
    assert select_params(stack_params(models), torch.tensor([1, 1])).mu.tolist() == [0.8, 0.8]


def test_fields_that_choose_code_paths_must_agree_within_a_batch():
    with pytest.raises(ConfigError, match="max_substep' differs"):
        stack_params([ForceActuatedPlantParams(), ForceActuatedPlantParams(max_substep=0.005)])
    with pytest.raises(ConfigError, match="friction_ellipse_ratio' differs"):
        stack_params([NominalParams(), NominalParams(friction_ellipse_ratio=1.0)])


def test_track_set_projects_each_row_onto_its_own_track():
    th = np.linspace(0, 2 * math.pi, 40, endpoint=False)
    tracks = [clothoid_track(), Track.from_waypoints(np.stack((30 * np.cos(th),
                                                               20 * np.sin(th)), 1))]
    rows = torch.tensor([1, 0, 1])
    both = TrackSet(tracks, rows)
    s = torch.tensor([10.0, 200.0, 90.0])
    xy = torch.stack([tracks[int(t)].at(s[i:i + 1])[0][0] for i, t in enumerate(rows)])
    xy = xy + torch.tensor([[0.5, -0.3], [1.0, 0.2], [-0.4, 0.4]])
    together = project(both, xy)
    for i, t in enumerate(rows.tolist()):
        alone = project(tracks[t], xy[i:i + 1])
        for field in ("s", "e", "phi_p", "k_p"):
            torch.testing.assert_close(getattr(together, field)[i:i + 1], getattr(alone, field))
    assert both.length.tolist() == [tracks[1].length, tracks[0].length, tracks[1].length]


def test_a_mixed_batch_equals_its_single_runs():
    # two tracks, two cars, two frictions, two starts, two lap counts in one batch
    steps = 15
    a = small_config(mu=[1.0], protocol={"max_steps": steps})
    b = small_config(mu=[0.9], protocol={"max_steps": steps, "initial_speed": 11.0, "laps": 2},
                     track={"r_min": 18.0, "r_max": 18.0},
                     force_plant={"vehicle": {"m": 1300.0, "I_z": 1150.0}},
                     nominal={"mu": 0.95})
    mixed = ClosedLoop(ScenarioBatch((a, b), ({"mu": 1.0}, {"mu": 0.9})), progress=False).run()
    for i, config in enumerate((a, b)):
        single = ClosedLoop(config, progress=False).run()
        for key in ("x", "pose", "e", "u", "x_ref", "u_ref"):     # to the bit
            assert torch.equal(mixed.records[key][:, i], single.records[key][:, 0]), (i, key)
    assert mixed.parameters == [{"mu": 1.0}, {"mu": 0.9}]


def test_scenarios_with_fewer_laps_stop_while_the_others_drive_on(tmp_path):
    one = small_config(mu=[1.0], protocol={"laps": 1, "max_steps": 200})
    two = small_config(mu=[1.0], protocol={"laps": 2, "max_steps": 200},
                       track={"r_min": 14.0, "r_max": 14.0})
    result = ClosedLoop(ScenarioBatch((one, two), ({}, {})), out=tmp_path,
                        progress=False).run()
    assert [len(laps) for laps in result.laps] == [1, 2]
    assert result.failure == [None, None]
    lap = result.records["lap"]
    assert lap[-1].tolist() == [2, 2]          # the last step: scenario 1 ends its lap 2
    assert int((lap[:, 0] == 1).sum()) < len(lap)        # scenario 0 waited for scenario 1
    assert (tmp_path / "lap_02.npz").is_file()
    assert json.loads((tmp_path / "metrics.json").read_text())["scenarios"][1]["parameters"] == {}


def test_grids_expand_to_the_product_and_bad_grids_name_the_problem(tmp_path):
    grid = {"mu": [1.0, 0.9], "track": {"r_min": [20.0, 30.0]},
            "force_plant.vehicle.m": [1140.0, 1231.0]}
    sset = ScenarioSet.from_grid(grid, {"protocol": {"laps": 2}})
    assert len(sset) == 8
    assert sset.overrides[1] == {"mu": 1.0, "track.r_min": 20.0, "force_plant.vehicle.m": 1231.0}
    c = sset.config(7)
    assert (c.mu, c.track.r_min, c.force_plant.vehicle.m, c.protocol.laps) == (
        (0.9,), 30.0, 1231.0, 2)
    assert sset.keys() == ["mu", "track.r_min", "force_plant.vehicle.m"]
    [(indices, batch)] = sset.batches()
    assert indices == list(range(8)) and len(batch) == 8
    # dealt round-robin: each batch a share of every part of the grid
    assert [i for i, _ in sset.batches(max_batch=3)] == [[0, 3, 6], [1, 4, 7], [2, 5]]
    # a batch-level setting splits the set into batches
    split = ScenarioSet.from_grid({"ocp.horizon": [8, 10], "mu": [1.0, 0.9]})
    assert [i for i, _ in split.batches()] == [[0, 1], [2, 3]]
    with pytest.raises(ConfigError, match="starts one batch"):
        run_scenario_set(split, None, gp_checkpoint=tmp_path / "any.pt", progress=False)
    # frictions of the base config multiply scenarios that have none
    assert [o["mu"] for o in ScenarioSet.from_grid({"track.r_min": [20.0]},
                                                   {"mu": [1.0, 0.8]}).overrides] == [1.0, 0.8]

    with pytest.raises(ConfigError, match=r"unknown config key 'track\.r_mim'"):
        ScenarioSet.from_grid({"track.r_mim": [20.0]}).configs()
    with pytest.raises(ConfigError, match="'mu' has an empty list"):
        ScenarioSet.from_grid({"mu": []})
    with pytest.raises(ConfigError, match="must list its values"):
        ScenarioSet.from_grid({"mu": 0.9})
    with pytest.raises(ConfigError, match=r"scenario 1 \(mu = -0\.5\).*positive"):
        ScenarioSet.from_grid({"mu": [1.0, -0.5]}).configs()
    with pytest.raises(ConfigError, match=r"protocol\.laps' must be an integer"):
        ScenarioSet.from_grid({"protocol.laps": [2.5]}).configs()
    bad = tmp_path / "bad.toml"
    bad.write_text("mu = [1.0,\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        ScenarioSet.from_grid_file(bad)


def test_a_scenario_csv_gives_one_scenario_per_row(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("mu,track.r_min,protocol.initial_speed,track.waypoints\n"
                    "1.0,20,12.5,\n"
                    '0.9,,11,"[[0.0, 0.0], [40.0, 0.0], [40.0, 30.0], [0.0, 30.0]]"\n')
    sset = ScenarioSet.from_csv(path, {"protocol": {"laps": 3}})
    first, second = sset.configs()
    assert (first.mu, first.track.r_min, first.protocol.initial_speed) == ((1.0,), 20, 12.5)
    assert second.track.r_min == 20.0 and second.track.waypoints[2] == (40.0, 30.0)
    assert second.protocol.laps == 3
    # listed clockwise, the same rectangle upside down: built as its mirror image
    clockwise = replace(second.track, waypoints=[(x, -y) for x, y in second.track.waypoints])
    track, mirror = second.track.build(), clockwise.build()
    assert mirror.mirrored and not track.mirrored
    assert mirror.total_turn == pytest.approx(2 * math.pi)
    for name in ("s", "xy", "phi", "k"):
        torch.testing.assert_close(getattr(mirror, name), getattr(track, name))
    (tmp_path / "empty.csv").write_text("mu\n")
    with pytest.raises(ConfigError, match="has no rows"):
        ScenarioSet.from_csv(tmp_path / "empty.csv")


def test_a_failing_batch_leaves_the_others_and_ray_gives_the_same_table(tmp_path):
    ray = pytest.importorskip("ray")
    base = small_mapping(protocol={"max_steps": 110, "laps": 1})
    # scenario 1's clothoids turn by more than pi: its track cannot be built
    sset = ScenarioSet.from_grid({"track.transition": [1.0, 200.0], "mu": [1.0]}, base)
    local = run_scenario_set(sset, tmp_path / "local", max_batch=1, progress=False)
    assert [i for i, _ in local.errors] == [[1]] and "pi" in local.errors[0][1]
    assert [i for i, _ in local.batches] == [[0]]
    assert len(local.batches[0][1].laps[0]) == 1
    assert (tmp_path / "local" / "batch_00" / "lap_01.npz").is_file()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        remote = run_scenario_set(sset, tmp_path / "ray", max_batch=1, progress=False,
                                  ray_address="local")
    finally:
        ray.shutdown()
    assert rows_match(remote.rows(), local.rows())
    changed = [dict(r) for r in local.rows()]                 # one last bit apart
    changed[0]["rmse_lateral_m"] = math.nextafter(changed[0]["rmse_lateral_m"], math.inf)
    assert not rows_match(remote.rows(), changed)
    assert [i for i, _ in remote.errors] == [[1]]


def test_sweep_grid_on_the_command_line(tmp_path, capsys):
    config = small_toml(tmp_path / "small.toml", "max_steps = 6\n")     # in [protocol]
    grid = tmp_path / "grid.toml"
    grid.write_text('mu = [1.0, 0.9]\n"force_plant.vehicle.m" = [1140.0, 1300.0]\n')
    out = tmp_path / "out"
    status = main(["sweep", "--grid", str(grid), "--config", str(config), "--out", str(out)])
    assert status == 1                              # 6 steps: no lap finished, but it ran
    summary = json.loads((out / "set.json").read_text())
    assert [s["parameters"] for s in summary["scenarios"]][1] == {
        "mu": 1.0, "force_plant.vehicle.m": 1300.0}
    assert (out / "scenario_map.png").is_file()
    with open(out / "laps.csv") as fh:
        assert csv.DictReader(fh).fieldnames[:4] == ["scenario", "mu", "force_plant.vehicle.m",
                                                     "arm"]
    grid.write_text('"track.rmin" = [20.0]\n')
    assert main(["sweep", "--grid", str(grid), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("torchdrift: error: scenario 0 (mu = 1, track.rmin = 20): "
                              "unknown config key 'track.rmin'")


def test_long_parameter_values_read_short_in_lines_and_figures():
    # a waypoint track in a line of the sweep's output (and its figure's axis) is its
    # number of points, two tracks with as many points numbered apart; the tables keep it
    square = [[0.0, 0.0], [30.0, 0.0], [30.0, 30.0], [0.0, 30.0]]
    assert describe({"mu": 1.0, "track.waypoints": square}) == "mu = 1, track.waypoints = 4 points"
    assert describe({"name": "x" * 40}) == "name = '" + "x" * 26 + "..."
    from torchdrift.plots import _tick_labels

    wide = [[0.0, 0.0], [60.0, 0.0], [60.0, 30.0], [0.0, 30.0]]
    summaries = [{"parameters": {"track.waypoints": w}} for w in (square, wide, square)]
    assert _tick_labels(summaries, "track.waypoints") == ["4 points #1", "4 points #2"]


def test_a_scenario_can_start_at_its_own_drift_equilibrium():
    from torchdrift.equilibrium import solve_drift_equilibrium

    paper = small_config(protocol={"max_steps": 1})
    equilibrium = small_config(protocol={"max_steps": 1, "start_at_equilibrium": True},
                               track={"r_min": 25.0, "r_max": 25.0})
    result = ClosedLoop(ScenarioBatch((paper, equilibrium), ({}, {})), progress=False).run()
    x0 = result.records["x"][0]
    assert float(x0[0, 0]) == pytest.approx(12.0)           # the paper's start speed
    eq = solve_drift_equilibrium(torch.tensor([1 / 25.0]), math.radians(-20.0))
    torch.testing.assert_close(x0[1], eq.x[0], rtol=0, atol=1e-3)


def test_a_start_within_grip_is_the_plants_own_drift_where_12_m_s_is_too_fast():
    # protocol.start_within_grip: a slippery road starts in the drift equilibrium of the
    # nominal model with the plant's car and the road's friction (its V, beta, r), a plant
    # car with another axle split in its own; where that drift is faster than the start,
    # 12 m/s as before.
    from dataclasses import replace

    from torchdrift.equilibrium import solve_drift_equilibrium

    within = {"max_steps": 1, "start_within_grip": True}
    slippery = small_config(mu=[0.5], protocol=within)
    other = small_config(mu=[0.5], protocol=within,
                         force_plant={"vehicle": {"a": 1.0, "b": 1.33}})
    grippy = small_config(protocol=within, track={"r_min": 25.0, "r_max": 25.0})
    result = ClosedLoop(ScenarioBatch((slippery, other, grippy), ({}, {}, {})),
                        progress=False).run()
    x0 = result.records["x"][0]
    for row, cfg in enumerate((slippery, other)):
        road = replace(cfg.nominal, vehicle=cfg.force_plant.vehicle)
        eq = solve_drift_equilibrium(torch.tensor([1 / 15.0]), math.radians(-20.0), road,
                                     mu=torch.tensor([0.5], dtype=torch.float64))
        torch.testing.assert_close(x0[row], eq.x[0], rtol=0, atol=1e-3)
        assert float(x0[row, 0]) < 10.0
    assert abs(float(x0[0, 1] - x0[1, 1])) > 1e-2                  # their own drifts
    assert float(x0[2, 0]) == pytest.approx(12.0)


def test_a_grid_over_designs_runs_each_in_its_own_batch():
    # design is a key like any other: a grid over it compares the paper's design with
    # torchdrift's (their periods differ, so they cannot share a batch).
    base = small_mapping(protocol={"max_steps": 3})
    base.pop("design")
    sset = ScenarioSet.from_grid({"design": ["paper", "torchdrift"]}, base)
    batches = sset.batches()
    assert [indices for indices, _ in batches] == [[0], [1]]
    assert [b.scenarios[0].nominal.dt for _, b in batches] == [0.1, 0.05]
    assert [b.scenarios[0].ocp.path_states for _, b in batches] == [False, True]
    assert sset.parameters(0) == {"mu": 1.0, "design": "paper"}


def test_a_run_does_not_depend_on_torchs_default_dtype():
    # the tests run under float64 (conftest); a user's script may not have set it: the
    # preview's stage times, the grip threshold and the GP's constraint bounds were made in
    # the default dtype (float32: another reference from step 1, other GP fits)
    config = small_config(mu=[1.0], protocol={"max_steps": 12})
    in_float64 = ClosedLoop(config, progress=False).run().records
    torch.set_default_dtype(torch.float32)
    try:
        in_float32 = ClosedLoop(config, progress=False).run().records
    finally:
        torch.set_default_dtype(torch.float64)
    for key, value in in_float64.items():
        assert in_float32[key].dtype == value.dtype, key
        if "time" not in key:                                    # to the bit
            torch.testing.assert_close(in_float32[key], value, rtol=0, atol=0,
                                       equal_nan=True, msg=key)
    from torchdrift.gp.residual import BatchResidualGP

    torch.set_default_dtype(torch.float32)
    try:
        gp = BatchResidualGP(torch.zeros(1, 4, 5, dtype=torch.float64),
                             torch.zeros(1, 4, 3, dtype=torch.float64), 0.5, 2.0)
    finally:
        torch.set_default_dtype(torch.float64)
    noise_bound = gp.likelihood.noise_covar.raw_noise_constraint.lower_bound
    assert noise_bound.dtype == torch.float64 and float(noise_bound) == 1e-4
