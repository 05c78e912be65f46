"""Warm-started MPC steps, eager against compiled kernels against IPOPT, in one process.

    OMP_NUM_THREADS=1 python training/compiled_steps.py --out out/compiled_steps [--steps 15]
        [--repeats 3]

The B = 1 part of ``torchdrift bench --compile`` without the batched runs (which on a cold
inductor cache take most of an hour): the benchmark's sequence of ``--steps`` states near
drift equilibria, the nominal OCP and the OCP with the benchmark's GP, each solver
warm-started from its own previous solution. The compiled variant first runs three
untimed steps (its compile, reported as ``warm_up_s``); then IPOPT, eager and compiled run
in turn ``--repeats`` times, and each ratio to IPOPT is the median of the per-repeat ratios.
Writes ``OUT/compiled_steps.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from torchdrift.bench import admm_sequence, benchmark_gp, ipopt_sequence
from torchdrift.control import DriftOCP, OCPSettings
from torchdrift.control.admm import ADMMSettings
from torchdrift.dynamics.belief import BeliefDynamics
from torchdrift.sim.synthetic import lqr_lap


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/compiled_steps")
    parser.add_argument("--steps", type=int, default=15)
    parser.add_argument("--repeats", type=int, default=3,
                        help="IPOPT, eager and compiled in turn this many times")
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    lap = lqr_lap(torch.tensor([30.0]), steps=args.steps, seed=0)
    seq = [(lap.x[:, k], lap.x_ref[:, k], lap.u_ref[:, k]) for k in range(args.steps)]
    trainer = benchmark_gp()
    eager = ADMMSettings()
    compiled = replace(eager, ilqr=replace(eager.ilqr, compile=True))
    figures = {}
    for name, residual in (("nominal", None), ("gp", trainer.posterior())):
        ocp = DriftOCP(BeliefDynamics(residual=residual), OCPSettings())
        warm_up = {"eager": 0.0}
        t0 = time.perf_counter()
        admm_sequence(ocp, seq[:3], compiled)
        warm_up["compiled"] = time.perf_counter() - t0
        # IPOPT and each variant in turn, --repeats times: on a shared machine the speed
        # drifts over minutes, so each ratio compares runs seconds apart.
        runs = {"ipopt": [], "eager": [], "compiled": []}
        for _ in range(args.repeats):
            runs["ipopt"].append(ipopt_sequence(ocp, seq)[:2])
            for label, settings in (("eager", eager), ("compiled", compiled)):
                runs[label].append(admm_sequence(ocp, seq, settings))
        ipopt_ms = [float(np.median(t) * 1e3) for t, _ in runs["ipopt"]]
        J_ipopt = runs["ipopt"][0][1]
        entry = {"ipopt_median_ms": float(np.median(ipopt_ms)), "ipopt_ms_per_repeat": ipopt_ms}
        for label in ("eager", "compiled"):
            ms = [float(np.median(times) * 1e3) for times, *_ in runs[label]]
            ratios = [a / b for a, b in zip(ms, ipopt_ms)]
            _, J, _, stats = runs[label][-1]
            gap = ((J - J_ipopt) / J_ipopt.abs()).abs().max()
            entry[label] = {"median_ms": float(np.median(ms)), "ms_per_repeat": ms,
                            "cpu_median_ms": float(np.median(stats["cpu_s"]) * 1e3),
                            "over_ipopt": float(np.median(ratios)),
                            "over_ipopt_per_repeat": ratios,
                            "warm_up_s": warm_up[label], "gap_vs_ipopt_max_abs": float(gap),
                            "breakdown_ms_per_step": {k: v * 1e3 / len(seq) for k, v in
                                                      stats["breakdown_s"].items()}}
            print(f"{name:8s} {label:9s} {entry[label]['median_ms']:8.2f} ms, IPOPT "
                  f"{entry['ipopt_median_ms']:.2f} ms, ratio {entry[label]['over_ipopt']:.3f} "
                  f"({', '.join(f'{r:.3f}' for r in ratios)}), warm-up {warm_up[label]:.0f} s,"
                  f" gap {gap:.1e}", flush=True)
        figures[name] = entry
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "compiled_steps.json").write_text(json.dumps(figures, indent=2))
    print(f"wrote {out / 'compiled_steps.json'}")


if __name__ == "__main__":
    main()
