"""What a scenario costs: batched grids against single runs, Ray workers, memory.

    OMP_NUM_THREADS=1 python training/scenario_scaling.py --out out/scaling [--steps 100]
        [--config settings.toml]

Every measurement runs in a fresh process (wall time, CPU time, peak RSS of that
process), on the first ``--steps`` control steps of the protocol (lap 1, both arms), so
the figures compare the same work; an unmeasured first run (``kernel_warm_up``, up to
1,000 steps of the 64-grid's first scenario: its laps' GP kernels included) leaves numba's
compiled kernels in its disk cache, so that the first measured process does not compile
them:

* ``single``: ``--singles`` scenarios of the 64-grid (evenly spaced; 64: all), one
  process each; their mean, times 64, is what 64 single runs cost;
* ``grid8`` (2 frictions x 2 radius ranges x 2 masses) and ``grid64`` (4 x 4 x 4), each
  one batched process;
* ``ray``: 16 scenarios as 2 Ray tasks on a local cluster of 1 and of 2 CPUs, timed once
  its workers have started (torchdrift imported and its compiled kernels loaded by a
  two-step run; the driver's RSS only), and whether the merged table equals the
  in-process one;
* ``memory``: a 1,000-scenario batch for a few steps.

The first 100 steps are all lap 1, where a scenario's nominal twin shares its learning
arm's MPC solves (``protocol.share_twin_solves``); ``--config`` with ``[protocol]
share_twin_solves = false`` measures two solved rows per scenario, as after lap 1.
``--parts`` picks some of them; ``--compile`` runs the solver's compiled kernels
(``[admm.ilqr] compile``): every process then also loads (or, on a cold inductor cache,
compiles) its kernels, which its wall time includes. Writes ``OUT/scaling.json`` and
prints the ratios of the targets.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

from torchdrift.config import read_toml
from torchdrift.sim.report import rows_match

GRID64 = read_toml(Path(__file__).resolve().parents[1] / "configs" / "grids" / "g64.toml")
GRID8 = {"mu": [1.0, 0.9], "track.r_min": [20.0, 30.0], "force_plant.vehicle.m": [1140.0, 1300.0]}
PARTS = ("single", "grid8", "grid64", "ray", "memory")


def child(spec: dict) -> dict:
    """Run one measurement in this process; its figures."""
    import torch

    from torchdrift.sim.scenario_set import ScenarioSet
    from torchdrift.sim.sweep import run_scenario_set

    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    base = spec.get("config", {})
    base["protocol"] = {**base.get("protocol", {}), "max_steps": spec["steps"]}
    if spec.get("compile"):
        base["admm"] = {"ilqr": {"compile": True}}
    if "repeat" in spec:                        # the first scenario of GRID64, many times
        sset = ScenarioSet.from_grid({"protocol.initial_speed": [12.0] * spec["repeat"]}, base)
    else:
        sset = ScenarioSet.from_grid(spec["grid"], base)
        if spec.get("only") is not None:
            sset = ScenarioSet(sset.base, tuple(sset.overrides[i] for i in spec["only"]))
    ray_address = None
    if spec.get("ray_cpus"):
        import ray

        ray.init(num_cpus=spec["ray_cpus"], include_dashboard=False, log_to_driver=False)
        ray_address = "local"
        # start the workers (torchdrift imported, its kernels loaded) before the clock
        warm = ray.remote(num_cpus=1)(_start_worker)
        ray.get([warm.remote() for _ in range(spec["ray_cpus"])])
    t, c = time.perf_counter(), time.process_time()
    result = run_scenario_set(sset, None, max_batch=spec.get("max_batch"), progress=False,
                              ray_address=ray_address)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    rows = result.rows()
    return {"scenarios": len(sset), "wall_s": wall, "cpu_s": cpu,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "failed_gp_arms": sum(f is not None for _, run in result.batches
                                  for f in run.failure),
            "rows": rows}


def _start_worker() -> None:
    """A worker's start: torchdrift imported and its compiled kernels loaded (a two-step
    run of the default scenario), as a worker that has run a chunk before has them."""
    import torch

    from torchdrift.sim.scenario_set import ScenarioSet
    from torchdrift.sim.sweep import run_scenario_set

    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    run_scenario_set(ScenarioSet.from_grid({"mu": [1.0]}, {"protocol": {"max_steps": 2}}),
                     None, progress=False)


def measure(spec: dict) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/scaling")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--singles", type=int, default=4,
                        help="single runs of the 64-grid to average (64: every one)")
    parser.add_argument("--memory-scenarios", type=int, default=1000)
    parser.add_argument("--parts", default=",".join(PARTS),
                        help=f"comma-separated, of {', '.join(PARTS)}")
    parser.add_argument("--compile", action="store_true",
                        help="the solver's compiled kernels in every process")
    parser.add_argument("--config", help="TOML settings shared by every scenario (e.g. the "
                                         "solver's [admm] ilqr_budget)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return 0
    parts = set(args.parts.split(","))
    if not parts <= set(PARTS):
        parser.error(f"--parts: unknown {sorted(parts - set(PARTS))}, choose from {PARTS}")
    steps = args.steps
    config = read_toml(args.config) if args.config else {}
    figures: dict = {"steps": steps, "compile": args.compile, "config": config}
    run = lambda spec: measure({**spec, "compile": args.compile, "config": config})  # noqa: E731
    ratios: dict = {}
    # a first, unmeasured run: numba compiles the kernels for this tree and caches them on
    # disk (a minute on a fresh copy), so that no measured process pays for it
    figures["kernel_warm_up"] = run({"grid": GRID64, "only": [0], "steps": min(steps, 1000)})
    if "single" in parts:
        picks = sorted({round(i * 63 / max(args.singles - 1, 1)) for i in range(args.singles)})
        figures["single"] = [run({"grid": GRID64, "only": [i], "steps": steps}) for i in picks]
    if "grid8" in parts:
        figures["grid8"] = run({"grid": GRID8, "steps": steps})
        figures["grid8_single"] = run({"grid": GRID8, "only": [0], "steps": steps})
        ratios["grid8 / its scenario 0 alone"] = (figures["grid8"]["wall_s"]
                                                  / figures["grid8_single"]["wall_s"])
    if "grid64" in parts:
        figures["grid64"] = run({"grid": GRID64, "steps": steps})
    if "single" in parts and "grid64" in parts:
        single = sum(m["wall_s"] for m in figures["single"]) / len(figures["single"])
        ratios["grid64 / (64 x mean single)"] = figures["grid64"]["wall_s"] / (64 * single)
    if "ray" in parts:
        ray16 = {"grid": GRID64, "only": list(range(0, 64, 4)), "steps": steps,
                 "max_batch": 8}
        figures["in_process16"] = run(ray16)
        figures["ray1"] = run({**ray16, "ray_cpus": 1})
        figures["ray2"] = run({**ray16, "ray_cpus": 2})
        ratios["ray throughput 2 CPUs / 1 CPU"] = (figures["ray1"]["wall_s"]
                                                   / figures["ray2"]["wall_s"])
        ratios["ray table equals in-process (every number to the bit)"] = (
            rows_match(figures["ray2"]["rows"], figures["in_process16"]["rows"])
            and rows_match(figures["ray1"]["rows"], figures["in_process16"]["rows"]))
    if "memory" in parts:
        figures["memory"] = [run({"repeat": n, "steps": 3})
                             for n in (100, args.memory_scenarios)]
        low, high = (m["peak_rss_mb"] for m in figures["memory"])
        ratios["peak RSS MB per 100 scenarios"] = (high - low) / (
            (args.memory_scenarios - 100) / 100)
        ratios[f"peak RSS MB of {args.memory_scenarios} scenarios"] = high
    figures["ratios"] = ratios
    for name, m in figures.items():                    # the tables were only for comparing
        if name != "ratios" and isinstance(m, (dict, list)):
            for entry in (m if isinstance(m, list) else [m]):
                entry.pop("rows", None)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scaling.json").write_text(json.dumps(figures, indent=2))
    print(json.dumps(ratios, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
