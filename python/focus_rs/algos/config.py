"""Configuration of `focus-rs train` / `focus_rs.train`: the dataclasses, presets and per-dataset defaults.

One generic `from_dict` builds any config dataclass from nested plain values (TOML, JSON,
keyword overrides), checking every value against the field's annotation and refusing unknown keys
with the close matches, so a wrong type (``epochs = "3"``) or a misspelt key fails at load,
naming the field, before any long work. One `merge_dicts` layers presets, files and flags.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import importlib
import json
import types
import typing
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

import tomllib

from focus_rs.algos.mopo import MOPOConfig
from focus_rs.utils.io import json_default, read_json
from focus_rs.utils.logs import LoggingSettings
from focus_rs.world_models.ensemble import WorldModelConfig

ALGOS = ("focus", "mopo")
PRESETS = ("cpu", "paper", "smoke")

# Rollout horizon H and penalty lambda per (env, dataset kind); the env entry is the fallback for
# the env's other kinds (the mixed-X datasets), _FALLBACK_DEFAULTS (MOPO's common H = 5,
# lambda = 1) for other envs. Chosen with the `cpu` preset, 3 seeds x FOCUS and MOPO per cell, on
# the mean normalised return of the last 5 evaluations (README "Rollout horizon and penalty").
# Pendulum medium-replay takes lambda = 1: at lambda = 5 the penalty, about 0.4 x 5 a step,
# outweighs the reward of 1 for staying up, and the policy learns to fall at once.
DATASET_DEFAULTS: dict[tuple[str, str | None], dict[str, float]] = {
    ("focus_rs/CarDriving-v0", "random"): {"rollout_horizon": 5, "penalty_coef": 1.0},
    ("focus_rs/CarDriving-v0", "medium"): {"rollout_horizon": 5, "penalty_coef": 1.0},
    ("focus_rs/CarDriving-v0", "medium-replay"): {"rollout_horizon": 5, "penalty_coef": 1.0},
    ("focus_rs/CarDriving-v0", None): {"rollout_horizon": 5, "penalty_coef": 1.0},
    ("InvertedPendulum-v5", "random"): {"rollout_horizon": 5, "penalty_coef": 5.0},
    ("InvertedPendulum-v5", "medium"): {"rollout_horizon": 5, "penalty_coef": 5.0},
    ("InvertedPendulum-v5", "medium-replay"): {"rollout_horizon": 5, "penalty_coef": 1.0},
    ("InvertedPendulum-v5", None): {"rollout_horizon": 5, "penalty_coef": 5.0},
}
_FALLBACK_DEFAULTS = {"rollout_horizon": 5, "penalty_coef": 1.0}


class ConfigError(ValueError):
    """A configuration value of the wrong type, out of range, or an unknown key; the message names the field."""


@dataclass
class StructureSettings:
    """Stage 1 settings.

    Attributes:
        mask: a given mask instead of discovery: a path to a JSON file (a list of lists, or an
            object with a "mask" key) or a nested list, shape (n_s + n_a, n_s); None = discover.
        max_samples: transitions (random subset) the KCI sweep runs on; KCI costs O(N^3).
        options: keyword arguments passed to `focus_rs.discover_structure` (rule, threshold, ...).
    """

    mask: str | list[list[int]] | None = None
    max_samples: int = 2000
    options: dict[str, Any] = field(default_factory=dict)


@dataclass
class TrainConfig:
    """Everything `focus-rs train` / `focus_rs.train` needs (one dataclass for the command).

    Attributes:
        algo: "focus" (learned mask) or "mopo" (all-ones mask).
        dataset: a dataset id (e.g. "focus_rs/car-random-v0") or a path (see focus_rs.data).
        env: the gymnasium env the policy is evaluated in and whose termination rule the model
            rollouts use (a shipped name such as "car", a MuJoCo id such as "Hopper-v5", or any
            id with a known rule); None = the env the dataset's metadata names. Needed for a
            dataset that names no env; must agree with the one it names.
        seed: root seed of every random stream of the run.
        out: run directory (None = no files, for quick experiments and tests).
        preset: "cpu" (a 2-core machine, well under an hour), "paper" (full budget, GPU) or
            "smoke" (about a minute end to end: checks an install, learns little).
        device: torch device for the world model and SAC.
        torch_threads: `torch.set_num_threads` during the run (restored afterwards). Pinned, not
            "all cores", so that a seed gives the same run on any machine (torch's CPU kernels sum
            in a thread-dependent order) and 2-core machines are not oversubscribed.
        world_model_architecture: "per_output" (the causal architecture; MOPO uses the
            all-ones mask) or "shared" (the classic single network; MOPO only).
        world_model_from: a trained world model to use instead of fitting one: a run directory
            (its ``world_model/``) or a directory saved by `EnsembleDynamics.save`. Its settings
            must equal ``world_model``, its mask this run's mask, and it must have been trained
            with this run's seed, so the run is the one that fitting afresh would give (the fit is
            deterministic); a sweep over MOPO settings (H, lambda) then shares one model per seed.
            None = fit the model (stage 2a).
        progress: show progress bars.
        structure: stage 1 settings.
        world_model: the ensemble's settings.
        mopo: the policy-learning settings.
        sac: the SAC agent's settings (focus_rs.policies.SACConfig fields; only those given).
        logging: where the epoch scalars go besides metrics.csv (TensorBoard, Weights & Biases).
    """

    algo: Literal["focus", "mopo"] = "focus"
    dataset: str = "focus_rs/car-random-v0"
    env: str | None = None
    seed: int = 0
    out: str | None = None
    preset: Literal["cpu", "paper", "smoke"] = "cpu"
    device: str = "cpu"
    torch_threads: int = 1
    world_model_architecture: Literal["per_output", "shared"] = "per_output"
    world_model_from: str | None = None
    progress: bool = True
    structure: StructureSettings = field(default_factory=StructureSettings)
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    mopo: MOPOConfig = field(default_factory=MOPOConfig)
    sac: dict[str, Any] = field(default_factory=dict, metadata={"schema": "focus_rs.policies.sac:SACConfig"})
    logging: LoggingSettings = field(default_factory=LoggingSettings)

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ConfigError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        if self.preset not in PRESETS:
            raise ConfigError(f"preset must be one of {PRESETS}, got {self.preset!r}")
        if self.world_model_architecture not in ("per_output", "shared"):
            raise ConfigError(
                f"world_model_architecture must be 'per_output' or 'shared', got {self.world_model_architecture!r}"
            )
        if self.algo == "focus" and self.world_model_architecture == "shared":
            raise ConfigError(
                "algo 'focus' needs world_model_architecture 'per_output' (a shared network cannot apply a mask)"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative int, got {self.seed!r}")
        if isinstance(self.torch_threads, bool) or not isinstance(self.torch_threads, int) or self.torch_threads < 1:
            raise ConfigError(f"torch_threads must be a positive int, got {self.torch_threads!r}")
        # Checked here, before any fit: with one elite the disagreement penalty is zero everywhere.
        if self.mopo.penalty_kind == "max_pairwise_diff" and self.world_model.num_elites < 2:
            raise ConfigError(
                "mopo.penalty_kind 'max_pairwise_diff' needs world_model.num_elites >= 2 (one elite never "
                f"disagrees with itself), got {self.world_model.num_elites}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def preset_values(preset: str) -> dict[str, Any]:
    """The nested overrides a preset applies on top of the dataclass defaults."""
    if preset == "paper":
        # The defaults are the paper / MOPO budget: 7x200x4 ensembles, 1000 epochs x 1000 steps.
        # Structure: 2000 rows for every full preset: with the calibrated (gp) test car random's
        # mask is 0.981 accurate at 1000 rows, 0.995 at 2000 (5 seeds), and the 2000-row car sweep
        # takes about 12 s on 2 cores.
        return {"preset": "paper", "structure": {"max_samples": 2000}}
    if preset == "cpu":
        return {
            "preset": "cpu",
            "structure": {"max_samples": 2000},
            # Bounded in optimiser steps, never in time (a wall-clock cap would make the model depend
            # on machine load) nor in epochs (an epoch of car medium-replay's 5000 transitions is 16
            # steps, of a 100k dataset 387). 11,600 steps stop a 100k dataset after epoch 30.
            "world_model": {"per_output_hidden_dim": 48, "max_gradient_steps": 11_600},
            "mopo": {"epochs": 30, "steps_per_epoch": 1000, "rollout_batch_size": 5000},
        }
    if preset == "smoke":
        # Every stage once, on a budget that checks an install in about a minute on 2 cores; the
        # policy learns little.
        return {
            "preset": "smoke",
            "structure": {"max_samples": 300},
            "world_model": {"per_output_hidden_dim": 16, "hidden_dims": [32, 32, 32, 32], "max_epochs": 3},
            "mopo": {
                "epochs": 2,
                "steps_per_epoch": 200,
                "rollout_freq": 100,
                "rollout_batch_size": 500,
                "eval_episodes": 2,
            },
            "sac": {"hidden_sizes": [64, 64]},
        }
    raise ConfigError(f"preset must be one of {PRESETS}, got {preset!r}")


# ---------------------------------------------------------------------------------------------
# one merge, one generic from_dict
def merge_dicts(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """`extra` layered on `base`: nested dicts merged key by key, anything else replaced."""
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_dicts(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def unknown_keys_message(section: str, unknown: list[str], known: list[str]) -> str:
    """'unknown <section> option(s) [...] (did you mean ...?); expected some of [...]'."""
    hints = []
    for key in unknown:
        close = difflib.get_close_matches(key, known, n=3)
        if close:
            hints.append(f"{key!r}: did you mean {' or '.join(repr(c) for c in close)}?")
    hint = f" ({'; '.join(hints)})" if hints else ""
    return f"unknown {section} option(s) {unknown}{hint}; expected some of {sorted(known)}"


def schema_class(spec: str) -> type:
    """The dataclass a ``schema`` field metadata names (``module:Class``)."""
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)


def _type_name(hint: Any) -> str:
    if hint is type(None):
        return "None"
    origin = typing.get_origin(hint)
    if origin is Literal:
        return f"one of {typing.get_args(hint)}"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(hint))
    if origin in (list, tuple):
        args = typing.get_args(hint)
        return f"a list of ({_type_name(args[0])})" if args else "a list"
    if origin is dict:
        return "a table/dict"
    if dataclasses.is_dataclass(hint):
        return "a table/dict"
    return {int: "an int", float: "a number", str: "a string", bool: "true or false"}.get(hint, str(hint))


def _matches(value: Any, hint: Any) -> bool:
    if hint is Any:
        return True
    if hint is type(None):
        return value is None
    origin = typing.get_origin(hint)
    if origin is Literal:
        return any(value == a and type(value) is type(a) for a in typing.get_args(hint))
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, a) for a in typing.get_args(hint))
    if origin in (list, tuple, typing.get_origin(typing.Sequence[int])):
        if not isinstance(value, (list, tuple)):
            return False
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        return not args or all(_matches(v, args[0]) for v in value)
    if origin is dict:
        return isinstance(value, dict)
    if dataclasses.is_dataclass(hint):
        return isinstance(value, dict) or isinstance(value, typing.cast(type, hint))
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(hint, type):
        return isinstance(value, hint)
    return True


def check_values(cls: type, values: dict[str, Any], where: str) -> None:
    """Refuse unknown keys (with close matches) and values whose type does not fit the annotation."""
    hints = typing.get_type_hints(cls)
    known = [f.name for f in fields(cls)]
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(unknown_keys_message(where, unknown, known))
    for name, value in values.items():
        hint = hints[name]
        label = name if where == "train" else f"{where}.{name}"
        if not _matches(value, hint):
            raise ConfigError(f"{label} must be {_type_name(hint)}, got {value!r} ({type(value).__name__})")


def from_dict(cls: type, values: dict[str, Any] | Any, where: str) -> Any:
    """Build the config dataclass `cls` from nested plain values, type-checked; `where` names it in errors."""
    if dataclasses.is_dataclass(values) and isinstance(values, cls):
        return values
    if not isinstance(values, dict):
        raise ConfigError(f"{where} must be a table/dict, got {type(values).__name__}")
    check_values(cls, values, where)
    hints = typing.get_type_hints(cls)
    kwargs = dict(values)
    for f in fields(cls):
        if f.name not in kwargs:
            continue
        label = f.name if where == "train" else f"{where}.{f.name}"
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint) and isinstance(kwargs[f.name], dict):
            kwargs[f.name] = from_dict(typing.cast(type, hint), kwargs[f.name], label)
        elif "schema" in f.metadata:
            # A section stored as a plain dict of only the given fields, checked against its dataclass.
            section = kwargs[f.name]
            if dataclasses.is_dataclass(section):
                section = asdict(section)  # type: ignore[arg-type]
            check_values(schema_class(f.metadata["schema"]), section, label)
            kwargs[f.name] = dict(section)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def config_from_dict(values: dict[str, Any]) -> TrainConfig:
    """Build a TrainConfig from a nested dict (JSON / TOML / kwargs), naming unknown keys and wrong types."""
    config: TrainConfig = from_dict(TrainConfig, values, "train")
    return config


def build_config(preset: str = "cpu", overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Preset values, then nested ``overrides`` (a TOML file's tables, CLI flags) on top."""
    return config_from_dict(merge_dicts(preset_values(preset), overrides or {}))


def load_config_file(path: str | Path) -> dict[str, Any]:
    """A config file's values: TOML (top-level TrainConfig fields and tables) or a run's config.json."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--config file {path} not found")
    if path.suffix == ".json":
        values = read_json(path, "--config file")
        if not isinstance(values, dict):
            raise ConfigError(f"--config file {path} holds a {type(values).__name__}, expected an object")
        return values
    try:
        with path.open("rb") as handle:
            return tomllib.load(handle)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"--config file {path} is not valid TOML: {exc}") from None


def resolve_rollout_settings(mopo: MOPOConfig, env_id: str, kind: str | None) -> MOPOConfig:
    """Fill H and lambda left as None from DATASET_DEFAULTS for (env, kind)."""
    defaults = DATASET_DEFAULTS.get((env_id, kind)) or DATASET_DEFAULTS.get((env_id, None)) or _FALLBACK_DEFAULTS
    resolved = copy.deepcopy(mopo)
    if resolved.rollout_horizon is None:
        resolved.rollout_horizon = int(defaults["rollout_horizon"])
    if resolved.penalty_coef is None:
        resolved.penalty_coef = float(defaults["penalty_coef"])
    return resolved


def config_json(config: TrainConfig) -> dict[str, Any]:
    """The config as plain JSON values (tuples become lists), as config.json stores it."""
    result: dict[str, Any] = json.loads(json.dumps(config.to_dict(), default=json_default))
    return result


# Fields that may differ between a run and its resumption (where it reports to is not what it computes).
RESUME_FREE = ("progress", "out", "logging")


#: Options added after runs were stored, each with the value that computes exactly what the code
#: computed before the option existed (dotted names). A saved config that lacks one held that value,
#: so a resume accepts it; experiment fingerprints leave the option out while it has that value.
NEUTRAL_VALUES: dict[str, Any] = {
    "mopo.penalty_scale": "raw",
    "mopo.penalty_kind": "max_aleatoric",
    "world_model.holdout_split": "random",
}


def config_differences(saved: dict[str, Any], wanted: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted names of the fields that differ (nested sections field by field), resume-free ones aside;
    a field missing from ``saved`` counts as its `NEUTRAL_VALUES` value where it has one."""
    differing: list[str] = []
    for key in sorted(set(saved) | set(wanted)):
        if not prefix and key in RESUME_FREE:
            continue
        a, b = saved.get(key, NEUTRAL_VALUES.get(f"{prefix}{key}")), wanted.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            differing += config_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            differing.append(f"{prefix}{key}")
    return differing


def describe_differences(saved: dict[str, Any], wanted: dict[str, Any]) -> str:
    """'mopo.epochs = 4 in the run, 5 requested; ...' for the fields that differ."""

    def lookup(values: dict[str, Any], dotted: str) -> Any:
        for part in dotted.split("."):
            values = values.get(part) if isinstance(values, dict) else None  # type: ignore[assignment]
        return values

    return "; ".join(
        f"{name} = {lookup(saved, name)!r} in the run, {lookup(wanted, name)!r} requested"
        for name in config_differences(saved, wanted)
    )
