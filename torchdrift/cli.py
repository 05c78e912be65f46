"""The ``torchdrift`` command: the paper's experiments as subcommands.

Each subcommand only parses arguments and calls the package.
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
import sys
from pathlib import Path

import torch

from torchdrift.errors import TorchDriftError


def cmd_equilibria(args: argparse.Namespace) -> int:
    """Equilibria over ``R = r_min..r_max`` at ``delta_eq``: CSV + the paper's figure."""
    from torchdrift.equilibrium import solve_drift_equilibrium
    from torchdrift.plots import equilibrium_figure

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    radius = torch.linspace(args.r_min, args.r_max, args.points, dtype=torch.float64)
    res = solve_drift_equilibrium(1.0 / radius, math.radians(args.steering))
    rows = [
        {"R_m": R, "V_mps": x[0], "beta_rad": x[1], "r_radps": x[2], "delta_rad": u[0],
         "F_xr_N": u[1], "converged": bool(c)}
        for R, x, u, c in zip(radius.tolist(), res.x.tolist(), res.u.tolist(),
                              res.converged.tolist())
    ]
    with open(out / "equilibria.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    fig = equilibrium_figure(radius.numpy(), res.x[:, 1].numpy(), res.x[:, 2].numpy(),
                             out / "equilibria.png", args.steering)
    print(f"{int(res.converged.sum())}/{len(rows)} equilibria converged; "
          f"R = {args.r_min:g} m: V = {rows[0]['V_mps']:.3f} m/s, "
          f"beta = {rows[0]['beta_rad']:.4f} rad, r = {rows[0]['r_radps']:.4f} rad/s, "
          f"F_xr = {rows[0]['F_xr_N']:.0f} N")
    print(f"wrote {out / 'equilibria.csv'} and {fig}")
    return 0 if bool(res.converged.all()) else 1


def cmd_refit(args: argparse.Namespace) -> int:
    """Refit the residual GPs from lap logs and write a checkpoint."""
    from torchdrift.gp.refit import refit_from_logs
    from torchdrift.gp.trainer import TrainerSettings

    settings = TrainerSettings(capacity=args.capacity, iterations=args.iterations)
    trainer, reports = refit_from_logs(args.logs, args.out, start=args.start,
                                       settings=settings, laps=args.laps)
    for report in reports:
        state = "accepted" if report.accepted else f"rolled back ({report.reason})"
        print(f"update: {state}; points {report.points.tolist()}")
    print(f"wrote {args.out} ({trainer.num_scenarios} scenarios, "
          f"{trainer.dictionary.count.tolist()} dictionary points)")
    return 0 if all(r.accepted for r in reports) else 1


def cmd_bench(args: argparse.Namespace) -> int:
    """Solver benchmark: ADMM-iLQR vs IPOPT (and mpc.pytorch) -> bench.json."""
    from torchdrift.bench import main_bench

    main_bench(args.out, args.steps, args.batch_steps)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchdrift", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    eq = sub.add_parser("equilibria", help="drift equilibria over the radius (paper Fig. 3)")
    eq.add_argument("--r-min", type=float, default=20.0, help="smallest radius in m")
    eq.add_argument("--r-max", type=float, default=45.0, help="largest radius in m")
    eq.add_argument("--points", type=int, default=26, help="number of radii")
    eq.add_argument("--steering", type=float, default=-20.0, help="delta_eq in deg")
    eq.add_argument("--out", default="out/equilibria", help="output folder")
    eq.set_defaults(func=cmd_equilibria)

    rf = sub.add_parser("refit", help="refit the residual GPs from lap logs to a checkpoint")
    rf.add_argument("logs", help="folder with lap_*.npz logs")
    rf.add_argument("--out", required=True, help="checkpoint file to write")
    rf.add_argument("--start", help="checkpoint to continue from")
    rf.add_argument("--laps", type=int, nargs="+", help="lap numbers to use (default: all)")
    rf.add_argument("--capacity", type=int, default=50, help="dictionary points per scenario")
    rf.add_argument("--iterations", type=int, default=120, help="Adam iterations per refit")
    rf.set_defaults(func=cmd_refit)

    be = sub.add_parser("bench", help="solver timing: ADMM-iLQR vs CasADi/IPOPT -> bench.json")
    be.add_argument("--steps", type=int, default=30, help="MPC steps of the B=1 sequence")
    be.add_argument("--batch-steps", type=int, default=8, help="MPC steps of batched runs")
    be.add_argument("--out", default="out/bench", help="output folder")
    be.set_defaults(func=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except TorchDriftError as exc:
        print(f"torchdrift: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
