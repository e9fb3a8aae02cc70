"""`focus-rs train`: FOCUS or plain MOPO on an offline dataset, into a run directory.

The command's config dataclass is `focus_rs.algos.pipeline.TrainConfig` (documented fields);
precedence: preset < ``--config FILE.toml`` < command-line flags. With ``--resume`` the run's own
config.json is the base and flags must agree with it.
"""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path
from typing import Any


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML override file (top-level TrainConfig fields, tables [structure], [world_model], [mopo], [sac])."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--config file {path} not found")
    try:
        with path.open("rb") as handle:
            return tomllib.load(handle)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"--config file {path} is not valid TOML: {exc}") from exc


def config_from_args(args: argparse.Namespace):
    """Resolve the TrainConfig from preset, TOML file and flags (or the run's config.json on --resume)."""
    from focus_rs.algos.pipeline import build_config, config_from_dict

    flags: dict[str, Any] = {}
    for name in ("algo", "dataset", "seed", "preset"):
        if getattr(args, name) is not None:
            flags[name] = getattr(args, name)
    if args.world_model_from is not None:
        flags["world_model_from"] = args.world_model_from
    flags["out"] = args.out
    flags["progress"] = not args.no_progress
    if args.resume:
        saved_path = Path(args.out) / "config.json"
        if not saved_path.is_file():
            raise FileNotFoundError(f"--resume: {saved_path} not found (no run was started in {args.out})")
        base = json.loads(saved_path.read_text())
        if args.config is not None:
            base = _deep_update(base, load_toml(args.config))
        return config_from_dict(_deep_update(base, flags))
    overrides = load_toml(args.config) if args.config is not None else {}
    preset = flags.pop("preset", overrides.pop("preset", "cpu"))
    return build_config(preset, _deep_update(overrides, flags))


def _deep_update(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        out[key] = _deep_update(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def run(args: argparse.Namespace) -> int:
    from focus_rs.algos.pipeline import run_pipeline

    config = config_from_args(args)
    result = run_pipeline(config, resume=args.resume)
    acc = "" if result.mask_accuracy is None else f", mask accuracy {100 * result.mask_accuracy:.1f}%"
    print(
        f"{config.algo} on {config.dataset} (seed {config.seed}{acc}): final return "
        f"{result.final_return_mean:.1f} +- {result.final_return_std:.1f} "
        f"(normalised {result.final_normalized_mean:.1f}) in {result.wall_seconds:.0f} s; run dir {result.run_dir}"
    )
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train FOCUS or MOPO offline (structure -> causal world model -> MOPO)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--algo", choices=("focus", "mopo"), default=None, help="focus (learned mask) or mopo (all-ones mask); default focus")
    parser.add_argument("--dataset", default=None, help="dataset id or path, e.g. focus_rs/car-random-v0")
    parser.add_argument("--seed", type=int, default=None, help="root seed (default 0)")
    parser.add_argument("--out", required=True, help="run directory (config, structure, model, metrics, checkpoints, policy)")
    parser.add_argument("--config", default=None, help="TOML file overriding TrainConfig fields and its [structure]/[world_model]/[mopo]/[sac] tables")
    parser.add_argument("--preset", choices=("cpu", "paper"), default=None, help="cpu: a 2-core machine, well under an hour; paper: the full budget (GPU)")
    parser.add_argument("--world-model-from", default=None, metavar="DIR", help="use the world model of this run directory (same seed, mask and world_model settings) instead of fitting one")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)
