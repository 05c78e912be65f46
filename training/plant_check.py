"""Diagnostic: can a nominal-model LQR hold a drift on each plant? (foundation issue).

Linearizes the discrete nominal model at the R = 30 m drift equilibrium
(delta_eq = -20 deg), computes the paper-weighted LQR (Q = diag(0.1, 1, 1),
R = diag(1, 1e-7)), closes the loop on each plant variant and friction for
``--seconds`` and reports the final [V, beta, r] offset from the reference, plus the
one-step prediction error ``||x_{i+1} - f_n(x_i, u_i)||`` of the nominal model along
the run. Writes JSON to ``--out``.

    python training/plant_check.py --out out/plant_check.json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from torchdrift.control.lqr import drift_lqr_gains
from torchdrift.dynamics import NominalModel, make_plant
from torchdrift.equilibrium import solve_drift_equilibrium


def run(kind: str, mu: float, seconds: float, radius: float) -> dict:
    torch.set_default_dtype(torch.float64)
    model = NominalModel()
    eq = solve_drift_equilibrium(torch.tensor([1.0 / radius]), math.radians(-20.0))
    x_eq, u_eq = eq.x[0], eq.u[0]
    K = drift_lqr_gains(model, x_eq[None], u_eq[None])[0]
    plant = make_plant(kind, mu=torch.tensor([mu]))
    state = plant.initial_state(x_eq[None], u0=u_eq[None])
    errors, xs = [], []
    for _ in range(int(seconds / model.dt)):
        x = plant.measure(state).x
        u = u_eq[None] - (x - x_eq[None]) @ K.T
        u = torch.stack((u[:, 0].clamp(-0.6, 0.6), u[:, 1].clamp(-8000, 8000)), -1)
        state = plant.step(state, u, model.dt)
        x_next = plant.measure(state).x
        errors.append(float((x_next - model.step(x, u)).norm()))
        xs.append(x_next[0].tolist())
    final = np.array(xs[-10:]).mean(0)
    holds = bool(np.isfinite(final).all() and abs(final[1]) > 0.2 and final[0] > 3.0
                 and abs(final[2]) > 0.2)
    return {"plant": kind, "mu": mu, "holds_drift": holds,
            "x_ref": x_eq.tolist(), "x_final_mean": final.tolist(),
            "beta_offset_deg": math.degrees(final[1] - float(x_eq[1])),
            "prediction_error_mean": float(np.mean(errors)),
            "prediction_error_first_2s": float(np.mean(errors[:20]))}


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--radius", type=float, default=30.0)
    parser.add_argument("--out", default="out/plant_check.json")
    args = parser.parse_args()
    results = [run(kind, mu, args.seconds, args.radius)
               for kind in ("force", "wheel") for mu in (0.9, 1.0, 1.1)]
    for r in results:
        print(f"{r['plant']:5s} mu={r['mu']:.2f} holds={r['holds_drift']!s:5s} "
              f"final=[{', '.join(f'{v:.3f}' for v in r['x_final_mean'])}] "
              f"beta offset={r['beta_offset_deg']:+.2f} deg "
              f"pred.err={r['prediction_error_mean']:.4f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
