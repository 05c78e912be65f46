"""Solver benchmark (``torchdrift bench``): ADMM-iLQR vs CasADi/IPOPT vs mpc.pytorch.

All figures come from one run on one machine:

* a closed-loop-like sequence: the default plant under LQR around slowly wandering drift
  equilibria (:func:`~torchdrift.sim.synthetic.lqr_lap`), ``steps`` states with their
  references; each solver is warm-started from its own previous solution along it;
* two models: the nominal OCP and the OCP with a GP residual of ``capacity`` points per
  output (trained on a second synthetic lap);
* ADMM-iLQR in its default, with the paper's split and with ``carry_active_set`` (the
  warm start's active set held in the first polish);
* per solver and model: median / p95 wall time per MPC step (``time.perf_counter`` around
  the solve call), the optimality gap ``(J - J_ipopt) / J_ipopt`` with both costs
  evaluated by the same torch rollout, and the largest bound violation;
* ADMM-iLQR batched at ``B = 1, 16, 256`` (scenarios with different radii), time per call
  and per scenario;
* locuslab ``mpc`` (mpc.pytorch) on the same nominal OCP (state augmented with the
  previous input for the smoothing term), if it imports.
"""

from __future__ import annotations

import json
import logging
import platform
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from torchdrift._io import atomic_write_text
from torchdrift.control import ADMMiLQR, DriftOCP, OCPSettings
from torchdrift.control.admm import ADMMSettings
from torchdrift.dynamics.belief import BeliefDynamics
from torchdrift.gp import GPTrainer, TrainerSettings
from torchdrift.sim.synthetic import lqr_lap

log = logging.getLogger(__name__)


def _stats(times):
    t = np.asarray(times) * 1e3
    return {"median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)),
            "max_ms": float(t.max())}


def _violation(ocp: DriftOCP, u: torch.Tensor) -> float:
    w = ocp.weights(u)
    return float(torch.maximum(u - w["u_max"], w["u_min"] - u).clamp(min=0).max())


def _true_cost(ocp, x0, u, x_ref, u_ref):
    xbar0 = torch.cat((x0, torch.zeros_like(x0)), -1)
    return ocp.cost(ocp.rollout(xbar0, u), u, x_ref, u_ref)


def admm_sequence(ocp, seq, settings):
    """ADMM-iLQR along the sequence, warm-started.

    Returns:
        ``(times, costs [K], u list, stats)``; ``stats`` has per-step ADMM and iLQR
        iterations, statuses, CPU times and the summed per-component time breakdown.
    """
    solver = ADMMiLQR(ocp, settings)
    warm, times, costs, us = None, [], [], []
    stats = {"admm_iterations": [], "ilqr_iterations": [], "status": [], "cpu_s": [],
             "breakdown_s": {}}
    for x0, x_ref, u_ref in seq:
        t0, c0 = time.perf_counter(), time.process_time()
        res = solver.solve(x0, x_ref, u_ref, warm_start=warm)
        times.append(time.perf_counter() - t0)
        stats["cpu_s"].append(time.process_time() - c0)
        warm = res.warm_start.shifted()
        costs.append(_true_cost(ocp, x0, res.u, x_ref, u_ref))
        us.append(res.u)
        stats["admm_iterations"].append(int(res.iterations.max()))
        stats["ilqr_iterations"].append(int(res.ilqr_iterations.max()))
        stats["status"].extend(s.name for s in res.statuses())
        for name, sec in res.profile.seconds.items():
            stats["breakdown_s"][name] = stats["breakdown_s"].get(name, 0.0) + sec
    return times, torch.cat(costs), us, stats


def _warm_up(ocp, seq, settings) -> float:
    """Wall time of an untimed pass along ``seq`` (compiles the kernels of a compiled
    variant, so that its timed pass measures the solver, not the compiler), or along its
    first step where eager (numba's kernels: compiled at their first call where the disk
    cache lacks them, e.g. on a fresh clone, ~1 s a step measured otherwise)."""
    t0 = time.perf_counter()
    admm_sequence(ocp, seq if settings.ilqr.compile else seq[:1], settings)
    return time.perf_counter() - t0


def _admm_entry(ocp, seq, settings, J_ipopt, t_ipopt) -> dict:
    """Timing, iterations, statuses and the gap of one ADMM-iLQR variant along ``seq``."""
    warm_up_s = _warm_up(ocp, seq, settings)
    t_a, J_a, u_a, stats = admm_sequence(ocp, seq, settings)
    gap = ((J_a - J_ipopt) / J_ipopt.abs()).numpy()
    return {**_stats(t_a), "cpu_median_ms": float(np.median(stats["cpu_s"]) * 1e3),
            "compile_warm_up_s": warm_up_s,
            "admm_iterations_median": float(np.median(stats["admm_iterations"])),
            "admm_iterations_max": max(stats["admm_iterations"]),
            "ilqr_iterations_median": float(np.median(stats["ilqr_iterations"])),
            "converged_fraction": stats["status"].count("CONVERGED") / len(stats["status"]),
            "statuses": sorted(set(stats["status"])),
            "breakdown_ms_per_step": {k: v * 1e3 / len(seq)
                                      for k, v in stats["breakdown_s"].items()},
            "gap_vs_ipopt": {"median": float(np.median(gap)),
                             "max_abs": float(np.abs(gap).max()),
                             "admm_better_steps": int((gap < 0).sum())},
            "time_ratio_over_ipopt": float(np.median(t_a) / np.median(t_ipopt)),
            "max_bound_violation": max(_violation(ocp, u) for u in u_a)}


def ipopt_sequence(ocp, seq):
    from torchdrift.control.ipopt import IpoptSolver

    solver = IpoptSolver(ocp)
    times, costs, us = [], [], []
    for x0, x_ref, u_ref in seq:
        t0 = time.perf_counter()
        res = solver.solve(x0, x_ref, u_ref)
        times.append(time.perf_counter() - t0)
        costs.append(_true_cost(ocp, x0, res.u, x_ref, u_ref))
        us.append(res.u)
    return times, torch.cat(costs), us


def locuslab_sequence(ocp: DriftOCP, seq):
    """mpc.pytorch on the nominal OCP; returns None when the package is missing."""
    try:
        from mpc import mpc as locus
    except ImportError:
        return None
    st, N = ocp.settings, ocp.horizon
    nominal = ocp.dynamics.nominal

    class Augmented(torch.nn.Module):
        def forward(self, tau_x, u):          # state [x (3), u_prev (2)]
            return torch.cat((nominal.step(tau_x[..., :3], u), u), -1)

    dyn = Augmented()
    times, costs, us = [], [], []
    u_init = None
    for x0, x_ref, u_ref in seq:
        B = x0.shape[0]
        Q, Qf, R, P = (torch.tensor(v, dtype=x0.dtype) for v in (st.Q, st.Qf, st.R, st.P))
        n = 7  # tau = [x, u_prev, u]
        C = torch.zeros(N + 1, B, n, n, dtype=x0.dtype)
        c = torch.zeros(N + 1, B, n, dtype=x0.dtype)
        for t in range(N + 1):
            Qt = Qf if t == N else Q
            C[t, :, :3, :3] = 2 * torch.diag(Qt)
            c[t, :, :3] = -2 * Qt * x_ref
            Ru = R if t < N else torch.full_like(R, 1e-6)   # u_N is not part of the OCP
            C[t, :, 5:, 5:] = 2 * torch.diag(Ru)
            c[t, :, 5:] = -2 * Ru * u_ref if t < N else 0.0
            if 1 <= t < N:                                   # ||u_t - u_{t-1}||^2_P
                C[t, :, 3:5, 3:5] += 2 * torch.diag(P)
                C[t, :, 5:, 5:] += 2 * torch.diag(P)
                C[t, :, 3:5, 5:] -= 2 * torch.diag(P)
                C[t, :, 5:, 3:5] -= 2 * torch.diag(P)
        tau0 = torch.cat((x0, u_ref), -1)
        lo = torch.tensor(st.u_min, dtype=x0.dtype).expand(N + 1, B, 2)
        hi = torch.tensor(st.u_max, dtype=x0.dtype).expand(N + 1, B, 2)
        if u_init is None:
            u_init = u_ref[None].expand(N + 1, B, 2).clone()
        controller = locus.MPC(5, 2, N + 1, u_lower=lo, u_upper=hi, u_init=u_init,
                               lqr_iter=30, grad_method=locus.GradMethods.AUTO_DIFF,
                               exit_unconverged=False, backprop=False, verbose=-1, n_batch=B)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # mpc 0.0.6 uses deprecated torch.lu APIs
            t0 = time.perf_counter()
            _, u_opt, _ = controller(tau0, locus.QuadCost(C, c), dyn)
            times.append(time.perf_counter() - t0)
        u_opt = u_opt.detach()
        u = u_opt[:N].transpose(0, 1)
        u_init = torch.cat((u_opt[1:], u_opt[-1:]), 0).detach()
        costs.append(_true_cost(ocp, x0, u, x_ref, u_ref))
        us.append(u)
    return times, torch.cat(costs), us


# The variants also run batched, and the suffix of their ratio keys.
BATCHED_VARIANTS = (("admm_ilqr", "_admm"), ("admm_ilqr_compiled", "_compiled"),
                    ("admm_ilqr_budget", "_budget"))


def benchmark_gp(capacity: int = 50, seed: int = 0) -> GPTrainer:
    """The benchmark's GP: ``capacity`` points per output, trained on a synthetic 200-step
    plant lap at R = 30 m (``seed + 1``)."""
    train = lqr_lap(torch.tensor([30.0]), steps=200, seed=seed + 1)
    trainer = GPTrainer(1, TrainerSettings(capacity=capacity))
    trainer.update(train.x, train.u, train.x_next, train.valid)
    return trainer


def batched_sequence(B: int, steps: int, seed: int = 0):
    """The benchmark's batched sequence: ``B`` scenarios of radii 22-42 m (30 m alone),
    ``steps`` ``(x, x_ref, u_ref)`` states with their references."""
    radii = torch.linspace(22.0, 42.0, B) if B > 1 else torch.tensor([30.0])
    lap = lqr_lap(radii, steps=steps, seed=seed + 2)
    return [(lap.x[:, k], lap.x_ref[:, k], lap.u_ref[:, k]) for k in range(steps)]


def run_benchmark(out: str | Path, steps: int = 30, batch_sizes=(1, 16, 256),
                  batch_steps: int = 8, capacity: int = 50, seed: int = 0,
                  compile: bool = False, budget: int | None = None) -> dict:
    """Run the benchmark and write ``out/bench.json``; returns the figures.

    ``compile``: also the solver with compiled kernels (``admm_ilqr_compiled`` rows, its
    compile time as ``compile_warm_up_s``); a cold inductor cache makes that an hour's run
    on a 2-core machine (the GP kernels at every batch size), a warm one minutes.
    ``budget``: also the eager solver with that real-time iLQR budget
    (``ADMMSettings.ilqr_budget``; ``admm_ilqr_budget`` rows, whose steps may stop
    unconverged: their converged fraction says how often).
    """
    torch.set_default_dtype(torch.float64)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    radius = torch.tensor([30.0])
    lap = lqr_lap(radius, steps=steps, seed=seed)
    seq = [(lap.x[:, k], lap.x_ref[:, k], lap.u_ref[:, k]) for k in range(steps)]
    trainer = benchmark_gp(capacity, seed)
    gp = trainer.posterior()
    settings = ADMMSettings()
    variants = {"admm_ilqr": settings,
                "admm_ilqr_paper_split": replace(settings, split="paper"),
                "admm_ilqr_carried_set": replace(settings, carry_active_set=True)}
    if compile:
        variants["admm_ilqr_compiled"] = replace(settings,
                                                 ilqr=replace(settings.ilqr, compile=True))
    if budget is not None:
        variants["admm_ilqr_budget"] = replace(settings, ilqr_budget=budget)
    results: dict = {"machine": {"platform": platform.platform(), "torch": torch.__version__,
                                 "threads": torch.get_num_threads()},
                     "steps": steps, "gp_points_per_output": int(trainer.dictionary.count[0]),
                     "admm_settings": {"rho": settings.rho, "eps": settings.eps_primal,
                                       "ilqr_iterations": settings.ilqr_iterations,
                                       "polish_every": settings.polish_every,
                                       "ilqr_budget": budget},
                     "models": {}}
    binding = OCPSettings(u_min=(-0.6, -6000.0), u_max=(0.6, 3100.0))
    cases = [("nominal", None, OCPSettings()), ("gp", gp, OCPSettings()),
             ("nominal_binding_box", None, binding)]
    for name, residual, ocp_settings in tqdm(cases, desc="bench models"):
        ocp = DriftOCP(BeliefDynamics(residual=residual), ocp_settings)
        t_i, J_i, u_i = ipopt_sequence(ocp, seq)
        entry = {"ipopt": {**_stats(t_i),
                           "max_bound_violation": max(_violation(ocp, u) for u in u_i)}}
        for key, variant in variants.items():
            entry[key] = _admm_entry(ocp, seq, variant, J_i, t_i)
        for key, suffix in BATCHED_VARIANTS:
            if key in entry:
                entry[f"time_ratio{suffix}_over_ipopt"] = entry[key]["time_ratio_over_ipopt"]
        if residual is None and name == "nominal":
            peer = locuslab_sequence(ocp, seq)
            if peer is not None:
                t_l, J_l, u_l = peer
                gap_l = ((J_l - J_i) / J_i.abs()).numpy()
                entry["mpc_pytorch"] = {**_stats(t_l),
                                        "gap_vs_ipopt_max_abs": float(np.abs(gap_l).max()),
                                        "gap_vs_ipopt_median": float(np.median(gap_l)),
                                        "max_bound_violation": max(_violation(ocp, u)
                                                                   for u in u_l)}
        if name == "nominal_binding_box":
            results["models"][name] = entry
            continue
        for key, suffix in BATCHED_VARIANTS:
            if key not in variants:
                continue
            batched = {}
            for B in batch_sizes:
                bseq = batched_sequence(B, batch_steps, seed)
                bres = None if residual is None else gp.expand(B)
                bocp = DriftOCP(BeliefDynamics(residual=bres), OCPSettings())
                warm_up_s = _warm_up(bocp, bseq, variants[key])
                t_b, _, _, b_stats = admm_sequence(bocp, bseq, variants[key])
                med = float(np.median(t_b))
                batched[str(B)] = {"per_call_ms": med * 1e3, "per_scenario_ms": med * 1e3 / B,
                                   "cpu_per_call_ms": float(np.median(b_stats["cpu_s"]) * 1e3),
                                   "converged_fraction": b_stats["status"].count("CONVERGED")
                                   / len(b_stats["status"]),
                                   "compile_warm_up_s": warm_up_s}
            entry[f"{key}_batched"] = batched
            entry[f"batched256{suffix}_per_scenario_over_ipopt"] = (
                batched[str(batch_sizes[-1])]["per_scenario_ms"] / entry["ipopt"]["median_ms"])
        results["models"][name] = entry
    results["gp"] = gp_figures(capacity=capacity, seed=seed)
    atomic_write_text(out / "bench.json", json.dumps(results, indent=2))
    return results


def gp_figures(capacity: int = 50, batch_sizes=(1, 16, 256), seed: int = 0) -> dict:
    """Held-out one-step error of nominal vs nominal + GP, and posterior/Jacobian timings.

    The GP of each radius is trained on one synthetic plant lap and tested on another
    (different seed: other dither and radius wander). Timing: mean, variance and their
    Jacobians (``BeliefDynamics.linearize``) at ``20 x B`` points (one MPC horizon).
    """
    from torchdrift.dynamics.nominal import NominalModel

    radii = torch.tensor([22.0, 30.0, 40.0])
    train = lqr_lap(radii, steps=200, seed=seed + 10)
    test = lqr_lap(radii, steps=200, seed=seed + 11)
    trainer = GPTrainer(len(radii), TrainerSettings(capacity=capacity))
    trainer.update(train.x, train.u, train.x_next, train.valid)
    gp = trainer.posterior()
    err = test.x_next - NominalModel().step(test.x, test.u)
    mean, _ = gp(test.x, test.u)
    nominal = err.norm(dim=-1).mean(1)
    with_gp = (err - mean).norm(dim=-1).mean(1)
    timing = {}
    for B in batch_sizes:
        dyn = BeliefDynamics(residual=gp.select(torch.tensor([0])).expand(B))
        xbar = torch.cat((test.x[:1, :20], torch.zeros(1, 20, 3)), -1).expand(B, 20, 6)
        u = test.u[:1, :20].expand(B, 20, 2)
        times = []
        for _ in range(20):
            t0 = time.perf_counter()
            dyn.linearize(xbar, u)
            times.append(time.perf_counter() - t0)
        timing[str(B)] = _stats(times)
    return {"radii_m": radii.tolist(),
            "heldout_prediction_error_nominal": nominal.tolist(),
            "heldout_prediction_error_gp": with_gp.tolist(),
            "reduction": (1 - with_gp / nominal).tolist(),
            "posterior_and_jacobian_20xB": timing}


def format_table(results: dict) -> str:
    """A plain-text summary of :func:`run_benchmark`'s figures."""
    lines = [f"{'model':20s} {'solver':16s} {'median ms':>10s} {'p95 ms':>9s} "
             f"{'ADMM it':>8s} {'conv':>5s} {'gap max':>10s}"]
    for name, e in results["models"].items():
        for key, label in (("admm_ilqr", "ADMM-iLQR"), ("admm_ilqr_paper_split", "ADMM paper"),
                           ("admm_ilqr_carried_set", "ADMM carried set"),
                           ("admm_ilqr_compiled", "ADMM compiled"),
                           ("admm_ilqr_budget", "ADMM budget")):
            if key not in e:
                continue
            a = e[key]
            lines.append(f"{name:20s} {label:16s} {a['median_ms']:10.2f} {a['p95_ms']:9.2f} "
                         f"{a['admm_iterations_median']:8.1f} {a['converged_fraction']:5.2f} "
                         f"{a['gap_vs_ipopt']['max_abs']:10.2e}")
        lines.append(f"{name:20s} {'IPOPT':16s} {e['ipopt']['median_ms']:10.2f} "
                     f"{e['ipopt']['p95_ms']:9.2f}")
        if "mpc_pytorch" in e:
            m = e["mpc_pytorch"]
            lines.append(f"{name:20s} {'mpc.pytorch':16s} {m['median_ms']:10.2f} "
                         f"{m['p95_ms']:9.2f} {'':8s} {'':5s} {m['gap_vs_ipopt_max_abs']:10.2e}")
        for key, label in (("admm_ilqr_batched", "ADMM"),
                           ("admm_ilqr_compiled_batched", "compiled"),
                           ("admm_ilqr_budget_batched", "budget")):
            for B, b in e.get(key, {}).items():
                lines.append(f"{name:20s} {label + ' B=' + B:16s} {b['per_call_ms']:10.2f} "
                             f"{'':9s} per scenario {b['per_scenario_ms']:.3f} ms, "
                             f"converged {b['converged_fraction']:.2f}")
        for _, suffix in BATCHED_VARIANTS:
            if f"time_ratio{suffix}_over_ipopt" not in e:
                continue
            line = (f"{name:20s} ratio {suffix[1:]} / IPOPT (B=1) "
                    f"{e[f'time_ratio{suffix}_over_ipopt']:.3f}")
            if f"batched256{suffix}_per_scenario_over_ipopt" in e:
                line += (", B=256 per scenario / IPOPT "
                         f"{e[f'batched256{suffix}_per_scenario_over_ipopt']:.4f}")
            lines.append(line)
        parts = ", ".join(f"{k} {v:.2f}" for k, v in
                          e["admm_ilqr"]["breakdown_ms_per_step"].items())
        lines.append(f"{name:20s} ADMM-iLQR ms per step: {parts}")
    g = results.get("gp")
    if g:
        for R, a, b in zip(g["radii_m"], g["heldout_prediction_error_nominal"],
                           g["heldout_prediction_error_gp"]):
            lines.append(f"GP held-out one-step error at R={R:g} m: nominal {a:.4f} -> GP {b:.4f}")
        for B, t in g["posterior_and_jacobian_20xB"].items():
            lines.append(f"GP mean+var+Jacobians at 20 x {B} points: {t['median_ms']:.2f} ms")
    return "\n".join(lines)


def main_bench(out, steps, batch_steps, compile: bool = False,
               budget: int | None = None) -> dict:
    results = run_benchmark(out, steps=steps, batch_steps=batch_steps, compile=compile,
                            budget=budget)
    print(format_table(results))
    print(f"wrote {Path(out) / 'bench.json'}")
    return results


__all__ = ["format_table", "main_bench", "run_benchmark"]
