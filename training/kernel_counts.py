"""Where a batched solve spends its time: the compiled kernels' calls, rows and CPU time.

    OMP_NUM_THREADS=1 python training/kernel_counts.py --out out/kernel_counts [--batch 256]
        [--steps 8] [--model gp]

The benchmark's batched sequence (``torchdrift bench``: ``--batch`` scenarios of radii
22-42 m, warm-started along ``--steps`` states; its GP or the nominal model), solved once
untimed (numba's kernels compiled or loaded) and once with the line search, the GP
derivatives and the LQ pass counted: per kernel its calls, the rows they carried
(row-iterations) and CPU seconds (``time.process_time``), and the solve's wall and CPU
time. Row counts do not depend on the host; times do (compare runs made back to back).
Writes ``OUT/kernel_counts.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from torchdrift.bench import admm_sequence, batched_sequence, benchmark_gp
from torchdrift.control import DriftOCP, OCPSettings, native
from torchdrift.control.admm import ADMMSettings
from torchdrift.dynamics import compiled
from torchdrift.dynamics.belief import BeliefDynamics

KERNELS = ((native, "_line_search_kernel", "line_search"),
           (compiled, "_gp_derivatives_kernel", "gp_derivatives"),
           (native, "_lq_kernel", "lq_backward"))


def counted(kernel, tally: dict):
    """``kernel`` that adds its calls, rows (its first argument's) and CPU time to ``tally``."""
    def run(*args):
        t0 = time.process_time()
        out = kernel(*args)
        tally["calls"] += 1
        tally["rows"] += int(args[0].shape[0])
        tally["cpu_s"] += time.process_time() - t0
        return out
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/kernel_counts")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument("--model", choices=("gp", "nominal"), default="gp")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    residual = benchmark_gp().posterior().expand(args.batch) if args.model == "gp" else None
    ocp = DriftOCP(BeliefDynamics(residual=residual), OCPSettings())
    seq = batched_sequence(args.batch, args.steps)
    admm_sequence(ocp, seq, ADMMSettings())                     # compile or load, untimed
    tallies = {name: {"calls": 0, "rows": 0, "cpu_s": 0.0} for _, _, name in KERNELS}
    originals = [(module, attr, getattr(module, attr)) for module, attr, _ in KERNELS]
    for (module, attr, kernel), (_, _, name) in zip(originals, KERNELS, strict=True):
        setattr(module, attr, counted(kernel, tallies[name]))
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        times, _, _, stats = admm_sequence(ocp, seq, ADMMSettings())
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        for module, attr, kernel in originals:
            setattr(module, attr, kernel)
    for tally in tallies.values():
        tally["us_per_row"] = tally["cpu_s"] / max(tally["rows"], 1) * 1e6
    result = {"batch": args.batch, "steps": args.steps, "model": args.model,
              "wall_s": wall, "cpu_s": cpu,
              "median_step_ms_per_scenario": float(torch.tensor(times).median()) * 1e3
              / args.batch,
              "ilqr_iterations_max_per_step": stats["ilqr_iterations"],
              "row_iterations_per_scenario_step": tallies["lq_backward"]["rows"]
              / (args.batch * args.steps),
              "kernels": tallies}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "kernel_counts.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
