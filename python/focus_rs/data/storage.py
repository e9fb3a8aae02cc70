"""Dataset storage: local Minari datasets (HDF5), and D4RL-style `.npz` / `.hdf5` files.

Every write is all-or-nothing: files are written to a temporary name in the destination folder and
renamed into place; a Minari dataset is built under a hidden temporary root inside the datasets
root and its folder renamed into place. A failure leaves no half-written dataset behind (and an
existing dataset untouched unless `overwrite=True` and the new one is complete).

Minari root: `MINARI_DATASETS_PATH` if set, else Minari's default (~/.minari/datasets).
"""

from __future__ import annotations

import difflib
import glob
import json
import os
import re
import shutil
import tempfile
import warnings
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from focus_rs.data.dataset import ARRAY_KEYS, DatasetValidationError, TransitionDataset
from focus_rs.utils.locking import LockedError, exclusive_lock

NAMESPACE = "focus_rs"
FILE_SUFFIXES = (".npz", ".hdf5", ".h5")
_METADATA_KEY = "focus_rs_metadata"  # our metadata, as a JSON string, inside Minari / npz / hdf5
_TMP_ROOT_PREFIX = ".focus-rs-tmp-"
_LOCKS_FOLDER = ".focus_rs_locks"  # hidden: Minari's listing skips hidden folders
# One id part: ASCII letters, digits, "_" and "-", starting with a letter, digit or "_" (no dots, so
# no "." / ".." parts; no spaces or shell characters). A writable id ends in "-v<version>".
_ID_PART = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_-]*")
_VERSIONED_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_-]*?-v\d+")


def datasets_root() -> Path:
    """The local Minari datasets folder (MINARI_DATASETS_PATH or Minari's default), created if absent."""
    from minari.storage.datasets_root_dir import get_dataset_path

    return Path(get_dataset_path())


def dataset_id_for(env_short: str, kind: str, version: int = 0) -> str:
    """This project's Minari id, e.g. `focus_rs/car-random-v0`."""
    return f"{NAMESPACE}/{env_short}-{kind}-v{version}"


def _is_file_target(target: str | os.PathLike[str]) -> bool:
    return Path(str(target)).suffix.lower() in FILE_SUFFIXES


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def validate_dataset_id(dataset_id: Any, *, for_writing: bool = True) -> str:
    """Check a Minari dataset id before anything is read or written; returns it unchanged.

    An id is `[namespace/...]name-vN`: parts of ASCII letters, digits, "_" and "-", separated by
    single "/". Refused with a ValueError naming the problem: absolute ids, empty, "." or ".."
    parts, other characters, and (for writing) a missing "-v<version>". Such an id always names a
    folder inside the datasets root.
    """
    if not isinstance(dataset_id, str):
        raise TypeError(f"dataset id must be a str, got {type(dataset_id).__name__}")
    if not dataset_id:
        raise ValueError("dataset id is empty; expected e.g. 'focus_rs/car-random-v0'")
    if dataset_id.startswith("/") or dataset_id.startswith("~") or "\\" in dataset_id:
        raise ValueError(f"dataset id {dataset_id!r} is a path, not an id; ids look like 'focus_rs/car-random-v0'")
    parts = dataset_id.split("/")
    for part in parts:
        if part in ("", ".", ".."):
            raise ValueError(
                f"dataset id {dataset_id!r} has an empty, '.' or '..' part; ids look like 'focus_rs/car-random-v0'"
            )
        if not _ID_PART.fullmatch(part):
            raise ValueError(
                f"dataset id {dataset_id!r}: part {part!r} may hold only ASCII letters, digits, '_' and '-'"
            )
    if for_writing and not _VERSIONED_NAME.fullmatch(parts[-1]):
        raise ValueError(f"dataset id {dataset_id!r} must end in '-v<version>', e.g. 'focus_rs/car-random-v0'")
    return dataset_id


def _flat_id(dataset_id: str) -> str:
    # "~" and "#" cannot occur in an id part: the flat id is unambiguous, and "<flat>#" is a prefix
    # of no other id's temporary root.
    return dataset_id.replace("/", "~")


def _dataset_folder(root: Path, dataset_id: str) -> Path:
    final = root / dataset_id
    resolved_root = root.resolve()
    if resolved_root not in final.resolve().parents:  # a symlinked namespace pointing elsewhere
        raise ValueError(f"dataset id {dataset_id!r} resolves to {final.resolve()}, outside the datasets root {root}")
    return final


def _recover_interrupted_writes(root: Path, dataset_id: str, final: Path) -> None:
    """Clean up after writers of `dataset_id` that died (the caller holds the id's lock).

    A writer killed between moving the old dataset aside and moving the new one in leaves the old
    one in its temporary root: put it back, so that an interrupted overwrite loses nothing.
    """
    for stale in root.glob(f"{_TMP_ROOT_PREFIX}{_flat_id(dataset_id)}#*"):
        replaced = stale / "replaced"
        if not final.exists() and (replaced / "data").is_dir():
            final.parent.mkdir(parents=True, exist_ok=True)
            os.rename(replaced, final)
        shutil.rmtree(stale, ignore_errors=True)


@contextmanager
def dataset_writer(dataset_id: str, overwrite: bool = False) -> Iterator[Path]:
    """Hold the right to write the local Minari dataset `dataset_id`; yields its folder.

    Validates the id, takes the id's exclusive lock (a second writer fails at once with
    `focus_rs.utils.locking.LockedError` naming the holder), repairs what a killed writer of this id
    left, and refuses an existing id unless `overwrite` (FileExistsError naming `--overwrite`).
    Take it before building a dataset, so that nothing is built that cannot be stored;
    `save_minari` inside it re-uses the lock.
    """
    validate_dataset_id(dataset_id)
    root = datasets_root()
    final = _dataset_folder(root, dataset_id)
    with exclusive_lock(root / _LOCKS_FOLDER / _flat_id(dataset_id), "dataset id"):
        _recover_interrupted_writes(root, dataset_id, final)
        _refuse_existing(final, dataset_id, overwrite)
        yield final


def _refuse_existing(final: Path, dataset_id: str, overwrite: bool) -> None:
    if final.exists() and not overwrite:
        raise FileExistsError(
            f"dataset {dataset_id!r} already exists at {final}; pass --overwrite (overwrite=True) to replace it"
        )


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


@contextmanager
def _file_writer(path: Path, overwrite: bool) -> Iterator[Path]:
    """Lock `path`, drop temporary files a killed writer left next to it, refuse it if it exists."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with exclusive_lock(path, "dataset file"):
        for stale in path.parent.glob(f".{glob.escape(path.name)}.*.tmp{glob.escape(path.suffix)}"):
            stale.unlink(missing_ok=True)
        _refuse_existing_file(path, overwrite)
        tmp = _tmp_path_for(path)
        try:
            yield tmp
            _refuse_existing_file(path, overwrite)  # created by a program that does not take the lock?
            _commit_file(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)


def _refuse_existing_file(path: Path, overwrite: bool) -> None:
    if not overwrite and path.exists():
        raise FileExistsError(f"{path} already exists; pass overwrite=True (--overwrite) to replace it")


def save_npz(ds: TransitionDataset, path: str | os.PathLike[str], overwrite: bool = False) -> Path:
    """Write the six arrays plus the metadata (JSON string) as an uncompressed `.npz`, atomically.

    Refuses an existing file unless `overwrite`.
    """
    path = Path(path)
    with _file_writer(path, overwrite) as tmp:
        with open(tmp, "wb") as handle:
            # Typed as Any values: with ndarray values mypy assumes **kwargs could fill savez's `allow_pickle: bool`.
            arrays: dict[str, Any] = ds.arrays()
            metadata: dict[str, Any] = {_METADATA_KEY: np.array(json.dumps(ds.metadata, sort_keys=True))}
            np.savez(handle, **arrays, **metadata)
    return path


def save_hdf5(ds: TransitionDataset, path: str | os.PathLike[str], overwrite: bool = False) -> Path:
    """Write a D4RL-style `.hdf5` (top-level datasets; metadata as a JSON attribute), atomically.

    Refuses an existing file unless `overwrite`.
    """
    import h5py

    path = Path(path)
    with _file_writer(path, overwrite) as tmp:
        with h5py.File(tmp, "w") as handle:
            for key, arr in ds.arrays().items():
                handle.create_dataset(key, data=arr)
            handle.attrs[_METADATA_KEY] = json.dumps(ds.metadata, sort_keys=True)
    return path


def _load_npz(path: Path) -> TransitionDataset:
    try:
        data = np.load(path, allow_pickle=False)
    except ValueError as exc:  # neither a zip archive nor an .npy: numpy would need to unpickle it
        raise DatasetValidationError(
            f"{path} is not an .npz archive (it is neither a zip of arrays nor an .npy file; "
            f"pickled data is never loaded): {_one_line(exc)}"
        ) from None
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise DatasetValidationError(
            f"{path} is not a readable .npz file (empty, truncated or corrupt): {_one_line(exc)}"
        ) from None
    if isinstance(data, np.ndarray):
        raise DatasetValidationError(
            f"{path} holds a single array (.npy content), not an .npz archive of the arrays {list(ARRAY_KEYS)} "
            "(write one with numpy.savez or TransitionDataset.save)"
        )
    with data:
        arrays: dict[str, np.ndarray] = {}
        for key in (k for k in ARRAY_KEYS + (_METADATA_KEY,) if k in data.files):
            try:
                shape, dtype, stored = _npz_header(data, key)
            except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as exc:
                raise DatasetValidationError(
                    f"{path}: array {key!r} has no readable .npy header: {_one_line(exc)}"
                ) from None
            if not dtype.hasobject:
                _check_declared_size(path, key, shape, dtype, stored)
            try:
                arrays[key] = data[key]
            except ValueError as exc:  # an object array: loading it would unpickle
                raise DatasetValidationError(
                    f"{path}: array {key!r} holds Python objects (pickled data is never loaded): {_one_line(exc)}"
                ) from None
            except (OSError, EOFError, zipfile.BadZipFile, zlib.error, KeyError) as exc:
                raise DatasetValidationError(
                    f"{path}: array {key!r} is unreadable (truncated or corrupt archive): {_one_line(exc)}"
                ) from None
    raw = arrays.pop(_METADATA_KEY, None)
    if raw is not None and not (raw.ndim == 0 and raw.dtype.kind == "U"):
        raise DatasetValidationError(
            f"{path}: {_METADATA_KEY!r} must be a JSON string, got a {raw.dtype} array of shape {raw.shape}"
        )
    metadata = _parse_metadata(None if raw is None else str(raw), path)
    return _from_file_arrays(arrays, metadata, path)


def _available_memory() -> int | None:
    """Bytes this process may still allocate: MemAvailable, capped by an address-space rlimit."""
    import resource

    limits = []
    try:
        with open("/proc/meminfo", encoding="ascii") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    limits.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        limits.append(int(soft))
    return min(limits) if limits else None


def _check_declared_size(path: Path, key: str, shape: tuple[int, ...], dtype: np.dtype, stored: int | None) -> None:
    """Refuse an array whose declared size cannot be real (more than its stored bytes, uncompressed)
    or cannot fit in memory, before anything is allocated for it."""
    nbytes = int(np.prod(shape, dtype=object)) * int(dtype.itemsize)
    if stored is not None and nbytes > stored:
        raise DatasetValidationError(
            f"{path}: array {key!r} declares shape {shape} ({nbytes} bytes) but only {stored} bytes are stored "
            "(truncated file or crafted header)"
        )
    available = _available_memory()
    if available is not None and nbytes > available:
        raise DatasetValidationError(
            f"{path}: array {key!r} declares shape {shape} of {dtype} ({nbytes / 1e9:.1f} GB), more than the "
            f"{available / 1e9:.1f} GB of memory available (corrupt or crafted file?)"
        )


def _npz_header(data: Any, key: str) -> tuple[tuple[int, ...], np.dtype, int | None]:
    """(shape, dtype, stored bytes if uncompressed) of an .npz member, from its header only."""
    from numpy.lib import format as npy_format

    info = data.zip.getinfo(f"{key}.npy")
    with data.zip.open(info) as handle:
        version = npy_format.read_magic(handle)
        reader = npy_format.read_array_header_1_0 if version == (1, 0) else npy_format.read_array_header_2_0
        shape, _, dtype = reader(handle, max_header_size=100_000)
    stored = info.file_size if info.compress_type == zipfile.ZIP_STORED else None
    return tuple(int(d) for d in shape), np.dtype(dtype), stored


def _parse_metadata(raw: str | bytes | None, source: Any) -> dict[str, Any]:
    """Our metadata JSON (absent: {}); a clear error for non-UTF-8 text, bad JSON or a non-object."""
    if raw is None:
        return {}
    if isinstance(raw, bytes):
        try:
            raw = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise DatasetValidationError(f"{source}: metadata {_METADATA_KEY!r} is not UTF-8 text ({exc})") from None
    if not isinstance(raw, str):
        raise DatasetValidationError(
            f"{source}: metadata {_METADATA_KEY!r} must be a JSON string, got {type(raw).__name__}"
        )
    try:
        metadata = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise DatasetValidationError(f"{source}: metadata {_METADATA_KEY!r} is not valid JSON ({exc})") from None
    if not isinstance(metadata, dict):
        raise DatasetValidationError(
            f"{source}: metadata {_METADATA_KEY!r} must be a JSON object, got {type(metadata).__name__}"
        )
    return metadata


def _load_hdf5(path: Path) -> TransitionDataset:
    import h5py

    try:
        handle = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetValidationError(
            f"{path} is not a readable HDF5 file (empty, truncated or another format): {_one_line(exc)}"
        ) from None
    with handle:
        arrays: dict[str, np.ndarray] = {}
        for key in (k for k in ARRAY_KEYS if k in handle):
            node = handle[key]
            if not isinstance(node, h5py.Dataset):
                raise DatasetValidationError(f"{path}: {key!r} is an HDF5 {type(node).__name__}, expected an array")
            _check_declared_size(path, key, tuple(node.shape or ()), node.dtype, None)
            try:
                arrays[key] = node[()]
            except (OSError, ValueError, TypeError) as exc:
                raise DatasetValidationError(f"{path}: array {key!r} is unreadable: {_one_line(exc)}") from None
        try:
            raw = handle.attrs.get(_METADATA_KEY)
        except (OSError, ValueError, TypeError) as exc:
            raise DatasetValidationError(f"{path}: metadata attribute is unreadable: {_one_line(exc)}") from None
    if isinstance(raw, np.ndarray) and raw.ndim == 0:
        raw = raw.item()
    return _from_file_arrays(arrays, _parse_metadata(raw, path), path)


def _from_file_arrays(arrays: dict[str, np.ndarray], metadata: dict[str, Any], path: Path) -> TransitionDataset:
    missing = [k for k in ARRAY_KEYS if k not in arrays]
    if missing:
        raise DatasetValidationError(f"{path} lacks arrays {missing}; a D4RL-style file needs {list(ARRAY_KEYS)}")
    try:
        return TransitionDataset.from_arrays(arrays, metadata)
    except (DatasetValidationError, TypeError) as exc:
        raise DatasetValidationError(f"{path}: {exc}") from None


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
    dataset folder. Raises FileExistsError if the id exists and `overwrite` is False (checked before
    the write and again at the commit), `LockedError` if another process is writing the id.
    """
    import gymnasium
    import minari

    from focus_rs.envs import register_envs

    env_id = ds.metadata.get("env_id")
    if not isinstance(env_id, str):
        raise ValueError("save_minari needs metadata['env_id'] (a registered Gymnasium id)")
    register_envs()
    with dataset_writer(dataset_id, overwrite) as final:
        root = datasets_root()
        env = gymnasium.make(env_id)
        # Hidden (Minari skips it) and named after the id, so a later writer of the id can clean up.
        tmp_root = Path(tempfile.mkdtemp(prefix=f"{_TMP_ROOT_PREFIX}{_flat_id(dataset_id)}#", dir=root))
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
                    _ensure_namespace(namespace)
            final.parent.mkdir(parents=True, exist_ok=True)
            # The id may have appeared while this one was built (by a program that does not take
            # the lock): without overwrite, refuse at the commit too rather than replace it.
            _refuse_existing(final, dataset_id, overwrite)
            if final.exists():  # overwrite: move the old one aside first, drop it only after the swap
                os.rename(final, tmp_root / "replaced")
            os.rename(tmp_root / dataset_id, final)
        finally:
            env.close()
            shutil.rmtree(tmp_root, ignore_errors=True)
    return final


def _ensure_namespace(namespace: str) -> None:
    from minari.namespace import create_namespace, list_local_namespaces

    try:
        if namespace not in list_local_namespaces():
            create_namespace(namespace, description="datasets made by focus-rs")
    except ValueError:  # created meanwhile by a writer of another id of the namespace
        if namespace not in list_local_namespaces():
            raise


def _float_or_none(value: Any) -> float | None:
    return None if value is None else float(value)


def _open_minari(dataset_id_or_dir: str | Path) -> tuple[Any, str]:
    """(MinariDataset, name for messages) for a dataset folder or a local id."""
    import minari

    path = Path(str(dataset_id_or_dir))
    if path.is_dir():
        data_dir = path / "data" if (path / "data").is_dir() else path
        if not (data_dir / "metadata.json").is_file():
            raise DatasetValidationError(
                f"folder {path} is not a Minari dataset (no data/metadata.json inside); "
                "expected a Minari dataset folder, a local Minari id or a .npz/.hdf5 file"
            )
        name = str(path)
        opener = lambda: minari.MinariDataset(data_dir)  # noqa: E731
    else:
        dataset_id = str(dataset_id_or_dir)
        try:
            validate_dataset_id(dataset_id, for_writing=False)
        except ValueError as exc:
            raise FileNotFoundError(
                f"no such dataset file or folder {dataset_id!r}, and not a dataset id: {exc}"
            ) from None
        root = datasets_root()
        if not _VERSIONED_NAME.fullmatch(dataset_id.rsplit("/", 1)[-1]):
            dataset_id = _latest_version(root, dataset_id)
        if not (_dataset_folder(root, dataset_id) / "data").is_dir():
            _repair_if_idle(root, dataset_id)
        if not (_dataset_folder(root, dataset_id) / "data").is_dir():
            local = sorted(minari.list_local_datasets())
            close = difflib.get_close_matches(dataset_id, local, n=3, cutoff=0.5)
            hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
            raise FileNotFoundError(
                f"no local Minari dataset {dataset_id!r} under {root} and no such .npz/.hdf5 file{hint} "
                f"(`focus-rs dataset list` shows the {len(local)} local ids)"
            )
        name = dataset_id
        opener = lambda: minari.load_dataset(dataset_id)  # noqa: E731
    try:
        return opener(), name
    except Exception as exc:  # Minari raises JSONDecodeError, KeyError, AttributeError, OSError, ...
        raise DatasetValidationError(
            f"Minari dataset {name} is unreadable (corrupt metadata or data): {_one_line(exc)}"
        ) from None


def _repair_if_idle(root: Path, dataset_id: str) -> None:
    """Put back a dataset whose overwrite was killed mid-swap, unless a writer of the id is at work."""
    if not any(root.glob(f"{_TMP_ROOT_PREFIX}{_flat_id(dataset_id)}#*/replaced")):
        return
    try:
        with exclusive_lock(root / _LOCKS_FOLDER / _flat_id(dataset_id), "dataset id"):
            _recover_interrupted_writes(root, dataset_id, _dataset_folder(root, dataset_id))
    except LockedError:
        pass  # a live writer: it is between its two renames, and will finish the swap
    except OSError:
        pass  # a read-only datasets root: nothing this reader may repair


def _latest_version(root: Path, dataset_id: str) -> str:
    """An id without "-vN" names its latest local version (unchanged if there is none)."""
    folder = _dataset_folder(root, dataset_id)
    versions = (
        [
            int(p.parent.name.rsplit("-v", 1)[1])
            for p in folder.parent.glob(f"{glob.escape(folder.name)}-v*/data")
            if p.parent.name.rsplit("-v", 1)[1].isdigit()
        ]
        if folder.parent.is_dir()
        else []
    )
    return f"{dataset_id}-v{max(versions)}" if versions else dataset_id


def _load_minari(dataset_id_or_dir: str | Path) -> TransitionDataset:
    dataset, name = _open_minari(dataset_id_or_dir)
    try:
        return _minari_to_dataset(dataset, name)
    except DatasetValidationError:
        raise
    except Exception as exc:  # h5py / Minari errors on a truncated or crafted main_data.hdf5
        raise DatasetValidationError(f"Minari dataset {name} is unreadable (corrupt data): {_one_line(exc)}") from None


def _minari_to_dataset(dataset: Any, name: str) -> TransitionDataset:
    raw_meta = dataset.storage.metadata.get(_METADATA_KEY)
    metadata = _parse_metadata(raw_meta, f"Minari dataset {name}") if isinstance(raw_meta, (str, bytes)) else {}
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
                f"Minari dataset {name}: episode {ep_id} has {type(obs).__name__} observations; "
                "only Box spaces are supported"
            )
        rewards = np.asarray(episode["rewards"])
        terminations = np.asarray(episode["terminations"], dtype=bool)
        steps = len(rewards)
        if obs.shape[0] != steps + 1:
            raise DatasetValidationError(
                f"Minari dataset {name}: episode {ep_id} has {obs.shape[0]} observations for {steps} steps "
                f"(expected {steps + 1})"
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
    try:
        arrays = {k: np.concatenate(v) for k, v in parts.items()}
    except ValueError as exc:
        raise DatasetValidationError(f"Minari dataset {name}: episodes disagree in width: {_one_line(exc)}") from None
    try:
        return TransitionDataset.from_arrays(arrays, metadata)
    except (DatasetValidationError, TypeError) as exc:
        raise DatasetValidationError(f"Minari dataset {name}: {exc}") from None


# ------------------------------------------------------------------------ public API
def save_dataset(ds: TransitionDataset, path_or_id: str | os.PathLike[str], overwrite: bool = False) -> Path:
    """Save to a `.npz` or `.hdf5`/`.h5` file (by suffix) or a local Minari id, atomically.

    An existing file or id is refused (FileExistsError) unless `overwrite`; a bad id (ValueError) is
    refused before anything is written; a concurrent writer of the same target fails with
    `focus_rs.utils.locking.LockedError`.
    """
    if not isinstance(ds, TransitionDataset):
        raise TypeError(f"ds must be a TransitionDataset, got {type(ds).__name__}")
    target = os.fspath(path_or_id)
    suffix = Path(target).suffix.lower()
    if suffix == ".npz":
        return save_npz(ds, target, overwrite=overwrite)
    if suffix in (".hdf5", ".h5"):
        return save_hdf5(ds, target, overwrite=overwrite)
    if suffix == ".npy" or isinstance(path_or_id, os.PathLike):
        raise ValueError(f"{target}: a dataset file must end in .npz, .hdf5 or .h5 (or be a Minari id)")
    return save_minari(ds, target, overwrite=overwrite)


def load_dataset(id_or_path: str | os.PathLike[str]) -> TransitionDataset:
    """Load a `.npz` / `.hdf5` / `.h5` file, a Minari dataset folder, or a local Minari id; validated.

    Raises FileNotFoundError for a missing file or id (with the close local ids of a mistyped id),
    `DatasetValidationError` (a ValueError) with one line naming the file and the problem for a
    corrupt, truncated or malformed one (the array and first offending index for bad data). Pickled
    data is never loaded.
    """
    target = os.fspath(id_or_path)
    if not isinstance(target, str):
        raise TypeError(f"dataset must be a path or an id (str), got {type(id_or_path).__name__}")
    path = Path(target)
    suffix = path.suffix.lower()
    if _is_file_target(target) or suffix == ".npy":
        if not path.is_file():
            raise FileNotFoundError(f"dataset file {target!r} does not exist")
        if suffix == ".npy":
            raise DatasetValidationError(
                f"{target} is a single .npy array; a dataset file is an .npz (or .hdf5) holding the arrays "
                f"{list(ARRAY_KEYS)}"
            )
        return _load_npz(path) if suffix == ".npz" else _load_hdf5(path)
    return _load_minari(target)


def list_datasets() -> dict[str, dict[str, Any]]:
    """Local Minari datasets: id -> {total_steps, total_episodes, focus_rs (bool), kind, env_id}."""
    import minari

    out: dict[str, dict[str, Any]] = {}
    for dataset_id, meta in sorted(minari.list_local_datasets().items()):
        raw = meta.get(_METADATA_KEY)
        try:
            ours = _parse_metadata(raw, dataset_id) if isinstance(raw, (str, bytes)) else {}
        except DatasetValidationError:
            ours = {}
        out[dataset_id] = {
            "total_steps": meta.get("total_steps"),
            "total_episodes": meta.get("total_episodes"),
            "focus_rs": bool(ours),
            "kind": ours.get("kind"),
            "env_id": ours.get("env_id"),
        }
    return out
