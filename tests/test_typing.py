"""A user's script type-checks against the package: a mistyped option is a mypy error naming the argument.

mypy runs through its API on small scripts, against the focus_rs that the tests import.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

import focus_rs

mypy_api = pytest.importorskip("mypy.api", reason="needs mypy.api (the `test` extra), which scripts/test.sh installs")

PREAMBLE = """\
import numpy as np
import focus_rs

x = np.random.default_rng(0).normal(size=(200, 2))
"""


@pytest.fixture(scope="module")
def mypy_config(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A config of our own (none of the repository's settings) that finds the focus_rs under test, and a cache."""
    folder = tmp_path_factory.mktemp("mypy")
    package_parent = Path(focus_rs.__file__).resolve().parent.parent
    lines = ["[mypy]", "follow_imports = silent", "ignore_missing_imports = True"]
    if package_parent.name not in ("site-packages", "dist-packages"):  # mypy refuses site-packages on its path
        lines.append(f"mypy_path = {package_parent}")
    config = folder / "mypy.ini"
    config.write_text("\n".join(lines) + "\n")
    return config, folder / "cache"


def run_mypy(script: str, tmp_path: Path, mypy_config: tuple[Path, Path]) -> tuple[int, str]:
    config, cache = mypy_config
    path = tmp_path / "user_script.py"
    path.write_text(PREAMBLE + textwrap.dedent(script))
    stdout, stderr, status = mypy_api.run([str(path), "--config-file", str(config), "--cache-dir", str(cache)])
    return status, stdout + stderr


def test_a_mistyped_test_name_fails_with_an_error_naming_the_argument(tmp_path, mypy_config):
    status, output = run_mypy('focus_rs.discover_structure(x, None, x, test="kcii")\n', tmp_path, mypy_config)
    assert status == 1, output
    assert 'Argument "test" to "discover_structure" has incompatible type "Literal[\'kcii\']"' in output, output


def test_the_correct_calls_pass(tmp_path, mypy_config):
    script = """\
    structure = focus_rs.discover_structure(
        x, None, x, test="fisherz", rule="all", threshold=("fdr", 0.1), target="delta", kernel_width=0.5
    )
    print(structure.mask.sum())
    result = focus_rs.kci_test(x[:, 0], x[:, 1], kernel_width="median", null="spectral")
    print(result.pvalue)
    options = focus_rs.DiscoverOptions(threshold="gap", large_n="block", backend="ray")
    print(focus_rs.discover_structure(x, None, x, **options.keywords()).n_edges)
    """
    status, output = run_mypy(script, tmp_path, mypy_config)
    assert status == 0, output


@pytest.mark.parametrize(
    "call, argument",
    [
        ('focus_rs.kci_test(x[:, 0], x[:, 1], null="gama")', '"null" to "kci_test"'),
        ('focus_rs.kci_test(x[:, 0], x[:, 1], kernel_width="medain")', '"kernel_width" to "kci_test"'),
        ('focus_rs.discover_structure(x, None, x, threshold="bonferroni")', '"threshold" to "discover_structure"'),
        ('focus_rs.DiscoverOptions(rule="temporl")', '"rule" to "DiscoverOptions"'),
    ],
)
def test_other_mistyped_choices_are_caught(tmp_path, mypy_config, call, argument):
    status, output = run_mypy(call + "\n", tmp_path, mypy_config)
    assert status == 1 and f"Argument {argument}" in output, output
