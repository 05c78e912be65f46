"""GP fits of one logged lap with several settings, judged on later laps (held out).

    python training/gp_heldout.py RUN [--fit lap_01] [--test lap_02 nominal_lap_02 ...] \\
        [--config FILE.toml] ["NAME:gp.key=value,..." ...]

``RUN`` is the output folder of ``torchdrift laps`` / ``sweep``; ``--fit`` and ``--test``
name its lap logs (``RUN/NAME.npz``; default: fit ``lap_01``, test ``lap_02`` (the GP arm's
own lap, driven with the GP fit on lap 1), ``nominal_lap_02`` and ``nominal_lap_04`` (its
nominal twin's, near lap 1's states)). Each variant refits the GP of every scenario on the
fit lap with the ``[gp]`` settings of ``--config`` (default: the defaults) changed by its
``gp.key=value`` pairs (TOML values, ``none`` for no bound); the first line is the
unchanged settings. Printed per test lap and scenario: the RMS of what the GP mean leaves of the
residual ``x_next - f_n(x, u)`` over the RMS of the residual, per output ``[r, V, beta]``;
``z``, the RMS of that error in posterior standard deviations (1: a calibrated variance);
and ``R2(du)``, the share of that error (per output) that a linear fit on the input
increment ``u_t - u_{t-1}`` explains (the actuators' lag, which the GP's inputs ``[x, u]``
cannot represent).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import tomllib
import torch

from torchdrift.config import read_toml
from torchdrift.dynamics.nominal import NominalModel
from torchdrift.gp import GPTrainer
from torchdrift.logs import LapLog
from torchdrift.sim.scenarios import ExperimentConfig

OUTPUTS = (2, 0, 1)                  # report order: r, V, beta


def load_lap(path: Path):
    """``x, u, x_next [B, T, *]`` and ``valid [B, T]`` of a lap log."""
    log = LapLog.load(path)
    return log.x, log.u, log.x_next, log.valid.bool()


def parse_variant(text: str) -> tuple[str, dict]:
    """``NAME:gp.key=value,...`` -> ``(NAME, {key: value})``."""
    name, _, pairs = text.partition(":")
    changes = {}
    for pair in filter(None, pairs.split(",")):
        key, _, value = pair.partition("=")
        if not key.startswith("gp."):
            raise SystemExit(f"variant {name!r}: only gp.* settings, got {key!r}")
        changes[key[3:]] = None if value == "none" else tomllib.loads(f"v = {value}")["v"]
    return name, changes


def judge(posterior, nominal: NominalModel, lap) -> list[str]:
    """Per scenario of ``lap``: shares left ``r / V / beta``, ``z`` and ``R2(du)``."""
    x, u, x_next, valid = lap
    residual = x_next - nominal.step(x, u)
    mean, var = posterior(x, u)
    error = residual - mean
    z_all = error / var.clamp(min=1e-300).sqrt()
    out = []
    for b in range(x.shape[0]):
        v = valid[b]
        if v.sum() < 3:
            out.append("-")
            continue
        left, total, z = error[b][v], residual[b][v], z_all[b][v]
        shares = [float(left[:, i].pow(2).mean().sqrt() / total[:, i].pow(2).mean().sqrt())
                  for i in OUTPUTS]
        r2 = increment_r2(error[b:b + 1], u[b:b + 1], valid[b:b + 1])
        out.append(" / ".join(f"{v:.2f}" for v in shares)
                   + f", z {float(z.pow(2).mean().sqrt()):.1f}, R2(du) "
                   + " / ".join(f"{v:.2f}" for v in r2))
    return out


def increment_r2(error: torch.Tensor, u: torch.Tensor, valid: torch.Tensor) -> list[float]:
    """Per output (``OUTPUTS`` order) the R^2 of ``error [B, T, 3]`` fit linearly on
    ``u_t - u_{t-1}`` (steps whose predecessor is valid)."""
    both = valid[:, 1:] & valid[:, :-1]
    du = (u[:, 1:] - u[:, :-1])[both]
    design = torch.cat((du, torch.ones(len(du), 1, dtype=du.dtype)), -1)
    out = []
    for i in OUTPUTS:
        e = error[:, 1:, i][both]
        fit = design @ torch.linalg.lstsq(design, e[:, None]).solution[:, 0]
        out.append(float(1 - (e - fit).pow(2).sum() / (e - e.mean()).pow(2).sum()))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("variants", nargs="*", help="NAME:gp.key=value,...")
    parser.add_argument("--fit", default="lap_01")
    parser.add_argument("--test", nargs="+", default=["lap_02", "nominal_lap_02",
                                                      "nominal_lap_04"])
    parser.add_argument("--config", type=Path)
    args = parser.parse_intermixed_args(argv)
    torch.set_num_threads(1)
    cfg = ExperimentConfig.from_dict(read_toml(args.config)) if args.config else \
        ExperimentConfig()
    x, u, x_next, valid = load_lap(args.run / f"{args.fit}.npz")
    tests = {name: load_lap(args.run / f"{name}.npz") for name in args.test}
    nominal = NominalModel(cfg.nominal)
    mu = LapLog.load(args.run / f"{args.fit}.npz").mu
    print(f"fit on {args.fit}; per test lap and scenario: r / V / beta left of the residual")
    for name, changes in [("config", {})] + [parse_variant(v) for v in args.variants]:
        trainer = GPTrainer(x.shape[0], replace(cfg.gp, **changes), NominalModel(cfg.nominal))
        trainer.update(x, u, x_next, valid, scenarios=torch.ones(x.shape[0], dtype=torch.bool))
        posterior = trainer.posterior()
        print(name)
        for test, lap in tests.items():
            for b, line in enumerate(judge(posterior, nominal, lap)):
                print(f"  {test:16s} mu {mu[b]:.2f}: {line}", flush=True)


if __name__ == "__main__":
    main()
