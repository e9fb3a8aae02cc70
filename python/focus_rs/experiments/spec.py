"""Experiment specs: a TOML file naming methods x datasets x seeds, validated before any work.

A spec (see ``experiments/*.toml``)::

    name = "table2"                 # results/<name>/, runs/experiments/<name>/
    kind = "policy"                 # "policy": one `train` run per cell; "structure": Table 1 cells
    preset = "cpu"                  # the TrainConfig preset ("cpu" or "paper"; policy kind)
    datasets = ["focus_rs/car-random-v0", {path = "runs/x.npz", make = {env = "car", kind = "random", size = 1000}}]
    methods = ["focus", "mopo"]
    seeds = [100, 101, 102]
    sizes = [250, 500]              # structure kind only: rows n per cell
    # a dataset table may give its own sizes (structure kind), e.g. a smaller dataset's row count:
    # datasets = [{id = "focus_rs/car-medium-replay-v0", sizes = [3000]}]
    model_error_datasets = []       # policy kind only: score each world model's next-state error here

    [overrides]                     # TrainConfig overrides for every cell (tables [overrides.mopo], ...)
    [method.lncm]                   # per method: seeds, overrides, lncm (LNCMConfig fields), options
    seeds = [100, 101, 102]

Every error is a `SpecError` naming the file and the field (``method.lncm.seeds[2]``).
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import tomllib

__all__ = [
    "POLICY_METHODS",
    "STRUCTURE_METHODS",
    "DatasetRef",
    "ExperimentSpec",
    "MethodSettings",
    "SpecError",
    "load_spec",
    "parse_spec",
]

#: Methods of a policy experiment (Table 2, generalisation). "true-mask" expands per environment:
#: one cell on the car (its two mask kinds are equal), "true-mask-exact" and "true-mask-effective"
#: on the pendulum.
POLICY_METHODS = (
    "focus",
    "mopo",
    "mopo-shared",
    "focus-kci",
    "focus-condition",
    "lncm",
    "true-mask",
    "true-mask-exact",
    "true-mask-effective",
)
#: Methods of a structure experiment (Table 1): the mask alone, scored against the true mask.
STRUCTURE_METHODS = ("focus", "focus-kci", "focus-condition", "lncm")
KINDS = ("policy", "structure")
PRESETS = ("cpu", "paper")

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_TOP_KEYS = {
    "name",
    "kind",
    "description",
    "preset",
    "datasets",
    "methods",
    "seeds",
    "sizes",
    "overrides",
    "method",
    "model_error_datasets",
    "model_error_rows",
}
_METHOD_KEYS = {"seeds", "overrides", "lncm", "options"}
_DATASET_KEYS = {"id", "path", "make", "name", "sizes"}
_MAKE_KEYS = {"env", "kind", "size", "seed"}
# Fields the method (algo, architecture, mask) or the runner (dataset, seed, out, progress) sets.
_RESERVED_OVERRIDES = ("algo", "dataset", "seed", "out", "progress", "world_model_architecture", "world_model_from")


class SpecError(ValueError):
    """An experiment spec is invalid; the message names the file and the field."""


@dataclass(frozen=True)
class DatasetRef:
    """One dataset of a spec.

    Attributes:
        source: what `focus_rs.data.load_dataset` is given (a Minari id or a file path).
        name: the short name used in cell ids and tables (``car-random-v0``, a file's stem).
        make: `focus_rs.data.make_dataset` arguments (env, kind, size, seed) to build ``source``
            when it does not exist yet; None = it must exist.
        sizes: rows per structure cell on this dataset, in place of the spec's ``sizes`` (a
            dataset smaller than the spec's largest n); None = the spec's.
    """

    source: str
    name: str
    make: dict[str, Any] | None = None
    sizes: tuple[int, ...] | None = None


@dataclass(frozen=True)
class MethodSettings:
    """Per-method settings of a spec.

    Attributes:
        seeds: the method's seeds (the spec's ``seeds`` unless the method gives its own).
        overrides: TrainConfig overrides on top of the spec's (policy kind).
        lncm: `focus_rs.baselines.LNCMConfig` fields (method "lncm").
        options: `focus_rs.discover_structure` options on top of the method's own (structure kind).
    """

    seeds: tuple[int, ...]
    overrides: dict[str, Any] = field(default_factory=dict)
    lncm: dict[str, Any] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ExperimentSpec:
    """A validated experiment spec (see the module docstring for the TOML layout).

    Attributes:
        name: the experiment's name (results/<name>/).
        kind: "policy" or "structure".
        description: free text.
        preset: the TrainConfig preset of every policy cell.
        datasets: the datasets, in spec order.
        methods: method name -> its settings, in spec order.
        sizes: rows per structure cell (structure kind; a dataset's own ``sizes`` replace them).
        overrides: TrainConfig overrides for every cell (policy kind).
        model_error_datasets: datasets on which each trained world model's next-state error is
            scored after training (policy kind; the generalisation figure's model error).
        model_error_rows: rows drawn from each of them (seeded, the same rows for every cell).
        path: the file the spec was read from (None for a dict).
    """

    name: str
    kind: str
    description: str
    preset: str
    datasets: tuple[DatasetRef, ...]
    methods: dict[str, MethodSettings]
    sizes: tuple[int, ...]
    overrides: dict[str, Any]
    model_error_datasets: tuple[DatasetRef, ...]
    model_error_rows: int
    path: str | None = None


def load_spec(path: str | Path) -> ExperimentSpec:
    """Read and validate a spec file; `SpecError` names the file and the field on any problem."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"experiment spec {path} not found")
    try:
        with path.open("rb") as handle:
            values = tomllib.load(handle)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: not valid TOML: {exc}") from exc
    return parse_spec(values, where=str(path))


def parse_spec(values: dict[str, Any], where: str = "<spec>") -> ExperimentSpec:
    """Validate a spec given as a dict (a parsed TOML file)."""

    def fail(field_name: str, problem: str) -> SpecError:
        return SpecError(f"{where}: {field_name}: {problem}")

    if not isinstance(values, dict):
        raise SpecError(f"{where}: a spec must be a table, got {type(values).__name__}")
    unknown = sorted(set(values) - _TOP_KEYS)
    if unknown:
        raise fail(unknown[0], f"unknown field; expected some of {sorted(_TOP_KEYS)}")
    name = values.get("name")
    if not isinstance(name, str) or not _NAME.match(name):
        raise fail("name", f"must be a non-empty name of letters, digits, '_', '-', '.', got {name!r}")
    kind = values.get("kind", "policy")
    if kind not in KINDS:
        raise fail("kind", f"must be one of {KINDS}, got {kind!r}")
    description = values.get("description", "")
    if not isinstance(description, str):
        raise fail("description", f"must be a string, got {type(description).__name__}")
    preset = values.get("preset", "cpu")
    if preset not in PRESETS:
        raise fail("preset", f"must be one of {PRESETS}, got {preset!r}")

    datasets = _datasets(values.get("datasets"), "datasets", fail, required=True)
    names = [d.name for d in datasets]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise fail("datasets", f"two datasets share the short name {duplicates[0]!r} (cell ids would collide)")

    allowed = POLICY_METHODS if kind == "policy" else STRUCTURE_METHODS
    methods_list = values.get("methods")
    if not isinstance(methods_list, list) or not methods_list:
        raise fail("methods", f"must be a non-empty list of method names from {allowed}")
    for i, method in enumerate(methods_list):
        if method not in allowed:
            raise fail(f"methods[{i}]", f"unknown {kind} method {method!r}; expected one of {allowed}")
    if len(set(methods_list)) != len(methods_list):
        raise fail("methods", "lists a method twice")

    seeds = _seeds(values.get("seeds"), "seeds", fail) if "seeds" in values else None
    per_method = values.get("method", {})
    if not isinstance(per_method, dict):
        raise fail("method", "must be a table of per-method tables ([method.NAME])")
    for method in per_method:
        if method not in methods_list:
            raise fail(f"method.{method}", f"settings for a method not in methods {methods_list}")

    overrides = values.get("overrides", {})
    if not isinstance(overrides, dict):
        raise fail("overrides", "must be a table of TrainConfig overrides")
    if kind == "structure" and overrides:
        raise fail("overrides", "a structure experiment trains no policy; use [method.NAME] options or lncm")
    _check_reserved(overrides, "overrides", fail)

    methods: dict[str, MethodSettings] = {}
    for method in methods_list:
        settings = per_method.get(method, {})
        prefix = f"method.{method}"
        if not isinstance(settings, dict):
            raise fail(prefix, "must be a table")
        bad = sorted(set(settings) - _METHOD_KEYS)
        if bad:
            raise fail(f"{prefix}.{bad[0]}", f"unknown field; expected some of {sorted(_METHOD_KEYS)}")
        method_seeds = _seeds(settings["seeds"], f"{prefix}.seeds", fail) if "seeds" in settings else seeds
        if method_seeds is None:
            raise fail(f"{prefix}.seeds", "no seeds: give the spec's seeds or the method's own")
        for key in ("overrides", "lncm", "options"):
            if not isinstance(settings.get(key, {}), dict):
                raise fail(f"{prefix}.{key}", "must be a table")
        if "lncm" in settings and method != "lncm":
            raise fail(f"{prefix}.lncm", "LNCM options apply to method 'lncm' only")
        if "options" in settings and kind != "structure":
            raise fail(
                f"{prefix}.options", "discover_structure options of a policy cell go in overrides.structure.options"
            )
        if kind == "structure" and settings.get("overrides"):
            raise fail(f"{prefix}.overrides", "a structure experiment trains no policy")
        _check_reserved(settings.get("overrides", {}), f"{prefix}.overrides", fail)
        methods[method] = MethodSettings(
            seeds=method_seeds,
            overrides=copy.deepcopy(settings.get("overrides", {})),
            lncm=copy.deepcopy(settings.get("lncm", {})),
            options=copy.deepcopy(settings.get("options", {})),
        )
        if settings.get("lncm"):
            _check_lncm(settings["lncm"], f"{prefix}.lncm", fail)
        if kind == "policy":
            _check_train_overrides(preset, overrides, methods[method].overrides, prefix, fail)

    sizes: tuple[int, ...] = ()
    if kind == "structure":
        # The spec's sizes may be left out only when every dataset gives its own.
        if "sizes" in values or any(ref.sizes is None for ref in datasets):
            sizes = _sizes(values.get("sizes"), "sizes", fail)
    else:
        if "sizes" in values:
            raise fail("sizes", "applies to structure experiments only (kind = 'structure')")
        for i, ref in enumerate(datasets):
            if ref.sizes is not None:
                raise fail(f"datasets[{i}].sizes", "applies to structure experiments only (kind = 'structure')")

    model_error = _datasets(values.get("model_error_datasets", []), "model_error_datasets", fail, required=False)
    if model_error and kind != "policy":
        raise fail("model_error_datasets", "applies to policy experiments only")
    for i, ref in enumerate(model_error):
        if ref.sizes is not None:
            raise fail(f"model_error_datasets[{i}].sizes", "applies to structure experiments' datasets only")
    rows = values.get("model_error_rows", 4000)
    if isinstance(rows, bool) or not isinstance(rows, int) or rows < 1:
        raise fail("model_error_rows", f"must be a positive int, got {rows!r}")

    return ExperimentSpec(
        name=name,
        kind=kind,
        description=description,
        preset=preset,
        datasets=datasets,
        methods=methods,
        sizes=sizes,
        overrides=copy.deepcopy(overrides),
        model_error_datasets=model_error,
        model_error_rows=rows,
        path=None if where == "<spec>" else where,
    )


def deep_merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``extra`` on top, tables merged key by key (a copy; neither is changed)."""
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def dataset_short_name(source: str) -> str:
    """``focus_rs/car-random-v0`` -> ``car-random-v0``; a file path -> its stem."""
    text = str(source).rstrip("/")
    if Path(text).suffix.lower() in (".npz", ".hdf5", ".h5"):
        return Path(text).stem
    return text.split("/")[-1]


def _datasets(raw: Any, field_name: str, fail: Any, required: bool) -> tuple[DatasetRef, ...]:
    if raw is None and not required:
        return ()
    if not isinstance(raw, list) or (required and not raw):
        raise fail(field_name, "must be a non-empty list of dataset ids / paths or {path, make} tables")
    out = []
    for i, entry in enumerate(raw):
        where = f"{field_name}[{i}]"
        if isinstance(entry, str) and entry:
            out.append(DatasetRef(source=entry, name=dataset_short_name(entry)))
            continue
        if not isinstance(entry, dict):
            raise fail(where, f"must be a dataset id, a path or a table, got {entry!r}")
        bad = sorted(set(entry) - _DATASET_KEYS)
        if bad:
            raise fail(f"{where}.{bad[0]}", f"unknown field; expected some of {sorted(_DATASET_KEYS)}")
        source = entry.get("path", entry.get("id"))
        if not isinstance(source, str) or not source:
            raise fail(where, "needs 'id' (a Minari id) or 'path' (a .npz / .hdf5 file)")
        make = entry.get("make")
        if make is not None:
            if not isinstance(make, dict):
                raise fail(f"{where}.make", "must be a table of make_dataset arguments")
            bad = sorted(set(make) - _MAKE_KEYS)
            if bad:
                raise fail(f"{where}.make.{bad[0]}", f"unknown field; expected some of {sorted(_MAKE_KEYS)}")
            if not isinstance(make.get("env"), str) or not isinstance(make.get("kind"), str):
                raise fail(f"{where}.make", "needs env and kind (strings)")
            for key in ("size", "seed"):
                if key in make and (isinstance(make[key], bool) or not isinstance(make[key], int) or make[key] < 0):
                    raise fail(f"{where}.make.{key}", f"must be a non-negative int, got {make[key]!r}")
        name = entry.get("name", dataset_short_name(source))
        if not isinstance(name, str) or not _NAME.match(name):
            raise fail(f"{where}.name", f"must be a name of letters, digits, '_', '-', '.', got {name!r}")
        sizes = _sizes(entry["sizes"], f"{where}.sizes", fail) if "sizes" in entry else None
        out.append(DatasetRef(source=source, name=name, make=None if make is None else dict(make), sizes=sizes))
    return tuple(out)


def _sizes(raw: Any, field_name: str, fail: Any) -> tuple[int, ...]:
    if not isinstance(raw, list) or not raw:
        raise fail(field_name, "a structure experiment needs a non-empty list of row counts n")
    for i, n in enumerate(raw):
        if isinstance(n, bool) or not isinstance(n, int) or n < 10:
            raise fail(f"{field_name}[{i}]", f"must be an int >= 10, got {n!r}")
    if len(set(raw)) != len(raw):
        raise fail(field_name, "lists a size twice")
    return tuple(raw)


def _seeds(raw: Any, field_name: str, fail: Any) -> tuple[int, ...]:
    if not isinstance(raw, list) or not raw:
        raise fail(field_name, f"must be a non-empty list of non-negative ints, got {raw!r}")
    for i, seed in enumerate(raw):
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise fail(f"{field_name}[{i}]", f"must be a non-negative int, got {seed!r}")
    if len(set(raw)) != len(raw):
        raise fail(field_name, "lists a seed twice")
    return tuple(raw)


def _check_reserved(overrides: dict[str, Any], field_name: str, fail: Any) -> None:
    for key in _RESERVED_OVERRIDES:
        if key in overrides:
            raise fail(f"{field_name}.{key}", "is set by the method and the runner, not by overrides")
    structure = overrides.get("structure", {})
    if isinstance(structure, dict) and "mask" in structure:
        raise fail(f"{field_name}.structure.mask", "a given mask is a method (lncm, true-mask), not an override")


def _check_train_overrides(preset: str, shared: dict[str, Any], own: dict[str, Any], prefix: str, fail: Any) -> None:
    """Build the TrainConfig once so that an unknown or invalid option fails now, named."""
    from focus_rs.algos.pipeline import build_config

    try:
        build_config(preset, deep_merge(shared, own))
    except (TypeError, ValueError) as exc:
        raise fail(f"{prefix}.overrides" if own else "overrides", str(exc)) from None


def _check_lncm(values: dict[str, Any], field_name: str, fail: Any) -> None:
    from focus_rs.baselines.lncm import LNCMConfig

    names = {f.name for f in fields(LNCMConfig)}
    bad = sorted(set(values) - names)
    if bad:
        raise fail(f"{field_name}.{bad[0]}", f"unknown LNCM option; expected some of {sorted(names)}")
    try:
        LNCMConfig(**values)
    except (TypeError, ValueError) as exc:
        raise fail(field_name, str(exc)) from None
