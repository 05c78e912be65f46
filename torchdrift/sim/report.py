"""Run outputs: metrics CSV, the paper's Table I layout, and the figures of a run."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from torchdrift import plots
from torchdrift._io import atomic_write_csv, atomic_write_text
from torchdrift.path.frenet import project
from torchdrift.sim.closed_loop import RunResult
from torchdrift.sim.metrics import arm_comparison, format_ratio, tracking_cost

TABLE_METRICS = (("rmse_lateral_m", "RMSE lateral error (m)"),
                 ("max_lateral_m", "Max. lateral error (m)"),
                 ("avg_cost", "Avg. cost"),
                 ("avg_prediction_error", "Avg. prediction error"))

METRIC_FIELDS = ("steps", "rmse_lateral_m", "max_lateral_m", "avg_cost", "avg_prediction_error",
                 "solve_time_median_ms", "solve_time_p95_ms", "solve_time_max_ms",
                 "solver_converged_fraction", "drifting_fraction", "drifting",
                 "recovery_fraction", "grip_fraction", "corner_drifting_fraction",
                 "mu_estimate", "mass_estimate",
                 "curvature_gain")


def arms(result: RunResult) -> list[tuple[str, list[list[dict]], list[str | None]]]:
    """``[(arm name, per-scenario laps, per-scenario failure)]`` of the arms that ran
    (learning arm first)."""
    out = [("GP" if result.learning else "nominal", result.laps, result.failure)]
    if result.nominal_laps is not None:
        out.append(("nominal", result.nominal_laps, result.nominal_failure))
    return out


def _metric_cells(m: dict) -> dict:
    t = m.get("solve_time_ms", {})
    times = {"solve_time_median_ms": t.get("median"), "solve_time_p95_ms": t.get("p95"),
             "solve_time_max_ms": t.get("max")}
    return {k: times[k] if k in times else m.get(k) for k in METRIC_FIELDS}


def tidy_rows(result: RunResult, scenarios=None, keys=("mu",)) -> list[dict]:
    """One row per scenario x arm x lap (the tidy table ``laps.csv``).

    Columns: ``scenario`` (its number in the set: ``scenarios[b]``, default ``b``), the
    scenario's parameters under their dotted names (``keys``), ``arm``, ``lap``,
    ``finished``, ``failure`` and every lap metric. A failed arm has one more row, for the
    lap it did not finish (``finished = False``, the reason in ``failure``, no metrics).
    """
    rows = []
    for arm, per_scenario, failures in arms(result):
        for b, (laps, failure) in enumerate(zip(per_scenario, failures)):
            params = result.parameters[b] if result.parameters else {"mu": result.mu[b]}
            head = {"scenario": b if scenarios is None else scenarios[b],
                    **{k: params.get(k, "") for k in keys}, "mu": result.mu[b], "arm": arm}
            for m in laps:
                rows.append({**head, "lap": m["lap"], "finished": True, "failure": "",
                             **_metric_cells(m)})
            if failure is not None:
                rows.append({**head, "lap": len(laps) + 1, "finished": False,
                             "failure": failure})
    return rows


def tidy_fields(keys=("mu",)) -> list[str]:
    """The columns of :func:`tidy_rows`."""
    return ["scenario", *dict.fromkeys([*keys, "mu"]), "arm", "lap", "finished", "failure",
            *METRIC_FIELDS]


def write_laps_csv(rows: list[dict], path, keys=("mu",)) -> Path:
    """``laps.csv``: the tidy table of :func:`tidy_rows`."""
    return atomic_write_csv(path, rows, tidy_fields(keys))


def _cell(m: dict | None, key: str) -> str:
    if m is None:
        return "failed"
    return f"{m[key]:.4f}" + ("" if m["drifting"] else " (no drift)")


def table_markdown(result: RunResult) -> str:
    """Table I: metric x lap x arm rows, one column per friction.

    ``(no drift)`` marks laps that did not drift, ``failed`` laps an arm never finished;
    with a nominal arm each lap also has the row ``GP / nominal`` (the controlled ratio).
    """
    ran = arms(result)
    laps = sorted({m["lap"] for _, per, _ in ran for laps in per for m in laps})
    header = ("| Metric | Lap | Arm | " + " | ".join(f"mu = {mu:.2f}" for mu in result.mu)
              + " |")
    lines = [header, "|" + "---|" * (3 + len(result.mu))]
    find = lambda scenario, lap: next((m for m in scenario if m["lap"] == lap), None)  # noqa: E731
    for key, title in TABLE_METRICS:
        for lap in laps:
            for arm, per, _ in ran:
                cells = [_cell(find(scenario, lap), key) for scenario in per]
                lines.append(f"| {title} | {lap} | {arm} | " + " | ".join(cells) + " |")
            if len(ran) == 2:
                cells = []
                for gp, nom in zip(ran[0][1], ran[1][1]):
                    a, b = find(gp, lap), find(nom, lap)
                    cells.append("-" if a is None or b is None or not b[key]
                                 else f"{a[key] / b[key]:.2f}")
                lines.append(f"| {title} | {lap} | GP / nominal | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def comparison_markdown(result: RunResult) -> str:
    """Per friction: laps 2.. of the GP arm against the nominal arm (controlled) and
    against the GP arm's own lap 1 (the paper's measure)."""
    lines = ["| mu | laps compared | GP/nominal RMSE | GP/nominal max | GP/lap 1 RMSE | "
             "failed first |", "|---|---|---|---|---|---|"]
    for mu, gp, nom in zip(result.mu, result.laps, result.nominal_laps or []):
        c = arm_comparison(gp, nom)
        first = ("GP arm" if c["gp_failed_where_nominal_survived"] else
                 "nominal arm" if c["nominal_failed_where_gp_survived"] else "-")
        lines.append(f"| {mu:.2f} | {', '.join(map(str, c['laps'])) or '-'} | "
                     f"{format_ratio(c['controlled']['rmse_lateral_m'])} | "
                     f"{format_ratio(c['controlled']['max_lateral_m'])} | "
                     f"{format_ratio(c['paper']['rmse_lateral_m'])} | {first} |")
    return "\n".join(lines)


def write_table(result: RunResult, out: Path) -> None:
    """``table.md`` (with the controlled comparison) and ``table.json``."""
    text = table_markdown(result) + "\n"
    if result.nominal_laps is not None:
        text += "\n" + comparison_markdown(result) + "\n"
    atomic_write_text(out / "table.md", text)
    rows = tidy_rows(result)
    payload = {"mu": result.mu, "failure": result.failure,
               "nominal_failure": result.nominal_failure, "rows": rows}
    atomic_write_text(out / "table.json", json.dumps(payload, indent=2))


def write_figures(result: RunResult, track, out: Path, scenario: int = 0) -> list[Path]:
    """The paper's figures (Figs. 4-8) for one scenario of a run."""
    done = [m["lap"] for m in result.laps[scenario]]
    if not done:
        return []
    R, dt = result.records, result.dt
    lap_ids = R["lap"][:, scenario]
    valid = R["alive"][:, scenario]
    first, last = done[0], done[-1]
    sel = lambda n: ((lap_ids == n) & valid).nonzero().flatten()  # noqa: E731
    xy = R["pose"][:, scenario, :2]
    side = -1.0 if track.mirrored else 1.0   # shown in the track's frame, not its mirror's
    shown = torch.tensor([1.0, side], dtype=xy.dtype)
    files = [plots.trajectory_figure((track.xy * shown).numpy(), (xy[sel(first)] * shown).numpy(),
                                     (xy[sel(last)] * shown).numpy(), first, last,
                                     out / "trajectory.png")]
    err, cost = [], []
    for n in done:
        idx = sel(n)
        s = project(track, xy[idx]).s.numpy()
        err.append((n, s, (R["e"][idx, scenario] * side).numpy()))
        c = tracking_cost(R["x"][idx, scenario], R["u"][idx, scenario],
                          R["x_ref"][idx, scenario], R["u_ref"][idx, scenario])
        cost.append((n, (idx - idx[0]).numpy() * dt, c.numpy()))
    files.append(plots.lateral_error_figure(err, out / "lateral_error.png"))
    files.append(plots.cost_figure(cost, out / "cost.png"))
    idx = sel(last)
    states = torch.tensor([1.0, side, side], dtype=xy.dtype)   # V, beta, r
    if bool((R["gp_var"][idx, scenario] > 0).any()):     # the last lap ran with a GP
        files.append(plots.compensation_figure(
            (idx - idx[0]).numpy() * dt, (R["model_error"][idx, scenario] * states).numpy(),
            (R["gp_mean"][idx, scenario] * states).numpy(),
            R["gp_var"][idx, scenario].clamp(min=0).sqrt().numpy(), last,
            out / "gp_compensation.png"))
    admm = [m["solve_time_ms"]["median"] for m in result.laps[scenario]]
    ipopt = np.array([m.get("ipopt_time_ms", {}).get("median", np.nan)
                      for m in result.laps[scenario]])
    files.append(plots.timing_figure(done, admm, ipopt, out / "computation_time.png"))
    if result.nominal_laps is not None:
        files.append(plots.arm_comparison_figure(result.mu, result.laps, result.nominal_laps,
                                                 out / "arms.png"))
    if bool(torch.isfinite(R["mu_estimate"]).any()):      # the friction estimate was on
        rows = [("GP arm", scenario)] + ([("nominal arm", scenario + len(result.mu))]
                                          if result.nominal_laps is not None else [])
        files.append(plots.friction_figure(
            np.arange(len(valid)) * dt, R["mu"][:, scenario].numpy(),
            [(name, np.where(R["alive"][:, row].numpy(), R["mu_estimate"][:, row].numpy(),
                             np.nan)) for name, row in rows], out / "friction_estimate.png"))
    return files



def rows_match(a: list[dict], b: list[dict], rel: float = 0.0,
               ignore_prefix: str = "solve_time") -> bool:
    """Whether two tidy tables agree: the same rows and columns, numbers to ``rel``
    (default: exactly, NaN equal to NaN; a scenario's laps are the same bits in any
    process and batch), timing columns ignored."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b):
        keys = {k for k in (*x, *y) if not k.startswith(ignore_prefix)}
        for k in keys:
            u, v = x.get(k), y.get(k)
            numbers = all(isinstance(t, int | float) and not isinstance(t, bool) for t in (u, v))
            if numbers and not (math.isclose(u, v, rel_tol=rel, abs_tol=rel)
                                or (math.isnan(u) and math.isnan(v))):
                return False
            if not numbers and u != v:
                return False
    return True
