"""The ``torchdrift`` command: the paper's experiments as subcommands.

Each subcommand only parses arguments and calls the package.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import shutil
import sys
from pathlib import Path

import torch

from torchdrift._io import atomic_write_csv, atomic_write_text
from torchdrift.errors import ConfigError, TorchDriftError


def set_threads(threads: int | None) -> int:
    """Set torch's intra-op threads: ``threads``, or 1 by default.

    The solver and the plant work on tensors of a few hundred numbers, where intra-op
    threads only add synchronization; with torch's default (one per core) and another
    busy process a step runs several times slower. Returns the count in use.
    """
    if threads is not None and threads < 1:
        raise TorchDriftError(f"--threads must be >= 1, got {threads}")
    torch.set_num_threads(1 if threads is None else threads)
    return torch.get_num_threads()


def cmd_equilibria(args: argparse.Namespace) -> int:
    """Equilibria over ``R = r_min..r_max`` at ``delta_eq``: CSV + the paper's figure."""
    from torchdrift.equilibrium import solve_drift_equilibrium
    from torchdrift.plots import equilibrium_figure

    if args.points < 1:
        raise TorchDriftError(f"--points must be >= 1, got {args.points}")
    if not 0 < args.r_min <= args.r_max:
        raise TorchDriftError(f"need 0 < --r-min <= --r-max, got {args.r_min} and {args.r_max}")
    out = _out_folder(args.out)
    radius = torch.linspace(args.r_min, args.r_max, args.points, dtype=torch.float64)
    res = solve_drift_equilibrium(1.0 / radius, math.radians(args.steering))
    rows = [
        {"R_m": R, "V_mps": x[0], "beta_rad": x[1], "r_radps": x[2], "delta_rad": u[0],
         "F_xr_N": u[1], "converged": bool(c)}
        for R, x, u, c in zip(radius.tolist(), res.x.tolist(), res.u.tolist(),
                              res.converged.tolist())
    ]
    atomic_write_csv(out / "equilibria.csv", rows, rows[0])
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
    from torchdrift.sim.scenarios import ExperimentConfig

    given = {k: v for k, v in (("capacity", args.capacity), ("iterations", args.iterations))
             if v is not None}
    run = ExperimentConfig.from_toml(args.config) if args.config else None
    trainer, reports = refit_from_logs(
        args.logs, args.out, start=args.start, laps=args.laps,
        settings=(run or ExperimentConfig()).gp, nominal=run.nominal if run else None, **given)
    for report in reports:
        print(f"update: accepted; points {report.points.tolist()}")
    print(f"wrote {args.out} ({trainer.num_scenarios} scenarios, "
          f"{trainer.dictionary.count.tolist()} dictionary points)")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """Solver benchmark: ADMM-iLQR vs IPOPT (and mpc.pytorch) -> bench.json."""
    from torchdrift.bench import main_bench

    main_bench(args.out, args.steps, args.batch_steps, args.compile, args.budget)
    return 0


def _scenario_set(args: argparse.Namespace, mu: list[float] | None):
    """The run's scenarios: ``--config`` (with ``--laps``, ``--plant``) as the base, one
    scenario per friction, or the ``--grid`` / ``--scenarios`` file's."""
    from torchdrift.config import read_tomls
    from torchdrift.sim.scenario_set import ScenarioSet

    data = read_tomls(args.config or [])
    if mu is not None:
        data["mu"] = mu
    if args.laps is not None:
        data.setdefault("protocol", {})["laps"] = args.laps
    if args.plant is not None:
        data["plant_kind"] = args.plant
    if args.compile:
        data.setdefault("admm", {}).setdefault("ilqr", {})["compile"] = True
    grid, table = getattr(args, "grid", None), getattr(args, "scenarios", None)
    if grid and table:
        raise TorchDriftError("--grid and --scenarios exclude each other")
    if grid:
        return ScenarioSet.from_grid_file(grid, data)
    if table:
        return ScenarioSet.from_csv(table, data)
    return ScenarioSet.from_config(data)


def _out_folder(path) -> Path:
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise TorchDriftError(f"--out {out} is a file, not a folder")
    out.mkdir(parents=True, exist_ok=True)
    return out


# What a closed-loop run writes into its folder (and --overwrite removes first).
RUN_OUTPUTS = ("metrics.json", "laps.csv", "set.json", "config.json", "table.*", "lap_*.npz",
               "nominal_lap_*.npz", "gp_after_lap_*.pt", "*.png", "batch_*")


def _run_folder(path, overwrite: bool) -> Path:
    """The run's ``--out``: refuses to mix with an earlier run's outputs unless told to."""
    out = _out_folder(path)
    previous = sorted({f for pattern in RUN_OUTPUTS for f in out.glob(pattern)})
    if previous and not overwrite:
        names = ", ".join(f.name for f in previous[:4]) + (", ..." if len(previous) > 4 else "")
        raise TorchDriftError(f"--out {out} holds an earlier run's outputs ({names}); choose "
                              "another folder or pass --overwrite to replace them")
    for f in previous:
        shutil.rmtree(f) if f.is_dir() else f.unlink()
    return out


def _check_tracks(scenarios, configs) -> None:
    """Build every distinct track once, so that an impossible one (e.g. a grid's tight
    radius with the default transitions) is a named error before ``--out`` is touched."""
    built = set()
    for i, c in enumerate(configs):
        key = repr(c.track)
        if key in built:
            continue
        try:
            c.track.build()
        except TorchDriftError as error:
            raise ConfigError(f"scenario {i} {scenarios.parameters(i)}: track: {error}") from error
        built.add(key)


def _run_set(args: argparse.Namespace, scenarios) -> tuple:
    """Run the scenario set and write its outputs; ``interrupted`` when Ctrl-C stopped it.

    Always ``laps.csv`` (the tidy table); one batch: its run's figures; several
    scenarios: ``set.json`` and ``scenario_map.png``.
    """
    from torchdrift.errors import RunInterrupted
    from torchdrift.plots import scenario_map_figure
    from torchdrift.sim.report import write_figures, write_laps_csv
    from torchdrift.sim.sweep import run_scenario_set

    configs = scenarios.configs()                       # named errors before any work
    _check_tracks(scenarios, configs)
    if args.gp:
        from torchdrift.gp.checkpoint import load_checkpoint, require_step

        trainer = load_checkpoint(args.gp)
        for dt in sorted({c.nominal.dt for c in configs}):
            require_step(args.gp, trainer, dt)
    out = _run_folder(args.out, args.overwrite)
    atomic_write_text(out / "config.json", json.dumps(
        {"shared": dataclasses.asdict(configs[0]), "scenarios": list(scenarios.overrides)},
        indent=2, default=str))
    try:
        result, interrupted = run_scenario_set(
            scenarios, out, max_batch=getattr(args, "max_batch", None), gp_checkpoint=args.gp,
            compare_ipopt=args.compare_ipopt, ray_address=getattr(args, "ray", None)), False
    except RunInterrupted as stop:
        result, interrupted = stop.result, True
    write_laps_csv(result.rows(), out / "laps.csv", result.keys)
    figures = []
    if len(result.batches) == 1 and result.batches[0][1].records:
        indices, run = result.batches[0]
        figures = write_figures(run, configs[indices[0]].track.build(), out)
        figures.append(_equilibrium_figure(configs[indices[0]], out))
    if len(scenarios) > 1 and result.batches:
        summaries = result.summaries()
        atomic_write_text(out / "set.json", json.dumps(
            {"keys": result.keys, "wall_time_s": result.wall_time, "scenarios": summaries,
             "errors": [{"scenarios": i, "reason": why} for i, why in result.errors]},
            indent=2, default=str))
        figures.append(scenario_map_figure(summaries, result.keys, out / "scenario_map.png"))
    return result, figures, interrupted


def _equilibrium_figure(config, out: Path) -> Path:
    from torchdrift.equilibrium import solve_drift_equilibrium
    from torchdrift.plots import equilibrium_figure

    radius = torch.linspace(20.0, 45.0, 26, dtype=torch.float64)
    eq = solve_drift_equilibrium(1 / radius, config.protocol.steering, config.nominal)
    return equilibrium_figure(radius.numpy(), eq.x[:, 1].numpy(), eq.x[:, 2].numpy(),
                              out / "equilibria.png", config.protocol.steering_deg)


def _finish(result, out, interrupted: bool) -> int:
    """Exit status of a closed-loop command: 130 on Ctrl-C, 1 when no lap finished or a
    batch could not run."""
    finished = sum(len(laps) for _, run in result.batches for laps in run.laps)
    for indices, why in result.errors:
        print(f"torchdrift: error: scenarios {indices} did not run: {why}", file=sys.stderr)
    if interrupted:
        print(f"torchdrift: interrupted; wrote the {finished} finished laps to {out}",
              file=sys.stderr)
        return 130
    if finished == 0:
        why = "; ".join(f"mu = {m:.2f}: {f}" for _, run in result.batches
                        for m, f in zip(run.mu, run.failure) if f)
        print(f"torchdrift: error: no lap finished ({why or 'step limit reached'})",
              file=sys.stderr)
        return 1
    return 1 if result.errors else 0


def _print_laps(result) -> None:
    from torchdrift.sim.metrics import arm_comparison, format_ratio

    twin = result.nominal_laps is not None
    nominal_laps = result.nominal_laps or [[] for _ in result.mu]
    nominal_failure = result.nominal_failure or [None for _ in result.mu]
    for mu, laps, why, nom, nom_why in zip(result.mu, result.laps, result.failure,
                                           nominal_laps, nominal_failure):
        print(f"mu = {mu:.2f}" + (f"  FAILED: {why}" if why else "")
              + (f"  nominal arm FAILED: {nom_why}" if nom_why else ""))
        print(f"  {'lap':>3s} {'RMSE e':>8s} {'max e':>7s} {'avg cost':>9s} {'pred err':>9s} "
              f"{'solve ms':>9s} {'conv':>5s} drifting"
              + (f" | {'nominal RMSE':>12s} {'max e':>7s} drifting" if twin else ""))
        twin_by_lap = {m["lap"]: m for m in nom}
        for m in laps:
            line = (f"  {m['lap']:3d} {m['rmse_lateral_m']:8.3f} {m['max_lateral_m']:7.3f} "
                    f"{m['avg_cost']:9.4f} {m['avg_prediction_error']:9.4f} "
                    f"{m['solve_time_ms']['median']:9.1f} "
                    f"{m.get('solver_converged_fraction', float('nan')):5.2f} "
                    f"{m['drifting']!s:8s}")
            n = twin_by_lap.get(m["lap"])
            if n is not None:
                line += f" | {n['rmse_lateral_m']:12.3f} {n['max_lateral_m']:7.3f} {n['drifting']}"
            print(line)
        if twin:
            c = arm_comparison(laps, nom)
            print(f"  laps {c['laps']}: GP / nominal arm RMSE "
                  f"{format_ratio(c['controlled']['rmse_lateral_m'])}, "
                  f"max {format_ratio(c['controlled']['max_lateral_m'])} (controlled); "
                  f"GP / lap 1 RMSE {format_ratio(c['paper']['rmse_lateral_m'])} (paper's measure)"
                  + ("; GP arm failed where the nominal arm survived"
                     if c["gp_failed_where_nominal_survived"] else "")
                  + ("; nominal arm failed where the GP arm survived"
                     if c["nominal_failed_where_gp_survived"] else ""))


def cmd_laps(args: argparse.Namespace) -> int:
    """The paper's six-lap protocol on one friction (the main job)."""
    result, figures, interrupted = _run_set(
        args, _scenario_set(args, [args.mu] if args.mu is not None else None))
    run = result.batches[0][1]
    _print_laps(run)
    print(f"wall time {run.wall_time:.0f} s; wrote {args.out}/metrics.json, laps.csv, "
          f"lap logs, GP checkpoints and {len(figures)} figures")
    return _finish(result, args.out, interrupted)


SWEEP_FRICTIONS = [1.10, 1.05, 1.00, 0.95, 0.90]


def cmd_sweep(args: argparse.Namespace) -> int:
    """A scenario set in batched runs: the frictions of the paper's Table I by default,
    or a ``--grid`` / ``--scenarios`` file."""
    from torchdrift.sim.report import table_markdown, write_table

    mu = args.mu
    if mu is None and not (args.grid or args.scenarios or args.config):
        mu = SWEEP_FRICTIONS
    scenarios = _scenario_set(args, mu)
    result, _, interrupted = _run_set(args, scenarios)
    if result.keys == ["mu"] and len(result.batches) == 1:       # the paper's Table I
        run = result.batches[0][1]
        write_table(run, Path(args.out))
        print(table_markdown(run))
        print(f"wall time {result.wall_time:.0f} s; wrote {args.out}/table.md, table.json, "
              "laps.csv")
    else:
        _print_set(result)
        print(f"{len(scenarios)} scenarios in {len(result.batches)} batches, wall time "
              f"{result.wall_time:.0f} s; wrote {args.out}/laps.csv, set.json, scenario_map.png")
    return _finish(result, args.out, interrupted)


def _print_set(result) -> None:
    """One line per scenario: its parameters, laps finished and failures of both arms."""
    from torchdrift.sim.scenario_set import describe

    for s in result.summaries():
        params = describe(s["parameters"])
        gp = s["failure"] or f"{s['laps']} laps"
        nominal = s["nominal_failure"] or (f"{s['nominal_laps']} laps"
                                           if s["nominal_laps"] is not None else "-")
        rmse = s["gp_rmse_later_laps_m"]
        ratio = (s["comparison"] or {}).get("controlled", {}).get("rmse_lateral_m")
        print(f"  {s['scenario']:4d}  {params}: GP arm {gp}, nominal arm {nominal}"
              + (f"; GP RMSE laps 2+ {rmse:.2f} m" if rmse is not None else "")
              + (f", GP / nominal {ratio:.2f}" if ratio is not None else ""))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchdrift", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads (default: %(default)s = pick one that "
                             "fits the work: 1, since the solver's tensors are tiny)")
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
    rf.add_argument("--config", help="the run's TOML config: its [gp] settings and nominal "
                                     "model (default: torchdrift's, at the logs' period)")
    rf.add_argument("--laps", type=int, nargs="+", help="lap numbers to use (default: all)")
    rf.add_argument("--capacity", type=int,
                    help="dictionary points per scenario (default 50; a --start keeps its own)")
    rf.add_argument("--iterations", type=int,
                    help="Adam iterations per refit (default 120, or the --start's)")
    rf.set_defaults(func=cmd_refit)

    be = sub.add_parser("bench", help="solver timing: ADMM-iLQR vs CasADi/IPOPT -> bench.json")
    be.add_argument("--steps", type=int, default=15, help="MPC steps of the B=1 sequence")
    be.add_argument("--batch-steps", type=int, default=3, help="MPC steps of batched runs")
    be.add_argument("--out", default="out/bench", help="output folder")
    be.add_argument("--compile", action="store_true",
                    help="also the solver with compiled kernels (9 min measured on 2 cores "
                         "with a mostly warm inductor cache, longer on a cold one)")
    be.add_argument("--budget", type=int, metavar="N",
                    help="also the solver with a real-time budget of N iLQR iterations per "
                         "scenario and step ([admm] ilqr_budget)")
    be.set_defaults(func=cmd_bench)

    def experiment_options(p, default_out):
        p.add_argument("--config", action="append",
                       help="TOML file with any ExperimentConfig settings (design = "
                            "\"paper\": on the paper's design instead of torchdrift's, e.g. "
                            "configs/paper.toml); given again, the files merge in order, a "
                            "later one's keys replacing an earlier one's")
        p.add_argument("--laps", type=int, help="laps per scenario (default 6)")
        p.add_argument("--plant", choices=("force", "wheel"), help="plant model (default force)")
        p.add_argument("--gp", help="start from this GP checkpoint instead of a nominal lap 1")
        p.add_argument("--compile", action="store_true",
                       help="run the solver's kernels compiled (torch.compile: ~5 x faster "
                            "MPC steps after a one-off compile, ~11 min on 2 cores, cached "
                            "on disk)")
        p.add_argument("--compare-ipopt", action="store_true",
                       help="also time CasADi/IPOPT on every step's OCP (the paper's "
                            "OCP: with --config configs/paper.toml)")
        p.add_argument("--out", default=default_out, help="output folder")
        p.add_argument("--overwrite", action="store_true",
                       help="replace an earlier run's outputs in --out (default: refuse)")

    lp = sub.add_parser("laps", help="the six-lap protocol (the main job)")
    lp.add_argument("--mu", type=float, help="plant friction (default 1.0)")
    experiment_options(lp, "out/laps")
    lp.set_defaults(func=cmd_laps)

    sw = sub.add_parser("sweep", help="scenario sets in batched runs (default: the frictions "
                                      "of paper Table I)")
    sw.add_argument("--mu", type=float, nargs="+",
                    help="plant frictions, one scenario each (default: 1.10 1.05 1.00 0.95 "
                         "0.90; with --grid or --scenarios: every scenario without its own mu "
                         "runs at each)")
    sw.add_argument("--grid", help="TOML grid: the Cartesian product of listed values, keyed "
                                   "by dotted config names (e.g. \"track.r_min\" = [20.0, 30.0])")
    sw.add_argument("--scenarios", help="CSV: one scenario per row, dotted config names as "
                                        "columns")
    sw.add_argument("--max-batch", type=int,
                    help="largest batch of scenarios in one process (default: all that can "
                         "share one; with --ray: the set split over the cluster's CPUs)")
    sw.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                    help="run the batches as Ray tasks (no ADDRESS: a local cluster; needs "
                         "the [ray] extra)")
    experiment_options(sw, "out/sweep")
    sw.set_defaults(func=cmd_sweep)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    torch.set_default_dtype(torch.float64)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        set_threads(args.threads)
        return args.func(args)
    except TorchDriftError as exc:
        print(f"torchdrift: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:                     # unwritable --out, disk full, ...
        where = f": {exc.filename}" if exc.filename else ""
        print(f"torchdrift: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("torchdrift: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
