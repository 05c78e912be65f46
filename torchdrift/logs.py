"""On-disk lap logs: one ``.npz`` file per lap, written atomically.

Layout of ``lap_XX.npz`` (``B`` scenarios, ``T`` steps of ``T_s``; float64 unless noted):

=========  ===========  ====================================================
key        shape        meaning
=========  ===========  ====================================================
lap        []  int      lap number (1-based)
t          [T]          time of each step in s
x          [B, T, 3]    measured state ``[V, beta, r]`` at the step
u          [B, T, 2]    applied input ``[delta, F_xr]``
x_next     [B, T, 3]    measured state one step later
pose       [B, T, 3]    pose ``[X, Y, psi]`` at the step
x_ref      [B, T, 3]    equilibrium reference given to the MPC
u_ref      [B, T, 2]    equilibrium input reference
valid      [B, T] bool  the scenario was running (False after it failed/stopped)
mu         [B]          the plant's friction per scenario
=========  ===========  ====================================================

Files load with ``allow_pickle=False``; anything else raises :class:`DataError`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

from torchdrift._io import atomic_write
from torchdrift.errors import DataError

_SHAPES = {"t": ("T",), "x": ("B", "T", 3), "u": ("B", "T", 2), "x_next": ("B", "T", 3),
           "pose": ("B", "T", 3), "x_ref": ("B", "T", 3), "u_ref": ("B", "T", 2),
           "valid": ("B", "T"), "mu": ("B",)}


@dataclass
class LapLog:
    """One lap of a batch of scenarios (see the module docstring for the layout)."""

    lap: int
    t: torch.Tensor
    x: torch.Tensor
    u: torch.Tensor
    x_next: torch.Tensor
    pose: torch.Tensor
    x_ref: torch.Tensor
    u_ref: torch.Tensor
    valid: torch.Tensor
    mu: torch.Tensor

    def __post_init__(self):
        dims: dict[str, int] = {}
        for name, spec in _SHAPES.items():
            value = getattr(self, name)
            if value.ndim != len(spec):
                raise DataError(f"lap log field '{name}' must have {len(spec)} dims, "
                                f"got shape {list(value.shape)}")
            for size, want in zip(value.shape, spec):
                if isinstance(want, int):
                    if size != want:
                        raise DataError(f"lap log field '{name}' has shape {list(value.shape)}")
                elif dims.setdefault(want, size) != size:
                    raise DataError(f"lap log field '{name}': dimension {want} is {size}, "
                                    f"elsewhere {dims[want]}")

    @property
    def num_scenarios(self) -> int:
        return self.x.shape[0]

    def save(self, path: str | Path) -> Path:
        """Write atomically (temporary file in the same folder, then rename)."""
        arrays = {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}
        return atomic_write(path, lambda fh: np.savez(fh, **arrays))

    @classmethod
    def load(cls, path: str | Path) -> LapLog:
        """Read a lap log.

        Raises:
            DataError: Missing, unreadable or malformed file.
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [f.name for f in fields(cls) if f.name not in data]
                if missing:
                    raise DataError(f"lap log {path} lacks fields {missing}")
                values = {f.name: data[f.name] for f in fields(cls)}
        except DataError:
            raise
        except Exception as exc:
            raise DataError(f"cannot read lap log {path}: {exc}") from exc
        lap = int(values.pop("lap"))
        tensors = {k: torch.from_numpy(np.array(v)) for k, v in values.items()}
        return cls(lap=lap, **tensors)


def load_laps(folder: str | Path) -> list[LapLog]:
    """All ``lap_*.npz`` logs of a folder, ordered by lap number.

    Raises:
        DataError: No lap log in the folder.
    """
    files = sorted(Path(folder).glob("lap_*.npz"))
    if not files:
        raise DataError(f"no lap logs (lap_*.npz) in {folder}")
    return sorted((LapLog.load(f) for f in files), key=lambda log: log.lap)
