"""Logging for runs and commands: the stdlib `focus_rs` logger, a run's text log, progress bars.

Library code logs to ``logging.getLogger("focus_rs...")`` and never configures handlers itself
(an application that imports focus_rs decides where messages go); the command line adds a stderr
handler, and a run directory gets ``run.log`` for the duration of the run.

Progress bars suit where they print: on a terminal a tqdm bar redrawn in place; elsewhere (a log
file, CI) one log line every `interval_s` seconds, not thousands of carriage-return redraws.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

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
