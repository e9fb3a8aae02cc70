"""Atomic checkpoint files.

`atomic_save` serialises with torch and writes through `focus_rs.utils.io.atomic_write_bytes`
(temporary file in the destination folder, fsync, rename): a crash at any point leaves either the
old file or the new one, never a truncated mix.

Checkpoints hold tensors and plain data only, and are read back with torch's weights-only
unpickler: a run directory is something people hand to each other, and a full unpickler would run
whatever code a crafted `policy.pt` or `last.pt` names. numpy arrays (replay buffers, action
bounds) are stored as tensors under a marker key and turned back into arrays on load; numpy
scalars become Python numbers.
"""

from __future__ import annotations

import io
import os
import pickle
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from focus_rs.utils.io import atomic_write_bytes

__all__ = ["CheckpointError", "atomic_save", "atomic_write_bytes", "load_checkpoint"]


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, unreadable, corrupted or lacks expected keys."""


_NDARRAY_KEY = "__focus_rs_ndarray__"


def _to_plain(obj: Any) -> Any:
    """`obj` with numpy arrays as marked tensors and numpy scalars as Python numbers."""
    import numpy as np
    import torch

    if isinstance(obj, np.ndarray):
        if obj.dtype == object:
            raise TypeError("cannot checkpoint a numpy array of dtype object (only numeric arrays are stored)")
        return {_NDARRAY_KEY: torch.from_numpy(np.ascontiguousarray(obj))}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {key: _to_plain(value) for key, value in obj.items()}
    if isinstance(obj, list):
        return [_to_plain(value) for value in obj]
    if isinstance(obj, tuple):
        return tuple(_to_plain(value) for value in obj)
    return obj


def _from_plain(obj: Any) -> Any:
    """Inverse of `_to_plain`."""
    if isinstance(obj, dict):
        if len(obj) == 1 and _NDARRAY_KEY in obj:
            return obj[_NDARRAY_KEY].numpy().copy()
        return {key: _from_plain(value) for key, value in obj.items()}
    if isinstance(obj, list):
        return [_from_plain(value) for value in obj]
    if isinstance(obj, tuple):
        return tuple(_from_plain(value) for value in obj)
    return obj


def atomic_save(obj: Any, path: str | os.PathLike[str]) -> Path:
    """Serialise `obj` (tensors, numpy arrays, plain Python data) and write it atomically to `path`."""
    import torch

    buffer = io.BytesIO()
    torch.save(_to_plain(obj), buffer)
    return atomic_write_bytes(buffer.getvalue(), path)


def load_checkpoint(path: str | os.PathLike[str], expected_keys: Iterable[str] = ()) -> dict[str, Any]:
    """Load a checkpoint written by `atomic_save`; raise `CheckpointError` naming what is wrong.

    `expected_keys`: top-level keys the checkpoint must contain (a mismatch usually means a file from
    another program or an older format).
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch reports both a refused global and plain garbage as UnpicklingError; only the former
        # names a GLOBAL. Nothing in the file has run either way.
        named = [line.strip() for line in str(exc).splitlines() if "global" in line.lower()]
        if not named:
            raise CheckpointError(f"checkpoint {str(path)!r} is corrupted or not a torch file") from exc
        raise CheckpointError(
            f"checkpoint {str(path)!r} holds objects other than tensors and plain data; refusing to "
            f"unpickle it (a crafted file, or one written by an older focus-rs): {named[0]}"
        ) from exc
    except Exception as exc:  # torch raises several unrelated types on corruption
        raise CheckpointError(f"checkpoint {str(path)!r} is corrupted or not a torch file: {exc}") from exc
    obj = _from_plain(obj)
    if not isinstance(obj, dict):
        raise CheckpointError(f"checkpoint {str(path)!r} holds a {type(obj).__name__}, expected a dict")
    missing = [key for key in expected_keys if key not in obj]
    if missing:
        raise CheckpointError(f"checkpoint {str(path)!r} lacks keys {missing}; it has {sorted(obj)} (another format?)")
    return obj
