"""How well a fitted GP knows the inputs' effect: its Jacobian against the plant's.

    python training/gp_input_sensitivity.py RUN [RUN ...] [--config FILE.toml] [--lap 1]

``RUN`` is the output folder of ``torchdrift laps`` / ``sweep`` (``lap_LL.npz`` and
``gp_after_lap_LL.pt``). At every valid step of lap ``LL`` the GP's ``d mean / d u``
(``u = [delta (rad), F_xr (N)]``) is compared with the derivative of the plant's own
residual, ``x_next(x, u) - f_n(x, u)``, by central differences of the command in one plant
step from the logged ``x``, its actuators starting at the logged command (an
approximation: in the lap they started at the previous step's). Printed per output and
input: the mean of both over the lap, their correlation over the lap's states, and the
relative error ``||gp - plant|| / ||plant||``. ``--config``: the run's settings (car,
plant, nominal model; default: the defaults); the frictions are the lap file's.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from torchdrift.config import read_toml
from torchdrift.dynamics.nominal import NominalModel
from torchdrift.dynamics.plant import make_plant
from torchdrift.gp.checkpoint import load_posterior
from torchdrift.logs import LapLog
from torchdrift.sim.scenarios import ExperimentConfig

STEPS = (1e-4, 1.0)                 # central-difference steps of delta (rad), F_xr (N)
STATES, INPUTS = ("V", "beta", "r"), ("delta", "F_xr")


def plant_residual(plant, nominal, x, u_actuators, u, dt):
    """``[B, T, 3]`` one-step residual of ``plant`` over ``nominal`` at ``x [B, T, 3]`` for
    the command ``u [B, T, 2]``, the plant's actuators starting at ``u_actuators``."""
    B, T, _ = x.shape
    state = plant.initial_state(x.reshape(-1, 3), None, u_actuators.reshape(-1, 2))
    x_next = plant.measure(plant.step(state, u.reshape(-1, 2), dt)).x
    return x_next.reshape(B, T, 3) - nominal.step(x, u)


def compare(run: Path, cfg: ExperimentConfig, lap: int) -> list[str]:
    log = LapLog.load(run / f"lap_{lap:02d}.npz")
    x, u, mu, valid = log.x, log.u, log.mu, log.valid.bool()
    _, _, d_mean, _ = load_posterior(run / f"gp_after_lap_{lap:02d}.pt").jacobians(x, u)
    T = x.shape[1]
    plant = make_plant(cfg.plant_kind, cfg.plant_params(), mu=mu.repeat_interleave(T))
    nominal = NominalModel(cfg.nominal)
    lines = []
    for j, h in enumerate(STEPS):
        du = torch.zeros_like(u)
        du[..., j] = h
        truth = (plant_residual(plant, nominal, x, u, u + du, cfg.protocol.dt)
                 - plant_residual(plant, nominal, x, u, u - du, cfg.protocol.dt)) / (2 * h)
        for i, name in enumerate(STATES):
            t, g = truth[..., i][valid], d_mean[..., i, 3 + j][valid]
            corr = float(torch.corrcoef(torch.stack((t, g)))[0, 1])
            lines.append(f"  d{name}/d{INPUTS[j]}: plant {float(t.mean()):+.2e} "
                         f"GP {float(g.mean()):+.2e}  corr {corr:+.2f}  "
                         f"rel. error {float((g - t).norm() / t.norm()):.2f}")
    return lines


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--config", type=Path, help="the runs' TOML settings")
    parser.add_argument("--lap", type=int, default=1)
    args = parser.parse_args(argv)
    cfg = ExperimentConfig.from_dict(read_toml(args.config)) if args.config else \
        ExperimentConfig()
    for run in args.runs:
        print(f"{run} (lap {args.lap})")
        print("\n".join(compare(run, cfg, args.lap)))


if __name__ == "__main__":
    main()
