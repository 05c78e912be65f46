"""How much of the nominal model's one-step error the actuators' lag explains.

    python training/actuator_lag_residual.py RUN [RUN ...] [--config FILE.toml] [--lap 1]

``RUN`` is the output folder of ``torchdrift laps`` / ``sweep``. For the valid steps of
``lap_LL.npz`` and ``nominal_lap_LL.npz`` the RMS of the nominal model's residual
``x_next - f_n(x, u)`` per state is printed for the logged command ``u`` and for the
step-mean input of first-order actuators driven by the logged commands: with time
constant ``tau`` and step ``T``, an actuator at ``a`` under a held command ``u`` averages
``u + (a - u) (tau / T) (1 - exp(-T / tau))`` over the step and ends it at
``u + (a - u) exp(-T / tau)`` (the plant's servo also has a rate limit, ignored here).
The time constants are the plant's (``--config``: the run's settings; default: the
defaults), each alone and both. A large drop would say the controller's model should carry
the actuators; a small one that the residual is elsewhere (tires, load transfer).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch

from torchdrift.config import read_toml
from torchdrift.dynamics.nominal import NominalModel
from torchdrift.logs import LapLog
from torchdrift.sim.scenarios import ExperimentConfig


def step_mean_inputs(u: torch.Tensor, time_constants: tuple[float, float],
                     dt: float) -> torch.Tensor:
    """``[B, T, 2]`` step-mean actuator outputs for the commands ``u [B, T, 2]`` (the
    actuators start at the first command; time constant 0: ideal)."""
    decay, mean_gap = [], []
    for tau in time_constants:
        decay.append(math.exp(-dt / tau) if tau > 0 else 0.0)
        mean_gap.append(tau / dt * (1 - math.exp(-dt / tau)) if tau > 0 else 0.0)
    decay_t, gap_t = u.new_tensor(decay), u.new_tensor(mean_gap)
    actuator, out = u[:, 0].clone(), torch.empty_like(u)
    for k in range(u.shape[1]):
        out[:, k] = u[:, k] + (actuator - u[:, k]) * gap_t
        actuator = u[:, k] + (actuator - u[:, k]) * decay_t
    return out


def residual_rms(log: LapLog, nominal: NominalModel, u: torch.Tensor) -> torch.Tensor:
    """``[3]`` RMS over the valid steps of ``x_next - f_n(x, u)``."""
    error = (log.x_next - nominal.step(log.x, u))[log.valid.bool()]
    return error.pow(2).mean(0).sqrt()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--config", help="the runs' TOML settings (default: the defaults)")
    parser.add_argument("--lap", type=int, default=1)
    args = parser.parse_args()
    cfg = ExperimentConfig.from_dict(read_toml(args.config) if args.config else {})
    if cfg.plant_kind != "force":
        parser.error("the lag model follows the force plant's actuators (plant_kind 'force')")
    plant, nominal = cfg.force_plant, NominalModel(cfg.nominal)
    taus = (plant.steering_time_constant, plant.drive_time_constant)
    variants = {"logged command": (0.0, 0.0), f"steering lag {taus[0]} s": (taus[0], 0.0),
                f"drive lag {taus[1]} s": (0.0, taus[1]), "both lags": taus}
    for run in args.runs:
        for arm in ("", "nominal_"):
            path = run / f"{arm}lap_{args.lap:02d}.npz"
            if not path.exists():
                continue
            log = LapLog.load(path)
            base = None
            print(f"{path}  (RMS of the residual [V m/s, beta rad, r rad/s])")
            for name, time_constants in variants.items():
                rms = residual_rms(log, nominal, step_mean_inputs(
                    log.u, time_constants, cfg.protocol.dt))
                base = rms if base is None else base
                share = ", ".join(f"{float(v):.0%}" for v in rms / base)
                print(f"  {name:22s} {[round(float(v), 4) for v in rms]}  ({share} of the "
                      "logged command's)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
