"""The diagnostics scripts under test are files, not a package: each test loads the one it needs."""

import importlib.util
from pathlib import Path
from types import ModuleType

import pytest

DIAGNOSTICS = Path(__file__).resolve().parents[2] / "scripts" / "diagnostics"


@pytest.fixture
def diagnostic():
    """``diagnostic("policy_gap")`` is scripts/diagnostics/policy_gap.py as a fresh module."""

    def load(name: str) -> ModuleType:
        path = DIAGNOSTICS / f"{name}.py"
        spec = importlib.util.spec_from_file_location(path.stem, path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load
