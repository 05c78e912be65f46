"""What the drift equilibria cost in a closed loop: time, Newton iterations, GP calls.

    OMP_NUM_THREADS=1 python training/equilibrium_cost.py --out out/equilibria [--steps 700]

Runs the 8-scenario grid of ``training/scenario_scaling.py`` (``GRID8``, both arms) for
``--steps`` control steps in this process, with counters around
``ClosedLoop._equilibria`` (wall time, with and without a GP switched on in the batch),
the damped Newton (solves, iterations, histogram of iterations per solve, unconverged
rows) and the GP posterior's calls (``forward``, ``jacobians``: calls, points, time).
Writes ``OUT/equilibrium_cost.json`` and prints it; ``--records`` also saves the run's
per-step records (``torch.save``) to compare two checkouts.
"""

from __future__ import annotations

import argparse
import collections
import json
import time
from pathlib import Path

import torch
from scenario_scaling import GRID8

from torchdrift import equilibrium
from torchdrift.gp import GPPosterior
from torchdrift.sim.closed_loop import ClosedLoop
from torchdrift.sim.scenario_set import ScenarioSet
from torchdrift.sim.sweep import run_scenario_set


def _timed(owner, name: str, counts: collections.Counter, key) -> None:
    """Wrap ``owner.name`` to add its calls and seconds to ``counts`` under ``key(*args)``."""
    inner = getattr(owner, name)

    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        out = inner(*args, **kwargs)
        label = key(*args)
        counts[f"{label}_calls"] += 1
        counts[f"{label}_s"] += time.perf_counter() - start
        return out

    setattr(owner, name, wrapper)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/equilibria")
    parser.add_argument("--steps", type=int, default=700)
    parser.add_argument("--records", help="also save the run's records to this file")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    counts: collections.Counter = collections.Counter()
    iterations: collections.Counter = collections.Counter()
    _timed(ClosedLoop, "_equilibria", counts,
           lambda loop, *_: "equilibria_gp" if loop.gp_enabled.any() else "equilibria_nominal")
    for name in ("forward", "jacobians"):
        _timed(GPPosterior, name, counts, lambda *_, n=name: f"gp_{n}")
    newton = equilibrium._newton

    def counted_newton(equations, z, tol, max_iterations):
        out = newton(equations, z, tol, max_iterations)
        arm = "nominal" if equations.residual is None else "gp"
        counts[f"newton_{arm}_solves"] += 1
        counts[f"newton_{arm}_iterations"] += out[2]
        counts[f"newton_{arm}_unconverged_rows"] += int((~(out[1] < tol)).sum())
        iterations[f"{arm} {out[2]}"] += 1
        return out

    equilibrium._newton = counted_newton
    sset = ScenarioSet.from_grid(GRID8, {"protocol": {"max_steps": args.steps}})
    start, cpu = time.perf_counter(), time.process_time()
    result = run_scenario_set(sset, None, progress=False)
    figures = {"steps": args.steps, "wall_s": time.perf_counter() - start,
               "cpu_s": time.process_time() - cpu, **counts,
               "newton_iterations_per_solve": dict(sorted(iterations.items()))}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "equilibrium_cost.json").write_text(json.dumps(figures, indent=1))
    print(json.dumps(figures, indent=1))
    if args.records:
        (_, run), = result.batches
        torch.save(run.records, args.records)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
