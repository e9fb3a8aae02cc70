"""Shared set-up of the runner tests: the shipped tiny spec, run once per module into a temporary
folder (its dataset is built there on demand: the spec's relative paths are taken from the
current directory)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
TINY_SPEC = REPO / "experiments" / "tiny.toml"


@pytest.fixture(scope="session")
def tiny_spec_path() -> Path:
    return TINY_SPEC


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """The tiny spec run once on the local backend with 2 workers: (workdir, summary, results folder)."""
    pytest.importorskip("torch", reason="needs torch (the `rl` extra), which scripts/test.sh installs")
    from focus_rs.experiments import load_spec, run_experiment

    workdir = tmp_path_factory.mktemp("tiny")
    old = os.getcwd()
    os.chdir(workdir)
    try:
        summary = run_experiment(load_spec(TINY_SPEC), workers=2, log=lambda line: None)
    finally:
        os.chdir(old)
    return workdir, summary, workdir / "results" / "tiny"
