"""Batched sensitivity runs of the closed loop, judged by the controlled comparison.

    python training/sensitivity.py --out out/sensitivity --jobs 2 \\
        baseline \\
        guard:protocol.gp_variance_guard=true \\
        no_gp_eq:protocol.gp_in_equilibrium=false \\
        preview1:path.curvature_preview=1.0

Each variant ``NAME[:key=value,key=value...]`` (dotted keys of the TOML config, values in
TOML syntax) runs ``torchdrift sweep`` (every friction with its nominal twin, one batch)
in ``OUT/NAME``; ``--base FILE.toml`` adds settings to all. The summary
(``OUT/summary.md``, ``summary.json``) gives per variant and friction the failures of both
arms, their drifting laps from lap 2 on, and the GP arm's laps 2+ RMSE over the nominal
arm's.

One sweep is one sample of a chaotic loop (a change of 1e-12 in one solve changes which
laps fail). ``--replicas N`` runs every variant N times, replica k >= 2 in ``OUT/NAME_rk``
with sensor noise far below any fault (``REPLICA_NOISE``: 1 mm/s, 0.01 deg, 0.01 deg/s)
from seed k - 1, and adds the pooled counts per variant (``OUT/pooled.md``).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from statistics import median

import tomllib

from torchdrift.cli import SWEEP_FRICTIONS
from torchdrift.config import read_toml
from torchdrift.sim.metrics import arm_comparison

# Sensor noise that only decorrelates a replica ([V, beta, r] in m/s, deg, deg/s).
REPLICA_NOISE = [0.001, 0.01, 0.01]


def variant_config(spec: str, base: dict) -> tuple[str, dict]:
    """``NAME[:a.b=1,c=true]`` -> (name, the base mapping with those keys set)."""
    name, _, assignments = spec.partition(":")
    data = json.loads(json.dumps(base))
    for item in filter(None, re.split(r",(?=[\w.]+=)", assignments)):   # commas in lists
        key, _, text = item.partition("=")
        *sections, leaf = key.strip().split(".")
        node = data
        for section in sections:
            node = node.setdefault(section, {})
        node[leaf] = tomllib.loads(f"v = {text.strip()}")["v"]
    return name, data


def replicas(name: str, data: dict, count: int) -> list[tuple[str, dict]]:
    """``(name, data)`` and ``count - 1`` copies ``NAME_rk`` with noise seed k - 1: the
    variant's own sensor noise where it has some, else ``REPLICA_NOISE``."""
    runs = [(name, data)]
    for k in range(2, count + 1):
        copy = json.loads(json.dumps(data))
        faults = copy.setdefault("faults", {})
        if not any(faults.get("noise_state", [])):
            faults["noise_state"] = REPLICA_NOISE
        faults["noise_seed"] = faults.get("noise_seed", 0) + k - 1
        runs.append((f"{name}_r{k}", copy))
    return runs


def pooled_markdown(results: list[dict], count: int) -> str:
    """Failures per variant summed over its ``count`` replicas (``results`` in the order of
    :func:`replicas`), and per friction how many replicas the GP arm survived."""
    lines = ["| variant | runs | GP arms failed | nominal arms failed | GP arm failed first | "
             "drifting laps 2+, GP / nominal arm | "
             f"per mu: GP arm survived (of {count}) |", "|---|---|---|---|---|---|---|"]
    for start in range(0, len(results), count):
        group = results[start:start + count]
        survived: dict[float, int] = {}
        for r in group:
            for s in r["scenarios"]:
                survived[s["mu"]] = survived.get(s["mu"], 0) + (not s["gp_failure"])
        totals = [sum(r[key] for r in group)
                  for key in ("gp_failures", "nominal_failures", "gp_failed_first")]
        arms = sum(len(r["scenarios"]) for r in group)
        drifting = [sum(s[key] for r in group for s in r["scenarios"])
                    for key in ("gp_drifting_laps2", "nominal_drifting_laps2")]
        lines.append(f"| {group[0]['variant']} | {len(group)} x {arms // len(group)} | "
                     + " | ".join(map(str, totals)) + f" | {drifting[0]} / {drifting[1]} | "
                     + ", ".join(f"{mu:.2f}: {k}" for mu, k in survived.items()) + " |")
    return "\n".join(lines)


def to_toml(data: dict, prefix: str = "") -> str:
    """A plain mapping (nested tables, TOML-representable leaves) as TOML text."""
    leaves = [f"{k} = {json.dumps(v)}" for k, v in data.items() if not isinstance(v, dict)]
    text = (f"[{prefix[:-1]}]\n" if prefix and leaves else "") + "".join(f"{ln}\n" for ln in leaves)
    for k, v in data.items():
        if isinstance(v, dict):
            text += to_toml(v, f"{prefix}{k}.")
    return text


def run_variant(name: str, data: dict, out: Path, mu: list[str]) -> dict:
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "variant.toml").write_text(to_toml(data))
    argv = [sys.executable, "-m", "torchdrift.cli", "sweep", "--config",
            str(folder / "variant.toml"), "--out", str(folder), "--overwrite"]
    if mu:
        argv += ["--mu", *mu]
    with open(folder / "log.txt", "w") as log:
        status = subprocess.call(argv, stdout=log, stderr=subprocess.STDOUT)
    return summarize(name, folder, status)


def summarize(name: str, folder: Path, status: int) -> dict:
    metrics = json.loads((folder / "metrics.json").read_text())
    rows = []
    for s in metrics["scenarios"]:
        c = arm_comparison(s["laps"], s.get("nominal_laps", []))
        rows.append({"mu": s["mu"], "gp_failure": s.get("failure"),
                     "nominal_failure": s.get("nominal_failure"),
                     "gp_rmse_laps2": _mean_rmse(s["laps"]),
                     "nominal_rmse_laps2": _mean_rmse(s.get("nominal_laps", [])),
                     "gp_drifting_laps2": _drifting_laps2(s["laps"]),
                     "nominal_drifting_laps2": _drifting_laps2(s.get("nominal_laps", [])),
                     "controlled_rmse": c["controlled"]["rmse_lateral_m"],
                     "gp_worse_survival": c["gp_failed_where_nominal_survived"]})
    common = [r["controlled_rmse"] for r in rows if r["controlled_rmse"] is not None]
    return {"variant": name, "exit": status, "wall_time_s": metrics.get("wall_time_s"),
            "gp_failures": sum(bool(r["gp_failure"]) for r in rows),
            "nominal_failures": sum(bool(r["nominal_failure"]) for r in rows),
            "gp_failed_first": sum(r["gp_worse_survival"] for r in rows),
            "median_controlled_rmse": median(common) if common else None, "scenarios": rows}


def _mean_rmse(laps: list[dict]) -> float | None:
    later = [m["rmse_lateral_m"] for m in laps if m["lap"] >= 2]
    return sum(later) / len(later) if later else None


def _drifting_laps2(laps: list[dict]) -> int:
    """Laps >= 2 that drifted (the sweep's target: every one from lap 2 on)."""
    return sum(bool(m["drifting"]) for m in laps if m["lap"] >= 2)


def summary_markdown(results: list[dict]) -> str:
    lines = ["| variant | GP arms failed | nominal arms failed | GP arm failed first | median "
             "GP/nominal RMSE (laps both finished) | per mu: GP / nominal mean RMSE laps 2+ "
             "(F = failed) | wall s |", "|---|---|---|---|---|---|---|"]
    f = lambda v, failed: "F" if failed else ("-" if v is None else f"{v:.2f}")  # noqa: E731
    for r in results:
        cells = ", ".join(f"{s['mu']:.2f}: {f(s['gp_rmse_laps2'], s['gp_failure'])}/"
                          f"{f(s['nominal_rmse_laps2'], s['nominal_failure'])}"
                          for s in r["scenarios"])
        ratio = r["median_controlled_rmse"]
        lines.append(f"| {r['variant']} | {r['gp_failures']} | {r['nominal_failures']} | "
                     f"{r['gp_failed_first']} | {'-' if ratio is None else f'{ratio:.2f}'} | "
                     f"{cells} | "
                     f"{r['wall_time_s'] or float('nan'):.0f} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("variants", nargs="+", help="NAME[:dotted.key=value,...]")
    parser.add_argument("--out", default="out/sensitivity")
    parser.add_argument("--base", help="TOML settings shared by every variant")
    parser.add_argument("--mu", type=lambda text: text.split(","),
                        help="frictions, comma-separated, e.g. 1.0,0.9 (default: the sweep's five, "
                             "or the base config's mu)")
    parser.add_argument("--jobs", type=int, default=1, help="variants run at once")
    parser.add_argument("--replicas", type=int, default=1,
                        help="runs per variant, the extra ones with replica noise (default 1)")
    args = parser.parse_args()
    if args.replicas < 1:
        parser.error("--replicas must be >= 1")
    base = read_toml(args.base) if args.base else {}
    out = Path(args.out)
    variants = [run for spec in args.variants
                for run in replicas(*variant_config(spec, base), args.replicas)]
    # the sweep's frictions unless given (`sweep --config` alone would run the config's mu)
    mu = args.mu or ([] if "mu" in base else [str(m) for m in SWEEP_FRICTIONS])
    with ThreadPoolExecutor(args.jobs) as pool:
        results = list(pool.map(lambda v: run_variant(*v, out, mu), variants))
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(results, indent=2))
    text = summary_markdown(results)
    (out / "summary.md").write_text(text + "\n")
    print(text)
    if args.replicas > 1:
        pooled = pooled_markdown(results, args.replicas)
        (out / "pooled.md").write_text(pooled + "\n")
        print(pooled)
    return 0


if __name__ == "__main__":
    sys.exit(main())
