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


def test_structure_layer_and_cli_do_not_import_the_rl_stack():
    # Structure-only users install no RL stack: `import focus_rs` and building the whole CLI
    # must not import torch (gymnasium is imported only to register the car env).
    code = (
        "import sys, focus_rs, focus_rs.cli as cli; cli.build_parser(); "
        "print('torch' in sys.modules, 'focus_rs.policies' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
