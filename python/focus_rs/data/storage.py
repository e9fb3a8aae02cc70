"""Dataset storage: local Minari datasets (HDF5), and D4RL-style `.npz` / `.hdf5` files.

Every write is all-or-nothing: files are written to a temporary name in the destination folder and
renamed into place; a Minari dataset is built under a hidden temporary root inside the datasets
root and its folder renamed into place. A failure leaves no half-written dataset behind (and an
existing dataset untouched unless `overwrite=True` and the new one is complete).

Minari root: `MINARI_DATASETS_PATH` if set, else Minari's default (~/.minari/datasets).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from contextlib import contextmanager
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from focus_rs.data.dataset import ARRAY_KEYS, DatasetValidationError, TransitionDataset

NAMESPACE = "focus_rs"
FILE_SUFFIXES = (".npz", ".hdf5", ".h5")
_METADATA_KEY = "focus_rs_metadata"  # our metadata, as a JSON string, inside Minari / npz / hdf5


def datasets_root() -> Path:
    """The local Minari datasets folder (MINARI_DATASETS_PATH or Minari's default), created if absent."""
    from minari.storage.datasets_root_dir import get_dataset_path

    return Path(get_dataset_path())


def dataset_id_for(env_short: str, kind: str, version: int = 0) -> str:
    """This project's Minari id, e.g. `focus_rs/car-random-v0`."""
    return f"{NAMESPACE}/{env_short}-{kind}-v{version}"


def _is_file_target(target: str | os.PathLike[str]) -> bool:
    return Path(str(target)).suffix.lower() in FILE_SUFFIXES


# --------------------------------------------------------------------------- files
def _tmp_path_for(path: Path) -> Path:
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    return Path(name)


def _commit_file(tmp: Path, path: Path) -> None:
    with open(tmp, "rb+") as handle:
        os.fsync(handle.fileno())
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def save_npz(ds: TransitionDataset, path: str | os.PathLike[str]) -> Path:
    """Write the six arrays plus the metadata (JSON string) as an uncompressed `.npz`, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path_for(path)
    try:
        with open(tmp, "wb") as handle:
            np.savez(handle, **ds.arrays(), **{_METADATA_KEY: np.array(json.dumps(ds.metadata, sort_keys=True))})
        _commit_file(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def save_hdf5(ds: TransitionDataset, path: str | os.PathLike[str]) -> Path:
    """Write a D4RL-style `.hdf5` (top-level datasets; metadata as a JSON attribute), atomically."""
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path_for(path)
    try:
        with h5py.File(tmp, "w") as handle:
            for key, arr in ds.arrays().items():
                handle.create_dataset(key, data=arr)
            handle.attrs[_METADATA_KEY] = json.dumps(ds.metadata, sort_keys=True)
        _commit_file(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _load_npz(path: Path) -> TransitionDataset:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files if k in ARRAY_KEYS}
            metadata = json.loads(str(data[_METADATA_KEY])) if _METADATA_KEY in data.files else {}
    except (OSError, ValueError) as exc:
        raise DatasetValidationError(f"{path} is not a readable .npz file: {exc}") from exc
    return _from_file_arrays(arrays, metadata, path)


def _load_hdf5(path: Path) -> TransitionDataset:
    import h5py

    try:
        with h5py.File(path, "r") as handle:
            arrays = {k: handle[k][()] for k in ARRAY_KEYS if k in handle}
            raw = handle.attrs.get(_METADATA_KEY)
    except OSError as exc:
        raise DatasetValidationError(f"{path} is not a readable HDF5 file: {exc}") from exc
    metadata = json.loads(raw if isinstance(raw, str) else raw.decode()) if raw is not None else {}
    return _from_file_arrays(arrays, metadata, path)


def _from_file_arrays(arrays: dict[str, np.ndarray], metadata: dict[str, Any], path: Path) -> TransitionDataset:
    missing = [k for k in ARRAY_KEYS if k not in arrays]
    if missing:
        raise DatasetValidationError(f"{path} lacks arrays {missing}; a D4RL-style file needs {list(ARRAY_KEYS)}")
    try:
        return TransitionDataset.from_arrays(arrays, metadata)
    except DatasetValidationError as exc:
        raise DatasetValidationError(f"{path}: {exc}") from exc


# -------------------------------------------------------------------------- Minari
@contextmanager
def _minari_root(root: Path) -> Iterator[None]:
    """Point Minari at `root` for the duration (Minari reads the root from the environment)."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _episode_buffers(ds: TransitionDataset) -> list[Any]:
    from minari.data_collector import EpisodeBuffer

    buffers = []
    for i, sl in enumerate(ds.episode_slices()):
        obs = np.concatenate([ds.observations[sl], ds.next_observations[sl][-1:]]).astype(np.float64)
        buffers.append(
            EpisodeBuffer(
                id=i,
                observations=obs,
                actions=ds.actions[sl].astype(np.float64),
                rewards=ds.rewards[sl].astype(np.float64),
                terminations=ds.terminals[sl].copy(),
                truncations=ds.timeouts[sl].copy(),
            )
        )
    return buffers


def save_minari(ds: TransitionDataset, dataset_id: str, overwrite: bool = False) -> Path:
    """Store `ds` as the local Minari dataset `dataset_id` (via `minari.create_dataset_from_buffers`).

    The env is taken from `metadata["env_id"]` (it must be a registered Gymnasium id). Returns the
    dataset folder. Raises FileExistsError if the id exists and `overwrite` is False.
    """
    import gymnasium
    import minari
    from minari.namespace import create_namespace, list_local_namespaces

    from focus_rs.envs import register_envs

    env_id = ds.metadata.get("env_id")
    if not isinstance(env_id, str):
        raise ValueError("save_minari needs metadata['env_id'] (a registered Gymnasium id)")
    register_envs()
    root = datasets_root()
    final = root / dataset_id
    if final.exists() and not overwrite:
        raise FileExistsError(f"Minari dataset {dataset_id!r} already exists at {final}; pass overwrite=True")
    env = gymnasium.make(env_id)
    tmp_root = Path(tempfile.mkdtemp(prefix=".focus-rs-tmp-", dir=root))  # hidden: Minari skips it
    try:
        with _minari_root(tmp_root), warnings.catch_warnings():
            # Minari warns about unset optional fields (permalink, e-mail, eval env); not actionable here.
            warnings.filterwarnings("ignore", category=UserWarning, module=r"minari\.")
            created = minari.create_dataset_from_buffers(
                dataset_id,
                _episode_buffers(ds),
                env=env,
                algorithm_name=f"focus_rs:{ds.metadata.get('kind', 'unknown')}",
                author={"focus-rs"},
                ref_min_score=_float_or_none(ds.metadata.get("random_return")),
                ref_max_score=_float_or_none(ds.metadata.get("expert_return")),
                description=f"focus-rs {ds.metadata.get('kind')} dataset of {env_id}",
            )
            created.storage.update_metadata({_METADATA_KEY: json.dumps(ds.metadata, sort_keys=True)})
        namespace = dataset_id.rsplit("/", 1)[0] if "/" in dataset_id else None
        if namespace is not None:
            with _minari_root(root):
                if namespace not in list_local_namespaces():
                    create_namespace(namespace, description="datasets made by focus-rs")
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():  # overwrite: move the old one aside first, drop it only after the swap
            os.rename(final, tmp_root / "replaced")
        os.rename(tmp_root / dataset_id, final)
    finally:
        env.close()
        shutil.rmtree(tmp_root, ignore_errors=True)
    return final


def _float_or_none(value: Any) -> float | None:
    return None if value is None else float(value)


def _load_minari(dataset_id_or_dir: str | Path) -> TransitionDataset:
    import minari

    path = Path(str(dataset_id_or_dir))
    if (path / "data").is_dir():
        dataset = minari.MinariDataset(path / "data")
        name = str(path)
    else:
        try:
            dataset = minari.load_dataset(str(dataset_id_or_dir))
        except FileNotFoundError:
            raise FileNotFoundError(
                f"no local Minari dataset {str(dataset_id_or_dir)!r} under {datasets_root()} "
                f"(local ids: {sorted(minari.list_local_datasets())}), and no such .npz/.hdf5 file"
            ) from None
        name = str(dataset_id_or_dir)
    raw_meta = dataset.storage.metadata.get(_METADATA_KEY)
    metadata = json.loads(raw_meta) if isinstance(raw_meta, str) else {}
    if not metadata:  # a Minari dataset from elsewhere: keep what Minari knows
        spec = dataset.spec
        metadata = {
            "env_id": spec.env_spec.id if spec.env_spec is not None else None,
            "kind": "minari",
            "random_return": dataset.storage.metadata.get("ref_min_score"),
            "expert_return": dataset.storage.metadata.get("ref_max_score"),
            "minari_id": spec.dataset_id,
        }
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ARRAY_KEYS}
    # One storage call for all episodes (iterate_episodes reopens the HDF5 file per episode).
    for episode in dataset.storage.get_episodes([int(i) for i in dataset.episode_indices]):
        obs = episode["observations"]
        ep_id = episode["id"]
        if not isinstance(obs, np.ndarray):
            raise DatasetValidationError(
                f"Minari dataset {name}: episode {ep_id} has {type(obs).__name__} observations; only Box spaces are supported"
            )
        rewards = np.asarray(episode["rewards"])
        terminations = np.asarray(episode["terminations"], dtype=bool)
        steps = len(rewards)
        if obs.shape[0] != steps + 1:
            raise DatasetValidationError(
                f"Minari dataset {name}: episode {ep_id} has {obs.shape[0]} observations for {steps} steps (expected {steps + 1})"
            )
        parts["observations"].append(obs[:-1].reshape(steps, -1))
        parts["next_observations"].append(obs[1:].reshape(steps, -1))
        parts["actions"].append(np.asarray(episode["actions"]).reshape(steps, -1))
        parts["rewards"].append(rewards)
        parts["terminals"].append(terminations)
        timeouts = np.asarray(episode["truncations"], dtype=bool).copy()
        if steps and not (timeouts[-1] or terminations[-1]):
            # A Minari episode is self-contained; mark its unflagged end so the concatenation stays
            # a valid transition table (only this project's own last episode can be unflagged).
            timeouts[-1] = True
        parts["timeouts"].append(timeouts)
    if not parts["rewards"]:
        raise DatasetValidationError(f"Minari dataset {name} has no episodes")
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    try:
        return TransitionDataset.from_arrays(arrays, metadata)
    except DatasetValidationError as exc:
        raise DatasetValidationError(f"Minari dataset {name}: {exc}") from exc


# ------------------------------------------------------------------------ public API
def save_dataset(ds: TransitionDataset, path_or_id: str | os.PathLike[str], overwrite: bool = False) -> Path:
    """Save to a `.npz` or `.hdf5`/`.h5` file (by suffix; replaced atomically) or a local Minari id."""
    if not isinstance(ds, TransitionDataset):
        raise TypeError(f"ds must be a TransitionDataset, got {type(ds).__name__}")
    target = str(path_or_id)
    suffix = Path(target).suffix.lower()
    if suffix == ".npz":
        return save_npz(ds, target)
    if suffix in (".hdf5", ".h5"):
        return save_hdf5(ds, target)
    return save_minari(ds, target, overwrite=overwrite)


def load_dataset(id_or_path: str | os.PathLike[str]) -> TransitionDataset:
    """Load a `.npz` / `.hdf5` file, a Minari dataset folder, or a local Minari id; validated.

    Raises FileNotFoundError for a missing file or id, `DatasetValidationError` (a ValueError)
    naming the array and first offending index for malformed data.
    """
    target = str(id_or_path)
    path = Path(target)
    if _is_file_target(target):
        if not path.is_file():
            raise FileNotFoundError(f"dataset file {target!r} does not exist")
        return _load_npz(path) if path.suffix.lower() == ".npz" else _load_hdf5(path)
    return _load_minari(target)


def list_datasets() -> dict[str, dict[str, Any]]:
    """Local Minari datasets: id -> {total_steps, total_episodes, focus_rs (bool), kind, env_id}."""
    import minari

    out: dict[str, dict[str, Any]] = {}
    for dataset_id, meta in sorted(minari.list_local_datasets().items()):
        raw = meta.get(_METADATA_KEY)
        ours = json.loads(raw) if isinstance(raw, str) else {}
        out[dataset_id] = {
            "total_steps": meta.get("total_steps"),
            "total_episodes": meta.get("total_episodes"),
            "focus_rs": bool(ours),
            "kind": ours.get("kind"),
            "env_id": ours.get("env_id"),
        }
    return out
