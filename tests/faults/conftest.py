"""Fault-injection suite: counts what it tried, and prints the tally at the end of the session.

Each probe is one check of one behaviour under one injected fault (a corrupt, crafted or truncated
file, a SIGKILL at a commit point or at a random moment, a second writer). `fault_log.probe(faults=k)`
records a probe that injected k faults; `fault_log.lost(what)` records data lost or half-written
(the test then fails too). The summary line reads "fault-injection: N probes, M faults, L lost".

Fast probes run by default; the random-time SIGKILL loops are marked `slow`
(run them with `pytest -m slow tests/faults`, or everything with `pytest tests/faults -m "slow or not slow"`).

The commands under test run in child processes started by the `killable_cli` fixture, which can
SIGKILL them at any commit point.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest


@dataclass
class FaultLog:
    probes: int = 0
    faults: int = 0
    losses: list[str] = field(default_factory=list)

    def probe(self, faults: int = 1) -> None:
        self.probes += 1
        self.faults += faults

    def lost(self, what: str) -> None:
        self.losses.append(what)


_LOG = FaultLog()


@pytest.fixture
def fault_log() -> FaultLog:
    return _LOG


def pytest_terminal_summary(terminalreporter, exitstatus, config):  # noqa: ANN001, ARG001
    if _LOG.probes:
        terminalreporter.write_line(
            f"fault-injection: {_LOG.probes} probes, {_LOG.faults} faults, {len(_LOG.losses)} lost"
            + ("" if not _LOG.losses else f" ({'; '.join(_LOG.losses[:5])})")
        )


# The CLI (`focus_rs.cli.main` on argv[3:]), SIGKILLed by itself at its k-th os.rename/os.replace
# (argv[1]; 0: never): every atomic write commits with one, so a test can aim at any commit point.
# With a count file (argv[2]) it writes there how many renames it made, so a clean run tells how
# many commit points there are.
KILLABLE_CLI = textwrap.dedent(
    """
    import atexit, os, signal, sys
    kill_at, count_file = int(sys.argv[1]), sys.argv[2]
    calls = [0]
    def dying(real):
        def wrapper(*args, **kwargs):
            calls[0] += 1
            if calls[0] == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
            return real(*args, **kwargs)
        return wrapper
    os.rename, os.replace = dying(os.rename), dying(os.replace)
    if count_file:
        atexit.register(lambda: open(count_file, "w").write(str(calls[0])))
    from focus_rs.cli import main
    sys.exit(main(sys.argv[3:]))
    """
)


class KillableCli:
    """Runs `focus-rs ARGS` in a child process that may SIGKILL itself at a commit point."""

    @staticmethod
    def env() -> dict[str, str]:
        """The child's environment: this one as it is now (a test's monkeypatched variables
        included), this interpreter's import path, one BLAS/torch thread."""
        threads = {name: "1" for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
        return {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path), **threads}

    @staticmethod
    def command(args: list[str], kill_at: int = 0, count_file: Path | None = None) -> list[str]:
        return [sys.executable, "-c", KILLABLE_CLI, str(kill_at), str(count_file or ""), *args]

    def run(
        self,
        args: list[str],
        kill_at: int = 0,
        count_file: Path | None = None,
        cwd: Path | None = None,
        timeout: float = 600,
    ) -> subprocess.CompletedProcess:
        command = self.command(args, kill_at, count_file)
        return subprocess.run(command, env=self.env(), cwd=cwd, capture_output=True, text=True, timeout=timeout)

    def popen(self, args: list[str], cwd: Path | None = None, **options: Any) -> subprocess.Popen:
        """The command started and left running (never killed at a commit point: the test kills it);
        its output is discarded unless ``options`` say where it goes."""
        options = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, **options}
        return subprocess.Popen(self.command(args), env=self.env(), cwd=cwd, **options)


@pytest.fixture(scope="session")
def killable_cli() -> KillableCli:
    return KillableCli()
