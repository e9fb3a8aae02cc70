"""`focus-rs dataset make | list | info | plot`: build, list, inspect and plot offline datasets."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from focus_rs.cli import GeneratedCommand
from focus_rs.utils.logs import get_logger

_log = get_logger("focus_rs.dataset")


@dataclass
class DatasetCommandConfig:
    """What `execute` runs: one of the four actions with its settings (the command's flags come from
    DatasetMakeConfig, DatasetInfoConfig, DatasetPlotConfig; this record is their union).

    action: "make", "list", "info" or "plot".
    env: (make) "car", "pendulum" or a registered Gymnasium id.
    kind: (make) "random", "medium", "medium-replay" or "mixed-X".
    size: (make) transitions (medium-replay: the replay buffer's length instead).
    seed: (make) root seed.
    dataset_id: (make) Minari id to write; None: `focus_rs/<env>-<kind>-v0`.
    npz, hdf5: (make) also write these D4RL-style files (None: skip).
    overwrite: (make) replace an existing Minari dataset of the same id.
    cache_dir: (make) where the medium SAC run is cached; None: `<datasets root>/.focus_rs_cache`.
    sac_max_steps: (make) step budget of that SAC run.
    target: (info, plot) Minari id, Minari dataset folder, or `.npz` / `.hdf5` file.
    out: (plot) image path.
    progress: show progress bars.
    """

    action: str = "list"
    env: str = "car"
    kind: str = "random"
    size: int = 100_000
    seed: int = 0
    dataset_id: str | None = None
    npz: str | None = None
    hdf5: str | None = None
    overwrite: bool = False
    cache_dir: str | None = None
    sac_max_steps: int = 100_000
    target: str | None = None
    out: str = "density.png"
    progress: bool = True


@dataclass
class DatasetMakeConfig:
    """Build a dataset and store it as a local Minari dataset.

    Attributes:
        env: "car", "pendulum" or a registered Gymnasium id.
        kind: "random", "medium", "medium-replay" or "mixed-X".
        size: transitions (medium-replay: the replay buffer's length instead).
        seed: root seed.
        dataset_id: Minari id to write; None: focus_rs/<env>-<kind>-v0.
        npz: also write this .npz file.
        hdf5: also write this .hdf5 file.
        overwrite: replace an existing dataset of the same id (and the --npz / --hdf5 files).
        cache_dir: cache of the medium SAC run; None: <datasets root>/.focus_rs_cache.
        sac_max_steps: SAC step budget for medium kinds.
        progress: show progress bars.
    """

    env: str = "car"
    kind: str = "random"
    size: int = 100_000
    seed: int = 0
    dataset_id: Annotated[str | None, tyro.conf.arg(name="id")] = None
    npz: str | None = None
    hdf5: str | None = None
    overwrite: bool = False
    cache_dir: str | None = None
    sac_max_steps: int = 100_000
    progress: bool = True


@dataclass
class DatasetListConfig:
    """List local Minari datasets."""


@dataclass
class DatasetInfoConfig:
    """Metadata and statistics of a dataset.

    Attributes:
        target: a Minari id, a Minari dataset folder, or a .npz / .hdf5 file.
    """

    target: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="ID_OR_PATH")]


@dataclass
class DatasetPlotConfig:
    """Data-density heat map (car: positions; pendulum: cart vs pole angle).

    Attributes:
        target: a Minari id, a Minari dataset folder, or a .npz / .hdf5 file.
        out: image path.
    """

    target: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="ID_OR_PATH")]
    out: str = "density.png"


ACTIONS: dict[str, type] = {
    "make": DatasetMakeConfig,
    "list": DatasetListConfig,
    "info": DatasetInfoConfig,
    "plot": DatasetPlotConfig,
}


def _command_config(parsed: Any) -> DatasetCommandConfig:
    """The one DatasetCommandConfig `execute` takes, from an action's parsed dataclass."""
    action = next(name for name, cls in ACTIONS.items() if isinstance(parsed, cls))
    return DatasetCommandConfig(action=action, **dataclasses.asdict(parsed))


def run_action(parsed: Any) -> int:
    """Entry point of `focus-rs dataset ACTION ...`."""
    return execute(_command_config(parsed))


COMMAND = GeneratedCommand(
    name="dataset",
    help="build, list, inspect and plot offline datasets",
    configs=ACTIONS,
    execute=run_action,
    description=__doc__,
)


def short_env_name(env_id: str) -> str:
    """ "car" / "pendulum" for this project's envs, else the id with "/" replaced."""
    from focus_rs.envs import ENV_IDS

    for short, full in ENV_IDS.items():
        if full == env_id:
            return short
    return env_id.replace("/", "-").lower()


def execute(cfg: DatasetCommandConfig) -> int:
    """Run one dataset action."""
    from focus_rs import data

    if cfg.action == "make":
        from focus_rs.utils.gym_helpers import resolve_any_env_id

        env_id = resolve_any_env_id(cfg.env)
        if data.parse_kind(cfg.kind)[0] == "medium-replay":
            _log.info("medium-replay is the SAC replay buffer up to the medium moment; --size does not apply")
        dataset_id = cfg.dataset_id or data.dataset_id_for(short_env_name(env_id), cfg.kind)
        cache = Path(cfg.cache_dir) if cfg.cache_dir else data.datasets_root() / ".focus_rs_cache"
        for extra in (e for e in (cfg.npz, cfg.hdf5) if e and not cfg.overwrite and Path(e).exists()):
            raise FileExistsError(f"{extra} already exists; pass --overwrite to replace it")
        # Held while building: a second writer of this id fails at once, naming this process.
        with data.dataset_writer(dataset_id, overwrite=cfg.overwrite):
            ds = data.make_dataset(
                env_id,
                cfg.kind,
                size=cfg.size,
                seed=cfg.seed,
                source_config=data.MediumSourceConfig(max_steps=cfg.sac_max_steps),
                cache_dir=cache,
                progress=cfg.progress,
            )
            written = [str(data.save_dataset(ds, dataset_id, overwrite=cfg.overwrite))]
            for extra_path in (cfg.npz, cfg.hdf5):
                if extra_path:
                    written.append(str(data.save_dataset(ds, extra_path, overwrite=cfg.overwrite)))
        print(json.dumps({"id": dataset_id, "written": written, **ds.summary(), "metadata": ds.metadata}, indent=2))
        return 0
    if cfg.action == "list":
        listing = data.list_datasets()
        print(f"datasets root: {data.datasets_root()}")
        if not listing:
            print("(no local Minari datasets)")
        for dataset_id, info in listing.items():
            tag = f"{info['kind']} of {info['env_id']}" if info["focus_rs"] else "external"
            print(f"{dataset_id:40s} {info['total_steps']:>9} steps {info['total_episodes']:>6} episodes  {tag}")
        return 0
    if cfg.action in ("info", "plot") and cfg.target is None:
        raise ValueError(f"dataset {cfg.action} needs ID_OR_PATH (a Minari id, dataset folder, .npz or .hdf5 file)")
    if cfg.action == "info":
        ds = data.load_dataset(str(cfg.target))
        print(json.dumps({"target": cfg.target, **ds.summary(), "metadata": ds.metadata}, indent=2))
        return 0
    if cfg.action == "plot":
        ds = data.load_dataset(str(cfg.target))
        path = data.plot_density(ds, cfg.out)
        print(f"wrote {path}")
        return 0
    raise ValueError(f"unknown dataset action {cfg.action!r}; expected make, list, info or plot")
