"""Experiment configuration: every parameter of a run, loadable from TOML.

A TOML file mirrors :class:`ExperimentConfig`, e.g.::

    mu = [1.0, 0.9]
    plant_kind = "force"
    [protocol]
    laps = 6
    [admm]
    max_iterations = 30
    [gp]
    capacity = 50

Unknown keys and impossible values raise :class:`~torchdrift.errors.ConfigError` naming
the key (see :mod:`torchdrift.config`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, replace

import torch

from torchdrift.config import from_mapping, read_toml
from torchdrift.control.admm import ADMMSettings
from torchdrift.control.friction import FrictionEstimatorSettings
from torchdrift.control.ocp import OCPSettings
from torchdrift.dynamics.nominal import NominalParams
from torchdrift.dynamics.plant import ForceActuatedPlantParams, WheelDynamicsPlantParams
from torchdrift.errors import ConfigError
from torchdrift.gp.trainer import TrainerSettings
from torchdrift.path.track import Track, clothoid_track
from torchdrift.path.tracking import PathTrackingParams


@dataclass(frozen=True)
class TrackSettings:
    """The experiment's track: the clothoid track (:func:`~torchdrift.path.track.clothoid_track`)
    or, with ``waypoints``, a closed spline through them (:meth:`Track.from_waypoints`).

    Long transitions (40 m by default): with 25 m clothoids the drift equilibrium speed must
    change between 13.7 and 20.6 m/s within 1.5 s, which the drift controller cannot follow.

    Attributes:
        r_min, r_max: Smallest and largest radius of the clothoid track in m.
        transition: Clothoid length between them in m; ``None``: 40 m where the radii
            leave room for it, else the longest that fits (tighter radius ranges).
        tight_arc: Length of the ``r_min`` arc in m.
        waypoints: ``[[X, Y], ...]`` in m of a closed track, driven in the order listed;
            replaces the clothoid track. The drift controller turns left (a negative
            ``delta_eq``): a clockwise track is driven as its mirror image
            (:meth:`Track.mirror`, ``Track.mirrored``), which for the car, symmetric about
            its centre line, is the same drive with ``beta, r, delta`` negated; the run's
            records are in the mirror image's frame, the figures in the track's.
    """

    r_min: float = 20.0
    r_max: float = 45.0
    transition: float | None = None
    tight_arc: float = 4.0
    waypoints: tuple[tuple[float, ...], ...] | None = None

    def __post_init__(self):
        if self.waypoints is not None:
            points = tuple(tuple(float(c) for c in p) for p in self.waypoints)
            if len(points) < 3 or any(len(p) != 2 for p in points):
                raise ConfigError("track.waypoints must be a list of >= 3 [X, Y] pairs")
            object.__setattr__(self, "waypoints", points)

    def build(self) -> Track:
        """The track, counter-clockwise: a clockwise one's mirror image."""
        if self.waypoints is None:
            return clothoid_track(self.r_min, self.r_max, self.transition, self.tight_arc)
        track = Track.from_waypoints(self.waypoints)
        return track.mirror() if track.total_turn < -math.pi else track


GP_IN_MPC = ("model", "offset", "off")   # protocol.gp_in_mpc
SLOWEST_LAP_SPEED = 5.0   # m/s: without protocol.max_lap_time, a lap slower on average fails


@dataclass(frozen=True)
class ProtocolSettings:
    """The paper's protocol (Sec. V-A) and the failure rules.

    Attributes:
        laps: Laps per scenario (lap 1 nominal, then GP-enhanced).
        initial_speed: Start speed in m/s (body slip and yaw rate start at the start
            curvature's equilibrium values).
        start_at_equilibrium: Start at the whole drift equilibrium of the start curvature
            (its speed instead of ``initial_speed``), so a scenario whose track or car
            needs another speed does not start in a transient (``False``: the paper).
        start_within_grip: Start no faster than the car can drift there: where the drift
            equilibrium of the start curvature of the nominal model with the plant's car
            and the road's friction (the simulator's knowledge, not the controller's) is
            slower than the start, the plant starts in that equilibrium (its speed, body
            slip, yaw rate and drive force). ``False`` (the paper): 12 m/s on any road,
            which in the tightest corner of a slippery road (0.73 g at mu 0.5 in the
            default track's 20 m) spun both arms out in lap 1 (docs/results.md,
            thirty-seventh session).
        start_s: Start position along the track in m; ``None``: the middle of the
            tightest arc, where the equilibrium speed (13.7 m/s at R = 20 m) is closest
            to the initial speed.
        steering_deg: ``delta_eq`` in deg.
        dt: Control period ``T_s`` in s.
        gp_in_equilibrium: Use the GP mean in the equilibrium calculation (paper: yes).
        gp_in_mpc: How the MPC's prediction model uses the GP (not in the paper except
            ``"model"``): ``"model"`` the GP's mean and variance along the plan (the
            paper's belief-space MPC); ``"offset"`` the GP mean at the reference, one
            constant offset over the horizon (the reference is a fixed point of the MPC's
            model, whose derivatives and belief stay nominal); ``"off"`` the nominal model
            (the GP corrects only the references, with ``gp_in_equilibrium``).
        max_lap_time: A lap longer than this (s) marks the scenario failed (stopped);
            ``None``: the longer of 40 s and the track's length at 5 m/s, far below any
            drift speed (:meth:`lap_time_limit`: a long track driven in grip takes longer).
        max_lateral_error: Leaving the track by more (m) marks it failed.
        min_speed: Slower (m/s) marks it failed (stopped).
        max_abs_beta: Larger body slip (rad) marks it failed (spun out).
        drift_beta_min_deg: Body slip (deg) counted as drifting (see metrics).
        max_steps: Optional cap on the control steps of the run (short runs, tests).
        learn: Refit the GP after each lap and switch it on from lap 2 (``False``: the
            run stays nominal, lap logs are still written).
        gp_from_lap: The first lap driven with the GP (paper: 2, after one nominal lap);
            later: the GP is refit after every lap but switched on only once it has the
            data of ``gp_from_lap - 1`` nominal laps.
        gp_blend_laps: Fade the GP's mean in linearly over this many laps after it is
            switched on (its variance at once); 0: at once (the paper).
        gp_trust_steps: Online check of the GP against the nominal model (not in the
            paper; 0: off): exponential averages over about this many control steps of
            the one-step prediction errors of the nominal model and of nominal + GP; the GP
            mean is weighted by ``clamp(2 - ratio, 0, 1)``, ``ratio`` the GP's average error
            over the nominal's, so a GP that predicts the plant worse than the nominal model
            fades out (and back in once it predicts better).
        gp_reference_proximity: Weigh the GP mean (not in the paper; off) by how near the
            car is to its last reference, in the GP's own metric: the kernel correlation
            between the measured state and the reference state
            (:meth:`~torchdrift.gp.GPPosterior.correlation` at the reference input, the mean
            over the three outputs), so that a car far from its drift references (cornering
            in grip) gets the nominal references and the GP corrects the ones it is near.
        gp_drift_gate: Weigh the GP mean (not in the paper; ``None``: off) by whether the
            car drifts: 0 while the measured counter-steered body slip (``beta`` opposite
            to the yaw rate) is below this many degrees, 1 from twice it on, linear
            between; a car cornering in grip gets the nominal drift references, whatever
            the GP learned of grip cornering (a coarser nearness than
            ``gp_reference_proximity``, which also mutes a drifting car that does not reach
            its references).
        gp_slip_guard: Mute a GP arm's GP (not in the paper; ``None``: off) while its
            counter-steered body slip is deeper than its laps without the GP (lap 1) went by
            more than this many degrees (where the GP, fit on those laps, extrapolates),
            and halve its weight for the next laps after each lap driven with it that went
            there (a GP whose drift deepened lap after lap spun out where its twin drove
            on; docs/results.md, thirtieth session). A GP from a checkpoint drives from lap
            1: with no lap without it, the guard does not act.
        gp_equilibrium_fallback: Where a stage's drift equilibrium with the GP does not
            converge (the GP's model has none there: it extrapolates) but the nominal
            model's does, take the nominal one (not in the paper; off: the stage keeps its
            previous reference: a GP arm that held one for 2.8 s along an arc spun out
            where it ended; with the fallback its reference jumps to the nominal one
            instead, docs/results.md, thirty-first session).
        gp_reference_rate: Let the GP's correction of the drift references (their
            difference from the nominal model's equilibria) change by at most this many
            m/s^2 in speed, its other entries in proportion (not in the paper; ``None``:
            off): the GP's equilibria jump (up to 2 m/s from one step to the next where the
            nominal ones move by at most 0.2), and at such a jump the MPC takes the
            counter-steer off and a GP arm spun out where its twin drove on
            (docs/results.md, thirty-first session).
        nominal_arm: Also run every scenario as a nominal twin in the same batch, the
            controlled comparison of the GP's effect (doubles the batch).
        share_twin_solves: While a scenario's learning arm drives without its GP (lap 1),
            its nominal twin's MPC step is not solved where the two rows' solver inputs are
            equal but copied from the learning arm (the same solution, computed once);
            ``False``: every row is solved (the arms may then differ by roundoff in lap 1).
        gp_variance_guard: Weigh the GP mean by the share of its prior variance the data
            explain (:meth:`~torchdrift.gp.GPPosterior.guarded`), in the equilibrium and
            the MPC: the model falls back to the nominal one where the GP is unsure
            (``False``: the paper's plain GP mean).
        gp_force_margin: Keep the GP's drift references gentle (not in the paper;
            ``None``: off): where the GP-corrected equilibrium of a curvature asks for a
            drive force ``F_xr`` more than this fraction above the nominal model's
            equilibrium of the same curvature, the references are taken that far along
            from the nominal equilibrium towards the GP's (linearly, per stage), so the
            margin is met. The controller's model has no coupling of the rear tire's drive
            and lateral force, and a drift it is asked to hold with more drive force than
            its own costs the plant's rear tire the grip the model counts on (the GP arms
            of heavier cars spun out there, docs/results.md, twenty-fourth and
            twenty-fifth sessions); a GP that asks for a gentler drift (less drive force)
            is taken as it is. The default design uses 0.
        gp_input_support: Bound the inputs ``[delta, F_xr]`` of the rows driving with the
            GP to the range of the GP's data, widened on each side by this many of the
            data's standard deviations (per input; not in the paper, ``None``: the OCP's
            box only), so the MPC does not plan where the GP extrapolates.
        gp_variance_floor: The MPC's belief cost sees only the GP variance in excess of
            this share of the prior variance
            (:meth:`~torchdrift.gp.GPPosterior.with_variance_floor`; not in the paper,
            ``None``: the posterior variance), so ``tr(Q Sigma)`` keeps the
            plan out of where the GP extrapolates without pulling it towards the data
            (the lap logs keep the posterior variance).
        gp_online_every: Offer the last this many control steps of the GP rows to the GP's
            dictionary every this many steps (:meth:`~torchdrift.gp.GPTrainer.observe`: the
            last refit's hyperparameters, the posterior conditioned on the updated
            dictionary), so that the GP has data where the GP-enhanced MPC takes the car
            (not in the paper, which refits between laps only; 0: off). The refit after
            each lap is unchanged.
        excitation_steering_deg, excitation_force: Standard deviations (deg, N) of
            Gaussian white noise added to the applied ``[delta, F_xr]`` in laps 1 to
            ``excitation_laps`` (not in the paper; 0: none), kept within the OCP's box: a
            persistently exciting input, so that the GP's data separate the inputs' effect
            (e.g. the drive force's on the rear grip) from the state's. The MPC smooths
            from its own input; the lap logs (the GP's data) keep the applied one. One draw
            per scenario, shared by its arms.
        excitation_laps: The last lap excited (1: the nominal lap the first GP learns from).
        excitation_seed: Seed of the excitation (one generator for the whole batch).
    """

    laps: int = 6
    initial_speed: float = 12.0
    start_at_equilibrium: bool = False
    start_within_grip: bool = False
    start_s: float | None = None
    steering_deg: float = -20.0
    dt: float = 0.1
    gp_in_equilibrium: bool = True
    gp_in_mpc: str = "model"
    max_lap_time: float | None = None
    max_lateral_error: float = 10.0
    min_speed: float = 3.0
    max_abs_beta: float = 1.3
    drift_beta_min_deg: float = 10.0
    max_steps: int | None = None
    learn: bool = True
    gp_from_lap: int = 2
    gp_blend_laps: float = 0.0
    gp_trust_steps: int = 0
    gp_reference_proximity: bool = False
    gp_drift_gate: float | None = None
    gp_slip_guard: float | None = None
    gp_equilibrium_fallback: bool = False
    gp_reference_rate: float | None = None
    nominal_arm: bool = True
    share_twin_solves: bool = True
    gp_variance_guard: bool = False
    gp_force_margin: float | None = None
    gp_input_support: float | None = None
    gp_variance_floor: float | None = None
    gp_online_every: int = 0
    excitation_steering_deg: float = 0.0
    excitation_force: float = 0.0
    excitation_laps: int = 1
    excitation_seed: int = 0

    def __post_init__(self):
        if not (isinstance(self.laps, int) and self.laps >= 1):
            raise ConfigError(f"protocol.laps must be an int >= 1, got {self.laps!r}")
        for name in ("initial_speed", "dt", "max_lateral_error", "min_speed", "max_abs_beta"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"protocol.{name} must be a finite number > 0, got {value!r}")
        if self.gp_in_mpc not in GP_IN_MPC:
            raise ConfigError(f"protocol.gp_in_mpc must be one of {', '.join(GP_IN_MPC)}, "
                              f"got {self.gp_in_mpc!r}")
        if self.gp_in_mpc == "off" and not self.gp_in_equilibrium:
            raise ConfigError('protocol.gp_in_mpc = "off" needs gp_in_equilibrium = true '
                              "(else the GP is used nowhere; protocol.learn = false runs "
                              "without it)")
        if not (isinstance(self.gp_from_lap, int) and self.gp_from_lap >= 2):
            raise ConfigError(f"protocol.gp_from_lap must be an int >= 2 (lap 1 is nominal), "
                              f"got {self.gp_from_lap!r}")
        if not (isinstance(self.gp_blend_laps, int | float) and self.gp_blend_laps >= 0):
            raise ConfigError(f"protocol.gp_blend_laps must be >= 0, got {self.gp_blend_laps!r}")
        if not (isinstance(self.gp_trust_steps, int) and self.gp_trust_steps >= 0):
            raise ConfigError(f"protocol.gp_trust_steps must be an int >= 0, "
                              f"got {self.gp_trust_steps!r}")
        for name, strict in (("gp_input_support", False), ("gp_force_margin", False),
                             ("gp_reference_rate", True), ("max_lap_time", True)):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, int | float)
                                          and math.isfinite(value)
                                          and (value > 0 if strict else value >= 0)):
                raise ConfigError(f"protocol.{name} must be a finite number "
                                  f"{'>' if strict else '>='} 0 (or absent), got {value!r}")
        for name in ("gp_drift_gate", "gp_slip_guard"):
            gate = getattr(self, name)
            if gate is not None and not (isinstance(gate, int | float) and 0 < gate < 90):
                raise ConfigError(f"protocol.{name} must be in (0, 90) degrees (or absent), "
                                  f"got {gate!r}")
        if self.gp_variance_floor is not None and not (
                isinstance(self.gp_variance_floor, int | float)
                and 0 <= self.gp_variance_floor < 1):
            raise ConfigError(f"protocol.gp_variance_floor must be in [0, 1) (or absent), "
                              f"got {self.gp_variance_floor!r}")
        for name in ("excitation_steering_deg", "excitation_force"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"protocol.{name} must be a finite number >= 0, "
                                  f"got {value!r}")
        for name in ("gp_online_every", "excitation_laps", "excitation_seed"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 0):
                raise ConfigError(f"protocol.{name} must be an int >= 0, "
                                  f"got {getattr(self, name)!r}")
        if self.max_steps is not None and not (isinstance(self.max_steps, int)
                                               and self.max_steps >= 1):
            raise ConfigError(f"protocol.max_steps must be an int >= 1 (or absent), "
                              f"got {self.max_steps!r}")

    @property
    def steering(self) -> float:
        return math.radians(self.steering_deg)

    @property
    def excitation(self) -> tuple[float, float]:
        """Standard deviations ``(rad, N)`` of the input excitation."""
        return math.radians(self.excitation_steering_deg), float(self.excitation_force)

    def lap_time_limit(self, length: torch.Tensor) -> torch.Tensor:
        """The longest lap in s on tracks of ``length [*]`` m: ``max_lap_time``, or without
        it the longer of 40 s and the length at ``SLOWEST_LAP_SPEED``."""
        if self.max_lap_time is not None:
            return torch.full_like(length, self.max_lap_time)
        return (length / SLOWEST_LAP_SPEED).clamp(min=40.0)


@dataclass(frozen=True)
class FaultSettings:
    """Faults injected into the closed loop, for robustness runs (all off by default).

    Attributes:
        friction_step_factor: Multiply each scenario's plant friction by this once it
            reaches ``friction_step_fraction`` of lap ``friction_step_lap`` (e.g. 0.9 at
            3 and 0.5: mu 1.0 -> 0.9 halfway through lap 3); ``None``: no step.
        friction_step_lap, friction_step_fraction: Where the step happens.
        noise_state: Standard deviations of Gaussian noise on the measured
            ``[V (m/s), beta (deg), r (deg/s)]`` (the controller and the GP see it).
        noise_position: Standard deviation on the measured ``X, Y`` in m.
        noise_heading_deg: Standard deviation on the measured heading in deg.
        noise_seed: Seed of the noise (one generator for the whole batch).
        steering_rate_factor: Scale of the plant's steering rate limit (0.5: a servo
            half as fast).
    """

    friction_step_factor: float | None = None
    friction_step_lap: int = 3
    friction_step_fraction: float = 0.5
    noise_state: tuple[float, ...] = (0.0, 0.0, 0.0)
    noise_position: float = 0.0
    noise_heading_deg: float = 0.0
    noise_seed: int = 0
    steering_rate_factor: float = 1.0

    def __post_init__(self):
        f = self.friction_step_factor
        if f is not None and not (math.isfinite(f) and f > 0):
            raise ConfigError(f"faults.friction_step_factor must be > 0, got {f!r}")
        if not (isinstance(self.friction_step_lap, int) and self.friction_step_lap >= 1):
            raise ConfigError("faults.friction_step_lap must be an int >= 1")
        if not 0 <= self.friction_step_fraction < 1:
            raise ConfigError("faults.friction_step_fraction must be in [0, 1)")
        if len(self.noise_state) != 3:
            raise ConfigError("faults.noise_state needs 3 entries [V, beta, r]")
        for name, value in (("noise_state", min(self.noise_state)),
                            ("noise_position", self.noise_position),
                            ("noise_heading_deg", self.noise_heading_deg)):
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"faults.{name} must be finite and >= 0")
        if not (math.isfinite(self.steering_rate_factor) and self.steering_rate_factor > 0):
            raise ConfigError("faults.steering_rate_factor must be > 0")

    @property
    def noisy(self) -> bool:
        return any(self.noise_state) or self.noise_position > 0 or self.noise_heading_deg > 0


# The closed loop's real-time ADMM budget per step, in either design (the paper gives none).
CLOSED_LOOP_ADMM_ITERATIONS = 40

# Where the closed loop's default design departs from the paper's (every settings
# dataclass defaults to the paper's values; ``design = "paper"`` keeps them; spelled out in
# configs/torchdrift.toml). Measured in docs/results.md (twelfth to thirty-eighth
# sessions): on the default track (two draws of mu 0.45-1.1) no arm of 52 lost, every lap
# from lap 2 drifting, the GP arm 0.81-0.83 x its twin at mu 1.0; on the 64-scenario grid
# no arm of 128 lost; on two draws of seven constructed grids of other cars, tracks and
# frictions no GP arm of 164 lost where its twin drove on (without the grip-turn recovery
# 5; a GP arm's estimate frozen, configs/frozen_estimate.toml: 6 of 132 on six of them); a
# friction step of -15 % loses 1 GP arm of 67 (frozen: 42), one of +15 % none (0.95 x the
# twins); the paper's design loses 12 of 15 GP arms first on the default track.
TORCHDRIFT_DESIGN: dict[str, dict] = {
    # twice the paper's control rate, the same 2 s horizon: the drift equilibrium is
    # unstable, and at 10 Hz it is lost after lap 1 on roads of mu >= 1.0; the rear tire's
    # friction circle and the load the drive force moves onto it (the car's centre of
    # gravity 0.5 m high): without the pair the drift at mu >= 1.05 was lost after lap 1
    # and roads of mu <= 0.65 spun out in lap 1, either alone spun the cars out
    # (thirty-third session)
    "nominal": {"dt": 0.05, "cg_height": 0.5, "friction_ellipse_ratio": 1.0},
    "protocol": {"dt": 0.05,
                 # the car starts no faster than it can drift in the start's corner on its
                 # road (12 m/s in the tightest corner of a slippery road spun both arms
                 # out in lap 1 at mu <= 0.5, and light cars on tight tracks at 0.7;
                 # thirty-seventh session)
                 "start_within_grip": True,
                 # the GP corrects the drift references, weighed by its variance; in the
                 # MPC's prediction it spun the GP arms where their twins drove on
                 "gp_in_mpc": "off", "gp_variance_guard": True,
                 # ... asking no more drive force than the nominal equilibrium's (heavier
                 # cars spun out where it asked for more; twenty-fifth session)
                 "gp_force_margin": 0.0,
                 # ... and only while the car drifts (counter-steered body slip above 5 deg,
                 # fully from 10): a car cornering in grip tracked worse with them
                 "gp_drift_gate": 5.0,
                 # ... halved after a lap that drifted 3 deg deeper than the nominal lap 1
                 # (a GP arm's drift deepening lap after lap spun out where its twin drove
                 # on; thirtieth session)
                 "gp_slip_guard": 3.0,
                 # ... the nominal equilibrium where the GP's has none, and the GP's
                 # correction of the references moving at most 2 m/s^2 (held and jumping
                 # references spun GP arms: 3 of 192 lost on three draws of the 64-grid
                 # against 8; thirty-first session)
                 "gp_equilibrium_fallback": True, "gp_reference_rate": 2.0},
    # lateral and course errors predicted and weighed in the MPC (Goh et al. 2020), the
    # smoothing from the applied input, the belief cost tr(Q Sigma) made to count
    "ocp": {"horizon": 40, "path_states": True, "smooth_from_applied": True,
            "variance_weight": 100.0},
    # half the look-ahead PID: the MPC steers too; a car out of its drift (over-rotating
    # 15 deg beyond the reference, or yawing against the path) recovers in a grip turn
    # (heavy cars at the edge left the track where they chased the drift; thirty-eighth
    # session); a path wider than R = 50 m (a straight, a bend the other way) is driven
    # in grip at a speed it can brake from for the next drift, no slower than the
    # tightest drift in range (tracks with them drifted 2-3.5 m off the path and lost 13
    # of 60 arms; thirty-ninth and fortieth sessions); a car that drifted less than half
    # of a lap's drift corners in grip from then on (roads grippier than believed and
    # heavy cars at mu 1.2 cornered 1-3 m off under drift references, a GP arm and a
    # nominal arm lost; in grip 0.1-0.6 m; forty-second session); where the references
    # switch between a drift and a grip turn the MPC also starts cold (the drift's plan
    # held the counter-steer at the lock through a recovery: the last two arms lost on
    # the grids and the edge cars; forty-second session)
    "path": {"kp": 0.001, "ki": 0.0001, "recovery_slip": 15.0, "grip_curvature": 0.02,
             "min_drift_fraction": 0.5, "cold_start_at_switch": True},
    # lengthscales within 0.5-2 data standard deviations: no linear extrapolation of one
    # lap, no sensor noise read as structure
    "gp": {"max_lengthscale": 2.0, "min_lengthscale": 0.5},
    # ... and 20 iLQR iterations per scenario and step (60 until the twenty-third session:
    # the same laps on the default track and on two grids of other cars, the 64-scenario
    # grid's first 100 steps 21-26 % faster)
    "admm": {"max_iterations": CLOSED_LOOP_ADMM_ITERATIONS, "ilqr_budget": 20,
             # a step whose warm-started solve spends its budget is solved again from
             # the references, the cheaper kept (the coupled model's shifted plan held
             # the solver in a spin; thirty-third session)
             "cold_restart": True},
    # the road's friction estimated online (noise levels per 0.05 s step), the controller
    # at most 0.1 above the estimate and never above nominal.mu: on a slipperier road the
    # nominal first lap spun out (mu <= 0.85), and an estimate followed exactly lost the
    # drift on the nominal road (it reads a drift ~0.1 slipperier than it is)
    # (a GP arm's estimate frozen when its GP switches on: the GP and the estimate both
    # explaining the same residual spun the slippery roads' GP arms; twenty-fifth session)
    # (the car's mass estimated beside it: the coupled model of a heavier car than its
    # own spun out; thirty-third session)
    # (... and the frozen friction followed down by the estimate of the nominal model plus
    # the GP mean, as far as it falls below its highest value: a frozen estimate lost the
    # GP arm in a friction step, and the heavy cars' GP arms; thirty-fourth session)
    # (... where a refit has learned a rise above the held friction, that rise not read as
    # a fall: a road grippier by 15 % lowered the GP arms' controllers below it lap after
    # lap; thirty-fifth session)
    "friction": {"enabled": True, "adapt_with_gp": True, "follow_drop_with_gp": True,
                 "absorb_rises_at_refit": True,
                 "rear_ellipse_ratio": 2.0, "initial_std": 0.2, "process_std": 0.0021,
                 "measurement_std": (0.025, 0.005, 0.05), "dead_band": 0.1,
                 "estimate_mass": True,
                 # (an estimate as low as 0.1: at 0.3 the bound held the controller at 0.4
                 # on roads of 0.3 and below, and both arms spun out; forty-second session)
                 "bounds": (0.1, 1.0)},
}

#: The designs a config's top-level ``design`` key chooses between.
DESIGNS = ("torchdrift", "paper")


def _design(section: str, cls):
    """The default factory of ``section``: ``cls`` with :data:`TORCHDRIFT_DESIGN`'s values."""
    return lambda: from_mapping(cls, TORCHDRIFT_DESIGN[section], prefix=f"{section}.")


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything a closed-loop run needs.

    The defaults are torchdrift's closed-loop design (:data:`TORCHDRIFT_DESIGN`: 20 Hz,
    path-error states in the MPC, whose model couples the rear tire to the drive force,
    the GP in the drift references weighed by its variance, capped at the nominal drive
    force, while the car drifts, an online estimate of the friction and the mass, a grip
    turn for a car out of its drift);
    :meth:`paper` (a config's ``design = "paper"``) is the paper's hierarchy at its values.

    Attributes:
        mu: Plant friction per scenario (the batch; one number: one scenario).
        plant_kind: ``"force"`` (default plant) or ``"wheel"`` (CommonRoad STD).
        nominal: The controller's nominal model.
        force_plant, wheel_plant: Parameters of the two plants.
        track: The reference path.
        path: Look-ahead PID.
        ocp: MPC weights, horizon and bounds.
        admm: Solver settings (a real-time iteration budget by default).
        gp: GP trainer settings.
        protocol: Laps, start and failure rules.
        faults: Friction step, sensor noise, a slower steering servo (off by default).
        friction: Online estimate of the controller's friction (on by default, with a
            dead band below ``nominal.mu``; the paper's design: its fixed ``nominal.mu``).
    """

    mu: tuple[float, ...] | float = (1.0,)
    plant_kind: str = "force"
    nominal: NominalParams = field(default_factory=_design("nominal", NominalParams))
    force_plant: ForceActuatedPlantParams = field(default_factory=ForceActuatedPlantParams)
    wheel_plant: WheelDynamicsPlantParams = field(default_factory=WheelDynamicsPlantParams)
    track: TrackSettings = field(default_factory=TrackSettings)
    path: PathTrackingParams = field(default_factory=_design("path", PathTrackingParams))
    ocp: OCPSettings = field(default_factory=_design("ocp", OCPSettings))
    admm: ADMMSettings = field(default_factory=_design("admm", ADMMSettings))
    gp: TrainerSettings = field(default_factory=_design("gp", TrainerSettings))
    protocol: ProtocolSettings = field(default_factory=_design("protocol", ProtocolSettings))
    faults: FaultSettings = field(default_factory=FaultSettings)
    friction: FrictionEstimatorSettings = field(
        default_factory=_design("friction", FrictionEstimatorSettings))

    def __post_init__(self):
        if isinstance(self.mu, int | float):
            object.__setattr__(self, "mu", (float(self.mu),))
        if len(self.mu) == 0 or not all(isinstance(m, int | float) and math.isfinite(m) and m > 0
                                        for m in self.mu):
            raise ConfigError(f"mu must be a non-empty list of positive numbers, got {self.mu!r}")
        if self.plant_kind not in ("force", "wheel"):
            raise ConfigError(f"plant_kind must be 'force' or 'wheel', got {self.plant_kind!r}")
        if not math.isclose(self.protocol.dt, self.nominal.dt, rel_tol=1e-9):
            raise ConfigError(f"protocol.dt = {self.protocol.dt} s must equal nominal.dt = "
                              f"{self.nominal.dt} s (the MPC's model steps once per control "
                              "period; torchdrift's design runs at 0.05 s, the paper's, "
                              "design = \"paper\", at 0.1 s)")

    def plant_params(self):
        """The plant's parameters, with the steering servo of ``faults`` applied."""
        k = self.faults.steering_rate_factor
        if self.plant_kind == "force":
            return replace(self.force_plant,
                           steering_rate_limit=self.force_plant.steering_rate_limit * k)
        return replace(self.wheel_plant, steering_rate_min=self.wheel_plant.steering_rate_min * k,
                       steering_rate_max=self.wheel_plant.steering_rate_max * k)

    @classmethod
    def paper(cls) -> ExperimentConfig:
        """The paper's design: every section at its dataclass's (the paper's) defaults,
        the solver with the closed loop's 40 ADMM iterations and no iLQR budget."""
        return cls(nominal=NominalParams(), path=PathTrackingParams(), ocp=OCPSettings(),
                   admm=ADMMSettings(max_iterations=CLOSED_LOOP_ADMM_ITERATIONS),
                   gp=TrainerSettings(), protocol=ProtocolSettings(),
                   friction=FrictionEstimatorSettings())

    @classmethod
    def from_toml(cls, path) -> ExperimentConfig:
        return cls.from_dict(read_toml(path))

    @classmethod
    def from_dict(cls, data) -> ExperimentConfig:
        """The config of a plain mapping (a TOML file's): its top-level ``design``
        (``"torchdrift"``, the default, or ``"paper"``) chooses the defaults its other keys
        override.

        Raises:
            ConfigError: An unknown design, key or an impossible value (named).
        """
        data = dict(data)
        design = data.pop("design", "torchdrift")
        if design not in DESIGNS:
            raise ConfigError(f"design must be one of {', '.join(DESIGNS)}, got {design!r}")
        return from_mapping(cls, data, base=cls.paper() if design == "paper" else cls())


# Settings that may differ between the scenarios of one batch (dotted names; a section
# name covers all its keys). Any other setting is shared by a batch.
SCENARIO_KEYS = ("mu", "nominal", "force_plant", "wheel_plant", "track", "protocol.laps",
                 "protocol.initial_speed", "protocol.start_at_equilibrium",
                 "protocol.start_within_grip", "protocol.start_s",
                 "protocol.steering_deg")


def is_scenario_key(dotted: str) -> bool:
    """Whether the setting ``dotted`` may differ within one batch (see ``SCENARIO_KEYS``)."""
    return any(dotted == k or dotted.startswith(f"{k}.") for k in SCENARIO_KEYS)


def flatten(value, prefix: str = "") -> dict[str, object]:
    """``{dotted name: value}`` of a (nested) dataclass's leaf settings."""
    if not dataclasses.is_dataclass(value):
        return {prefix.removesuffix("."): value}
    out: dict[str, object] = {}
    for f in dataclasses.fields(value):
        out.update(flatten(getattr(value, f.name), f"{prefix}{f.name}."))
    return out


def shared_settings(config: ExperimentConfig) -> tuple:
    """The settings a batch's scenarios must share, as a hashable key."""
    return tuple((k, v) for k, v in flatten(config).items() if not is_scenario_key(k))


@dataclass(frozen=True)
class ScenarioBatch:
    """Scenarios that run in one batch, each with its own car, friction, track and start.

    Attributes:
        scenarios: One :class:`ExperimentConfig` per scenario (one ``mu`` each); they may
            differ only in the ``SCENARIO_KEYS`` settings.
        parameters: Per scenario, the settings that set it apart (dotted names; for the
            reports), e.g. ``{"mu": 0.9, "track.r_min": 30.0}``.

    Raises:
        ConfigError: A scenario with several frictions, or scenarios that differ in a
            shared setting (the message names it).
    """

    scenarios: tuple[ExperimentConfig, ...]
    parameters: tuple[dict, ...]

    def __post_init__(self):
        if not self.scenarios or len(self.parameters) != len(self.scenarios):
            raise ConfigError("a ScenarioBatch needs >= 1 scenario and one parameter dict each")
        if any(len(c.mu) != 1 for c in self.scenarios):
            raise ConfigError("each scenario of a ScenarioBatch has one friction mu")
        first = dict(shared_settings(self.scenarios[0]))
        for c in self.scenarios[1:]:
            for key, value in shared_settings(c):
                if value != first[key]:
                    raise ConfigError(f"'{key}' differs between the scenarios of one batch "
                                      f"({first[key]!r} vs {value!r}); only "
                                      f"{', '.join(SCENARIO_KEYS)} may differ within a batch")

    @classmethod
    def from_config(cls, config: ExperimentConfig) -> ScenarioBatch:
        """One scenario per friction of ``config.mu`` (the classic friction sweep)."""
        return cls(tuple(replace(config, mu=(m,)) for m in config.mu),
                   tuple({"mu": m} for m in config.mu))

    def __len__(self) -> int:
        return len(self.scenarios)

    @property
    def shared(self) -> ExperimentConfig:
        """The settings all scenarios share (those of scenario 0)."""
        return self.scenarios[0]

    @property
    def mu(self) -> list[float]:
        return [c.mu[0] for c in self.scenarios]
