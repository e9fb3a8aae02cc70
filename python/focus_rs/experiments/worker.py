"""Running one cell (in a worker process or a Ray task): the pipeline or the structure step, then
the result dict.

A policy cell is one `run_pipeline` call in its run directory, resumed (``resume=True``) when the
directory holds the same cell's interrupted run, so a killed cell loses at most its current epoch.
A run directory left by other settings or other code is moved aside, never reused.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from focus_rs.experiments.results import RESULT_FORMAT, write_result

__all__ = ["CellBusyError", "CellTask", "execute_cell"]

MARKER = "experiment_cell.json"


class CellBusyError(RuntimeError):
    """Another process holds the cell's run directory."""


@dataclass(frozen=True)
class CellTask:
    """A cell ready to run, as plain picklable values.

    Attributes:
        experiment: the spec's name.
        cell_id: the cell's id.
        dataset_name: the dataset's short name (tables, cell ids).
        plan: the cell's plan (`focus_rs.experiments.cells.cell_plan`).
        config_fingerprint, settings_fingerprint: the plan's hashes.
        code: the code version the parent computed for the cell's scope (`code_version(scope)`).
        run_dir: the cell's run directory (outside git).
        result_path: where the result file goes.
        write: whether this process writes the result file (local workers do; on Ray the driver
            writes what the task returns, so that results land in the driver's checkout).
    """

    experiment: str
    cell_id: str
    dataset_name: str
    plan: dict[str, Any]
    config_fingerprint: str
    settings_fingerprint: str
    code: dict[str, Any]
    run_dir: str
    result_path: str
    write: bool = True


def execute_cell(task: CellTask) -> dict[str, Any]:
    """Run (or resume) one cell and return its result dict (also written when ``task.write``)."""
    start = time.perf_counter()
    run_dir = Path(task.run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    with _cell_lock(run_dir):
        _prepare_run_dir(run_dir, task)
        if task.plan["experiment_kind"] == "structure":
            body = _structure_cell(task.plan)
        else:
            body = _policy_cell(task.plan, run_dir)
    result = {
        "format": RESULT_FORMAT,
        "experiment": task.experiment,
        "cell": task.cell_id,
        "kind": task.plan["experiment_kind"],
        "method": task.plan["method"],
        "dataset": task.dataset_name,
        "dataset_source": task.plan["dataset"],
        "env_id": task.plan["env_id"],
        "dataset_kind": task.plan["dataset_kind"],
        "seed": task.plan["seed"],
        "config_fingerprint": task.config_fingerprint,
        "settings_fingerprint": task.settings_fingerprint,
        "code_version": task.code,
        **body,
        "seconds": body.pop("seconds", time.perf_counter() - start),
        "host": socket.gethostname(),
        "worker_pid": os.getpid(),
        "finished_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "run_dir": str(run_dir),
    }
    result = json.loads(json.dumps(result, default=_json_default))
    if task.write:
        write_result(result, task.result_path)
    return result


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    raise TypeError(f"cannot write {type(value).__name__} to a result file")


@contextlib.contextmanager
def _cell_lock(run_dir: Path) -> Iterator[None]:
    """The run directory's exclusive lock (the one the pipeline takes too, re-entrant within a
    process), so an orphaned worker of a killed runner and a new runner never write one run
    directory at once (released by the kernel on exit)."""
    from focus_rs.utils.locking import LockedError, exclusive_lock

    try:
        with exclusive_lock(run_dir, "run directory"):
            yield
    except LockedError as exc:
        raise CellBusyError(str(exc)) from None


def _prepare_run_dir(run_dir: Path, task: CellTask) -> None:
    """Keep a run directory of this very cell (to resume it); move any other aside."""
    marker = {
        "cell": task.cell_id,
        "config_fingerprint": task.config_fingerprint,
        "source_hash": task.code["source_hash"],
    }
    if run_dir.exists():
        try:
            existing = json.loads((run_dir / MARKER).read_text())
        except (OSError, json.JSONDecodeError):
            existing = None
        if existing != marker:
            stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%S")
            aside = run_dir.with_name(f"{run_dir.name}.stale-{stamp}")
            os.replace(run_dir, aside)
            print(f"{task.cell_id}: {run_dir} held another run (other settings or code); moved to {aside}", flush=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    from focus_rs.utils.checkpoint import atomic_write_bytes

    atomic_write_bytes(json.dumps(marker, indent=1).encode(), run_dir / MARKER)


def _accuracies(mask: np.ndarray, env_id: str) -> dict[str, float | None]:
    from focus_rs.envs import true_mask
    from focus_rs.structure import structure_accuracy

    out: dict[str, float | None] = {}
    for kind in ("exact", "effective"):
        try:
            truth = np.asarray(true_mask(env_id, kind), dtype=bool)
        except (ValueError, KeyError, OSError):
            out[kind] = None
            continue
        out[kind] = None if truth.shape != mask.shape else float(structure_accuracy(mask, truth))
    return out


def _lncm_mask(plan: dict[str, Any], arrays: dict[str, np.ndarray], max_samples: int) -> np.ndarray:
    """LNCM on the rows FOCUS's stage 1 would use (the same seeded subset of the dataset)."""
    from focus_rs.baselines.lncm import LNCMConfig, learn_structure_lncm
    from focus_rs.utils.seeding import derive_seed

    seed = int(plan["seed"])
    n = arrays["observations"].shape[0]
    rng = np.random.Generator(np.random.PCG64(derive_seed(seed, "structure")))
    rows = rng.choice(n, size=min(max_samples, n), replace=False)
    learned = learn_structure_lncm(
        arrays["observations"][rows].astype(np.float64),
        arrays["actions"][rows].astype(np.float64),
        arrays["next_observations"][rows].astype(np.float64),
        config=LNCMConfig(**plan["lncm"]),
        seed=derive_seed(seed, "lncm"),
    )
    return np.asarray(learned.mask, dtype=bool)


def _policy_cell(plan: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    from focus_rs.algos.pipeline import config_from_dict, run_pipeline, training_arrays
    from focus_rs.data import load_dataset
    from focus_rs.utils.checkpoint import atomic_write_bytes

    train = json.loads(json.dumps(plan["train"]))
    train["out"] = str(run_dir)
    train["progress"] = False
    dataset = load_dataset(plan["dataset"])
    lncm_seconds = 0.0
    if plan["method"] == "lncm":
        saved = run_dir / "lncm_mask.json"
        if saved.is_file():
            mask = np.asarray(json.loads(saved.read_text())["mask"], dtype=bool)
        else:
            lncm_start = time.perf_counter()
            mask = _lncm_mask(plan, training_arrays(dataset), int(train["structure"]["max_samples"]))
            lncm_seconds = time.perf_counter() - lncm_start
            atomic_write_bytes(json.dumps({"mask": mask.astype(int).tolist()}).encode(), saved)
        train["structure"]["mask"] = mask.astype(int).tolist()
    config = config_from_dict(train)
    # config.json is the pipeline's first file: its presence means a run of this cell was started.
    resume = (run_dir / "config.json").is_file()
    outcome = run_pipeline(config, dataset_obj=dataset, resume=resume)
    mask = np.asarray(outcome.mask, dtype=bool)
    final = {
        "return_mean": outcome.final_return_mean,
        "return_std": outcome.final_return_std,
        "normalized_mean": outcome.final_normalized_mean,
        "normalized_std": outcome.final_normalized_std,
    }
    curve = [
        {
            "epoch": int(row["epoch"]),
            "steps": int(row["steps"]),
            "return_mean": float(row["eval_return_mean"]),
            "return_std": float(row["eval_return_std"]),
            "normalized_mean": float(row["eval_normalized_mean"]),
            "normalized_std": float(row["eval_normalized_std"]),
        }
        for row in outcome.metrics
    ]
    references = json.loads((run_dir / "result.json").read_text())
    body: dict[str, Any] = {
        "final": final,
        "curve": curve,
        "mask": mask.astype(int).tolist(),
        "mask_edges": int(mask.sum()),
        "mask_accuracy": _accuracies(mask, plan["env_id"]),
        "rollout_horizon": plan["rollout_horizon"],
        "penalty_coef": plan["penalty_coef"],
        "references": [references["random_return"], references["expert_return"]],
        "resumed": resume,
        # The pipeline hashed the data at the run's start (a resume checks it is unchanged).
        "dataset_sha256": json.loads((run_dir / "resolved.json").read_text())["dataset_sha256"],
    }
    if plan.get("model_error_datasets"):
        body["model_error"] = _model_errors(run_dir, plan["model_error_datasets"], int(plan["model_error_rows"]))
    # The pipeline's own clock spans its resumptions; LNCM runs outside it.
    body["seconds"] = outcome.wall_seconds + lncm_seconds
    return body


def _model_errors(run_dir: Path, sources: list[str], rows: int) -> dict[str, dict[str, float]]:
    """The trained world model's errors on other datasets (states outside its training data): the
    mean-prediction next-state MSE summed over dimensions, the reward MSE and the mean MOPO penalty,
    on the same seeded rows for every cell."""
    from focus_rs.algos.pipeline import training_arrays, world_model_dir
    from focus_rs.data import load_dataset
    from focus_rs.world_models import EnsembleDynamics

    model = EnsembleDynamics.load(world_model_dir(run_dir))
    out = {}
    for source in sources:
        arrays = training_arrays(load_dataset(source))
        n = arrays["observations"].shape[0]
        pick = np.random.Generator(np.random.PCG64(0)).choice(n, min(rows, n), replace=False)
        obs, act, nxt, rew = (arrays[k][pick] for k in ("observations", "actions", "next_observations", "rewards"))
        pred = model.predict(obs, act)
        out[source] = {
            "rows": len(pick),
            "next_state_mse": float(((np.asarray(pred.next_obs_mean) - nxt) ** 2).mean(axis=0).sum()),
            "reward_mse": float(((np.asarray(pred.reward_mean) - rew) ** 2).mean()),
            "mean_penalty": float(np.mean(np.asarray(pred.penalty))),
        }
    return out


def _structure_cell(plan: dict[str, Any]) -> dict[str, Any]:
    """Table 1: the mask of one method on ``size`` seeded rows of the dataset, scored against the truth."""
    from focus_rs.algos.pipeline import training_arrays
    from focus_rs.algos.run_dir import dataset_content_hash
    from focus_rs.data import load_dataset
    from focus_rs.utils.seeding import derive_seed

    seed, size = int(plan["seed"]), int(plan["size"])
    dataset = load_dataset(plan["dataset"])
    arrays = training_arrays(dataset)
    n = arrays["observations"].shape[0]
    if size > n:
        raise ValueError(f"structure cell wants {size} rows; dataset {plan['dataset']!r} has {n} usable transitions")
    rows = np.random.Generator(np.random.PCG64(derive_seed(seed, "rows", size))).choice(n, size=size, replace=False)
    states, actions, next_states = (
        arrays[k][rows].astype(np.float64) for k in ("observations", "actions", "next_observations")
    )
    start = time.perf_counter()
    body: dict[str, Any] = {"size": size, "dataset_sha256": dataset_content_hash(dataset)}
    if plan["method"] == "lncm":
        from focus_rs.baselines.lncm import LNCMConfig, learn_structure_lncm

        options = dict(plan["lncm"])
        options["max_samples"] = max(int(options.get("max_samples", size)), size)
        learned = learn_structure_lncm(
            states, actions, next_states, config=LNCMConfig(**options), seed=derive_seed(seed, "lncm")
        )
        mask = np.asarray(learned.mask, dtype=bool)
        body["edge_probability"] = np.round(learned.edge_probability, 6).tolist()
    else:
        from focus_rs.structure import discover_structure

        options = {"max_samples": size, "seed": derive_seed(seed, "structure"), **plan["options"]}
        structure = discover_structure(states, actions, next_states, **options)
        mask = np.asarray(structure.mask, dtype=bool)
        body["pvalues"] = np.asarray(structure.pvalues, dtype=float).tolist()
        body["threshold"] = float(structure.threshold)
    body.update(
        {
            "mask": mask.astype(int).tolist(),
            "mask_edges": int(mask.sum()),
            "mask_accuracy": _accuracies(mask, plan["env_id"]),
            "seconds": time.perf_counter() - start,
        }
    )
    return body
