"""Run outputs: metrics CSV, the paper's Table I layout, and the figures of a run."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from torchdrift import plots
from torchdrift.path.frenet import project
from torchdrift.sim.closed_loop import RunResult
from torchdrift.sim.metrics import tracking_cost

TABLE_METRICS = (("rmse_lateral_m", "RMSE lateral error (m)"),
                 ("max_lateral_m", "Max. lateral error (m)"),
                 ("avg_cost", "Avg. cost"),
                 ("avg_prediction_error", "Avg. prediction error"))

CSV_FIELDS = ("mu", "lap", "steps", "rmse_lateral_m", "max_lateral_m", "avg_cost",
              "avg_prediction_error", "solve_time_median_ms", "solve_time_p95_ms",
              "solve_time_max_ms", "solver_converged_fraction", "drifting_fraction", "drifting")


def metrics_rows(result: RunResult) -> list[dict]:
    """One flat row per scenario and lap."""
    rows = []
    for mu, laps in zip(result.mu, result.laps):
        for m in laps:
            t = m.get("solve_time_ms", {})
            rows.append({"mu": mu, "lap": m["lap"], "steps": m["steps"],
                         **{k: m.get(k) for k, _ in TABLE_METRICS},
                         "solve_time_median_ms": t.get("median"), "solve_time_p95_ms": t.get("p95"),
                         "solve_time_max_ms": t.get("max"),
                         "solver_converged_fraction": m.get("solver_converged_fraction"),
                         "drifting_fraction": m.get("drifting_fraction"),
                         "drifting": m.get("drifting")})
    return rows


def write_metrics_csv(result: RunResult, path) -> Path:
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        writer.writeheader()
        writer.writerows(metrics_rows(result))
    return Path(path)


def table_markdown(result: RunResult) -> str:
    """Table I: metric x lap rows, one column per friction; ``(no drift)`` marks laps that
    did not drift, ``failed`` laps a scenario never finished."""
    laps = sorted({m["lap"] for laps in result.laps for m in laps})
    header = "| Metric | Lap | " + " | ".join(f"mu = {mu:.2f}" for mu in result.mu) + " |"
    lines = [header, "|" + "---|" * (2 + len(result.mu))]
    for key, title in TABLE_METRICS:
        for lap in laps:
            cells = []
            for scenario in result.laps:
                m = next((m for m in scenario if m["lap"] == lap), None)
                if m is None:
                    cells.append("failed")
                else:
                    mark = "" if m["drifting"] else " (no drift)"
                    cells.append(f"{m[key]:.4f}{mark}")
            lines.append(f"| {title} | {lap} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_table(result: RunResult, out: Path) -> None:
    """``table.md``, ``table.csv`` and ``table.json`` of :func:`table_markdown`'s layout."""
    (out / "table.md").write_text(table_markdown(result) + "\n")
    rows = metrics_rows(result)
    with open(out / "table.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    (out / "table.json").write_text(json.dumps(
        {"mu": result.mu, "failure": result.failure, "rows": rows}, indent=2))


def write_figures(result: RunResult, track, out: Path, scenario: int = 0) -> list[Path]:
    """The paper's figures (Figs. 4-8) for one scenario of a run."""
    R = result.records
    lap_ids = R["lap"][:, scenario]
    valid = R["alive"][:, scenario]
    done = [m["lap"] for m in result.laps[scenario]]
    if not done:
        return []
    first, last = done[0], done[-1]
    sel = lambda n: ((lap_ids == n) & valid).nonzero().flatten()  # noqa: E731
    xy = R["pose"][:, scenario, :2]
    files = [plots.trajectory_figure(track.xy.numpy(), xy[sel(first)].numpy(),
                                     xy[sel(last)].numpy(), first, last,
                                     out / "trajectory.png")]
    err, cost = [], []
    for n in done:
        idx = sel(n)
        s = project(track, xy[idx]).s.numpy()
        err.append((n, s, R["e"][idx, scenario].numpy()))
        c = tracking_cost(R["x"][idx, scenario], R["u"][idx, scenario],
                          R["x_ref"][idx, scenario], R["u_ref"][idx, scenario])
        cost.append((n, (idx - idx[0]).numpy() * 0.1, c.numpy()))
    files.append(plots.lateral_error_figure(err, out / "lateral_error.png"))
    files.append(plots.cost_figure(cost, out / "cost.png"))
    idx = sel(last)
    if bool((R["gp_var"][idx, scenario] > 0).any()):     # the last lap ran with a GP
        files.append(plots.compensation_figure(
            (idx - idx[0]).numpy() * 0.1, R["model_error"][idx, scenario].numpy(),
            R["gp_mean"][idx, scenario].numpy(),
            R["gp_var"][idx, scenario].clamp(min=0).sqrt().numpy(), last,
            out / "gp_compensation.png"))
    admm = [m["solve_time_ms"]["median"] for m in result.laps[scenario]]
    ipopt = np.array([m.get("ipopt_time_ms", {}).get("median", np.nan)
                      for m in result.laps[scenario]])
    files.append(plots.timing_figure(done, admm, ipopt, out / "computation_time.png"))
    return files

