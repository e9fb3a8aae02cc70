"""exclusive_lock: one holder at a time across processes, the holder named, released on exit and death."""

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import pytest

from focus_rs.utils.locking import LockedError, exclusive_lock, lock_file_for, read_holder

# A child that takes the lock, says so on stdout, then sleeps until killed (or exits after `hold` s).
HOLDER = textwrap.dedent(
    """
    import sys, time
    from focus_rs.utils.locking import exclusive_lock
    with exclusive_lock(sys.argv[1], "test thing"):
        print("locked", flush=True)
        time.sleep(float(sys.argv[2]))
    """
)


def start_holder(path, hold: float) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(path), str(hold)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_second_process_fails_at_once_naming_the_holder(tmp_path):
    target = tmp_path / "run"
    proc = start_holder(target, 60)
    try:
        start = time.monotonic()
        with pytest.raises(LockedError) as info:
            with exclusive_lock(target, "run directory"):
                pass
        assert time.monotonic() - start < 2.0  # non-blocking
        message = str(info.value)
        assert str(target) in message and "run directory" in message
        assert f"pid {proc.pid}" in message and socket.gethostname() in message
        assert "-c" in message  # the holder's command line
        assert info.value.holder["pid"] == proc.pid and info.value.holder["since"]
        assert isinstance(info.value, RuntimeError)
    finally:
        proc.kill()
        proc.wait()


def test_sigkill_releases_the_lock(tmp_path):
    target = tmp_path / "ds"
    proc = start_holder(target, 60)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert lock_file_for(target).exists()  # the dead holder's record stays behind, harmless
    with exclusive_lock(target, "dataset id") as lock_file:
        assert read_holder(lock_file)["pid"] == os.getpid()
    assert not lock_file.exists()


def test_clean_exit_releases_and_removes_the_lock_file(tmp_path):
    target = tmp_path / "x"
    proc = start_holder(target, 0.1)
    assert proc.wait(timeout=30) == 0
    assert not lock_file_for(target).exists()
    with exclusive_lock(target, "thing"):
        pass


def test_released_when_the_body_raises_and_reentrant_in_one_process(tmp_path):
    target = tmp_path / "y"
    with pytest.raises(KeyError):
        with exclusive_lock(target, "thing"):
            with exclusive_lock(target, "thing"):  # re-entrant
                assert lock_file_for(target).exists()
            assert lock_file_for(target).exists()  # still held by the outer block
            raise KeyError("boom")
    assert not lock_file_for(target).exists()
    with exclusive_lock(target, "thing"):
        pass


def test_forked_child_does_not_inherit_the_right_to_reenter(tmp_path):
    target = tmp_path / "z"
    with exclusive_lock(target, "thing"):
        pid = os.fork()
        if pid == 0:  # child: must be refused although its parent holds the lock
            try:
                with exclusive_lock(target, "thing"):
                    os._exit(1)
            except LockedError:
                os._exit(0)
            os._exit(2)
        _, status = os.waitpid(pid, 0)
        assert os.WEXITSTATUS(status) == 0


def test_lock_file_sits_next_to_the_path_and_creates_nothing_else(tmp_path):
    target = tmp_path / "sub" / "run"
    assert lock_file_for(target) == tmp_path / "sub" / ".run.lock"
    with exclusive_lock(target, "thing"):
        assert not target.exists()
    assert [p.name for p in (tmp_path / "sub").iterdir()] == []
