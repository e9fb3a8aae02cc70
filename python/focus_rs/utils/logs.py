"""Logging for runs and commands: the stdlib `focus_rs` logger, a run's text log, progress bars.

Library code logs to ``logging.getLogger("focus_rs...")`` and never configures handlers itself
(an application that imports focus_rs decides where messages go); the command line adds a stderr
handler, and a run directory gets ``run.log`` for the duration of the run.

Epoch scalars go to TensorBoard events in the run directory (on by default) and, with
``--logging.wandb``, to Weights & Biases: both receive the same values, those of metrics.csv.

Progress bars suit where they print: on a terminal a tqdm bar redrawn in place; elsewhere (a log
file, CI) one log line every `interval_s` seconds, not thousands of carriage-return redraws.
"""

from __future__ import annotations

import importlib.util
import logging
import math
import os
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

LOGGER_NAME = "focus_rs"
RUN_LOG = "run.log"
_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def get_logger(name: str = LOGGER_NAME) -> logging.Logger:
    """The package's logger (or a child of it)."""
    return logging.getLogger(name)


def configure_cli_logging(debug: bool = False) -> None:
    """One stderr handler on the `focus_rs` logger for the command line (INFO, or DEBUG with --debug)."""
    logger = get_logger()
    logger.setLevel(logging.DEBUG if debug else logging.INFO)
    if not any(getattr(h, "_focus_rs_cli", False) for h in logger.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(levelname)s: %(message)s" if not debug else _FORMAT))
        handler._focus_rs_cli = True  # type: ignore[attr-defined]
        logger.addHandler(handler)


@contextmanager
def run_log(run_dir: str | os.PathLike[str] | None) -> Iterator[None]:
    """Append everything the `focus_rs` logger emits at INFO and above to ``run_dir/run.log`` meanwhile."""
    if run_dir is None:
        yield
        return
    path = Path(run_dir) / RUN_LOG
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setFormatter(logging.Formatter(_FORMAT))
    handler.setLevel(logging.INFO)
    logger = get_logger()
    previous_level = logger.level
    if logger.getEffectiveLevel() > logging.INFO:
        logger.setLevel(logging.INFO)
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(previous_level)
        handler.close()


WANDB_MISSING = "--logging.wandb needs the wandb package: pip install 'focus-rs[wandb]' (or drop --logging.wandb)"


def wandb_available() -> bool:
    """Whether `import wandb` would find a module (one already imported counts)."""
    if "wandb" in sys.modules:
        return sys.modules["wandb"] is not None
    return importlib.util.find_spec("wandb") is not None


@dataclass
class LoggingSettings:
    """Where a run's epoch scalars (the columns of metrics.csv) are logged besides metrics.csv.

    Attributes:
        tensorboard: TensorBoard events in the run directory's tensorboard/ (the `rl` extra
            installs tensorboard; a run without it says so once in its log).
        wandb: also log them to Weights & Biases (the `wandb` extra), one W&B run per run.
        wandb_project: the W&B project.
        wandb_entity: the W&B team or user; None: the logged-in user's default.
        wandb_mode: "online", or "offline" (files under the run directory, `wandb sync` later).
    """

    tensorboard: bool = True
    wandb: bool = False
    wandb_project: str = "focus-rs"
    wandb_entity: str | None = None
    wandb_mode: Literal["online", "offline"] = "online"

    def __post_init__(self) -> None:
        if self.wandb_mode not in ("online", "offline"):
            raise ValueError(f"logging.wandb_mode must be 'online' or 'offline', got {self.wandb_mode!r}")
        # Checked when the config is read, so a run without the package fails before any work.
        if self.wandb and not wandb_available():
            raise ValueError(WANDB_MISSING)


def epoch_scalars(row: Mapping[str, float]) -> dict[str, float]:
    """The values of a metrics row that are logged as scalars: all finite ones but the step count (the x axis)."""
    return {key: float(value) for key, value in row.items() if key != "steps" and math.isfinite(value)}


class ScalarLog(Protocol):
    """A destination of epoch scalars."""

    def log(self, row: Mapping[str, float]) -> None: ...
    def close(self) -> None: ...


class TensorBoardLog:
    """Epoch scalars as TensorBoard events in `folder`.

    Without the tensorboard package the run goes on and says once, in the log, how to get the events.
    """

    def __init__(self, folder: Path):
        self.writer = None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            get_logger().warning("tensorboard is not installed: no TensorBoard events (pip install 'focus-rs[rl]')")
            return
        self.writer = SummaryWriter(str(folder))

    def log(self, row: Mapping[str, float]) -> None:
        if self.writer is None:
            return
        for key, value in epoch_scalars(row).items():
            self.writer.add_scalar(key, value, int(row["steps"]))
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


class WandbLog:
    """Epoch scalars as one Weights & Biases run, at the SAC step count as W&B's step."""

    def __init__(
        self,
        settings: LoggingSettings,
        run_dir: Path | None,
        config: Mapping[str, Any] | None = None,
        name: str | None = None,
    ):
        try:
            import wandb
        except ImportError:
            raise ImportError(WANDB_MISSING) from None
        if run_dir is not None:
            run_dir.mkdir(parents=True, exist_ok=True)
        self.run = wandb.init(
            project=settings.wandb_project,
            entity=settings.wandb_entity,
            mode=settings.wandb_mode,
            dir=None if run_dir is None else str(run_dir),
            name=name if name is not None else (None if run_dir is None else run_dir.name),
            config=None if config is None else dict(config),
        )

    def log(self, row: Mapping[str, float]) -> None:
        self.run.log(epoch_scalars(row), step=int(row["steps"]))

    def close(self) -> None:
        self.run.finish()


class ScalarLogs:
    """Every destination of a run's epoch scalars, fed the same rows."""

    def __init__(self, logs: Sequence[ScalarLog]):
        self.logs = list(logs)

    @classmethod
    def for_run(
        cls, settings: LoggingSettings, run_dir: Path | None, config: Mapping[str, Any] | None = None
    ) -> ScalarLogs:
        """TensorBoard events in ``run_dir/tensorboard`` (when the run has a directory) and, if asked, W&B."""
        logs: list[ScalarLog] = []
        if settings.tensorboard and run_dir is not None:
            logs.append(TensorBoardLog(run_dir / "tensorboard"))
        if settings.wandb:
            logs.append(WandbLog(settings, run_dir, config))
        return cls(logs)

    def log(self, row: Mapping[str, float]) -> None:
        for destination in self.logs:
            destination.log(row)

    def close(self) -> None:
        for destination in self.logs:
            destination.close()


class ProgressBar(Protocol):
    """What the training loops call on a progress bar (tqdm's names)."""

    def update(self, n: int = 1) -> Any: ...
    def set_postfix(self, **values: Any) -> Any: ...
    def close(self) -> Any: ...


class _Silent:
    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, **values: Any) -> None:
        pass

    def close(self) -> None:
        pass


class LoggedProgress:
    """A progress report as log lines, at most one every `interval_s` seconds (and one at the end)."""

    def __init__(self, total: int, desc: str, unit: str, initial: int, interval_s: float) -> None:
        self.total, self.desc, self.unit, self.count = total, desc, unit, initial
        self.interval_s = interval_s
        self.postfix: dict[str, Any] = {}
        self._last = time.monotonic()
        self._logger = get_logger(f"{LOGGER_NAME}.progress")

    def update(self, n: int = 1) -> None:
        self.count += n
        now = time.monotonic()
        if now - self._last >= self.interval_s:
            self._last = now
            self._emit()

    def set_postfix(self, **values: Any) -> None:
        self.postfix = values

    def close(self) -> None:
        self._emit()

    def _emit(self) -> None:
        share = f" ({100 * self.count / self.total:.0f}%)" if self.total else ""
        extra = "".join(f", {k}={v}" for k, v in self.postfix.items())
        self._logger.info("%s: %d/%d %s%s%s", self.desc, self.count, self.total, self.unit, share, extra)


def progress_bar(
    total: int, desc: str, *, enabled: bool = True, initial: int = 0, unit: str = "step", interval_s: float = 30.0
) -> ProgressBar:
    """tqdm on a terminal, `LoggedProgress` elsewhere, nothing when not `enabled`."""
    if not enabled:
        return _Silent()
    if sys.stderr.isatty():
        from tqdm.auto import tqdm

        return tqdm(total=total, initial=initial, desc=desc, unit=unit, leave=False, dynamic_ncols=True)
    return LoggedProgress(total, desc, unit, initial, interval_s)
