"""`focus-rs experiment verify`: show that the running code reproduces stored results, then link
the two code hashes so that those results stay fresh.

A code edit that cannot change a number (a refactor, a renamed variable) still changes the code
hash and stales every result of its scope. `verify_experiment` reruns a few of the stale cells
under the running code, policy cells for their first E epochs only (nothing in a run depends on
its total epoch count: the epoch loop, the evaluation seeds and the SAC updates are the same for
the first E epochs of a 5-epoch and of a 30-epoch run), and compares bit for bit with the stored
result: the mask, the p-values (structure cells; and policy cells whose stored run directory still
holds its ``structure.json``), and every field of the first E per-epoch evaluations. Only when
every rerun cell matches, the pair (stored hash, running hash) is written to the experiment
folder's ``equivalences.json`` with the cells, the epochs, the date and the host; `result_status`
and `report` then treat the two hashes as the same code.
"""

from __future__ import annotations

import copy
import datetime
import json
import shutil
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from focus_rs.experiments.cells import fingerprint
from focus_rs.experiments.results import (
    EQUIVALENCES,
    code_identity,
    libraries_difference,
    read_equivalences,
    read_result,
    recorded_hash,
    result_scope,
)
from focus_rs.experiments.runner import DEFAULT_RESULTS, DEFAULT_RUNS, CellPlanned, _run_local, plan_cells
from focus_rs.experiments.spec import ExperimentSpec
from focus_rs.experiments.worker import CellTask

__all__ = ["CURVE_FIELDS", "VerifyGroup", "compare_results", "dataset_difference", "verify_experiment"]

#: The per-epoch evaluation fields compared bit for bit.
CURVE_FIELDS = ("epoch", "steps", "return_mean", "return_std", "normalized_mean", "normalized_std")


@dataclass
class VerifyGroup:
    """Stale results of one scope made by one code hash, and what their rerun showed.

    Attributes:
        scope: the code scope (`focus_rs.experiments.code_hash.SCOPES`).
        stored_hash: the code hash the results were made by (today's scheme).
        current_hash: the running code's hash.
        cells: the stale cell ids of this group.
        rerun: the cell ids rerun.
        differences: cell id -> what differed (empty when the rerun matched).
        linked: whether the pair was written to the equivalences file.
    """

    scope: str
    stored_hash: str
    current_hash: str
    cells: list[str] = field(default_factory=list)
    rerun: list[str] = field(default_factory=list)
    differences: dict[str, list[str]] = field(default_factory=dict)
    linked: bool = False


def _choose(items: list[CellPlanned], count: int) -> list[CellPlanned]:
    """``count`` cells spread over the group's methods and datasets: the first cell of every
    (method, dataset) in spec order, then the second of each, and so on."""
    by_row: dict[tuple[str, str], list[CellPlanned]] = {}
    for item in items:
        by_row.setdefault((item.cell.method, item.cell.dataset.name), []).append(item)
    chosen: list[CellPlanned] = []
    depth = 0
    while len(chosen) < count and any(len(row) > depth for row in by_row.values()):
        for row in by_row.values():
            if len(row) > depth and len(chosen) < count:
                chosen.append(row[depth])
        depth += 1
    return chosen


def _stored_pvalues(result: dict[str, Any]) -> Any:
    """A result's p-values: its own (structure cells) or its run directory's structure file."""
    if "pvalues" in result:
        return result["pvalues"]
    run_dir = result.get("run_dir")
    path = Path(run_dir) / "structure.json" if run_dir else None
    if path is not None and path.is_file():
        try:
            return json.loads(path.read_text()).get("pvalues")
        except (OSError, json.JSONDecodeError):
            return None
    return None


def compare_results(stored: dict[str, Any], rerun: dict[str, Any], epochs: int | None) -> list[str]:
    """What differs between a stored result and its rerun (empty: they agree bit for bit).

    Compared: the mask; the p-values and threshold where the stored result has them (the rerun's
    own or its run directory's); LNCM's edge probabilities; for policy cells the first ``epochs``
    evaluations, every field of `CURVE_FIELDS`.
    """
    differences = []
    if stored.get("mask") != rerun.get("mask"):
        differences.append("mask")
    for key in ("threshold", "edge_probability"):
        if key in stored and stored[key] != rerun.get(key):
            differences.append(key)
    stored_p = _stored_pvalues(stored)
    if stored_p is not None and stored_p != _stored_pvalues(rerun):
        differences.append("pvalues")
    if stored.get("kind", "policy") == "policy":
        assert epochs is not None
        old, new = stored.get("curve", [])[:epochs], rerun.get("curve", [])[:epochs]
        if len(old) < epochs or len(new) < epochs:
            differences.append(f"curve: {len(old)} stored and {len(new)} rerun evaluations, {epochs} wanted")
        for a, b in zip(old, new, strict=False):  # a length mismatch is reported above
            for key in CURVE_FIELDS:
                if a.get(key) != b.get(key):
                    differences.append(f"curve epoch {a.get('epoch')}: {key} {a.get(key)!r} != {b.get(key)!r}")
    return differences


def dataset_difference(stored: dict[str, Any], rerun: Any) -> str:
    """Why a rerun may not see the stored run's data: the two content hashes when they differ, that
    the stored result records none, or "" when they agree (or the rerun failed). A dataset made by
    a trained agent (medium, medium-replay) is remade bit for bit only with the same libraries."""
    if not isinstance(rerun, dict) or "dataset_sha256" not in rerun:
        return ""
    before, now = stored.get("dataset_sha256"), rerun["dataset_sha256"]
    if before is None:
        return "the stored result records no dataset hash (a remade dataset changes every result)"
    return "" if before == now else f"content sha256 {before[:12]}... then, {now[:12]}... now"


def _shortened(task: CellTask, epochs: int, runs_root: Path) -> CellTask:
    """The cell's task with its policy run cut to ``epochs`` epochs, in a scratch run directory."""
    plan = copy.deepcopy(task.plan)
    if plan["experiment_kind"] == "policy":
        plan["train"]["mopo"]["epochs"] = epochs
        plan["model_error_datasets"] = []  # measured after the last epoch only: not part of the check
    run_dir = runs_root / "verify" / task.experiment / task.cell_id
    return CellTask(
        **{
            **task.__dict__,
            "plan": plan,
            "config_fingerprint": fingerprint(plan),
            "settings_fingerprint": fingerprint(plan, with_seed=False),
            "run_dir": str(run_dir.absolute()),
            "result_path": str((run_dir / "verify_result.json").absolute()),
            "write": False,
        }
    )


def _write_link(folder: Path, link: dict[str, Any]) -> None:
    from focus_rs.utils.checkpoint import atomic_write_bytes

    links = [*read_equivalences(folder), link]
    text = json.dumps({"format": 1, "links": links}, indent=1, sort_keys=True) + "\n"
    atomic_write_bytes(text.encode(), folder / EQUIVALENCES)


def verify_experiment(
    spec: ExperimentSpec,
    *,
    cells: int = 2,
    epochs: int = 2,
    workers: int = 1,
    results_dir: str | Path | None = None,
    runs_dir: str | Path | None = None,
    log: Callable[[str], Any] = print,
) -> list[VerifyGroup]:
    """Rerun ``cells`` stale cells of each (scope, stored code hash) group under the running code
    (policy cells for their first ``epochs`` epochs) and link the hashes of every group whose
    reruns all match (see the module docstring).

    Only results whose settings are the cell's current ones take part: a settings change is not a
    code change, and no rerun under other settings can vouch for it.
    """
    for name, value, least in (("cells", cells, 1), ("epochs", epochs, 1), ("workers", workers, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"{name} must be an int >= {least}, got {value!r}")
    results_root = Path(results_dir) if results_dir is not None else DEFAULT_RESULTS
    runs_root = Path(runs_dir) if runs_dir is not None else DEFAULT_RUNS
    folder = results_root / spec.name
    groups: dict[tuple[str, str, str], tuple[VerifyGroup, list[CellPlanned]]] = {}
    stored_results: dict[str, dict[str, Any]] = {}
    for item in plan_cells(spec, results_root, runs_root, log):
        path = Path(item.task.result_path)
        if item.status != "stale" or not path.is_file():
            continue
        try:
            result = read_result(path)
        except ValueError as exc:
            log(f"  {item.cell.cell_id}: not verifiable ({exc})")
            continue
        if result["config_fingerprint"] != item.task.config_fingerprint:
            continue
        stored, how = recorded_hash(result)
        current = item.task.code["source_hash"]
        if stored is None:
            log(f"  {item.cell.cell_id}: not verifiable ({how})")
            continue
        if code_identity(stored, folder) == code_identity(current, folder):
            continue
        key = (result_scope(result), stored, current)
        group, members = groups.setdefault(key, (VerifyGroup(*key), []))
        group.cells.append(item.cell.cell_id)
        members.append(item)
        stored_results[item.cell.cell_id] = result
    if not groups:
        log(f"{spec.name}: no stale result of current settings to verify")
        return []

    tasks: dict[str, CellTask] = {}
    for group, members in groups.values():
        for item in _choose(members, cells):
            group.rerun.append(item.cell.cell_id)
            length = len(stored_results[item.cell.cell_id].get("curve", []))
            task = _shortened(item.task, min(epochs, length) if length else epochs, runs_root)
            shutil.rmtree(task.run_dir, ignore_errors=True)  # a verification always starts afresh
            tasks[item.cell.cell_id] = task
        log(
            f"{spec.name}: {group.scope} results of code {group.stored_hash[:12]} ({len(group.cells)} cells): "
            f"rerunning {', '.join(group.rerun)} under code {group.current_hash[:12]}"
        )
    reruns: dict[str, Any] = dict(_run_local(list(tasks.values()), workers, None))
    for group, _ in groups.values():
        for cell_id in group.rerun:
            rerun = reruns[cell_id]
            if isinstance(rerun, BaseException):
                group.differences[cell_id] = [f"the rerun failed: {type(rerun).__name__}: {rerun}"]
                continue
            plan = tasks[cell_id].plan
            shortened = plan["train"]["mopo"]["epochs"] if plan["experiment_kind"] == "policy" else None
            found = compare_results(stored_results[cell_id], rerun, shortened)
            if found:
                group.differences[cell_id] = found
        if group.differences:
            for cell_id, found in group.differences.items():
                log(f"  {cell_id}: DIFFERS: {'; '.join(found[:5])}" + (" ..." if len(found) > 5 else ""))
            log(f"  not linked: code {group.current_hash[:12]} does not reproduce {group.stored_hash[:12]}")
            first = stored_results[group.rerun[0]]
            data = dataset_difference(first, reruns[group.rerun[0]])
            if data:
                log(f"  the dataset differs from the stored run's: {data}")
            libraries = libraries_difference(first["code_version"], tasks[group.rerun[0]].code)
            if libraries:
                log(f"  the libraries differ from the stored run's: {libraries}")
            continue
        current_code = next(iter(tasks[c].code for c in group.rerun))
        _write_link(
            folder,
            {
                "scope": group.scope,
                "hashes": [group.stored_hash, group.current_hash],
                "cells": group.rerun,
                "epochs": epochs,
                "compared": ["mask", "pvalues where stored", *(f"curve.{k}" for k in CURVE_FIELDS)],
                "git_commit": current_code.get("git_commit"),
                "git_dirty": current_code.get("git_dirty"),
                "libraries": current_code.get("libraries"),
                "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                "host": socket.gethostname(),
            },
        )
        group.linked = True
        log(f"  linked: {group.stored_hash[:12]} = {group.current_hash[:12]} ({len(group.cells)} results fresh again)")
    return list(group for group, _ in groups.values())
