"""Refit the residual GPs from logged laps to a checkpoint.

    python training/refit_gp.py LOG_DIR --out checkpoints/gp.pt [--config RUN.toml]
        [--start OLD.pt] [--laps 1 2]

Same as ``torchdrift refit``; lap logs are written by ``torchdrift laps`` (or by
``torchdrift.sim.synthetic.lqr_lap(...).save(...)``).
"""

import sys

from torchdrift.cli import main

if __name__ == "__main__":
    sys.exit(main(["refit", *sys.argv[1:]]))
