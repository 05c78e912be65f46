"""Gaussian-process residual learning (paper Sec. III-B)."""

from torchdrift.gp.checkpoint import load_checkpoint, load_posterior, save_checkpoint
from torchdrift.gp.dictionary import DistanceDictionary
from torchdrift.gp.posterior import GPPosterior
from torchdrift.gp.refit import refit_from_logs
from torchdrift.gp.residual import BatchResidualGP, Normalization
from torchdrift.gp.trainer import GPTrainer, TrainerSettings, TrainReport

__all__ = [
    "BatchResidualGP",
    "DistanceDictionary",
    "GPPosterior",
    "GPTrainer",
    "Normalization",
    "TrainReport",
    "TrainerSettings",
    "load_checkpoint",
    "load_posterior",
    "refit_from_logs",
    "save_checkpoint",
]
