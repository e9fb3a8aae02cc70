"""The experiment runner: plan every cell, skip the fresh ones, run the rest on local worker
processes or on Ray, each finished cell's result file written as soon as it finishes.

Local workers are spawned processes (no fork of a parent holding torch or rayon threads), one
cell per process, with BLAS/OpenMP pinned to one thread (the pipeline pins torch to its
``torch_threads``, 1 by default) and the KCI core's rayon pool to the worker's share of the
cores; a worker dies with the runner (Linux), so a kill -9 of the runner stops its cells, which
then resume from their last epoch checkpoint on the next run.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from focus_rs.experiments.cells import (
    Cell,
    DatasetInfo,
    cell_plan,
    dataset_info,
    ensure_datasets,
    expand_cells,
    fingerprint,
)
from focus_rs.experiments.code_hash import scope_for
from focus_rs.experiments.results import code_version, result_status
from focus_rs.experiments.spec import ExperimentSpec
from focus_rs.experiments.worker import CellTask, execute_cell

__all__ = ["BACKENDS", "CellPlanned", "RunSummary", "plan_cells", "run_experiment", "worker_environment"]

BACKENDS = ("local", "ray")
DEFAULT_RESULTS = Path("results")
DEFAULT_RUNS = Path("runs") / "experiments"


@dataclass(frozen=True)
class CellPlanned:
    """A cell with its task and the state of its result file.

    Attributes:
        cell: the cell.
        task: what a worker runs.
        status: "missing", "fresh" or "stale".
        why: the reason for the status.
    """

    cell: Cell
    task: CellTask
    status: str
    why: str


@dataclass
class RunSummary:
    """What a `run_experiment` call did.

    Attributes:
        planned: every cell of the spec with its status before the run.
        ran: cell ids that finished in this call.
        skipped: cell ids left alone (fresh, or missing under ``only_stale``).
        failed: cell id -> error message.
    """

    planned: list[CellPlanned]
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)


def plan_cells(
    spec: ExperimentSpec,
    results_dir: str | Path | None = None,
    runs_dir: str | Path | None = None,
    log: Callable[[str], Any] = print,
) -> list[CellPlanned]:
    """Every cell of ``spec`` with its task and status; builds datasets that have a ``make`` table."""
    results_root = Path(results_dir) if results_dir is not None else DEFAULT_RESULTS
    runs_root = Path(runs_dir) if runs_dir is not None else DEFAULT_RUNS
    ensure_datasets(spec, log)
    infos: dict[str, DatasetInfo] = {ref.source: dataset_info(ref.source) for ref in spec.datasets}
    planned = []
    for cell in expand_cells(spec, infos):
        plan = cell_plan(spec, cell, infos[cell.dataset.source])
        config_fp = fingerprint(plan)
        result_path = results_root / spec.name / f"{cell.cell_id}.json"
        task = CellTask(
            experiment=spec.name,
            cell_id=cell.cell_id,
            dataset_name=cell.dataset.name,
            plan=plan,
            config_fingerprint=config_fp,
            settings_fingerprint=fingerprint(plan, with_seed=False),
            code=code_version(scope_for(cell.kind, cell.method)),
            run_dir=str((runs_root / spec.name / cell.cell_id).absolute()),
            result_path=str(result_path.absolute()),
        )
        status, why = result_status(result_path, config_fp)
        planned.append(CellPlanned(cell, task, status, why))
    return planned


def worker_environment(workers: int) -> dict[str, str]:
    """Thread settings of a worker: BLAS/OpenMP one thread, rayon the worker's share of the cores."""
    share = max(1, (os.cpu_count() or 1) // max(1, workers))
    env = {name: "1" for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")}
    env["RAYON_NUM_THREADS"] = str(share)
    return env


@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """Set environment variables for the processes started inside (spawned workers inherit them
    at start, before numpy or torch is imported); the old values come back afterwards."""
    old = {key: os.environ.get(key) for key in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in old.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _init_local_worker() -> None:
    # Die with the runner: a kill -9 of the runner must not leave cells running unobserved.
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the runner's to handle


def run_experiment(
    spec: ExperimentSpec,
    *,
    workers: int = 1,
    backend: str = "local",
    address: str | None = None,
    only_stale: bool = False,
    results_dir: str | Path | None = None,
    runs_dir: str | Path | None = None,
    log: Callable[[str], Any] = print,
) -> RunSummary:
    """Run the spec's missing and stale cells (only the stale ones with ``only_stale``).

    Args:
        spec: the experiment.
        workers: cells run at once (local processes; on Ray the cluster decides, one CPU a cell).
        backend: "local" or "ray".
        address: the Ray cluster's address (None: connect to an already initialised Ray, or start
            a local one).
        only_stale: rerun only cells whose result is stale, leave missing ones.
        results_dir: the results root (default ``results``); files go to ``<root>/<name>/``.
        runs_dir: the run directories' root (default ``runs/experiments``).
        log: where progress lines go.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    if address is not None and backend != "ray":
        raise ValueError("address applies to the ray backend only (--backend ray)")
    planned = plan_cells(spec, results_dir, runs_dir, log)
    summary = RunSummary(planned=planned)
    wanted = {"stale"} if only_stale else {"stale", "missing"}
    todo = []
    for item in planned:
        if item.status in wanted:
            todo.append(item)
        else:
            summary.skipped.append(item.cell.cell_id)
    counts = {s: sum(p.status == s for p in planned) for s in ("fresh", "stale", "missing")}
    log(
        f"{spec.name}: {len(planned)} cells ({counts['fresh']} fresh, {counts['stale']} stale, "
        f"{counts['missing']} missing); running {len(todo)} on {backend}"
        + (f" with {workers} worker(s)" if backend == "local" else "")
    )
    for item in todo:
        if item.status == "stale":
            log(f"  {item.cell.cell_id}: stale ({item.why})")
    if not todo:
        return summary
    start = time.perf_counter()
    runner = _run_local if backend == "local" else _run_ray
    for cell_id, outcome in runner([p.task for p in todo], workers, address):
        if isinstance(outcome, BaseException):
            summary.failed[cell_id] = f"{type(outcome).__name__}: {outcome}"
            log(f"  {cell_id}: FAILED: {summary.failed[cell_id]}")
            continue
        summary.ran.append(cell_id)
        final = outcome.get("final")
        score = "" if final is None else f", final normalised {final['normalized_mean']:.1f}"
        accuracy = outcome.get("mask_accuracy", {}).get("exact")
        acc = "" if accuracy is None else f", mask accuracy {100 * accuracy:.1f}%"
        log(
            f"  {cell_id}: done in {outcome['seconds']:.0f} s{score}{acc} "
            f"[{len(summary.ran) + len(summary.failed)}/{len(todo)}, {time.perf_counter() - start:.0f} s]"
        )
    return summary


def _run_local(tasks: list[CellTask], workers: int, address: str | None) -> Iterator[tuple[str, Any]]:
    context = multiprocessing.get_context("spawn")
    with _environment(worker_environment(workers)):
        pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=min(workers, len(tasks)),
            mp_context=context,
            initializer=_init_local_worker,
            # A fresh process per cell: a cell's result cannot depend on what ran before it.
            max_tasks_per_child=1,
        )
        futures = {pool.submit(execute_cell, task): task.cell_id for task in tasks}
    try:
        for future in concurrent.futures.as_completed(futures):
            error = future.exception()
            yield futures[future], error if error is not None else future.result()
    except KeyboardInterrupt:
        # Running cells are killed and resume from their checkpoints on the next run.
        for process in list(getattr(pool, "_processes", {}).values()):
            with contextlib.suppress(OSError):
                process.kill()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _run_ray(tasks: list[CellTask], workers: int, address: str | None) -> Iterator[tuple[str, Any]]:
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("the ray backend needs Ray: pip install 'focus-rs[distributed]'") from exc
    from focus_rs.experiments.results import write_result

    if not ray.is_initialized():
        ray.init(address=address) if address is not None else ray.init(num_cpus=workers)
    # One CPU a cell, a fresh worker process per cell (max_calls=1), threads pinned as locally.
    remote = ray.remote(num_cpus=1, max_calls=1)(execute_cell).options(runtime_env={"env_vars": worker_environment(1)})
    pending = {}
    for task in tasks:
        ray_task = CellTask(**{**task.__dict__, "write": False})
        pending[remote.remote(ray_task)] = task
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            task = pending.pop(ref)
            try:
                result = ray.get(ref)
            except ray.exceptions.RayError as exc:  # a failed cell is reported; the others go on
                yield task.cell_id, exc
                continue
            write_result(result, task.result_path)
            yield task.cell_id, result
