"""Cells: one (method, dataset, seed[, n]) of a spec, its fully resolved settings and their fingerprint.

A cell's *plan* is everything that decides its result: the resolved TrainConfig (preset, spec and
method overrides, the method's mask or structure options), the rollout horizon H and penalty lambda
the pipeline will take from `DATASET_DEFAULTS` for the dataset, the LNCM options, the model-error
datasets. Its sha256 is the cell's ``config_fingerprint``; the same hash with the seed blanked is
the ``settings_fingerprint`` that all seeds of one (method, dataset) row must share. A changed
default (a preset value, a DATASET_DEFAULTS entry, a method's mapping) changes the plan, so the
stored result goes stale.
"""

from __future__ import annotations

import copy
import hashlib
import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from focus_rs.experiments.spec import DatasetRef, ExperimentSpec, SpecError, deep_merge

__all__ = [
    "Cell",
    "DatasetInfo",
    "cell_plan",
    "dataset_info",
    "ensure_datasets",
    "expand_cells",
    "fingerprint",
    "method_structure_options",
    "method_train_overrides",
]

# The mask kinds of `focus_rs.envs.true_mask`; a result scores its mask against each.
MASK_KINDS = ("exact", "effective")
_STANDARD_ID = re.compile(r"^focus_rs/(car|pendulum)-(.+)-v\d+$")


@dataclass(frozen=True)
class DatasetInfo:
    """What a cell needs to know about its dataset before it runs.

    Attributes:
        env_id: the gymnasium id of the dataset's environment.
        kind: the dataset kind from its metadata ("random", "medium", "mixed-25", ...), or None.
    """

    env_id: str
    kind: str | None


@dataclass(frozen=True)
class Cell:
    """One unit of work of an experiment.

    Attributes:
        experiment: the spec's name.
        kind: "policy" (a `train` run) or "structure" (a mask on ``size`` rows).
        method: the method, with "true-mask" expanded to its kind where the kinds differ.
        dataset: the dataset.
        seed: the root seed.
        size: rows of a structure cell (None for policy cells).
    """

    experiment: str
    kind: str
    method: str
    dataset: DatasetRef
    seed: int
    size: int | None = None

    @property
    def cell_id(self) -> str:
        """The file-name-safe id: ``focus__car-random-v0__s100`` (``__n500`` before the seed for structure)."""
        size = "" if self.size is None else f"__n{self.size}"
        return f"{self.method}__{self.dataset.name}{size}__s{self.seed}"


def ensure_datasets(spec: ExperimentSpec, log: Any = print) -> None:
    """Build every spec dataset that has a ``make`` table and does not exist yet; check the others exist."""
    for ref in (*spec.datasets, *spec.model_error_datasets):
        if _dataset_exists(ref.source):
            continue
        if ref.make is None:
            raise SpecError(f"dataset {ref.source!r} not found{_build_hint(ref.source)}")
        from focus_rs import data

        make = ref.make
        log(f"building dataset {ref.source} ({make})")
        # The SAC run behind the medium kinds is cached where `focus-rs dataset make` caches it, so
        # that the mixed-X datasets of one seed share one run and equal the command's datasets.
        ds = data.make_dataset(
            make["env"],
            make["kind"],
            size=int(make.get("size", 100_000)),
            seed=int(make.get("seed", 0)),
            cache_dir=data.datasets_root() / ".focus_rs_cache",
        )
        if _is_file(ref.source):
            Path(ref.source).parent.mkdir(parents=True, exist_ok=True)
        data.save_dataset(ds, ref.source)


def _is_file(source: str) -> bool:
    return Path(source).suffix.lower() in (".npz", ".hdf5", ".h5")


def _dataset_exists(source: str) -> bool:
    if _is_file(source) or Path(source).is_dir():
        return Path(source).exists()
    from focus_rs.data import list_datasets

    return source in list_datasets()


def _build_hint(source: str) -> str:
    match = _STANDARD_ID.match(source)
    if match is None:
        return ""
    env, kind = match.groups()
    return f"; build it with `focus-rs dataset make --env {env} --kind {kind} --seed 0`"


def dataset_info(source: str) -> DatasetInfo:
    """Environment id and kind of a dataset, from the Minari listing when possible (no array load)."""
    from focus_rs.envs import resolve_env_id

    if not _is_file(source) and not Path(source).is_dir():
        from focus_rs.data import list_datasets

        listed = list_datasets().get(source)
        if listed is not None and listed.get("env_id"):
            return DatasetInfo(env_id=resolve_env_id(listed["env_id"]), kind=listed.get("kind"))
    from focus_rs.data import load_dataset

    meta = load_dataset(source).metadata or {}
    if not meta.get("env_id"):
        raise SpecError(f"dataset {source!r} has no env_id in its metadata; the runner needs it for the true mask")
    return DatasetInfo(env_id=resolve_env_id(meta["env_id"]), kind=meta.get("kind"))


def expand_cells(spec: ExperimentSpec, infos: dict[str, DatasetInfo]) -> list[Cell]:
    """All cells of a spec, in spec order (dataset, method, [size], seed)."""
    cells: list[Cell] = []
    for ref in spec.datasets:
        info = infos[ref.source]
        for method, settings in spec.methods.items():
            for expanded in _expand_method(method, info.env_id):
                sizes: tuple[int | None, ...] = (
                    (ref.sizes if ref.sizes is not None else spec.sizes) if spec.kind == "structure" else (None,)
                )
                for size in sizes:
                    for seed in settings.seeds:
                        cells.append(Cell(spec.name, spec.kind, expanded, ref, seed, size))
    return cells


def _expand_method(method: str, env_id: str) -> list[str]:
    if method != "true-mask":
        return [method]
    from focus_rs.envs import true_mask

    # The car's spec mask has one kind; the pendulum's exact and effective masks differ, and
    # both are reference rows (the exact graph, and the graph without weak couplings).
    if np.array_equal(true_mask(env_id, "exact"), true_mask(env_id, "effective")):
        return ["true-mask"]
    return ["true-mask-exact", "true-mask-effective"]


def method_train_overrides(method: str, env_id: str) -> dict[str, Any]:
    """The TrainConfig fields a policy method sets (the pipeline itself is unchanged).

    lncm's mask is learned in the cell and added there; its plan carries the LNCM options instead.
    """
    if method == "focus":
        return {"algo": "focus"}
    if method == "mopo":
        return {"algo": "mopo"}
    if method == "mopo-shared":
        return {"algo": "mopo", "world_model_architecture": "shared"}
    if method == "focus-kci":
        return {"algo": "focus", "structure": {"options": {"test": "fisherz"}}}
    if method == "focus-condition":
        return {"algo": "focus", "structure": {"options": {"rule": "all"}}}
    if method == "lncm":
        return {"algo": "focus"}
    if method.startswith("true-mask"):
        from focus_rs.envs import true_mask

        kind = "exact" if method == "true-mask" else method.removeprefix("true-mask-")
        return {"algo": "focus", "structure": {"mask": true_mask(env_id, kind).astype(int).tolist()}}
    raise ValueError(f"unknown policy method {method!r}")


def method_structure_options(method: str) -> dict[str, Any]:
    """The `discover_structure` options of a structure method (FOCUS and its two ablations)."""
    return {"focus": {}, "focus-kci": {"test": "fisherz"}, "focus-condition": {"rule": "all"}}.get(method, {})


def _base_method(method: str) -> str:
    return "true-mask" if method.startswith("true-mask") else method


def cell_plan(spec: ExperimentSpec, cell: Cell, info: DatasetInfo) -> dict[str, Any]:
    """Everything that decides the cell's result, as plain JSON values (see the module docstring)."""
    settings = spec.methods[cell.method if cell.method in spec.methods else _base_method(cell.method)]
    plan: dict[str, Any] = {
        "experiment_kind": cell.kind,
        "method": cell.method,
        "dataset": cell.dataset.source,
        "dataset_make": cell.dataset.make,
        "env_id": info.env_id,
        "dataset_kind": info.kind,
        "seed": cell.seed,
    }
    if cell.method == "lncm":
        from focus_rs.baselines.lncm import LNCMConfig

        plan["lncm"] = asdict(LNCMConfig(**settings.lncm))
    if cell.kind == "structure":
        plan["size"] = cell.size
        plan["options"] = deep_merge(method_structure_options(cell.method), settings.options)
        return _plain(plan)

    from focus_rs.algos.config import NEUTRAL_VALUES
    from focus_rs.algos.pipeline import build_config, config_json, resolve_rollout_settings

    overrides = deep_merge(
        deep_merge(spec.overrides, settings.overrides), method_train_overrides(cell.method, info.env_id)
    )
    overrides.update({"dataset": cell.dataset.source, "seed": cell.seed, "out": None, "progress": False})
    config = build_config(spec.preset, overrides)
    train = config_json(config)
    # Where a run reports its scalars (TensorBoard, W&B) is not part of what it computes.
    train.pop("logging", None)
    for dotted, neutral in NEUTRAL_VALUES.items():
        section, field = dotted.split(".")
        values = train.get(section)
        if isinstance(values, dict) and field in values and values[field] == neutral:
            del values[field]
    mopo = resolve_rollout_settings(config.mopo, info.env_id, info.kind)
    plan["train"] = train
    # resolve_rollout_settings fills both (None only ever means "not resolved yet").
    plan["rollout_horizon"] = int(cast(int, mopo.rollout_horizon))
    plan["penalty_coef"] = float(cast(float, mopo.penalty_coef))
    plan["model_error_datasets"] = [ref.source for ref in spec.model_error_datasets]
    plan["model_error_rows"] = spec.model_error_rows if spec.model_error_datasets else None
    return _plain(plan)


def _plain(value: Any) -> Any:
    return json.loads(json.dumps(value, sort_keys=True))


def fingerprint(plan: dict[str, Any], with_seed: bool = True) -> str:
    """sha256 (hex) of a plan; ``with_seed=False`` blanks the seed (the settings shared by all seeds)."""
    value = copy.deepcopy(plan)
    if not with_seed:
        value["seed"] = None
        if isinstance(value.get("train"), dict):
            value["train"]["seed"] = None
    return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()
