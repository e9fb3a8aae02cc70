"""Shared test set-up: one BLAS/torch thread per process (2-core machines oversubscribe badly), and
mypy run on a user's scripts against the focus_rs under test."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

try:  # torch is an optional (rl extra) dependency
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover - structure-only installs
    pass


@pytest.fixture
def run_mypy(tmp_path):
    """Runs mypy on the given script files against the focus_rs the tests import; returns the process.

    torch's own sources are skipped (their analysis takes minutes); focus-rs's annotations are what is
    checked. mypy finds an installed focus_rs by its py.typed marker and refuses site-packages on
    MYPYPATH, so only a source checkout (the package beside rust/) is put on MYPYPATH.
    """
    pytest.importorskip("mypy", reason="needs mypy (the `test` extra), which scripts/test.sh installs")
    import focus_rs

    python_dir = str(Path(focus_rs.__file__).resolve().parent.parent)
    env = dict(os.environ)
    if "site-packages" not in python_dir:
        env["MYPYPATH"] = python_dir
    config = tmp_path / "mypy.ini"
    config.write_text("[mypy]\nignore_missing_imports = True\n[mypy-torch.*]\nfollow_imports = skip\n")
    flags = ["--config-file", str(config), "--no-incremental", "--follow-imports=silent", "--no-error-summary"]

    def run(*scripts: Path) -> subprocess.CompletedProcess[str]:
        command = [sys.executable, "-m", "mypy", *flags, "--cache-dir", str(tmp_path / "cache"), *map(str, scripts)]
        return subprocess.run(command, capture_output=True, text=True, env=env, cwd=tmp_path)

    return run
