"""Running a scenario set: batch by batch in this process, or as Ray tasks.

Every batch of :meth:`ScenarioSet.batches` is one :class:`ClosedLoop` run (a batched
process: plant, equilibria, tracking, MPC and GP refits for all its scenarios at once).
A set of one batch writes its run's outputs into ``out`` itself; a larger set writes
batch ``k``'s into ``out/batch_kk`` and the merged tidy table (``laps.csv``, one row per
scenario x arm x lap) and the set's summary figures into ``out``.

With Ray (:func:`run_scenario_set` with ``ray_address``; the optional ``[ray]`` extra)
each batch is one task: a task whose worker dies is retried (Ray's ``max_retries``), a
batch that fails for a data reason (an impossible scenario) is reported in
:attr:`SetResult.errors` and the others' results are kept.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from tqdm import tqdm

from torchdrift.errors import ConfigError, RunInterrupted, TorchDriftError
from torchdrift.sim.closed_loop import ClosedLoop, RunResult
from torchdrift.sim.metrics import arm_comparison
from torchdrift.sim.report import tidy_rows
from torchdrift.sim.scenario_set import ScenarioSet

log = logging.getLogger(__name__)


@dataclass
class SetResult:
    """Outcome of a scenario set.

    Attributes:
        keys: The dotted settings the scenarios override (the table's parameter columns).
        batches: Per batch that ran, ``(scenario indices, RunResult)`` (results of more
            than one batch carry no per-step records).
        errors: Per batch that could not run, ``(scenario indices, reason)``.
        wall_time: Seconds for the whole set.
        folders: Per batch that ran, its output folder (``None``: nothing written).
    """

    keys: list[str]
    batches: list[tuple[list[int], RunResult]]
    errors: list[tuple[list[int], str]] = field(default_factory=list)
    wall_time: float = 0.0
    folders: list[Path | None] = field(default_factory=list)

    def rows(self) -> list[dict]:
        """The tidy table: one row per scenario x arm x lap, ordered by scenario."""
        rows = [r for indices, result in self.batches
                for r in tidy_rows(result, indices, self.keys)]
        return sorted(rows, key=lambda r: (r["scenario"], r["arm"] != "GP", r["lap"]))

    def add(self, k: int, indices: list[int], outcome: RunResult | str,
            folder: Path | None) -> None:
        """Batch ``k``'s outcome: its result, or the reason it could not run."""
        if isinstance(outcome, str):
            log.error("batch %d (scenarios %s) failed: %s", k, indices, outcome)
            self.errors.append((indices, outcome))
        else:
            self.batches.append((indices, outcome))
            self.folders.append(folder)

    def summaries(self) -> list[dict]:
        """Per scenario that ran: its parameters, how each arm ended, the GP arm's mean
        RMSE over its laps >= 2 and the controlled comparison (``set.json``)."""
        out = []
        for indices, r in self.batches:
            nominal = r.nominal_laps or [[] for _ in indices]
            for b, i in enumerate(indices):
                gp_later = [m["rmse_lateral_m"] for m in r.laps[b] if m["lap"] >= 2]
                out.append({
                    "scenario": i, "parameters": r.parameters[b],
                    "laps": len(r.laps[b]), "failure": r.failure[b],
                    "nominal_laps": len(nominal[b]) if r.nominal_laps is not None else None,
                    "nominal_failure": None if r.nominal_failure is None
                    else r.nominal_failure[b],
                    "gp_rmse_later_laps_m": sum(gp_later) / len(gp_later) if gp_later else None,
                    "comparison": arm_comparison(r.laps[b], nominal[b])
                    if r.nominal_laps is not None else None})
        return sorted(out, key=lambda s: s["scenario"])


def _batch_folder(out: Path | None, k: int, batches: int) -> Path | None:
    if out is None:
        return None
    return out if batches == 1 else out / f"batch_{k:02d}"


def _run_batch(batch, folder, gp_checkpoint, compare_ipopt, progress, keep_records):
    """One batch's closed loop; its result without records unless ``keep_records``."""
    loop = ClosedLoop(batch, folder, gp_checkpoint=gp_checkpoint, compare_ipopt=compare_ipopt,
                      progress=progress)
    result = loop.run()
    return result if keep_records else replace(result, records={})


def run_scenario_set(scenario_set: ScenarioSet, out: str | Path | None = None, *,
                     max_batch: int | None = None, gp_checkpoint: str | Path | None = None,
                     compare_ipopt: bool = False, progress: bool = True,
                     ray_address: str | None = None, ray_retries: int = 3) -> SetResult:
    """Run every scenario of ``scenario_set``.

    Args:
        scenario_set: The scenarios.
        out: Output folder (``None``: nothing written).
        max_batch: Largest batch (default: all scenarios that can share one; with Ray:
            the set split evenly over the cluster's CPUs).
        gp_checkpoint: Start every batch from this GP checkpoint (its scenario count must
            equal each batch's).
        compare_ipopt: Also time IPOPT on every step.
        progress: Progress bars.
        ray_address: Run each batch as a Ray task: ``"local"`` starts a local cluster,
            anything else is passed to ``ray.init(address=...)``; ``None``: in-process.
        ray_retries: Retries of a task whose worker died.

    Raises:
        ConfigError: A scenario with an unknown key or an impossible value.
        RunInterrupted: Ctrl-C during an in-process batch; its ``result`` is the
            :class:`SetResult` of the finished batches and the interrupted one's laps.
    """
    t0 = time.perf_counter()
    out = Path(out) if out is not None else None
    if ray_address is not None:
        return _run_with_ray(scenario_set, out, max_batch, gp_checkpoint, compare_ipopt,
                             progress, ray_address, ray_retries, t0)
    batches = _checked_batches(scenario_set, max_batch, gp_checkpoint)
    result = SetResult(keys=scenario_set.keys(), batches=[])
    bar = tqdm(batches, desc="scenario set", unit="batch",
               disable=not progress or len(batches) == 1)
    for k, (indices, batch) in enumerate(bar):
        folder = _batch_folder(out, k, len(batches))
        try:
            run = _run_batch(batch, folder, gp_checkpoint, compare_ipopt, progress,
                             keep_records=len(batches) == 1)
        except RunInterrupted as stop:              # keep the finished laps of this batch
            result.add(k, indices, stop.result, folder)
            result.wall_time = time.perf_counter() - t0
            raise RunInterrupted(result) from stop
        except TorchDriftError as exc:
            if len(batches) == 1:
                raise
            run = str(exc)
        result.add(k, indices, run, folder)
    result.wall_time = time.perf_counter() - t0
    return result


def _checked_batches(scenario_set, max_batch, gp_checkpoint):
    batches = scenario_set.batches(max_batch)
    if gp_checkpoint is not None and len(batches) > 1:
        raise ConfigError(f"a GP checkpoint (--gp) starts one batch, but this set runs as "
                          f"{len(batches)} batches (they differ in a shared setting, or "
                          "max_batch splits them)")
    return batches


def _ray_task(batch, folder, gp_checkpoint, compare_ipopt):
    """A Ray task: one batch on one torch thread; a data error comes back as a string."""
    import torch

    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    try:
        return _run_batch(batch, folder, gp_checkpoint, compare_ipopt, progress=False,
                          keep_records=False)
    except TorchDriftError as exc:
        return f"{type(exc).__name__}: {exc}"


def _run_with_ray(scenario_set, out, max_batch, gp_checkpoint, compare_ipopt, progress,
                  address, retries, t0) -> SetResult:
    try:
        import ray
    except ImportError as exc:
        raise ConfigError("--ray needs Ray: pip install 'torchdrift[ray]'") from exc
    started = not ray.is_initialized()
    if started:
        ray.init(address=None if address == "local" else address,
                 include_dashboard=False, log_to_driver=False)
    try:
        if max_batch is None:
            cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
            max_batch = max(1, math.ceil(len(scenario_set) / cpus))
        batches = _checked_batches(scenario_set, max_batch, gp_checkpoint)
        task = ray.remote(num_cpus=1, max_retries=retries)(_ray_task)
        pending = {task.remote(batch, _batch_folder(out, k, len(batches)), gp_checkpoint,
                               compare_ipopt): k for k, (_, batch) in enumerate(batches)}
        done: dict[int, RunResult | str] = {}
        bar = tqdm(total=len(scenario_set), desc="scenario set (ray)", unit="scenario",
                   disable=not progress)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            k = pending.pop(ready[0])
            try:
                done[k] = ray.get(ready[0])
            except ray.exceptions.RayError as exc:     # retries used up
                done[k] = f"{type(exc).__name__}: {exc}"
            bar.update(len(batches[k][0]))
        bar.close()
    finally:
        if started:
            ray.shutdown()
    result = SetResult(keys=scenario_set.keys(), batches=[])
    for k, (indices, _) in enumerate(batches):
        result.add(k, indices, done[k], _batch_folder(out, k, len(batches)))
    result.wall_time = time.perf_counter() - t0
    return result
