"""Refit the residual GPs from lap logs on disk (the ``torchdrift refit`` command's core)."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

from torchdrift._checks import same_step
from torchdrift.dynamics.nominal import NominalModel, NominalParams
from torchdrift.errors import DataError
from torchdrift.gp.checkpoint import load_checkpoint, save_checkpoint
from torchdrift.gp.trainer import GPTrainer, TrainerSettings, TrainReport
from torchdrift.logs import load_laps

log = logging.getLogger(__name__)


def refit_from_logs(logs: str | Path, out: str | Path, start: str | Path | None = None,
                    settings: TrainerSettings | None = None, laps: list[int] | None = None,
                    nominal: NominalParams | None = None,
                    **overrides) -> tuple[GPTrainer, list[TrainReport]]:
    """Feed the lap logs of a folder, in lap order, to a trainer and save a checkpoint.

    The checkpoint is written only when every lap's update was accepted for every
    scenario: a failed refit never replaces a file that is already there.

    Args:
        logs: Folder with ``lap_*.npz`` files.
        out: Checkpoint file to write.
        start: Optional checkpoint to continue from (its dictionary and hyperparameters;
            a one-scenario checkpoint is replicated to the logs' scenarios).
        settings: Trainer settings of a fresh trainer (default :class:`TrainerSettings`).
        laps: Optional lap numbers to use (all by default).
        nominal: The controller's nominal model whose residual the GPs learn (the run's
            ``nominal``); default: :class:`NominalParams` at the logs' control period.
        overrides: :class:`TrainerSettings` fields to change, e.g. ``iterations=30``, in
            ``settings`` or in the ``start``'s own settings (whose dictionary ``capacity``
            cannot change).

    Returns:
        The trainer and one report per lap used.

    Raises:
        DataError: No such laps, logs of different batch sizes or control periods, a
            ``nominal`` model or a ``start`` of another period, a ``start`` for another
            batch size,
            ``out`` is a folder, or an update was rolled back (nothing written).
    """
    out = Path(out)
    if out.is_dir():
        raise DataError(f"--out {out} is a folder; give the checkpoint file to write")
    available = load_laps(logs)
    if laps is not None:
        missing = sorted(set(laps) - {lg.lap for lg in available})
        if missing:
            raise DataError(f"no lap {missing} in {logs}; it has laps "
                            f"{[lg.lap for lg in available]}")
    lap_logs = [lg for lg in available if laps is None or lg.lap in laps]
    sizes = {lg.num_scenarios for lg in lap_logs}
    if len(sizes) > 1:
        raise DataError(f"the lap logs in {logs} hold different numbers of scenarios "
                        f"{sorted(sizes)}")
    B = sizes.pop()
    model = NominalModel(_model_params(lap_logs, nominal, logs))
    if start:
        trainer = load_checkpoint(start, num_scenarios=B)
        capacity = overrides.get("capacity", trainer.settings.capacity)
        if capacity != trainer.settings.capacity:
            raise DataError(f"--start {start} has a dictionary of {trainer.settings.capacity} "
                            f"points; its capacity cannot change to {capacity}")
        if not same_step(trainer.nominal.dt, model.dt):
            raise DataError(f"--start {start} learnt the residual of {trainer.nominal.dt} s "
                            f"steps, the logs step {model.dt} s")
        trainer.settings = dataclasses.replace(trainer.settings, **overrides)
        trainer.nominal = model
    else:
        trainer = GPTrainer(B, dataclasses.replace(settings or TrainerSettings(), **overrides),
                            model)
    reports = []
    for lap in lap_logs:
        report = trainer.update(lap.x, lap.u, lap.x_next, lap.valid)
        log.info("lap %d: %s", lap.lap, "accepted" if report.accepted else report.reason)
        reports.append(report)
    failed = [f"lap {lg.lap}: {r.reason}" for lg, r in zip(lap_logs, reports)
              if not r.accepted or r.rejected.any()]
    if failed:
        raise DataError(f"refit rolled back, nothing written to {out} ("
                        + "; ".join(failed) + "); leave such laps out with --laps")
    save_checkpoint(trainer, out, config={"logs": str(logs), "laps": [lg.lap for lg in lap_logs]})
    return trainer, reports


def _model_params(lap_logs, nominal: NominalParams | None, logs) -> NominalParams:
    """The nominal model's parameters at the logs' control period (``t`` steps by it)."""
    periods = {round(float(lg.t[1] - lg.t[0]), 9) for lg in lap_logs if len(lg.t) > 1}
    if len(periods) > 1:
        raise DataError(f"the lap logs in {logs} have different control periods "
                        f"{sorted(periods)} s")
    if not periods:
        return nominal or NominalParams()
    period = periods.pop()
    if nominal is None:
        return NominalParams(dt=period)
    if not same_step(nominal.dt, period):
        raise DataError(f"the lap logs in {logs} step {period} s, the nominal model "
                        f"{nominal.dt} s: refit with the run's own config")
    return nominal
