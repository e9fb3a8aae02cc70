"""`focus-rs train`: FOCUS or plain MOPO on an offline dataset, into a run directory.

Every TrainConfig field is a flag (``--seed 3``, ``--mopo.epochs 5``, ``--world-model.max-epochs 10``,
``--sac.hidden-sizes 64 64``); precedence: preset < ``--config FILE`` (TOML, or a run's
config.json) < flags. With ``--resume`` the run's own config.json is the base and flags must agree
with it. ``structure.options`` (discover_structure's keyword arguments) is set in a TOML file.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tyro

from focus_rs.cli import GeneratedCommand, UsageError, schema_sections_to_dicts, with_schema_sections


@functools.cache
def cli_class() -> type:
    """The flags' dataclass: TrainConfig plus --config and --resume, `sac` typed as SACConfig."""
    from focus_rs.algos.config import TrainConfig

    @dataclass(kw_only=True)
    class TrainCommandConfig(TrainConfig):
        """Train FOCUS or MOPO offline (structure -> causal world model -> MOPO) into the run directory --out.

        Settings: the preset, then --config FILE (TOML tables [structure], [world_model], [mopo], [sac],
        or a run's config.json), then these flags. With --resume the run's config.json is the base.

        Attributes:
            config: a TOML file of TrainConfig fields and tables, or a run's config.json.
            resume: continue the run in --out from its last checkpoint (flags must agree with the run).
        """

        config: str | None = None
        resume: bool = False
        # The values under the flags, for the schema sections (see cli.schema_sections_to_dicts); no flag.
        base_values: tyro.conf.Suppress[dict[str, Any]] = dataclasses.field(default_factory=dict)

    return with_schema_sections(TrainCommandConfig, "TrainCommandConfig")


def _base_values(argv: list[str]) -> tuple[dict[str, Any], argparse.Namespace]:
    """The nested values under the flags: preset + config file, or the run's config.json on --resume."""
    from focus_rs.algos.config import load_config_file, merge_dicts, preset_values
    from focus_rs.utils.io import read_json

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default=None)
    pre.add_argument("--config", default=None)
    pre.add_argument("--resume", action="store_true")
    pre.add_argument("--out", default=None)
    known, _ = pre.parse_known_args(argv)
    if known.resume:
        if known.out is None:
            raise UsageError("--resume needs --out DIR (the run directory to continue)")
        saved = Path(known.out) / "config.json"
        if not saved.is_file():
            raise UsageError(
                f"--resume: {saved} not found (no run was started in {known.out}); drop --resume to start one"
            )
        base = read_json(saved, "the run's config")
        if known.config is not None:
            base = merge_dicts(base, load_config_file(known.config))
        return base, known
    values = load_config_file(known.config) if known.config is not None else {}
    preset = known.preset or values.pop("preset", "cpu")
    return merge_dicts(preset_values(preset), values), known


def defaults(argv: list[str]) -> Any:
    """The default instance tyro parses the flags onto (type-checked here, before any work)."""
    from focus_rs.algos.config import TrainConfig, config_from_dict, preset_values
    from focus_rs.utils.logs import WANDB_MISSING, wandb_available

    cls = cli_class()
    # Said here, in one line, rather than by tyro while it builds the logging section.
    if "--logging.wandb" in argv and not wandb_available():
        raise UsageError(WANDB_MISSING)
    if any(a in ("-h", "--help") for a in argv):
        values: dict[str, Any] = preset_values("cpu")
        known = argparse.Namespace(config=None, resume=False)
    else:
        values, known = _base_values(argv)
    base = config_from_dict(values)
    schemas = {f.name: f.type for f in dataclasses.fields(cls)}
    kwargs = {f.name: getattr(base, f.name) for f in dataclasses.fields(TrainConfig)}
    for f in dataclasses.fields(TrainConfig):
        if "schema" in f.metadata:
            schema: Any = schemas[f.name]
            kwargs[f.name] = schema(**getattr(base, f.name))
    return cls(**kwargs, config=known.config, resume=known.resume, base_values=base.to_dict())


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    return value


def to_train_config(parsed: Any) -> tuple[Any, bool]:
    """The TrainConfig and resume flag of a parsed command line."""
    from focus_rs.algos.config import TrainConfig, config_from_dict

    values = schema_sections_to_dicts(TrainConfig, parsed, parsed.base_values)
    values = {k: _plain(v) for k, v in values.items()}
    config = config_from_dict(values)
    if config.out is None:
        raise UsageError("pass --out DIR (the run directory: config, structure, model, metrics, checkpoints, policy)")
    return config, bool(parsed.resume)


def config_from_argv(argv: list[str]) -> tuple[Any, bool]:
    """The TrainConfig (and resume flag) that `focus-rs train ARGV` would run."""
    from focus_rs.cli import parse_generated

    return to_train_config(parse_generated(COMMAND, argv))


def execute(parsed: Any) -> int:
    from focus_rs.algos.pipeline import run_pipeline

    config, resume = to_train_config(parsed)
    result = run_pipeline(config, resume=resume)
    acc = "" if result.mask_accuracy is None else f", mask accuracy {100 * result.mask_accuracy:.1f}%"
    print(
        f"{config.algo} on {config.dataset} (seed {config.seed}{acc}): final return "
        f"{result.final_return_mean:.1f} +- {result.final_return_std:.1f} "
        f"(normalised {result.final_normalized_mean:.1f}) in {result.wall_seconds:.0f} s; run dir {result.run_dir}"
    )
    return 0


COMMAND = GeneratedCommand(
    name="train",
    help="train FOCUS or MOPO offline (structure -> causal world model -> MOPO)",
    configs=cli_class,
    execute=execute,
    defaults=defaults,
    description=__doc__,
)
