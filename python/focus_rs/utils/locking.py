"""Exclusive, non-blocking locks on things one process at a time may write (a run directory, a dataset id).

`exclusive_lock(path, what)` takes an advisory `fcntl.flock` lock on `<parent>/.<name>.lock`, next
to `path` (not inside it: the lock must not create the thing it guards). A second holder fails at
once with `LockedError`, naming the path and the holder (pid, host, command line, since when) that
the holder wrote into the lock file. The kernel drops the lock when its holder exits or is killed.
"""

from __future__ import annotations

import datetime
import errno
import fcntl
import json
import os
import socket
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


class LockedError(RuntimeError):
    """Another process holds the lock; the message names the path and that process."""


def lock_file_for(path: str | os.PathLike[str]) -> Path:
    """The lock file guarding `path`: `<parent>/.<name>.lock`."""
    target = Path(os.path.abspath(os.fspath(path)))
    return target.parent / f".{target.name}.lock"


def _holder(lock_file: Path) -> dict[str, Any] | None:
    try:
        record = json.loads(lock_file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return record if isinstance(record, dict) else None


@contextmanager
def exclusive_lock(path: str | os.PathLike[str], what: str) -> Iterator[Path]:
    """Hold the exclusive lock guarding `path` meanwhile; `LockedError` at once if another process holds it."""
    lock_file = lock_file_for(path)
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(fd)
        if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise
        holder = _holder(lock_file) or {}
        raise LockedError(
            f"{what} {str(path)!r} is being written by pid {holder.get('pid')} on {holder.get('host')} since "
            f"{holder.get('since')} (command: {holder.get('command')}); wait for it to finish (lock file {lock_file})"
        ) from None
    try:
        since = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        record = {"pid": os.getpid(), "host": socket.gethostname(), "command": " ".join(sys.argv), "since": since}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(record).encode(), 0)
        yield lock_file
    finally:
        # The file stays: deleting it could let a process that opened it before the deletion lock an
        # orphan while a third locks the new file. A leftover lock file is harmless and reused.
        os.close(fd)
