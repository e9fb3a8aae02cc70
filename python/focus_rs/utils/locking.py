"""Exclusive, non-blocking locks on things that one process at a time may write (a run directory,
a dataset id).

`exclusive_lock(path, what)` takes an advisory `fcntl.flock` lock on the hidden file
`<parent>/.<name>.lock` next to `path` (next to, not inside: the lock must not create the thing it
guards, and must survive that thing being renamed into place). A second process asking for the
same lock fails at once with `LockedError`, whose message names the path and the holder (pid,
host, command line, since when), read from the lock file where the holder wrote them.

The kernel drops a flock lock when its holder's file descriptor closes, so a holder that exits or is
killed (even with SIGKILL) releases it; the lock file it leaves behind is harmless and reused. A
clean release deletes the file while still holding the lock, and an acquirer checks that the file it
locked is still the one at the path, so deletion never lets two processes hold the lock at once.

Within one process the lock is re-entrant: code that holds it can call code that takes it again
(e.g. `dataset make` holds the id's lock while building, and the save it calls takes it too).
"""

from __future__ import annotations

import datetime
import errno
import fcntl
import json
import os
import socket
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["LockedError", "exclusive_lock", "lock_file_for", "read_holder"]


class LockedError(RuntimeError):
    """Another process holds the lock; the message names the path and that process."""

    def __init__(self, message: str, path: Path, holder: dict[str, Any] | None) -> None:
        super().__init__(message)
        self.path = path
        self.holder = holder


@dataclass
class _Held:
    fd: int
    pid: int
    depth: int


# Locks this process holds, by lock-file path. Entries carry the pid that took them: a child made
# by fork() inherits the dict but not the right to re-enter its parent's lock.
_HELD: dict[str, _Held] = {}
_HELD_GUARD = threading.Lock()


def lock_file_for(path: str | os.PathLike[str]) -> Path:
    """The lock file that guards `path`: `<parent>/.<name>.lock`."""
    target = Path(os.path.abspath(os.fspath(path)))
    if not target.name:
        raise ValueError(f"cannot lock {str(path)!r}: it names no file or folder")
    return target.parent / f".{target.name}.lock"


def read_holder(lock_file: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The holder record a lock file holds (pid, host, command, since), or None if unreadable."""
    try:
        text = Path(lock_file).read_text(encoding="utf-8")
        record = json.loads(text)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return record if isinstance(record, dict) else None


def _describe(holder: dict[str, Any] | None) -> str:
    if not holder:
        return "a process that has not written its details yet"
    return (
        f"pid {holder.get('pid')} on {holder.get('host')} since {holder.get('since')} "
        f"(command: {holder.get('command')})"
    )


def _holder_record() -> str:
    since = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    command = " ".join(sys.argv) if sys.argv and sys.argv[0] else sys.executable
    return json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "command": command, "since": since})


def _acquire(lock_file: Path, path: Path, what: str) -> int:
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            holder = read_holder(lock_file)
            for _ in range(5):  # the holder writes its record just after locking: give it a moment
                if holder:
                    break
                time.sleep(0.02)
                holder = read_holder(lock_file)
            raise LockedError(
                f"{what} {str(path)!r} is being written by {_describe(holder)}; wait for it to finish "
                f"(lock file {lock_file})",
                path,
                holder,
            ) from None
        try:
            # A releasing holder deletes the file; if ours was deleted (or replaced) after we opened
            # it, our lock guards nothing: start again on the file now at the path.
            if os.stat(lock_file).st_ino == os.fstat(fd).st_ino:
                os.ftruncate(fd, 0)
                os.pwrite(fd, _holder_record().encode(), 0)
                return fd
        except FileNotFoundError:
            pass
        os.close(fd)


@contextmanager
def exclusive_lock(path: str | os.PathLike[str], what: str) -> Iterator[Path]:
    """Hold the exclusive lock guarding `path` for the duration; yields the lock file's path.

    `what` names the thing in the error (e.g. "run directory", "dataset id"). Raises `LockedError`
    at once if another process holds it; re-entrant within one process.
    """
    target = Path(os.path.abspath(os.fspath(path)))
    lock_file = lock_file_for(target)
    key = str(lock_file)
    with _HELD_GUARD:
        held = _HELD.get(key)
        if held is not None and held.pid == os.getpid():
            held.depth += 1
        else:
            fd = _acquire(lock_file, target, what)
            _HELD[key] = _Held(fd, os.getpid(), 1)
    try:
        yield lock_file
    finally:
        with _HELD_GUARD:
            held = _HELD[key]
            held.depth -= 1
            if held.depth == 0:
                del _HELD[key]
                try:
                    os.unlink(lock_file)  # still holding the lock, so no one can be between open and check
                except FileNotFoundError:
                    pass
                os.close(held.fd)
