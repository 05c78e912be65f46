"""Batched closed-loop drifting (paper Sec. V): the six-lap protocol for B scenarios.

One Python loop over control steps (``T_s``), none over scenarios::

    plant (RK4 substeps) -> measure x, pose -> Frenet projection -> look-ahead PID
    -> k_eq = k_p + dk -> drift equilibrium (nominal + GP mean) -> MPC (ADMM-iLQR,
    warm-started) -> u_0 -> plant

Laps are counted per scenario. When scenario ``b`` completes lap ``L`` its GP is refit
on that lap's transitions (the other scenarios keep theirs) and its residual is switched
on from lap 2 on (lap 1 is nominal, paper Sec. V-A).

**Scenarios are data.** A :class:`~torchdrift.sim.scenarios.ScenarioBatch` gives every
scenario its own plant friction and car (stacked parameters, see :mod:`torchdrift.params`),
nominal model, track (a :class:`~torchdrift.path.track.TrackSet`), start and lap count; a
scenario that finished its laps waits, frozen, for the others.

**Two arms.** With ``protocol.nominal_arm`` (default) every scenario also runs, in the
same batch, as a *nominal arm*: the same plant, track and start with the GP never
switched on. The batch has ``2B`` rows, the learning arm first (rows ``0..B-1``), its
nominal twin at ``B + b``; the arms do not interact, so the nominal arm equals a separate
run with ``protocol.learn = false``. Comparing GP lap ``L`` with nominal lap ``L`` is the
controlled measure of what the GP does (lap 1 is easier than the later laps for both
arms, which confounds the paper's measure, GP lap vs lap 1). A scenario that spins out
(``|beta| > max_abs_beta``), stops (``V < min_speed``, or a lap longer than
``max_lap_time``), leaves the track (``|e| > max_lateral_error``) or breaks down (NaN) is
marked failed and frozen; the others go on. Lap ``L``'s log (``lap_LL.npz``, the nominal
arm's ``nominal_lap_LL.npz``) and metrics are written once every running scenario has
finished lap ``L``, and the GP checkpoint after every refit, so an interrupted run keeps
its finished laps.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from torchdrift._io import atomic_write_text
from torchdrift.control.friction import FrictionEstimator
from torchdrift.control.mpc import MPC
from torchdrift.control.result import SolverStatus
from torchdrift.dynamics.belief import ConstantResidual, ZeroResidual
from torchdrift.dynamics.nominal import NominalModel
from torchdrift.dynamics.plant import Measurement, make_plant
from torchdrift.equilibrium import solve_drift_equilibrium, solve_drift_equilibrium_at_speed
from torchdrift.errors import ConfigError, RunInterrupted
from torchdrift.gp.checkpoint import load_checkpoint, require_step, save_checkpoint
from torchdrift.gp.trainer import GPTrainer
from torchdrift.logs import LapLog
from torchdrift.params import select_params, stack_params
from torchdrift.path.frenet import FrenetTracker
from torchdrift.path.lap_learning import CurvatureGainLearner
from torchdrift.path.track import Track, TrackSet
from torchdrift.path.tracking import (
    GRIP_HYSTERESIS,
    LookAheadPID,
    braking_curvature,
    curvature_ahead,
    curvature_bounds,
    grip_turn,
    look_ahead_error,
    path_preview,
    reference_curvature,
    turn_side,
)
from torchdrift.sim.metrics import arm_comparison, lap_metrics
from torchdrift.sim.scenarios import ExperimentConfig, ScenarioBatch

log = logging.getLogger(__name__)


def _counter_slip(x: torch.Tensor) -> torch.Tensor:
    """``|beta|`` (rad) where the body slip of ``x [*, 3]`` is counter-steered (opposite to
    the yaw rate), 0 elsewhere, ``[*]``."""
    beta, r = x[..., 1], x[..., 2]
    return torch.where(torch.sign(beta) == -torch.sign(r), beta.abs(), 0.0)

_RECORDED = ("x", "u", "x_next", "pose", "x_ref", "u_ref", "e", "pred_err", "model_error",
             "solve_time", "solver_status", "ipopt_time", "gp_mean", "gp_var", "mu",
             "mu_estimate", "recovering", "grip_section", "lap", "alive")


@dataclass
class _LoopState:
    """Everything that changes from one control period to the next (``rows`` = batch)."""

    state: torch.Tensor                   # [rows, n] plant state
    meas: Measurement | None              # what the controller sees of it
    tracker: FrenetTracker
    stage_times: torch.Tensor             # [S] s ahead of the foot point per reference
    x_refs: torch.Tensor                  # [rows, S, 3] equilibrium references
    u_refs: torch.Tensor                  # [rows, S, 2]
    lap: torch.Tensor                     # [rows] current lap (1-based)
    lap_start: torch.Tensor               # [rows] step the lap began
    alive: torch.Tensor                   # [rows] still running
    stepped: torch.Tensor                 # [rows] friction step applied
    failure: list[str | None]
    rec: dict[str, list[torch.Tensor]]
    step: int = 0
    written: int = 0

    def driving(self, laps: torch.Tensor) -> torch.Tensor:
        """``[rows]`` still running and not yet through its ``laps [rows]`` (a row that
        finished its laps waits, frozen, for the others: no more laps, no failure)."""
        return self.alive & (self.lap <= laps)


class MaskedResidual:
    """A residual of ``S`` scenarios on a batch of rows, switched on per row.

    Row ``i`` uses scenario ``source[i]`` of ``residual`` where ``enabled[i]``, and is
    zero elsewhere; only the enabled rows are evaluated. With ``weight``, row ``i``'s mean
    (and its derivatives) is scaled by ``weight[i]``, its variance is not (a GP blended in).

    Args:
        residual: A batched residual of ``S`` scenarios (e.g. a ``GPPosterior``).
        enabled: ``[rows]`` bool.
        source: ``[rows]`` long scenario of each row (default ``arange(rows)``).
        weight: Optional ``[rows]`` mean weights in ``[0, 1]``, read at every call (the
            caller may update the tensor in place; :meth:`select` takes a copy).
    """

    def __init__(self, residual, enabled: torch.Tensor, source: torch.Tensor | None = None,
                 weight: torch.Tensor | None = None):
        self.residual, self.enabled = residual, enabled.clone()
        self.source = torch.arange(len(enabled)) if source is None else source.clone()
        self.weight = weight
        self._rows = self.enabled.nonzero().flatten()
        self._part = residual.select(self.source[self._rows]) if len(self._rows) else None

    def _scatter(self, method: str, x, u, means: tuple[int, ...],
                 **kwargs) -> tuple[torch.Tensor, ...]:
        """``method``'s outputs on all rows; those at positions ``means`` are mean terms."""
        if self._part is None:
            return getattr(ZeroResidual(), method)(x, u)
        part = getattr(self._part, method)(x[self._rows], u[self._rows], **kwargs)
        if self.weight is not None:
            w = self.weight[self._rows]
            part = tuple(t * w.to(t).reshape(-1, *([1] * (t.ndim - 1))) if i in means else t
                         for i, t in enumerate(part))
        return tuple(t.new_zeros((x.shape[0], *t.shape[1:])).index_copy(0, self._rows, t)
                     for t in part)

    def __call__(self, x, u):
        return self._scatter("__call__", x, u, means=(0,))

    def jacobians(self, x, u):
        return self._scatter("jacobians", x, u, means=(0, 2))

    def hessians(self, x, u):
        return self._scatter("hessians", x, u, means=(0,))

    def derivatives(self, x, u, rows: torch.Tensor | None = None):
        """``jacobians`` and ``hessians`` together (one call of the residual's
        ``derivatives`` where it has one; ``rows``: see
        :meth:`~torchdrift.gp.GPPosterior.derivatives`)."""
        if getattr(self._part, "derivatives", None) is None:
            return (*self.jacobians(x, u), *self.hessians(x, u))
        wanted = None if rows is None else rows[self._rows]
        return self._scatter("derivatives", x, u, means=(0, 2, 4), rows=wanted)

    def select(self, index: torch.Tensor) -> MaskedResidual:
        return MaskedResidual(self.residual, self.enabled[index], self.source[index],
                              None if self.weight is None else self.weight[index])

    def compiled_gp(self):
        """The residual's :class:`~torchdrift.dynamics.compiled.GPTable` on these rows (see
        :mod:`torchdrift.dynamics.compiled`), or ``None`` where it has none."""
        compiled_gp = getattr(self.residual, "compiled_gp", None)
        table = None if compiled_gp is None else compiled_gp()
        if table is None:
            return None
        source = torch.where(self.enabled, self.source, -1).numpy()
        return table.rows(source, None if self.weight is None else self.weight.double().numpy())

    def casadi_export(self):
        if self.weight is not None:
            raise ConfigError("the CasADi export has no GP blend weights "
                              "(protocol.gp_blend_laps with --compare-ipopt)")
        return self.residual.select(self.source).masked(self.enabled).casadi_export()


class _PerStage:
    """A residual of ``B`` scenarios on ``[B*S, *]`` rows (``S`` stages per scenario), as
    the equilibria solve them: its call and, where it has them, its ``jacobians``."""

    def __init__(self, residual, B: int, S: int):
        self.residual, self.shape = residual, (B, S)
        if getattr(residual, "jacobians", None) is None:
            self.jacobians = None

    def _rows(self, fn, x, u):
        out = fn(x.reshape(*self.shape, 3), u.reshape(*self.shape, 2))
        return tuple(t.reshape(x.shape[0], *t.shape[2:]) for t in out)

    def __call__(self, x, u):
        return self._rows(self.residual, x, u)

    def jacobians(self, x, u):
        return self._rows(self.residual.jacobians, x, u)

    def compiled_gp(self):
        """The residual's :class:`~torchdrift.dynamics.compiled.GPTable` on the ``[B*S]``
        rows (row ``b S + s``: the residual's row ``b``), or ``None`` where it has none."""
        compiled_gp = getattr(self.residual, "compiled_gp", None)
        table = None if compiled_gp is None else compiled_gp()
        B, S = self.shape
        return None if table is None else table.rows(np.repeat(np.arange(B), S))

@dataclass
class RunResult:
    """Outcome of a closed-loop run.

    Attributes:
        mu: ``[B]`` plant friction per scenario.
        laps: Per scenario, the list of per-lap metric dicts of the learning arm (see
            :func:`~torchdrift.sim.metrics.lap_metrics`), with ``lap`` numbers.
        failure: Per scenario ``None`` or the reason its learning arm was stopped.
        wall_time: Seconds of the run.
        records: The recorded per-step tensors ``{name: [steps, rows, ...]}``: rows
            ``0..B-1`` the learning arm, ``B..2B-1`` the nominal arm (if it ran); a
            clockwise track's in its mirror image's frame (``Track.mirrored``).
        nominal_laps, nominal_failure: The same for the nominal arm (``None``: not run).
        learning: The first arm learned (``protocol.learn``); ``False``: it is nominal too.
        parameters: Per scenario, the settings that set it apart (dotted names).
        dt: Control period of the records in s (``protocol.dt``).
    """

    mu: list[float]
    laps: list[list[dict]]
    failure: list[str | None]
    wall_time: float
    records: dict[str, torch.Tensor] = field(repr=False, default_factory=dict)
    nominal_laps: list[list[dict]] | None = None
    nominal_failure: list[str | None] | None = None
    learning: bool = True
    parameters: list[dict] = field(default_factory=list)
    dt: float = 0.1


class ClosedLoop:
    """The batched lap simulator.

    Args:
        config: The experiment: an :class:`ExperimentConfig` (one scenario per friction of
            ``config.mu``) or a :class:`ScenarioBatch` (each scenario its own car, friction,
            track, start and lap count).
        out: Output folder for lap logs, metrics and checkpoints (``None``: nothing written).
        gp_checkpoint: Start from this GP (GP-enhanced from lap 1) instead of a nominal lap.
        compare_ipopt: Also solve each step's OCP with IPOPT and record its time.
        progress: Show a tqdm progress bar.
    """

    def __init__(self, config: ExperimentConfig | ScenarioBatch | None = None,
                 out: str | Path | None = None, gp_checkpoint: str | Path | None = None,
                 compare_ipopt: bool = False, progress: bool = True):
        config = config or ExperimentConfig()
        self.batch = config if isinstance(config, ScenarioBatch) else \
            ScenarioBatch.from_config(config)
        self.config = self.batch.shared               # the settings every scenario shares
        self.out = Path(out) if out is not None else None
        self.gp_checkpoint = gp_checkpoint
        self.compare_ipopt, self.progress = compare_ipopt, progress

    # --- set-up -------------------------------------------------------------------------
    @property
    def rows(self) -> int:
        """Rows of the batch: ``B`` scenarios times the arms."""
        return len(self.batch) * (2 if self.config.protocol.nominal_arm else 1)

    def _build(self):
        cfg, B = self.config, len(self.batch)
        # row i runs scenario i % B (rows >= B: the nominal twins)
        self._row_scenarios = row_scenarios = [self.batch.scenarios[i % B]
                                               for i in range(self.rows)]
        mu = torch.tensor(self.batch.mu, dtype=torch.float64).repeat(self.rows // B)
        self.plant = make_plant(cfg.plant_kind,
                                stack_params([c.plant_params() for c in row_scenarios]), mu=mu)
        self.nominal = NominalModel(stack_params([c.nominal for c in row_scenarios]))
        self.friction = None          # the controller's friction estimate (cfg.friction)
        if cfg.friction.enabled:
            self.friction = FrictionEstimator(cfg.friction, *(torch.tensor(
                values, dtype=torch.float64) for values in (
                    [c.nominal.mu for c in row_scenarios],
                    [c.nominal.vehicle.m for c in row_scenarios])))
            self.nominal = self.friction.share_with(self.nominal)
        # the model whose residual a GP learns (the believed friction, before the
        # controller's friction.reserve): every row's model error is read against it
        self._learned_model = self.nominal if self.friction is None else NominalModel(
            self.friction.shared_params(self.nominal.params, learned=True))
        tracks = list(dict.fromkeys(c.track for c in self.batch.scenarios))
        self.track = TrackSet([t.build() for t in tracks],
                              torch.tensor([tracks.index(c.track) for c in row_scenarios]))
        self.laps = torch.tensor([c.protocol.laps for c in row_scenarios])
        self.steering = torch.tensor([c.protocol.steering for c in row_scenarios],
                                     dtype=torch.float64)
        # The GP of scenario b drives row b only; the nominal twins (rows >= B) never learn.
        learns = cfg.protocol.learn
        learner_params = stack_params([c.nominal for c in self.batch.scenarios])
        if self.friction is not None:   # the GP learns the residual of its arm's model
            learner_params = self.friction.shared_params(learner_params, slice(0, B),
                                                         learned=True)
        learner_model = NominalModel(learner_params)
        if self.gp_checkpoint is not None:
            self.trainer = load_checkpoint(self.gp_checkpoint, num_scenarios=B)
            require_step(self.gp_checkpoint, self.trainer, cfg.nominal.dt)
            self.trainer.nominal = learner_model
        else:
            self.trainer = GPTrainer(B, cfg.gp, learner_model)
        # where (distance driven, m) each row's GP was switched on (inf: off)
        self._gp_on_at = torch.full((self.rows,), math.inf, dtype=torch.float64)
        if learns and self.gp_checkpoint is not None:
            self._gp_on_at[:B] = 0.0
        proto = cfg.protocol
        # the GP mean's weight per row: fade-in (gp_blend_laps) x online trust (gp_trust_steps)
        # x nearness to the reference (gp_reference_proximity) x drifting (gp_drift_gate)
        # x the laps' body slip (gp_slip_guard)
        self._blend = torch.ones(self.rows, dtype=torch.float64) \
            if proto.gp_blend_laps > 0 or proto.gp_trust_steps > 0 \
            or proto.gp_reference_proximity or proto.gp_drift_gate is not None \
            or proto.gp_slip_guard is not None else None
        self._trust = torch.ones(self.rows, dtype=torch.float64)
        self._slip_trust = torch.ones(self.rows, dtype=torch.float64)
        self._nominal_slip = torch.zeros(self.rows, dtype=torch.float64)   # rad, laps w/o GP
        self._proximity = torch.ones(self.rows, dtype=torch.float64)
        self._errors = torch.zeros(2, self.rows, dtype=torch.float64)   # [nominal; GP] averages
        if self.compare_ipopt and cfg.ocp.path_states:
            raise ConfigError("--compare-ipopt builds the paper's OCP, without path-error "
                              "states: run it with design = \"paper\" (configs/paper.toml) "
                              "or ocp.path_states = false")
        if self.compare_ipopt and (self._blend is not None
                                   or proto.gp_input_support is not None
                                   or proto.gp_in_mpc == "offset" or self.friction is not None):
            raise ConfigError("--compare-ipopt does not model protocol.gp_blend_laps, "
                              "gp_trust_steps, gp_reference_proximity, gp_drift_gate, "
                              "gp_input_support, gp_in_mpc = \"offset\" or friction.enabled")
        self.mpc = MPC(self.nominal, self._mpc_residual(), cfg.ocp, cfg.admm)
        self._u_bounds = self._input_support()
        self.pid = LookAheadPID(cfg.path, (self.rows,))
        bounds = torch.tensor([curvature_bounds(t.k, cfg.path) for t in self.track.tracks],
                              dtype=torch.float64)[self.track.rows]         # [rows, 2]
        self._k_bounds = bounds[:, :1], bounds[:, 1:]
        # the reference curvature's gain about the track's mean, learned from lap to lap
        self.curvature_learning = None if cfg.path.curvature_learning_gain == 0 else \
            CurvatureGainLearner(self.rows, cfg.path.curvature_learning_gain,
                                 cfg.path.curvature_learning_max_step,
                                 cfg.path.curvature_learning_max)
        self._mean_curvature = (self.track.turn / self.track.track_length)[self.track.rows]
        self._reference_correction = None           # gp_reference_rate's last correction
        self.ipopt = self._ipopt() if self.compare_ipopt else None

    @property
    def gp_enabled(self) -> torch.Tensor:
        """``[B]`` whether each scenario's learning arm drives with its GP."""
        return torch.isfinite(self._gp_on_at[: len(self.batch)])

    def _mpc_residual(self):
        """The MPC's residual after ``protocol.gp_in_mpc``: the controller's GP
        (``_residual``, "model"), its mean at the reference as a constant (``_offset``, set
        every step, "offset"), or none ("off")."""
        gp, mode = self._residual(), self.config.protocol.gp_in_mpc
        self._offset = None
        if gp is None or mode == "off":
            return None
        if mode == "offset":
            self._offset = ConstantResidual(torch.zeros(self.rows, 3, dtype=torch.float64))
            return self._offset
        return gp

    def _residual(self):
        """The controller's residual (also ``_gp``); also sets ``_recorded``, the same with
        the posterior variance (the records' ``gp_var``, also under
        ``protocol.gp_variance_floor``)."""
        enabled = torch.isfinite(self._gp_on_at)
        self._recorded = self._gp = None
        if not enabled.any():
            return None
        proto = self.config.protocol
        gp = self.trainer.posterior()
        if proto.gp_variance_guard:
            gp = gp.guarded()
        source = torch.arange(self.rows) % len(self.batch)
        masked = lambda g: MaskedResidual(g, enabled, source, self._blend)  # noqa: E731
        self._recorded = masked(gp)
        self._gp = self._recorded if proto.gp_variance_floor is None else masked(
            gp.with_variance_floor(proto.gp_variance_floor))
        return self._gp

    def _input_support(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Per row ``(lo, hi) [rows, 2]``: the GP rows' input range
        (``protocol.gp_input_support``), unbounded elsewhere; ``None`` when off."""
        margin = self.config.protocol.gp_input_support
        residual = self._gp
        if margin is None or residual is None:
            return None
        lo, hi = residual.residual.input_support(margin)
        rows = residual.source
        on = residual.enabled[:, None]
        inf = torch.full((self.rows, 2), math.inf, dtype=torch.float64)
        return (torch.where(on, lo[rows, 3:], -inf), torch.where(on, hi[rows, 3:], inf))

    def scenario_track(self, b: int) -> Track:
        """The track of scenario ``b`` (after :meth:`run`)."""
        return self.track.tracks[int(self.track.rows[b])]

    def _ipopt(self):
        from torchdrift.control.ipopt import IpoptSolver

        return IpoptSolver(self.mpc.solver.ocp)

    def _initial_state(self):
        protocols = [c.protocol for c in self._row_scenarios]
        tightest = self.track.tightest_point()
        s0 = torch.tensor([tightest[i] if p.start_s is None else p.start_s
                           for i, p in enumerate(protocols)], dtype=torch.float64)
        xy0, phi0, k0 = self.track.at(s0)
        eq0 = solve_drift_equilibrium(k0, self.steering, self.nominal.params)
        v0 = torch.tensor([p.initial_speed for p in protocols], dtype=torch.float64)
        at_equilibrium = torch.tensor([p.start_at_equilibrium for p in protocols])
        v0 = torch.where(at_equilibrium & eq0.converged, eq0.x[:, 0], v0)
        x0, u0 = torch.stack((v0, eq0.x[:, 1], eq0.x[:, 2]), -1), eq0.u
        within = torch.tensor([p.start_within_grip for p in protocols])
        if within.any():
            road = self._road_equilibrium(k0)
            slower = (within & road.converged & (road.x[:, 0] < x0[:, 0]))[:, None]
            x0, u0 = torch.where(slower, road.x, x0), torch.where(slower, road.u, u0)
        pose0 = torch.cat((xy0, (phi0 - x0[:, 1])[:, None]), -1)
        return self.plant.initial_state(x0, pose0, u0=u0), eq0

    def _road_equilibrium(self, curvature: torch.Tensor):
        """The drift equilibria of ``curvature [rows]`` (1/m) of the nominal model with
        each row's plant car and road friction (``protocol.start_within_grip``: the
        simulator's start, which the controller does not see)."""
        params = stack_params([replace(c.nominal, vehicle=c.plant_params().vehicle)
                               for c in self._row_scenarios])
        return solve_drift_equilibrium(curvature, self.steering, params, mu=self.plant.mu)

    # --- the loop -----------------------------------------------------------------------
    def run(self) -> RunResult:
        """Run the protocol; returns the per-lap metrics (and writes files under ``out``).

        Raises:
            RunInterrupted: Ctrl-C; its ``result`` holds the finished laps (already
                written under ``out``).
        """
        t_start = time.perf_counter()
        self._build()
        proto = self.config.protocol
        s = self._start()
        self._lap_time_limit = proto.lap_time_limit(self.track.length)     # [rows] s
        max_steps = math.ceil(float((self.laps * self._lap_time_limit).max()) / proto.dt)
        if proto.max_steps is not None:
            max_steps = min(max_steps, proto.max_steps)
        bar = tqdm(range(max_steps), desc="closed loop", disable=not self.progress, unit="step")
        interrupted = None
        try:
            for s.step in bar:
                self._step(s)
                lap = torch.minimum(s.lap, self.laps)
                bar.set_postfix(lap=f"{int(lap.min())}-{int(lap.max())}" if len(lap) > 4
                                else lap.tolist(), alive=int(s.alive.sum()))
                if not bool(s.driving(self.laps).any()):
                    break
        except KeyboardInterrupt as exc:
            interrupted = exc
            steps = min(len(v) for v in s.rec.values())       # drop a half-recorded step
            s.rec = {k: v[:steps] for k, v in s.rec.items()}
        finally:
            bar.close()
        self._write_finished_laps(s)
        result = self._result(s, time.perf_counter() - t_start)
        if self.out is not None:
            self._write_metrics(result)
        if interrupted is not None:
            raise RunInterrupted(result) from interrupted
        return result

    def _start(self) -> _LoopState:
        cfg = self.config
        rows, proto = self.rows, cfg.protocol
        state, eq0 = self._initial_state()
        stages = cfg.ocp.horizon + 1 if cfg.path.stage_references else 1
        self._laps: list[list[dict]] = [[] for _ in range(rows)]          # per row
        self._noise = torch.Generator().manual_seed(cfg.faults.noise_seed)
        self._excitation = torch.Generator().manual_seed(proto.excitation_seed)
        s = _LoopState(
            state=state, meas=None,
            tracker=FrenetTracker(self.track, self.plant.measure(state).pose[:, :2]),
            stage_times=cfg.path.curvature_preview + proto.dt * torch.arange(
                stages, dtype=state.dtype),
            x_refs=eq0.x[:, None].expand(rows, stages, 3),
            u_refs=eq0.u[:, None].expand(rows, stages, 2),
            lap=torch.ones(rows, dtype=torch.long), lap_start=torch.zeros(rows, dtype=torch.long),
            alive=torch.ones(rows, dtype=torch.bool), stepped=torch.zeros(rows, dtype=torch.bool),
            failure=[None] * rows, rec={k: [] for k in _RECORDED})
        s.meas = self._measure(state)
        self._recovering = torch.zeros(rows, dtype=torch.bool)   # path.recovery_slip
        self._in_grip_section = torch.zeros(rows, dtype=torch.bool)   # path.grip_curvature
        self._entering_drift = torch.zeros(rows, dtype=torch.bool)    # ... and out of one
        self._grip_fallback = torch.zeros(rows, dtype=torch.bool)   # path.min_drift_fraction
        self._grip_references = torch.zeros(rows, dtype=torch.bool)  # path.cold_start_at_switch
        return s

    def _measure(self, state: torch.Tensor) -> Measurement:
        """What the controller sees: the plant's state plus the configured sensor noise
        (the same draw for a scenario's two arms)."""
        meas = self.plant.measure(state)
        f = self.config.faults
        if not f.noisy:
            return meas
        sx = torch.tensor([f.noise_state[0], math.radians(f.noise_state[1]),
                           math.radians(f.noise_state[2])], dtype=meas.x.dtype)
        sp = torch.tensor([f.noise_position, f.noise_position, math.radians(f.noise_heading_deg)],
                          dtype=meas.x.dtype)
        noise = self._shared_draw(self._noise, 2, 3).to(meas.x.dtype)
        return Measurement(meas.x + sx * noise[0], meas.pose + sp * noise[1])

    def _step(self, s: _LoopState) -> None:
        """One control period: references, MPC, plant, records, failures, laps."""
        cfg, dt = self.config, self.config.protocol.dt
        x, pose = s.meas.x, s.meas.pose
        fr = s.tracker.update(pose[:, :2])
        self._friction_step(s)
        if cfg.protocol.gp_reference_proximity:
            self._update_proximity(x, s.x_refs[:, 0], s.u_refs[:, 0])
        if self._blend is not None:            # the GP fades in over gp_blend_laps laps
            into = torch.ones_like(self._blend) if cfg.protocol.gp_blend_laps == 0 else (
                s.tracker.distance - self._gp_on_at) / (
                cfg.protocol.gp_blend_laps * self.track.length)
            self._blend.copy_(into.clamp(0.0, 1.0) * self._trust * self._proximity
                              * self._drift_weight(x) * self._slip_weight(x))
        e_la = look_ahead_error(fr, pose[:, 2], x[:, 1], cfg.path.look_ahead)
        k_p = curvature_ahead(self.track, fr, x[:, 0], s.stage_times)
        if self.curvature_learning is not None:
            k_p = self.curvature_learning.adapted(k_p, self._mean_curvature)
        both_ways = cfg.path.drift_both_ways
        if cfg.path.braking_deceleration > 0:       # slow down in time for a tight arc
            side = turn_side(k_p, both_ways)
            k_p = side * torch.maximum(side * k_p, braking_curvature(
                self.track, fr, x[:, 0], s.x_refs[:, 0, 0] * s.x_refs[:, 0, 2],
                cfg.path.braking_deceleration, both_ways=both_ways)[:, None])
        if cfg.path.drift_entry_braking and bool(self._entering_drift.any()):
            k_p = self._drift_entry(fr, x, s.x_refs, k_p)
        dk = self.pid(e_la, dt)[:, None]
        k_eq = reference_curvature(k_p, dk, *self._k_bounds, both_ways=both_ways)
        # the curvature whose drift equilibrium is the reference (the PID's dk in it or not)
        k_equilibrium = k_eq if cfg.path.correct_equilibrium else reference_curvature(
            k_p, 0.0, *self._k_bounds, both_ways=both_ways)
        s.x_refs, s.u_refs = self._equilibria(k_equilibrium, s.x_refs, s.u_refs)
        x_refs, u_refs = s.x_refs, s.u_refs
        if cfg.path.reference_acceleration > 0:     # a speed the horizon can reach
            x_refs, u_refs = self._reachable_equilibria(k_equilibrium, x[:, 0], x_refs, u_refs)
        if cfg.path.yaw_rate_from_speed:        # r_ref = V k_eq: the path's yaw rate at V
            x_refs = torch.cat((x_refs[..., :2], (x[:, 0, None] * k_eq)[..., None]), -1)
        if cfg.path.recovery_slip > 0 or cfg.path.grip_curvature > 0:
            # a car out of its drift, or a path too straight to drift: a grip turn
            x_refs, u_refs = self._grip_turns(x, fr, k_p[:, 0], k_p + dk, x_refs, u_refs,
                                              s.driving(self.laps))
        x_ref, u_ref = x_refs[:, 0], u_refs[:, 0]
        if self._offset is not None:            # the GP mean at the reference (gp_in_mpc)
            self._offset.offset = self._gp(x_ref, u_ref)[0]
        driving = s.driving(self.laps)
        x_safe = torch.where(driving[:, None], x, x_ref)
        refs = (x_refs, u_refs[:, :-1]) if cfg.path.stage_references else (x_ref, u_ref)
        applied = self.mpc.applied_input          # the OCP's u_{-1}, for IPOPT too
        preview = None
        if cfg.ocp.path_states:
            preview = path_preview(self.track, fr, s.tracker.distance, pose[:, 2], x[:, 1],
                                   x[:, 0], cfg.ocp.horizon * dt).masked(driving)
        res = self.mpc.step(x_safe, *refs, active=driving, path=preview,
                            u_bounds=self._u_bounds, twins=self._solver_twins(),
                            restart=self._switched_references(driving))
        u = self._excite(res.u[:, 0], s.lap)
        ipopt_time = float("nan")
        if self.ipopt is not None:
            ipopt_time = self.ipopt.solve(x_safe, *refs, u_applied=applied).solve_time / self.rows
        s.state = torch.where(driving[:, None], self.plant.step(s.state, u, dt), s.state)
        if res.twin is not None:    # a shared solve: the same plant and input, the same state
            shared = (res.twin >= 0)[:, None]
            s.state = torch.where(shared, s.state[res.twin.clamp(min=0)], s.state)
        truth = self.plant.measure(s.state).x
        s.meas = self._measure(s.state)
        x_next = s.meas.x
        gm, gv = (self._recorded or _zero)(x_safe, u)
        model_error = x_next - self._learned_model.step(x_safe, u)
        if self.friction is not None:
            self._estimate_friction(x_safe, u, x_next, gm, driving)
        if cfg.protocol.gp_trust_steps > 0:
            self._update_trust(x_safe, u, model_error, driving)
        B = self.rows
        for key, value in (("x", x), ("u", u), ("x_next", x_next), ("pose", pose),
                           ("x_ref", x_ref), ("u_ref", u_ref), ("e", fr.e),
                           ("pred_err", (model_error - gm).norm(dim=-1)),
                           ("model_error", model_error), ("gp_mean", gm), ("gp_var", gv),
                           ("solve_time", x.new_full((B,), res.solve_time)),
                           ("solver_status", res.status),
                           ("ipopt_time", x.new_full((B,), ipopt_time)),
                           ("mu", self.plant.mu.clone()),
                           ("mu_estimate", x.new_full((B,), math.nan) if self.friction is None
                            else self.friction.mu.clone()),
                           ("recovering", self._recovering.clone()),
                           ("grip_section", self._in_grip_section.clone()),
                           ("lap", s.lap.clone()), ("alive", s.alive.clone())):
            s.rec[key].append(value.detach())
        self._check_failures(s, truth, fr.e, driving)
        self._observe_online(s)
        done = s.alive & driving & (s.tracker.distance >= s.lap.double() * self.track.length)
        if self.curvature_learning is not None:
            self.curvature_learning.record(fr.k_p - self._mean_curvature, fr.e,
                                           s.alive & driving)
        if done.any():
            self._end_laps(done, s.lap, s.rec)
            if self.curvature_learning is not None:     # after the laps' metrics read it
                self.curvature_learning.end_lap(done, s.lap)
            s.lap_start = torch.where(done, torch.full_like(s.lap_start, s.step + 1), s.lap_start)
            s.lap = s.lap + done.long()
        self._write_finished_laps(s)

    def _grip_turns(self, x, fr, k_track, curvature, x_refs, u_refs, driving):
        """The references ``x_refs [rows, S, 3]``, ``u_refs [rows, S, 2]`` with the grip
        turn of ``curvature [rows, S]`` (the path's, with the PID's correction;
        :func:`~torchdrift.path.tracking.grip_turn`) for the ``driving [rows]`` rows out
        of their drift (``path.recovery_slip``, :attr:`_recovering`, from the state ``x
        [rows, 3]``) or in a grip section (``path.grip_curvature``,
        :attr:`_in_grip_section`, from the path's curvature ``k_track [rows]`` at the
        preview point; its speed held to ``path.grip_braking`` for the path ahead of the
        foot points ``fr``, and no slower than the tightest drift in range: the car's own
        speed, step by step, ratchets down with the drag where no drift is ahead)."""
        p = self.config.path
        if p.recovery_slip > 0:
            self._update_recovering(x, x_refs[:, 0, 1], curvature[:, 0], driving)
        if p.grip_curvature > 0:
            threshold = torch.where(self._in_grip_section,
                                    k_track.new_tensor(GRIP_HYSTERESIS * p.grip_curvature),
                                    p.grip_curvature)
            k_track = k_track.abs() if p.drift_both_ways else k_track
            was = self._in_grip_section.clone()
            self._in_grip_section.copy_(driving & ((k_track < threshold) | self._grip_fallback))
            if p.drift_entry_braking:
                self._entering_drift |= was & ~self._in_grip_section & driving
        on = self._recovering | self._in_grip_section
        if not bool(on.any()):
            return x_refs, u_refs
        # the controller's friction (with an estimate, its shared view of FrictionEstimator.applied)
        mu = torch.as_tensor(self.nominal.params.mu, dtype=x.dtype).expand(len(x))
        vehicle = self.nominal.params.vehicle
        speed = x[:, 0]
        if p.grip_curvature > 0:        # no faster than it can brake from for the drift ahead
            a_y, k_brake = self._grip_braking(fr, speed, x_refs)
            slowest = torch.sqrt(a_y / self._k_bounds[1][:, 0])     # the tightest drift's
            speed = torch.where(self._in_grip_section,
                                torch.minimum(torch.maximum(speed, slowest),
                                              torch.sqrt(a_y / k_brake.clamp(min=1e-6))),
                                speed)
        x_grip, u_grip = grip_turn(curvature, speed, mu, vehicle.a, vehicle.b)
        on = on[:, None, None]
        return torch.where(on, x_grip, x_refs), torch.where(on, u_grip, u_refs)

    def _switched_references(self, driving: torch.Tensor) -> torch.Tensor | None:
        """``path.cold_start_at_switch``: ``[rows]`` the ``driving`` rows whose references
        switched between a drift and a grip turn this step (a recovery or a grip section
        begun or ended), for :meth:`MPC.step`'s ``restart``; ``None`` when off."""
        if not self.config.path.cold_start_at_switch:
            return None
        grip = self._recovering | self._in_grip_section
        switched = driving & (grip != self._grip_references)
        self._grip_references = grip.clone()
        return switched

    def _drift_entry(self, fr, x, x_refs, k_p):
        """``path.drift_entry_braking``: the preview curvature ``k_p [rows, S]`` of the
        rows just out of a grip section (:attr:`_entering_drift`) raised to the one whose
        drift the car can brake from, at ``path.grip_braking``, for the corner ahead
        (:func:`braking_curvature`, as in the grip section, from the foot points ``fr``,
        the state ``x`` and the drift references ``x_refs``' lateral acceleration). A row
        leaves the entry once nothing ahead needs that."""
        k_brake = self._grip_braking(fr, x[:, 0], x_refs)[1]
        side = turn_side(k_p[:, :1], self.config.path.drift_both_ways)     # [rows, 1]
        self._entering_drift &= k_brake > side[:, 0] * k_p[:, 0] + 1e-9
        raised = side * torch.maximum(side * k_p, k_brake[:, None])
        return torch.where(self._entering_drift[:, None], raised, k_p)

    def _grip_braking(self, fr, speed, x_refs):
        """``(a_y [rows], k [rows])``: the drift references ``x_refs``' lateral acceleration
        and the curvature whose drift the cars at ``speed`` can brake from, at
        ``path.grip_braking`` of the controller's friction, for the path ahead of ``fr``."""
        p = self.config.path
        # the controller's friction (with an estimate, its shared view of FrictionEstimator.applied)
        mu = torch.as_tensor(self.nominal.params.mu, dtype=speed.dtype).expand(len(speed))
        a_y = (x_refs[:, 0, 0] * x_refs[:, 0, 2]).abs().clamp(min=1e-3)
        return a_y, braking_curvature(self.track, fr, speed, a_y,
                                      p.grip_braking * mu * self.nominal.params.vehicle.g,
                                      both_ways=p.drift_both_ways)

    def _update_recovering(self, x, beta_ref, k, driving) -> None:
        """``path.recovery_slip``: :attr:`_recovering` of the ``driving [rows]`` rows from
        their state ``x [rows, 3]``, their drift reference's slip ``beta_ref [rows]`` and
        the path's curvature ``k [rows]``: on where the car over-rotates or yaws against
        the path, off where it is back (slip within 5 deg, turning with the path)."""
        beta, r = x[:, 1], x[:, 2]
        over = _counter_slip(x) > beta_ref.abs() + math.radians(self.config.path.recovery_slip)
        against = (torch.sign(r) == -torch.sign(k)) & (r.abs() > 0.3) & (k.abs() > 0.01)
        back = (beta.abs() < math.radians(5.0)) & (torch.sign(r) == torch.sign(k))
        self._recovering.copy_(driving & ((self._recovering & ~back) | over | against))

    def _solver_twins(self) -> torch.Tensor | None:
        """``[rows]`` for :meth:`MPC.step`'s ``twins``: a nominal twin's learning arm where
        that arm still drives without its GP (the same controller model: lap 1, or every
        lap without ``protocol.learn``), ``-1`` elsewhere; ``None`` without twins or
        ``protocol.share_twin_solves``. A twin that got its arm's solution also gets its
        plant state after the step (the same plant, state and input: the same state, but
        two rows of a batch can round differently, and a drift amplifies that where no
        feedback of its own corrects it)."""
        proto, B = self.config.protocol, len(self.batch)
        if not (proto.nominal_arm and proto.share_twin_solves):
            return None
        twins = torch.full((self.rows,), -1, dtype=torch.long)
        nominal = ~torch.isfinite(self._gp_on_at[:B])
        twins[B:] = torch.where(nominal, torch.arange(B), -1)
        return twins

    def _estimate_friction(self, x, u, x_next, gp_mean, driving) -> None:
        """One step of the friction estimate of the driving rows: from the nominal model's
        error, and once a GP arm's GP drives, frozen (``friction.adapt_with_gp`` off) or
        from the error of the nominal model (uncoupled) plus the GP mean
        ``gp_mean [rows, 3]`` (with ``follow_drop_with_gp`` the controller follows only
        its falls)."""
        settings = self.config.friction
        nominal = ~torch.isfinite(self._gp_on_at)        # rows not driving with a GP
        self.friction.update(self.nominal, x, u, x_next, active=driving & nominal)
        with_gp = driving & ~nominal
        if settings.follow_drop_with_gp:
            self.friction.hold(~nominal)
        if settings.adapt_with_gp and with_gp.any():   # the GP has learned the coupling
            frozen_mass = torch.zeros_like(with_gp) if settings.follow_drop_with_gp else None
            self.friction.update(self.nominal, x, u, x_next - gp_mean, active=with_gp,
                                 coupled=False, mass_active=frozen_mass)

    def _absorb_friction_rises(self, refit: torch.Tensor) -> None:
        """``friction.absorb_rises_at_refit``: the learning arms of the scenarios ``refit
        [B]`` (bool), whose GP has just learned new data (a refit, or online observations),
        no longer count their estimate's excursions above the held friction."""
        settings = self.config.friction
        if self.friction is None or not (settings.follow_drop_with_gp
                                         and settings.absorb_rises_at_refit):
            return
        self.friction.absorb_rises(self._learning_arm(refit))

    def _learning_arm(self, scenarios: torch.Tensor) -> torch.Tensor:
        """``[rows]`` bool: the learning-arm rows of the ``scenarios [B]`` (bool), no
        nominal-arm row."""
        return torch.cat((scenarios, torch.zeros(self.rows - len(self.batch),
                                                 dtype=torch.bool)))

    def _shared_draw(self, generator: torch.Generator, *shape: int) -> torch.Tensor:
        """``[*shape[:-1], rows, shape[-1]]`` standard normal: one draw per scenario, shared
        by its arms (common random numbers: the twins see the same draw, so the comparison
        measures the GP, not the draw)."""
        B = len(self.batch)
        draw = torch.randn(*shape[:-1], B, shape[-1], generator=generator, dtype=torch.float64)
        return draw.repeat(*[1] * (len(shape) - 1), self.rows // B, 1)

    def _excite(self, u: torch.Tensor, lap: torch.Tensor) -> torch.Tensor:
        """``u [rows, 2]`` plus ``protocol.excitation_*`` white noise in the excited laps,
        clamped to the OCP's box."""
        proto = self.config.protocol
        if not any(proto.excitation):
            return u
        scale, lo, hi = (torch.tensor(v, dtype=u.dtype, device=u.device) for v in (
            proto.excitation, self.config.ocp.u_min, self.config.ocp.u_max))
        noise = self._shared_draw(self._excitation, 2).to(u)
        on = (lap <= proto.excitation_laps).to(u.device)[:, None]
        return torch.where(on, torch.clamp(u + scale * noise, lo, hi), u)

    def _update_proximity(self, x, x_ref, u_ref) -> None:
        """``protocol.gp_reference_proximity``: the GP's correlation between the measured
        state ``x [rows, 3]`` and the last reference state (at the reference input)."""
        residual = self._gp
        if residual is None:
            return
        correlation = getattr(residual.residual, "correlation", None)
        if correlation is None:
            raise ConfigError("protocol.gp_reference_proximity needs a GP residual")
        self._proximity = correlation(x, u_ref, x_ref, u_ref, residual.source).mean(-1)

    def _drift_weight(self, x) -> torch.Tensor | float:
        """``protocol.gp_drift_gate``: per row of ``x [rows, 3]``, 0 below the gate's
        counter-steered body slip, 1 from twice it, linear between (1.0 when off)."""
        gate = self.config.protocol.gp_drift_gate
        if gate is None:
            return 1.0
        return (_counter_slip(x) / math.radians(gate) - 1.0).clamp(0.0, 1.0)

    def _slip_weight(self, x) -> torch.Tensor | float:
        """``protocol.gp_slip_guard``: per row of ``x [rows, 3]``, the laps' halvings, and 0
        while the counter-steered body slip is deeper than the laps without the GP went by
        more than the guard (where the GP would extrapolate; 1.0 when off)."""
        guard = self.config.protocol.gp_slip_guard
        if guard is None:
            return 1.0
        beyond = (self._nominal_slip > 0) & (
            _counter_slip(x) > self._nominal_slip + math.radians(guard))
        return torch.where(beyond, 0.0, self._slip_trust)

    def _guard_slip(self, lap_arrays, finished: torch.Tensor, number: int) -> None:
        """``protocol.gp_slip_guard``: from the ``finished [rows]`` rows' lap ``number``, the
        deepest counter-steered body slip of the laps driven without a GP, and a halved GP
        weight where a lap driven with it went deeper by more than the guard."""
        guard = self.config.protocol.gp_slip_guard
        if guard is None:
            return
        x, valid = lap_arrays["x"], lap_arrays["valid"]
        deepest = torch.where(valid, _counter_slip(x), 0.0).amax(-1)           # [rows]
        with_gp = self._gp_on_at <= (number - 1) * self.track.length         # the whole lap
        self._nominal_slip = torch.where(finished & ~with_gp,
                                         torch.maximum(self._nominal_slip, deepest),
                                         self._nominal_slip)
        deeper = finished & with_gp & (self._nominal_slip > 0) & (
            deepest > self._nominal_slip + math.radians(guard))
        for b in deeper.nonzero().flatten().tolist():
            log.info("%s: lap %d's body slip %.1f deg, %.1f deg without the GP: GP weight "
                     "halved", self._row_name(b), number, math.degrees(float(deepest[b])),
                     math.degrees(float(self._nominal_slip[b])))
        self._slip_trust = torch.where(deeper, 0.5 * self._slip_trust, self._slip_trust)

    def _update_trust(self, x, u, model_error, driving) -> None:
        """Average the one-step prediction errors of the nominal model and of nominal + the
        full GP mean (rows with the GP on), and weigh the GP by how they compare."""
        on = driving & torch.isfinite(self._gp_on_at)
        residual = self._gp
        if residual is None or not on.any():
            return
        full = MaskedResidual(residual.residual, residual.enabled, residual.source)
        errors = torch.stack((model_error.norm(dim=-1),
                              (model_error - full(x, u)[0]).norm(dim=-1)))
        alpha = 1.0 / self.config.protocol.gp_trust_steps
        fresh = on & (self._errors[0] == 0)                 # the GP's first step: start here
        averaged = torch.where(fresh, errors, (1 - alpha) * self._errors + alpha * errors)
        self._errors = torch.where(on, averaged, self._errors)
        ratio = self._errors[1] / self._errors[0].clamp(min=1e-12)
        self._trust = torch.where(on, (2.0 - ratio).clamp(0.0, 1.0), self._trust)

    def _friction_step(self, s: _LoopState) -> None:
        """``faults.friction_step_factor``: scale a scenario's plant friction once it has
        driven ``friction_step_lap - 1 + friction_step_fraction`` laps."""
        f = self.config.faults
        if f.friction_step_factor is None:
            return
        at = (f.friction_step_lap - 1 + f.friction_step_fraction) * self.track.length
        now = ~s.stepped & (s.tracker.distance >= at)
        if now.any():
            self.plant.mu = torch.where(now, self.plant.mu * f.friction_step_factor, self.plant.mu)
            s.stepped = s.stepped | now

    def _check_failures(self, s: _LoopState, x_next: torch.Tensor, e: torch.Tensor,
                        driving: torch.Tensor) -> None:
        """Freeze the driving rows whose true state breaks a failure rule, with the reason."""
        proto = self.config.protocol
        V, beta = x_next[:, 0], x_next[:, 1]
        reasons = (
            (~torch.isfinite(x_next).all(-1), "non-finite state"),
            (V < proto.min_speed, "stopped (speed below min_speed)"),
            (beta.abs() > proto.max_abs_beta, "spun out (|beta| > max_abs_beta)"),
            (e.abs() > proto.max_lateral_error, "left the track"),
            ((s.step + 1 - s.lap_start).to(V.dtype) * proto.dt > self._lap_time_limit,
             "lap took too long"),
        )
        for mask, why in reasons:
            mask = mask & driving
            for b in (mask & s.alive).nonzero().flatten().tolist():
                s.failure[b] = f"lap {int(s.lap[b])}: {why}"
                log.warning("%s (mu=%.2f) failed in %s", self._row_name(b),
                            float(self.plant.mu[b]), s.failure[b])
            s.alive = s.alive & ~mask

    def _write_finished_laps(self, s: _LoopState) -> None:
        """Write lap ``L`` once every row has finished it, stopped, or has fewer laps."""
        while s.written < int(self.laps.max()) and bool(
                ((s.lap > s.written + 1) | ~s.alive | (self.laps <= s.written)).all()):
            s.written += 1
            self._write_lap(s.written, s.rec)

    def _result(self, s: _LoopState, wall_time: float) -> RunResult:
        n, proto = len(self.batch), self.config.protocol
        twin = proto.nominal_arm
        records = {k: torch.stack(v) for k, v in s.rec.items() if v}
        return RunResult(mu=self.batch.mu, laps=self._laps[:n], failure=s.failure[:n],
                         wall_time=wall_time, records=records,
                         parameters=list(self.batch.parameters),
                         nominal_laps=self._laps[n:] if twin else None,
                         nominal_failure=s.failure[n:] if twin else None, learning=proto.learn,
                         dt=proto.dt)

    def _equilibrium_model(self, shape):
        """``(residual, row index)`` for equilibria of ``shape = (B, S)`` stages: the
        controller's residual (if on and ``gp_in_equilibrium``) on ``[B*S, *]`` rows, and
        each row's batch row (for the nominal parameters)."""
        B, S = shape
        residual = self._gp if self.config.protocol.gp_in_equilibrium else None
        per_stage = None if residual is None else _PerStage(residual, B, S)
        return per_stage, torch.arange(B).repeat_interleave(S)

    def _equilibria(self, k_eq, x_refs, u_refs):
        """Drift equilibria ``[B, S, 3]``, ``[B, S, 2]`` for the curvatures ``k_eq [B, S]``.

        Nominal model plus the GP mean (if on and ``gp_in_equilibrium``), then held to
        ``protocol.gp_force_margin`` (:meth:`_gentle`; at margin 0 a correction passes whole
        or not at all on the sign of its drive-force excess) and moved at most at
        ``protocol.gp_reference_rate`` (:meth:`_rate_limited`); the previous references are
        the Newton guess and stay where a solve does not converge (with
        ``protocol.gp_equilibrium_fallback``, the nominal model's where only the GP's
        does not).
        """
        B, S = k_eq.shape
        residual, per_row = self._equilibrium_model((B, S))
        guess = torch.cat((x_refs[..., :2], u_refs[..., 1:]), -1)
        steering = self.steering[per_row]
        if self.config.path.drift_both_ways:     # a right-hand drift: the mirrored family
            side = torch.sign(k_eq)
            turned = side != torch.sign(x_refs[..., 2])       # from the previous references
            guess = torch.cat((guess[..., :1], torch.where(turned, -1.0, 1.0)[..., None]
                               * guess[..., 1:2], guess[..., 2:]), -1)
            steering = steering * side.reshape(-1)
            last = self._reference_correction
            if last is not None and last.shape[:2] == turned.shape:   # the GP's, mirrored
                flip = torch.tensor([1.0, -1.0, -1.0, -1.0, 1.0], dtype=k_eq.dtype)
                self._reference_correction = torch.where(turned[..., None], flip * last, last)
        guess = guess.reshape(-1, 3)

        def solve(residual):
            eq = solve_drift_equilibrium(k_eq.reshape(-1), steering,
                                         select_params(self.nominal.params, per_row),
                                         residual=residual, initial_guess=guess)
            return eq.x.reshape(B, S, 3), eq.u.reshape(B, S, 2), eq.converged.reshape(B, S, 1)

        x, u, ok = solve(residual)
        proto = self.config.protocol
        margin, fallback = proto.gp_force_margin, proto.gp_equilibrium_fallback
        rate = proto.gp_reference_rate
        if residual is not None and (margin is not None or fallback or rate is not None):
            x_nominal, u_nominal, ok_nominal = solve(None)
            if margin is not None:
                x, u = self._gentle(x, u, x_nominal, u_nominal, ok_nominal, margin)
            if fallback:
                x, u = torch.where(ok, x, x_nominal), torch.where(ok, u, u_nominal)
                ok = ok | ok_nominal
            if rate is not None:
                x, u = self._rate_limited(x, u, x_nominal, u_nominal, ok & ok_nominal,
                                          rate * proto.dt)
        return torch.where(ok, x, x_refs), torch.where(ok, u, u_refs)

    def _rate_limited(self, x, u, x_nominal, u_nominal, both, step: float):
        """``protocol.gp_reference_rate``: the GP's correction of the references ``x [B, S,
        3]``, ``u [B, S, 2]`` (their difference from the nominal model's) moved from the
        last step's towards this one's by at most ``step`` m/s in speed, its other entries
        in proportion, where both equilibria converged (``both [B, S, 1]``; elsewhere the
        references and the kept correction as they are)."""
        correction = torch.cat((x - x_nominal, u - u_nominal), -1)          # [B, S, 5]
        last = self._reference_correction
        if last is None or last.shape != correction.shape:
            last = torch.zeros_like(correction)
        change = correction - last
        share = (step / change[..., :1].abs().clamp(min=1e-12)).clamp(max=1.0)
        moved = torch.where(both, last + share * change, last)
        self._reference_correction = moved
        return (torch.where(both, x_nominal + moved[..., :3], x),
                torch.where(both, u_nominal + moved[..., 3:], u))

    @staticmethod
    def _gentle(x, u, x_nominal, u_nominal, converged, margin: float):
        """``protocol.gp_force_margin``: the GP's equilibria ``x [B, S, 3]``, ``u [B, S,
        2]`` moved towards the nominal model's (``x_nominal``, ``u_nominal``, where they
        ``converged [B, S, 1]``) as far as their drive force exceeds ``(1 + margin)`` times
        the nominal one's."""
        excess = u[..., 1:] - u_nominal[..., 1:]
        allowed = margin * u_nominal[..., 1:].abs()
        over = converged & (excess > allowed)
        share = allowed / torch.where(over, excess, 1.0)
        return (torch.where(over, x_nominal + share * (x - x_nominal), x),
                torch.where(over, u_nominal + share * (u - u_nominal), u))

    def _reachable_equilibria(self, k_eq, speed, x_refs, u_refs):
        """The references ``[B, S, 3]``, ``[B, S, 2]`` with their speed moved into the
        window ``speed [B] +- a N T_s`` (``path.reference_acceleration``): the drift
        equilibrium of ``k_eq [B, S]`` at the window's nearest speed, steering free, where
        there is one (a counter-steered drift) with its input in the OCP's box; elsewhere
        (and inside the window) ``x_refs``, ``u_refs`` as they are."""
        cfg = self.config
        B, S = k_eq.shape
        window = cfg.path.reference_acceleration * cfg.ocp.horizon * cfg.protocol.dt
        target = torch.minimum(torch.maximum(x_refs[..., 0], (speed - window)[:, None]),
                               (speed + window)[:, None])
        moved = (target != x_refs[..., 0]) & (target > 0)
        if not moved.any():
            return x_refs, u_refs
        residual, per_row = self._equilibrium_model((B, S))
        guess = torch.stack((u_refs[..., 0], x_refs[..., 1], u_refs[..., 1]), -1)
        eq = solve_drift_equilibrium_at_speed(
            k_eq.reshape(-1), target.clamp(min=1e-3).reshape(-1),
            select_params(self.nominal.params, per_row), residual=residual,
            initial_guess=guess.reshape(-1, 3))
        x, u = eq.x.reshape(B, S, 3), eq.u.reshape(B, S, 2)
        lo, hi = (torch.tensor(b, dtype=u.dtype) for b in (cfg.ocp.u_min, cfg.ocp.u_max))
        ok = (moved & eq.converged.reshape(B, S) & ((u >= lo) & (u <= hi)).all(-1))[..., None]
        return torch.where(ok, x, x_refs), torch.where(ok, u, u_refs)

    # --- laps ---------------------------------------------------------------------------
    def _lap_arrays(self, number: int, rec) -> dict[str, torch.Tensor]:
        """Recorded tensors of lap ``number`` as ``[B, T, ...]`` with a ``valid [B, T]`` mask."""
        lap = torch.stack(rec["lap"])                                    # [S, B]
        alive = torch.stack(rec["alive"])
        in_lap = (lap == number) & alive
        steps = in_lap.any(1).nonzero().flatten()
        first, last = int(steps.min()), int(steps.max()) + 1
        arrays = {k: torch.stack(rec[k][first:last]).transpose(0, 1) for k in _RECORDED}
        arrays["valid"] = in_lap[first:last].T
        arrays["t"] = torch.arange(first, last, dtype=torch.float64) * self.config.protocol.dt
        return arrays

    def _row_name(self, row: int) -> str:
        B = len(self.batch)
        return f"scenario {row % B}" + (" (nominal arm)" if row >= B else "")

    def _new_gp(self) -> None:
        """Put the trainer's current posterior into the MPC (and what depends on it)."""
        self.mpc.set_residual(self._mpc_residual())
        self._u_bounds = self._input_support()
        if self.compare_ipopt:
            self.ipopt = self._ipopt()

    def _observe_online(self, s: _LoopState) -> None:
        """``protocol.gp_online_every``: the last steps of the rows driving with their GP
        offered to its dictionary, and the posterior updated where it changed."""
        every, B = self.config.protocol.gp_online_every, len(self.batch)
        if every == 0 or (s.step + 1) % every or not self.config.protocol.learn:
            return
        on = self.gp_enabled
        if not on.any():
            return
        window = {k: torch.stack(s.rec[k][-every:]).transpose(0, 1)[:B]
                  for k in ("x", "u", "x_next", "alive", "lap")}
        drove = window["alive"] & (window["lap"] <= self.laps[:B, None])
        if self.trainer.observe(window["x"], window["u"], window["x_next"], drove,
                                scenarios=on):
            self._absorb_friction_rises(on)
            self._new_gp()

    def _end_laps(self, done: torch.Tensor, lap: torch.Tensor, rec) -> None:
        """Refit the GP of the scenarios whose learning arm just finished a lap."""
        cfg = self.config
        B = len(self.batch)
        for number in sorted(set(lap[done].tolist())):
            who = done & (lap == number)
            a = self._lap_arrays(number, rec)
            self._guard_slip(a, who, number)
            learners = who[:B] & (number < self.laps[:B])       # a next lap to learn for
            if cfg.protocol.learn and learners.any():
                report = self.trainer.update(a["x"][:B], a["u"][:B], a["x_next"][:B],
                                             a["valid"][:B], scenarios=learners)
                if report.accepted:
                    self._absorb_friction_rises(learners & ~report.rejected)
                    if number + 1 >= cfg.protocol.gp_from_lap:
                        now = learners & ~report.rejected & ~self.gp_enabled
                        self._gp_on_at = torch.where(self._learning_arm(now),
                                                     number * self.track.length,
                                                     self._gp_on_at)
                    self._new_gp()
                    if self.out is not None:
                        save_checkpoint(self.trainer, self.out / f"gp_after_lap_{number:02d}.pt",
                                        config={"mu": self.batch.mu, "lap": number})
            for b in who.nonzero().flatten().tolist():
                self._laps[b].append(self._metrics(a, b, number))
                if self._drifted_too_little(self._laps[b][-1]):
                    self._grip_fallback[b] = True

    def _drifted_too_little(self, lap: dict) -> bool:
        """``path.min_drift_fraction``: whether a lap's metrics ``lap`` drifted less than
        that share of the steps where the path asked for a drift (its row then corners in
        grip from now on, :attr:`_grip_fallback`: a grip section everywhere)."""
        drifted = lap.get("corner_drifting_fraction")                 # None: not asked
        return drifted is not None and drifted < self.config.path.min_drift_fraction

    def _metrics(self, a, b: int, number: int) -> dict:
        v = a["valid"][b]
        p = self.config.protocol
        m = lap_metrics(a["e"][b][v], a["x"][b][v], a["u"][b][v], a["x_ref"][b][v],
                        a["u_ref"][b][v], a["pred_err"][b][v], a["solve_time"][b][v],
                        Q=self.config.ocp.Q, R=self.config.ocp.R,
                        drift_beta_min=math.radians(p.drift_beta_min_deg),
                        grip=a["grip_section"][b][v] if self.config.path.grip_curvature > 0
                        else None)
        if self.config.path.recovery_slip > 0:
            m["recovery_fraction"] = float(a["recovering"][b][v].double().mean())
        m["solver_converged_fraction"] = float(
            (a["solver_status"][b][v] == int(SolverStatus.CONVERGED)).double().mean())
        if self.friction is not None and v.any():
            m["mu_estimate"] = float(a["mu_estimate"][b][v][-1])     # at the lap's end
            if self.friction.mass is not None:
                m["mass_estimate"] = float(self.friction.mass[b])
        if self.curvature_learning is not None:
            m["curvature_gain"] = float(self.curvature_learning.theta[b])   # the lap's
        ip = a["ipopt_time"][b][v]
        if torch.isfinite(ip).all() and ip.numel():
            m["ipopt_time_ms"] = {"median": float(ip.median() * 1e3)}
        return {"lap": number, **m}

    def _write_lap(self, number: int, rec) -> None:
        """``lap_LL.npz`` (and ``nominal_lap_LL.npz``): every step any row drove in lap
        ``number``, a failed row's partial lap included."""
        if self.out is None or not rec["lap"]:
            return
        if not ((torch.stack(rec["lap"]) == number) & torch.stack(rec["alive"])).any():
            return
        a = self._lap_arrays(number, rec)
        B = len(self.batch)
        for name, rows in (("lap", slice(0, B)), ("nominal_lap", slice(B, self.rows))):
            if rows.start == rows.stop:
                continue
            LapLog(lap=number, t=a["t"], x=a["x"][rows], u=a["u"][rows],
                   x_next=a["x_next"][rows], pose=a["pose"][rows], x_ref=a["x_ref"][rows],
                   u_ref=a["u_ref"][rows], valid=a["valid"][rows],
                   mu=torch.tensor(self.batch.mu, dtype=torch.float64)).save(
                self.out / f"{name}_{number:02d}.npz")
        self._write_metrics(None)

    def _write_metrics(self, result: RunResult | None) -> None:
        """``metrics.json``: per scenario the laps of its arms (rewritten as laps finish)."""
        self.out.mkdir(parents=True, exist_ok=True)
        B = len(self.batch)
        scenarios = []
        for b, mu in enumerate(self.batch.mu):
            s = {"mu": mu, "parameters": self.batch.parameters[b], "laps": self._laps[b]}
            if self.config.protocol.nominal_arm:
                s["nominal_laps"] = self._laps[B + b]
                s["comparison"] = arm_comparison(self._laps[b], self._laps[B + b])
            scenarios.append(s)
        payload = {"mu": self.batch.mu, "scenarios": scenarios}
        if result is not None:
            for b, s in enumerate(scenarios):
                s["failure"] = result.failure[b]
                if result.nominal_failure is not None:
                    s["nominal_failure"] = result.nominal_failure[b]
            payload["wall_time_s"] = result.wall_time
        atomic_write_text(self.out / "metrics.json", json.dumps(payload, indent=2))


def _zero(x, u):
    z = torch.zeros_like(x)
    return z, z

