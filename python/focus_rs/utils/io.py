"""Atomic file writes: the one implementation every run directory, dataset and checkpoint uses.

A file is written to a temporary sibling, fsynced, then renamed over the destination
(`os.replace` is atomic on POSIX and Windows within one file system, which the same folder
guarantees). A crash at any point leaves the old file or the new one, never a truncated mix, and
a failed write removes its temporary file. Only a SIGKILL (or power loss) between the temporary file
and the rename leaves one behind; `remove_abandoned_temporaries` clears those once the folder's
writer holds its exclusive lock again.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np


def atomic_write_with(path: str | os.PathLike[str], write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(handle)`` on a temporary file beside `path`, fsync it, then rename it to `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp creates 0600 files; give the result the permissions a plain open() would.
        os.chmod(tmp_name, 0o666 & ~_current_umask())
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        # Any failure (including KeyboardInterrupt) removes the partial temporary file.
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)
    return path


# The names `atomic_write_with` gives its temporary files: "." + target name + "." + mkstemp's 8
# random characters + ".tmp".
_TEMPORARY_NAME = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")


@contextlib.contextmanager
def discarded_if_nothing_recorded(folder: str | os.PathLike[str] | None, keep: tuple[str, ...] = ()) -> Iterator[None]:
    """Meanwhile, if ``folder`` did not exist and the body fails before writing anything there but
    the files named in ``keep`` (e.g. the text log), remove it: a run refused at its first checks
    leaves no directory that a rerun would mistake for a started run."""
    if folder is None or Path(folder).exists():
        yield
        return
    try:
        yield
    except BaseException:
        path = Path(folder)
        if path.is_dir() and all(entry.name in keep for entry in path.iterdir()):
            shutil.rmtree(path, ignore_errors=True)
        raise


def remove_abandoned_temporaries(folder: str | os.PathLike[str]) -> list[Path]:
    """Delete the temporary files of atomic writes killed before their rename, directly in `folder`.

    Call it only while holding the folder's exclusive lock: then no live writer owns such a file.
    Not recursive: a sub-folder may be another writer's. Returns the paths removed.
    """
    root = Path(folder)
    if not root.is_dir():
        return []
    removed = []
    for path in root.glob(".*.tmp"):
        if path.is_file() and _TEMPORARY_NAME.match(path.name):
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def atomic_write_bytes(data: bytes, path: str | os.PathLike[str]) -> Path:
    """Write `data` to `path` atomically."""
    return atomic_write_with(path, lambda handle: handle.write(data))


def atomic_write_text(text: str, path: str | os.PathLike[str]) -> Path:
    """Write UTF-8 `text` to `path` atomically."""
    return atomic_write_bytes(text.encode("utf-8"), path)


def json_default(value: Any) -> Any:
    """JSON form of the numpy values and paths a run writes (arrays as nested lists)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def atomic_write_json(obj: Any, path: str | os.PathLike[str]) -> Path:
    """Write `obj` as indented JSON (numpy values converted) to `path` atomically."""
    return atomic_write_text(json.dumps(obj, indent=2, default=json_default), path)


def read_json(path: str | os.PathLike[str], what: str) -> Any:
    """Parse a JSON file; a missing, non-UTF-8 or corrupt file is a ValueError naming `what` and the path."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} {path} not found") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{what} {path} is not valid JSON ({exc}); the file is corrupt") from None


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(folder: Path) -> None:
    """Persist the rename itself (POSIX); silently skipped where folders cannot be opened."""
    try:
        dir_fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)
