"""Refit the residual GPs from lap logs on disk (the ``torchdrift refit`` command's core)."""

from __future__ import annotations

import logging
from pathlib import Path

from torchdrift.gp.checkpoint import load_checkpoint, save_checkpoint
from torchdrift.gp.trainer import GPTrainer, TrainerSettings, TrainReport
from torchdrift.sim.logs import load_laps

log = logging.getLogger(__name__)


def refit_from_logs(logs: str | Path, out: str | Path, start: str | Path | None = None,
                    settings: TrainerSettings | None = None,
                    laps: list[int] | None = None) -> tuple[GPTrainer, list[TrainReport]]:
    """Feed the lap logs of a folder, in lap order, to a trainer and save a checkpoint.

    Args:
        logs: Folder with ``lap_*.npz`` files.
        out: Checkpoint to write.
        start: Optional checkpoint to continue from (its dictionary and hyperparameters).
        settings: Trainer settings for a fresh trainer.
        laps: Optional lap numbers to use (all by default).

    Returns:
        The trainer and one report per lap used.
    """
    lap_logs = [lg for lg in load_laps(logs) if laps is None or lg.lap in laps]
    trainer = load_checkpoint(start) if start else GPTrainer(lap_logs[0].num_scenarios, settings)
    reports = []
    for lap in lap_logs:
        report = trainer.update(lap.x, lap.u, lap.x_next, lap.valid)
        log.info("lap %d: %s", lap.lap, "accepted" if report.accepted else report.reason)
        reports.append(report)
    save_checkpoint(trainer, out, config={"logs": str(logs), "laps": [lg.lap for lg in lap_logs]})
    return trainer, reports
