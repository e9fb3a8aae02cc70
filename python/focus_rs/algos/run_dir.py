"""A training run's directory: its JSON records, metrics CSV, checkpoint, TensorBoard events and lock.

Layout (``TrainConfig.out``)::

    config.json            the TrainConfig as given (the run's identity; a resume must agree with it)
    resolved.json          the config with H and lambda filled in, the env, the dataset's metadata and
                           content hash (written once, at the start; a resume checks the hash)
    run.log                the run's text log
    mask.json              the mask used (+ accuracy against the env's true mask when known)
    structure.json / .png  the learned CausalStructure (FOCUS only)
    world_model/           weights.pt + model.json (EnsembleDynamics.save)
    fit_report.json        world-model training summary
    metrics.csv            one row per epoch (the same scalars as TensorBoard events in tensorboard/)
    checkpoints/last.pt    atomic, every epoch: agent, MOPO loop state, metrics so far
    checkpoints/world_model_fit.pt  atomic, every world-model epoch; removed once world_model/ is saved
    policy.pt              the final policy (tensors and JSON-able data only)
    learning_curve.png     evaluation return against gradient steps
    result.json            final evaluation (raw and normalised return)

Every file is written atomically, and the whole directory is held under an exclusive lock while a
run writes it, so two processes never mix their files in one directory.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from focus_rs.utils.curves import write_curve_csv
from focus_rs.utils.io import atomic_write_json, read_json, remove_abandoned_temporaries
from focus_rs.utils.logs import LoggingSettings, ScalarLogs, get_logger

CHECKPOINT_FORMAT = 1
CHECKPOINT_KEYS = ("format", "config", "epoch", "agent", "trainer", "metrics", "wall_seconds")

_log = get_logger("focus_rs.run")


def dataset_content_hash(ds: Any) -> str:
    """sha256 of the dataset's arrays (`focus_rs.data.dataset_fingerprint` where the dataset is one)."""
    data = importlib.import_module("focus_rs.data")
    fingerprint = getattr(data, "dataset_fingerprint", None)
    if fingerprint is not None and isinstance(ds, data.TransitionDataset):
        return str(fingerprint(ds))
    # The same digest for any object with the arrays: name, dtype, shape and bytes, in a fixed order.
    digest = hashlib.sha256()
    for key in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
        if not hasattr(ds, key):
            continue
        arr = np.ascontiguousarray(getattr(ds, key))
        digest.update(f"{key}:{arr.dtype.str}:{arr.shape};".encode())
        digest.update(arr.tobytes())
    return digest.hexdigest()


class RunDirectory:
    """The files of one run; with ``path=None`` (a run without files) every write is a no-op."""

    def __init__(self, path: str | Path | None):
        self.path = None if path is None else Path(path)

    @property
    def enabled(self) -> bool:
        return self.path is not None

    def file(self, name: str) -> Path:
        assert self.path is not None, "a run without a directory has no files"
        return self.path / name

    def has(self, name: str) -> bool:
        return self.path is not None and (self.path / name).is_file()

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        """Hold the run directory's exclusive lock meanwhile (a second writer fails at once, naming the holder)."""
        if self.path is None:
            yield
            return
        from focus_rs.utils.locking import exclusive_lock

        with exclusive_lock(self.path, "run directory"):
            # A writer killed mid-write left its temporary file; under the lock none is live.
            for folder in (self.path, self.path / "checkpoints", self.path / "world_model"):
                remove_abandoned_temporaries(folder)
            yield

    def write_json(self, name: str, obj: Any) -> None:
        if self.path is not None:
            atomic_write_json(obj, self.path / name)

    def read_json(self, name: str) -> Any:
        return read_json(self.file(name), f"the run's {name}")

    def write_metrics(self, rows: list[dict[str, float]]) -> None:
        if self.path is not None:
            write_curve_csv(rows, self.path / "metrics.csv")

    @property
    def checkpoint_path(self) -> Path:
        return self.file("checkpoints/last.pt")

    def has_checkpoint(self) -> bool:
        return self.path is not None and self.checkpoint_path.exists()

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        if self.path is not None:
            from focus_rs.utils.checkpoint import atomic_save

            atomic_save({"format": CHECKPOINT_FORMAT, **state}, self.checkpoint_path)

    def load_checkpoint(self) -> dict[str, Any]:
        from focus_rs.utils.checkpoint import CheckpointError, load_checkpoint

        state = load_checkpoint(self.checkpoint_path, CHECKPOINT_KEYS)
        if state["format"] != CHECKPOINT_FORMAT:
            raise CheckpointError(
                f"checkpoint {self.checkpoint_path} has format {state['format']}, expected {CHECKPOINT_FORMAT}"
            )
        return state

    def scalar_logs(self, settings: LoggingSettings, config: dict[str, Any] | None = None) -> ScalarLogs:
        """Where the epoch scalars go besides metrics.csv: TensorBoard events in tensorboard/, W&B if asked."""
        return ScalarLogs.for_run(settings, self.path, config)
