"""GP checkpoints: dictionary, normalization, hyperparameters, settings and version.

Written atomically (temporary file in the same folder, then ``os.replace``) with
``torch.save``; read with ``torch.load(weights_only=True)`` (tensors, numbers, strings
and containers only). Every way a file can be wrong — missing, truncated, not a
checkpoint, another format version, inconsistent shapes — raises
:class:`~torchdrift.errors.CheckpointError` saying which.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

import torchdrift
from torchdrift._checks import same_step
from torchdrift._io import atomic_write
from torchdrift.dynamics.nominal import NominalModel, NominalParams
from torchdrift.errors import CheckpointError, ConfigError
from torchdrift.gp.posterior import GPPosterior
from torchdrift.gp.residual import Normalization
from torchdrift.gp.trainer import GPTrainer, TrainerSettings

FORMAT = "torchdrift-gp"
FORMAT_VERSION = 1


def save_checkpoint(trainer: GPTrainer, path: str | Path, config: dict | None = None) -> Path:
    """Write ``trainer``'s state to ``path`` atomically.

    Args:
        trainer: A trainer that has fitted at least once.
        path: Target file.
        config: Optional plain-data run configuration stored beside the GP.
    """
    if trainer.model is None:
        raise CheckpointError("nothing to save: the trainer has not fitted a GP yet")
    nm = trainer.normalization
    payload = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "package_version": torchdrift.__version__,
        "settings": dataclasses.asdict(trainer.settings),
        "config": config or {},
        "step_dt": float(trainer.nominal.dt),    # the residual is of one step of this length
        "updates": trainer.updates,
        "fits": trainer.fits,
        "normalization": {"offset": nm.offset, "scale": nm.scale, "y_scale": nm.y_scale},
        "dictionary": trainer.dictionary.state(),
        "model": trainer.model.state_dict(),
    }
    return atomic_write(path, lambda fh: torch.save(payload, fh))


def load_checkpoint(path: str | Path, num_scenarios: int | None = None) -> GPTrainer:
    """Restore a :class:`GPTrainer` (dictionary, normalization, fitted model).

    ``num_scenarios``: a checkpoint of one scenario is replicated to that many (e.g. the
    shipped checkpoint as the start of a friction sweep). The trainer's ``nominal`` model
    steps the checkpoint's ``step_dt`` (the control period its residual is of; checkpoints
    written before it was stored: 0.1 s, the paper's), its other parameters the defaults.

    Raises:
        CheckpointError: The file is missing, corrupt, truncated or incompatible.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a torchdrift GP checkpoint")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path} has format version {payload.get('format_version')}; "
                              f"this torchdrift reads version {FORMAT_VERSION}")
    try:
        settings = TrainerSettings(**payload["settings"])
        d = payload["dictionary"]
        stored = d["z"].shape[0]
        if num_scenarios is not None and num_scenarios != stored:
            if stored != 1:
                raise CheckpointError(f"checkpoint {path} holds {stored} scenarios; "
                                      f"cannot use it for {num_scenarios}")
            rep = lambda t: t.expand(num_scenarios, *t.shape[1:]).clone()  # noqa: E731
            d = {k: rep(v) for k, v in d.items()}
            payload["model"] = {k: rep(v) if v.ndim and v.shape[0] == 1 else v
                                for k, v in payload["model"].items()}
        B = d["z"].shape[0]
        step = float(payload.get("step_dt", NominalParams.dt))
        trainer = GPTrainer(B, settings, NominalModel(NominalParams(dt=step)))
        trainer.dictionary.load_state(d)
        nm = payload["normalization"]
        normalization = Normalization(nm["offset"], nm["scale"], nm["y_scale"])
        if normalization.offset.ndim == 1 or normalization.offset.shape[0] != B:
            normalization = normalization.replicated(B)
        trainer.normalization = normalization
        trainer.updates = int(payload["updates"])
        fits = payload.get("fits", torch.full((1,), trainer.updates, dtype=torch.long))
        trainer.fits = fits.expand(B).clone() if fits.numel() == 1 else fits.clone()
        model = trainer._new_model()
        model.load_state_dict(payload["model"])
    except CheckpointError:
        raise
    except Exception as exc:
        raise CheckpointError(f"checkpoint {path} is incompatible or inconsistent: {exc}") from exc
    _check_values(path, trainer, model)
    trainer.model = model
    return trainer


def require_step(path: str | Path, trainer: GPTrainer, dt: float) -> None:
    """Raise :class:`~torchdrift.errors.ConfigError` where the checkpoint at ``path`` (its
    ``trainer``) learnt the residual of another step than a run's ``dt`` (s)."""
    if not same_step(trainer.nominal.dt, dt):
        raise ConfigError(f"--gp {path} learnt the residual of a {trainer.nominal.dt} s step, "
                          f"this run steps {dt} s (the paper's design, configs/paper.toml, "
                          "runs at 0.1 s)")


def _check_values(path: Path, trainer: GPTrainer, model) -> None:
    """Raise :class:`CheckpointError` naming the first non-finite or non-positive field."""
    nm, d = trainer.normalization, trainer.dictionary
    held = torch.arange(d.capacity)[None, :] < d.count[:, None]          # [B, M]
    checks = [("normalization.offset", nm.offset, False), ("normalization.scale", nm.scale, True),
              ("normalization.y_scale", nm.y_scale, True),
              ("dictionary.z", d.z[held], False), ("dictionary.y", d.y[held], False)]
    checks += [(f"model.{k}", v.detach(), False) for k, v in model.named_parameters()]
    checks += [(f"hyperparameter {k}", v, True) for k, v in model.hyperparameters().items()]
    for name, value, positive in checks:
        if not torch.isfinite(value).all():
            raise CheckpointError(f"checkpoint {path}: {name} has NaN or infinite entries")
        if positive and (value <= 0).any():
            raise CheckpointError(f"checkpoint {path}: {name} must be > 0, "
                                  f"got min {float(value.min()):.3g}")


def load_posterior(path: str | Path, num_scenarios: int | None = None) -> GPPosterior:
    """The controller-ready residual of a checkpoint (for :class:`~torchdrift.control.MPC`
    and :func:`~torchdrift.equilibrium.solve_drift_equilibrium`); ``num_scenarios`` as in
    :func:`load_checkpoint`."""
    return load_checkpoint(path, num_scenarios).posterior()
