import pytest

from torchdrift.config import from_mapping, load_toml
from torchdrift.dynamics import ForceActuatedPlantParams, NominalParams
from torchdrift.errors import ConfigError


def test_nested_mapping_and_defaults():
    p = from_mapping(NominalParams, {"mu": 0.9, "vehicle": {"m": 1200.0}})
    assert p.mu == 0.9 and p.vehicle.m == 1200.0 and p.vehicle.a == 1.165


def test_unknown_key_is_named():
    with pytest.raises(ConfigError, match=r"unknown config key 'vehicle\.mass'"):
        from_mapping(NominalParams, {"vehicle": {"mass": 1.0}})


def test_impossible_value_is_a_config_error():
    with pytest.raises(ConfigError, match="cg_height"):
        from_mapping(ForceActuatedPlantParams, {"cg_height": -1.0})


def test_toml_file(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text("mu = 1.05\n[vehicle]\nI_z = 1100.0\n")
    assert load_toml(NominalParams, f).vehicle.I_z == 1100.0
    f.write_text("mu = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(NominalParams, f)
    with pytest.raises(ConfigError, match="not found"):
        load_toml(NominalParams, tmp_path / "missing.toml")


def test_the_readme_config_example_is_a_valid_config():
    from pathlib import Path

    import tomllib

    from torchdrift.sim.scenarios import ExperimentConfig

    text = (Path(__file__).parents[1] / "README.md").read_text()
    block = text.split("```toml", 1)[1].split("```", 1)[0]
    cfg = ExperimentConfig.from_dict(tomllib.loads(block))
    assert cfg.faults.friction_step_factor == 0.9 and cfg.protocol.nominal_arm


def test_the_readme_scenario_sets_expand(tmp_path):
    from pathlib import Path

    import tomllib

    from torchdrift.sim.scenario_set import ScenarioSet

    text = (Path(__file__).parents[1] / "README.md").read_text()
    grid = ScenarioSet.from_grid(tomllib.loads(text.split("```toml")[2].split("```", 1)[0]))
    configs = grid.configs()
    assert len(configs) == 8 and configs[-1].force_plant.vehicle.m == 1300.0
    assert {c.nominal.vehicle.m for c in configs} == {1140.0}
    table = tmp_path / "set.csv"
    table.write_text(text.split("```csv", 1)[1].split("```", 1)[0].lstrip())
    _, second = ScenarioSet.from_csv(table).configs()
    assert (second.mu, second.track.r_min, second.protocol.laps) == ((0.9,), 30, 3)


def _sensitivity():
    """``training/sensitivity.py`` as a module."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parents[1] / "training"))
    import sensitivity

    return sensitivity


def test_sensitivity_variants_round_trip_to_a_config():
    import tomllib

    from torchdrift.sim.scenarios import ExperimentConfig

    sens = _sensitivity()
    name, data = sens.variant_config(
        "heavy:force_plant.vehicle.m=1400.0,faults.noise_state=[0.05,0.3,0.3],"
        "path.yaw_rate_from_speed=true", {"protocol": {"laps": 2}})
    cfg = ExperimentConfig.from_dict(tomllib.loads(sens.to_toml(data)))
    assert name == "heavy" and cfg.force_plant.vehicle.m == 1400.0
    assert cfg.faults.noise_state == (0.05, 0.3, 0.3) and cfg.path.yaw_rate_from_speed
    assert cfg.protocol.laps == 2


def test_sensitivity_replicas_reseed_and_pool():
    import tomllib

    from torchdrift.sim.scenarios import ExperimentConfig

    sens = _sensitivity()
    quiet = sens.replicas("a", {"ocp": {"variance_weight": 100.0}}, 3)
    assert [n for n, _ in quiet] == ["a", "a_r2", "a_r3"] and "faults" not in quiet[0][1]
    cfgs = [ExperimentConfig.from_dict(tomllib.loads(sens.to_toml(d))) for _, d in quiet]
    assert [c.faults.noise_seed for c in cfgs] == [0, 1, 2]
    assert cfgs[2].faults.noise_state == tuple(sens.REPLICA_NOISE)
    assert cfgs[2].ocp.variance_weight == 100
    noisy = sens.replicas("n", {"faults": {"noise_state": [0.05, 0.3, 0.3], "noise_seed": 5}}, 2)
    assert noisy[1][1]["faults"] == {"noise_state": [0.05, 0.3, 0.3], "noise_seed": 6}
    run = lambda name, failed: {  # noqa: E731
        "variant": name, "gp_failures": sum(failed), "nominal_failures": 0,
        "gp_failed_first": sum(failed),
        "scenarios": [{"mu": m, "gp_failure": "lap 2" if f else None,
                       "gp_drifting_laps2": 0 if f else 5, "nominal_drifting_laps2": 4}
                      for m, f in zip((1.0, 0.9), failed)]}
    table = sens.pooled_markdown([run("a", [1, 0]), run("a_r2", [1, 1]),
                                  run("b", [0, 0]), run("b_r2", [0, 1])], 2)
    assert "| a | 2 x 2 | 3 | 0 | 3 | 5 / 16 | 1.00: 0, 0.90: 1 |" in table
    assert "| b | 2 x 2 | 1 | 0 | 1 | 15 / 16 | 1.00: 2, 0.90: 1 |" in table
    laps = [{"lap": 1, "drifting": True}, {"lap": 2, "drifting": False},
            {"lap": 3, "drifting": True}]
    assert sens._drifting_laps2(laps) == 1


def test_the_shipped_path_state_config_loads():
    from pathlib import Path

    from torchdrift.sim.scenarios import ExperimentConfig

    path = Path(__file__).parents[1] / "configs" / "path_states.toml"
    cfg = ExperimentConfig.from_toml(path)
    assert cfg.ocp.path_states and cfg.ocp.smooth_from_applied
    assert (cfg.path.kp, cfg.path.ki) == (0.001, 0.0001)
    assert cfg.gp.max_lengthscale == 2.0 and cfg.ocp.variance_weight == 100.0
    assert cfg.gp.min_lengthscale == 0.5
    assert cfg.protocol.gp_in_mpc == "off" and cfg.protocol.gp_variance_guard
    assert cfg.admm.ilqr_budget == 60                     # ... with the closed loop's
    assert cfg.admm.max_iterations == ExperimentConfig().admm.max_iterations    # ADMM limit
    assert cfg.ocp.Q == ExperimentConfig().ocp.Q          # the rest stays the paper's


def test_the_default_design_is_torchdrift_toml_and_paper_toml_the_papers():
    from dataclasses import replace
    from pathlib import Path

    from torchdrift.control import ADMMSettings, OCPSettings
    from torchdrift.control.friction import FrictionEstimatorSettings
    from torchdrift.dynamics import NominalParams
    from torchdrift.gp import TrainerSettings
    from torchdrift.path.tracking import PathTrackingParams
    from torchdrift.sim.scenarios import ExperimentConfig, ProtocolSettings

    configs = Path(__file__).parents[1] / "configs"
    default = ExperimentConfig()
    assert ExperimentConfig.from_toml(configs / "torchdrift.toml") == default
    # ... the 20 Hz path-state design with the drive-force cap and the drift gate, a
    # tighter real-time budget and the friction estimate
    fast = ExperimentConfig.from_toml(configs / "path_states_20hz.toml")
    assert fast == replace(default, protocol=replace(default.protocol, gp_force_margin=None,
                                                     gp_drift_gate=None, gp_slip_guard=None,
                                                     gp_equilibrium_fallback=False,
                                                     gp_reference_rate=None,
                                                     start_within_grip=False),
                           admm=replace(default.admm, ilqr_budget=60, cold_restart=False),
                           nominal=NominalParams(dt=0.05), friction=FrictionEstimatorSettings(),
                           path=replace(default.path, recovery_slip=0.0, grip_curvature=0.0,
                                        min_drift_fraction=0.0, cold_start_at_switch=False))
    paper = ExperimentConfig.from_toml(configs / "paper.toml")
    assert paper == ExperimentConfig.paper() != ExperimentConfig()
    # the paper's design: every section at its dataclass's defaults (the paper's values)
    assert (paper.nominal, paper.path, paper.ocp, paper.gp, paper.protocol, paper.friction) == (
        NominalParams(), PathTrackingParams(), OCPSettings(), TrainerSettings(),
        ProtocolSettings(), FrictionEstimatorSettings())
    assert paper.admm == replace(ADMMSettings(), max_iterations=40)
    # the other keys of a file override the design it names
    tweaked = ExperimentConfig.from_dict({"design": "paper", "ocp": {"horizon": 30}})
    assert tweaked.ocp.horizon == 30 and tweaked.nominal.dt == 0.1 and not tweaked.ocp.path_states
    assert ExperimentConfig.from_dict({"ocp": {"horizon": 30}}).nominal.dt == 0.05


def test_the_lap_time_limit_grows_with_the_track():
    # without protocol.max_lap_time: 40 s, or the track's length at 5 m/s on longer tracks
    # (a 565 m circle driven in grip at 12 m/s takes 47 s); with it, that
    import torch

    from torchdrift.errors import ConfigError
    from torchdrift.sim.scenarios import ProtocolSettings

    length = torch.tensor([173.0, 565.0], dtype=torch.float64)
    assert ProtocolSettings().lap_time_limit(length).tolist() == [40.0, 113.0]
    assert ProtocolSettings(max_lap_time=30.0).lap_time_limit(length).tolist() == [30.0, 30.0]
    with pytest.raises(ConfigError, match="max_lap_time must be a finite number > 0"):
        ProtocolSettings(max_lap_time=0.0)


def test_an_unknown_design_is_a_named_error():
    from torchdrift.errors import ConfigError
    from torchdrift.sim.scenarios import ExperimentConfig

    with pytest.raises(ConfigError, match="design must be one of torchdrift, paper"):
        ExperimentConfig.from_dict({"design": "carsim"})


def _settings_changed(base: str | None, variant: str) -> tuple[dict, dict, dict]:
    """The dotted settings that ``configs/VARIANT.toml`` changes against
    ``configs/BASE.toml`` (``None``: the library default), and both flattened."""
    from pathlib import Path

    from torchdrift.sim.scenarios import ExperimentConfig, flatten

    configs = Path(__file__).parents[1] / "configs"

    def read(name):
        return flatten(ExperimentConfig() if name is None
                       else ExperimentConfig.from_toml(configs / f"{name}.toml"))

    ref, var = read(base), read(variant)
    return {k: v for k, v in var.items() if ref[k] != v}, ref, var


def test_the_friction_adaptive_config_is_the_path_state_one_plus_the_estimate():
    changed, _, _ = _settings_changed("path_states", "friction_adaptive")
    assert changed == {"friction.enabled": True, "friction.adapt_with_gp": True,
                       "friction.rear_ellipse_ratio": 2.0, "protocol.gp_trust_steps": 20}


def test_the_low_friction_config_is_the_default_without_the_dead_band():
    changed, base, _ = _settings_changed(None, "low_friction")
    assert changed == {"friction.dead_band": 0.0}
    assert base["friction.enabled"] and base["friction.dead_band"] == 0.1


def test_the_grip_reserve_config_is_the_default_with_a_reserve_and_the_band_above():
    changed, base, _ = _settings_changed(None, "grip_reserve")
    assert changed == {"friction.reserve": 0.12, "friction.band_above_nominal": True,
                       "friction.bounds": (0.1, 1.2)}
    assert base["friction.reserve"] == 0.0 and not base["friction.band_above_nominal"]


def test_the_uncoupled_config_is_the_default_before_the_coupled_rear_tire():
    # "none" switches an optional setting off (TOML has no null)
    changed, base, _ = _settings_changed(None, "uncoupled")
    assert changed == {"nominal.cg_height": None, "nominal.friction_ellipse_ratio": None,
                       "admm.cold_restart": False, "friction.estimate_mass": False,
                       "friction.adapt_with_gp": False, "friction.follow_drop_with_gp": False,
                       "protocol.start_within_grip": False,
                       "path.recovery_slip": 0.0, "path.grip_curvature": 0.0,
                       "path.min_drift_fraction": 0.0, "path.cold_start_at_switch": False,
                       "friction.bounds": (0.3, 1.0)}
    assert base["nominal.cg_height"] == 0.5 and base["nominal.friction_ellipse_ratio"] == 1.0


def test_the_frozen_estimate_config_is_the_default_with_a_gp_arms_estimate_frozen():
    changed, base, _ = _settings_changed(None, "frozen_estimate")
    assert changed == {"friction.adapt_with_gp": False, "friction.follow_drop_with_gp": False,
                       "protocol.start_within_grip": False,
                       "path.recovery_slip": 0.0,       # ... and its time's start and drive
                       "path.grip_curvature": 0.0, "path.min_drift_fraction": 0.0,
                       "path.cold_start_at_switch": False,
                       "friction.bounds": (0.3, 1.0)}
    assert base["friction.enabled"] and base["friction.estimate_mass"]


def test_none_turns_only_an_optional_setting_off():
    from torchdrift.errors import ConfigError
    from torchdrift.sim.scenarios import ExperimentConfig

    config = ExperimentConfig.from_dict({"admm": {"ilqr_budget": "none"}})
    assert config.admm.ilqr_budget is None
    with pytest.raises(ConfigError, match=r"'ocp\.horizon' must be an integer, got 'none'"):
        ExperimentConfig.from_dict({"ocp": {"horizon": "none"}})
    with pytest.raises(ConfigError, match='must be a number or "none"'):
        ExperimentConfig.from_dict({"nominal": {"cg_height": "low"}})


def test_the_nearness_config_is_the_default_with_the_nearness_weight_for_the_force_cap():
    changed, base, _ = _settings_changed(None, "nearness")
    assert changed == {"protocol.gp_reference_proximity": True,
                       "protocol.gp_force_margin": None,
                       "friction.follow_drop_with_gp": False,   # it follows rises too
                       "protocol.gp_slip_guard": None, "protocol.gp_equilibrium_fallback": False,
                       "protocol.gp_reference_rate": None,
                       # ... and the uncoupled model of its time
                       "nominal.cg_height": None, "nominal.friction_ellipse_ratio": None,
                       "admm.cold_restart": False, "friction.estimate_mass": False,
                       "protocol.start_within_grip": False,
                       "path.recovery_slip": 0.0,       # ... and its time's start and drive
                       "path.grip_curvature": 0.0, "path.min_drift_fraction": 0.0,
                       "path.cold_start_at_switch": False,
                       "friction.bounds": (0.3, 1.0)}
    # ... and the default's variance guard, drift gate and friction estimate
    assert base["protocol.gp_variance_guard"] and base["friction.enabled"]
    assert base["protocol.gp_drift_gate"] == 5.0


def test_the_20hz_config_is_the_path_state_one_at_twice_the_rate_same_horizon_time():
    changed, base, fast = _settings_changed("path_states", "path_states_20hz")
    assert changed == {"protocol.dt": 0.05, "nominal.dt": 0.05, "ocp.horizon": 40}
    assert fast["ocp.horizon"] * fast["protocol.dt"] == base["ocp.horizon"] * base["protocol.dt"]


def test_the_closed_loop_runs_at_the_20hz_configs_period():
    # The loop, the MPC's model and the plant all step 0.05 s: the car moves V * 0.05 per
    # step (a short horizon and the small test track keep it quick).
    from pathlib import Path

    import torch
    from conftest import small_mapping

    from torchdrift.config import read_toml
    from torchdrift.sim.closed_loop import ClosedLoop
    from torchdrift.sim.scenarios import ExperimentConfig

    data = read_toml(Path(__file__).parents[1] / "configs" / "path_states_20hz.toml")
    small = small_mapping(protocol={"nominal_arm": False, "max_steps": 12, "laps": 1})
    for section in ("track", "gp", "protocol"):
        data.setdefault(section, {}).update(small[section])
    data["ocp"]["horizon"] = 10
    cfg = ExperimentConfig.from_dict(data)
    result = ClosedLoop(cfg, progress=False).run()
    rec = result.records
    assert result.dt == 0.05                  # the figures' time axes read it
    travelled = (rec["pose"][1:, 0, :2] - rec["pose"][:-1, 0, :2]).norm(dim=-1)
    speed = 0.5 * (rec["x"][1:, 0, 0] + rec["x"][:-1, 0, 0])
    assert len(travelled) == 11
    torch.testing.assert_close(travelled, speed * 0.05, rtol=0.02, atol=0)


def test_the_lag_scripts_step_mean_is_a_first_order_lag_averaged_over_the_step():
    import sys
    from pathlib import Path

    import torch

    sys.path.insert(0, str(Path(__file__).parents[1] / "training"))
    from actuator_lag_residual import step_mean_inputs

    u = torch.tensor([[[0.0, 0.0], [0.2, 3000.0], [0.2, 3000.0], [-0.1, 0.0]]],
                     dtype=torch.float64)
    taus, dt, fine = (0.04, 0.05), 0.1, 20000
    got = step_mean_inputs(u, taus, dt)
    actuator, want = u[0, 0].clone(), torch.empty_like(u[0])
    for k in range(u.shape[1]):                     # explicit Euler on a fine grid
        total = torch.zeros(2, dtype=torch.float64)
        for _ in range(fine):
            total += actuator
            actuator = actuator + dt / fine * (u[0, k] - actuator) / torch.tensor(taus)
        want[k] = total / fine
    torch.testing.assert_close(got[0], want, rtol=1e-3, atol=1e-3)
    assert torch.equal(step_mean_inputs(u, (0.0, 0.0), dt), u)     # ideal actuators


def test_the_curvature_learning_config_is_the_default_with_the_learned_gain():
    changed, base, _ = _settings_changed(None, "curvature_learning")
    assert changed == {"path.curvature_learning_gain": 0.7}
    assert base["path.curvature_learning_gain"] == 0.0
    assert base["path.curvature_learning_max"] == 0.3


def test_every_grid_in_configs_grids_builds_its_scenarios():
    # The constructed grids the docs measure on (configs/grids/*.toml): each a Cartesian
    # product of valid dotted keys (an unknown key or value fails here, not in a sweep).
    import math
    from pathlib import Path

    from torchdrift.config import read_toml
    from torchdrift.sim.scenario_set import ScenarioSet
    from torchdrift.sim.scenarios import ExperimentConfig

    grids = sorted((Path(__file__).parents[1] / "configs" / "grids").glob("*.toml"))
    assert [g.stem for g in grids] == ["g1", "g2", "g3", "g3_step", "g4", "g5", "g6", "g64",
                                       "g7"]
    for grid in grids:
        values = read_toml(grid)
        expected = math.prod(len(v) for v in values.values())
        assert len(ScenarioSet.from_grid_file(grid).configs()) == expected
    # ... and the table of the grids' edge scenarios (configs/grids/edge.csv)
    edge = ScenarioSet.from_csv(grids[0].parent / "edge.csv")
    assert [c.force_plant.vehicle.m for c in edge.configs()] == [1650.0, 1600.0, 1450.0,
                                                                1450.0, 1500.0, 1450.0]
    # ... and the general paths of configs/tracks as scenario rows (configs/grids/shapes.csv)
    shapes = ScenarioSet.from_csv(grids[0].parent / "shapes.csv").configs()
    assert [c.track.waypoints for c in shapes] == [
        ExperimentConfig.from_toml(grids[0].parents[1] / "tracks" / f"{name}.toml").track.waypoints
        for name in ("stadium", "ellipse", "peanut")]


def test_every_track_in_configs_tracks_is_a_closed_counter_clockwise_path():
    # The general paths the docs measure on (configs/tracks/*.toml): waypoint tracks that
    # load as configs, close and turn left once around, each with what it is named for.
    import math
    from pathlib import Path

    from torchdrift.sim.scenarios import ExperimentConfig

    tracks = {p.stem: ExperimentConfig.from_toml(p).track.build() for p in
              sorted((Path(__file__).parents[1] / "configs" / "tracks").glob("*.toml"))}
    assert sorted(tracks) == ["ellipse", "peanut", "stadium"]
    for track in tracks.values():
        assert track.total_turn == pytest.approx(2 * math.pi, abs=1e-6)
        assert max(abs(c) for c in track.closure_error()) < 1e-6
    assert float(tracks["peanut"].k.min()) < -0.02          # a right-hand bend
    assert float(tracks["stadium"].k.abs().min()) < 1e-3    # a straight
    assert 0.01 < float(tracks["ellipse"].k.min()) < 0.02 < 0.05 < float(tracks["ellipse"].k.max())
