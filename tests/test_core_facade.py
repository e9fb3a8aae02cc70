"""The compiled core is private: the package reaches `focus_rs._core` only through its facade modules."""

from __future__ import annotations

import ast
from pathlib import Path

import focus_rs

PACKAGE = Path(focus_rs.__file__).resolve().parent

# The facade (errors, limits and options, the structure API) and the large-n route's own binding users.
MODULES_THAT_MAY_IMPORT_THE_CORE = {
    "__init__.py",
    "errors.py",
    "options.py",
    "structure.py",
    "large_n.py",
    "distributed/ray_backend.py",
}


def imports_the_core(source: str) -> bool:
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            if node.module == "focus_rs._core" or (
                node.module == "focus_rs" and any(alias.name == "_core" for alias in node.names)
            ):
                return True
        elif isinstance(node, ast.Import) and any(alias.name == "focus_rs._core" for alias in node.names):
            return True
    return False


def test_the_detector_sees_each_import_form():
    assert imports_the_core("from focus_rs._core import InvalidInputError")
    assert imports_the_core("from focus_rs import _core")
    assert imports_the_core("def f():\n    import focus_rs._core\n")
    assert not imports_the_core("from focus_rs.errors import InvalidInputError")


def test_only_the_facade_imports_the_core():
    offenders = sorted(
        str(path.relative_to(PACKAGE))
        for path in PACKAGE.rglob("*.py")
        if str(path.relative_to(PACKAGE)) not in MODULES_THAT_MAY_IMPORT_THE_CORE
        and imports_the_core(path.read_text(encoding="utf-8"))
    )
    assert offenders == []
