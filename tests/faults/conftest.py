"""Fault-injection suite: counts what it tried, and prints the tally at the end of the session.

Each probe is one check of one behaviour under one injected fault (a corrupt, crafted or truncated
file, a SIGKILL at a commit point or at a random moment, a second writer). `fault_log.probe(faults=k)`
records a probe that injected k faults; `fault_log.lost(what)` records data lost or half-written
(the test then fails too). The summary line reads "fault-injection: N probes, M faults, L lost".

Fast probes run by default; the random-time SIGKILL loops are marked `slow`
(run them with `pytest -m slow tests/faults`, or everything with `pytest tests/faults -m "slow or not slow"`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
