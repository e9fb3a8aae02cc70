import subprocess
import sys

import focus_rs


def test_version_matches_rust_core():
    from focus_rs import _core

    assert focus_rs.__version__ == _core.__version__
    assert focus_rs.__version__.count(".") == 2


def test_cli_version():
    out = subprocess.run(
        [sys.executable, "-m", "focus_rs.cli", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == f"focus-rs {focus_rs.__version__}"
