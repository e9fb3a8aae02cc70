"""The code fingerprint of results: blind to comments and docstrings, scoped to what a cell's kind
runs, and able to judge results recorded under an older scheme through their commit."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from focus_rs.experiments import results
from focus_rs.experiments.code_hash import SCOPES, hash_at_commit, hash_of_checkout, normalise_python, normalise_rust
from focus_rs.experiments.results import RESULT_FORMAT, code_identity, recorded_hash, result_status, write_result

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def tree(tmp_path) -> Path:
    """A copy of the checkout's hashed sources (package Python, rust/src, Cargo.lock)."""
    root = tmp_path / "checkout"
    shutil.copytree(
        REPO / "python" / "focus_rs",
        root / "python" / "focus_rs",
        ignore=shutil.ignore_patterns("*.so", "__pycache__", "*.pyc"),
    )
    shutil.copytree(REPO / "rust" / "src", root / "rust" / "src")
    shutil.copy(REPO / "Cargo.lock", root / "Cargo.lock")
    return root


def hashes(root: Path) -> dict[str, str]:
    return {scope: hash_of_checkout(root / "python" / "focus_rs", root, scope)[0] for scope in SCOPES}


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, f"{old!r} not in {path}"
    path.write_text(text.replace(old, new, 1))


def test_python_normalisation_drops_comments_docstrings_and_layout():
    base = 'def f(x):\n    """Doc."""\n    return x + 1\n'
    same = '# a comment\ndef f(x):  # why\n    """Another doc,\n    two lines."""\n    return (x +\n            1)\n'
    assert normalise_python(base) == normalise_python(same)
    assert normalise_python(base) != normalise_python(base.replace("+ 1", "+ 2"))
    # A docstring-only body still parses back to a function.
    assert normalise_python('def g():\n    """Only a doc."""\n') == "def g():\n    pass"
    assert normalise_python(base + "def h():\n    return 0\n", "h") == "def h():\n    return 0"
    with pytest.raises(ValueError, match="no top-level function or class 'missing'"):
        normalise_python(base, "missing", label="m.py")


def test_rust_normalisation_drops_comments_but_keeps_literals():
    base = 'fn f(x: u32) -> u32 { x + 1 }\nlet s = "a // b /* c */";\n'
    same = (
        "/// Doc.\n//! Module doc.\nfn f(x: u32)   -> u32 {\n    // why\n    x + /* nested /* inner */ */ 1\n}\n"
        'let s = "a // b /* c */";\n'
    )
    assert normalise_rust(base) == normalise_rust(same)
    assert '"a // b /* c */"' in normalise_rust(base)
    assert normalise_rust(base) != normalise_rust(base.replace("+ 1", "+ 2"))
    assert normalise_rust(base) != normalise_rust(base.replace("a // b", "a // B"))
    # Raw strings, char literals and lifetimes.
    text = "fn g<'a>(s: &'a str) -> char { let r = r#\"x \"// y\"#; '\\'' }"
    assert normalise_rust(text) == "fn g<'a>(s:&'a str)->char{let r=r#\"x \"// y\"#;'\\''}"
    assert normalise_rust("let ab = 1;") != normalise_rust("let a b = 1;")


def test_comment_and_docstring_edits_keep_every_hash(tree):
    before = hashes(tree)
    edit(tree / "python/focus_rs/structure.py", '"""', '"""A new first line of the docstring.\n')
    edit(tree / "python/focus_rs/algos/mopo.py", "\nclass ", "\n# A new comment on the class below.\nclass ")
    edit(tree / "rust/src/kci.rs", "\nfn ", "\n// A new comment.\n/* and a block */\nfn ")
    assert hashes(tree) == before


def test_a_code_edit_stales_what_runs_it_and_an_algos_edit_no_structure_cell(tree):
    before = hashes(tree)
    edit(tree / "python/focus_rs/algos/mopo.py", "epochs: int = 1000", "epochs: int = 999")
    after = hashes(tree)
    assert after["policy"] != before["policy"] and after["policy-lncm"] != before["policy-lncm"]
    assert after["structure"] == before["structure"] and after["structure-lncm"] == before["structure-lncm"]

    edit(tree / "python/focus_rs/baselines/lncm.py", "import math", "import math\n\nEXTRA = 1")
    lncm = hashes(tree)
    assert lncm["structure-lncm"] != after["structure-lncm"] and lncm["policy-lncm"] != after["policy-lncm"]
    assert lncm["structure"] == after["structure"] and lncm["policy"] == after["policy"]

    edit(tree / "python/focus_rs/structure.py", "import json", "import json\n\nEXTRA = 1")
    structure = hashes(tree)
    assert all(structure[s] != lncm[s] for s in SCOPES)

    # The row reader of structure cells is covered, the rest of its module is not.
    stages = tree / "python/focus_rs/algos/stages.py"
    edit(stages, 'if arrays["actions"].ndim == 1:', 'if arrays["actions"].ndim <= 1:')
    rows = hashes(tree)
    assert rows["structure"] != structure["structure"]
    edit(stages, '_log = get_logger("focus_rs.train")', '_log = get_logger("focus_rs.train2")')
    assert hashes(tree)["structure"] == rows["structure"] != hashes(tree)["policy"]

    # The Rust core counts for every scope; the runner, the report and the theory do for none.
    edit(tree / "rust/src/kci.rs", "\nfn ", "\nconst EXTRA: u8 = 1;\nfn ")
    rust = hashes(tree)
    assert all(rust[s] != structure[s] for s in SCOPES)
    for name in ("experiments/report.py", "experiments/runner.py", "theory.py", "cli.py"):
        (tree / "python/focus_rs" / name).write_text("EXTRA = 1\n")
    assert hashes(tree) == rust


def _result(kind: str, method: str, code: dict) -> dict:
    return {
        "format": RESULT_FORMAT,
        "cell": f"{method}__x__s0",
        "kind": kind,
        "method": method,
        "dataset": "x",
        "seed": 0,
        "config_fingerprint": "c" * 64,
        "settings_fingerprint": "s" * 64,
        "code_version": code,
    }


def _use_checkout(monkeypatch, root: Path) -> None:
    """Make `code_version` and `recorded_hash` see ``root`` as the running checkout."""
    monkeypatch.setattr(results, "_PACKAGE_DIR", root / "python" / "focus_rs")
    monkeypatch.setattr(results, "_repo_root", lambda: root)
    results.code_version.cache_clear()
    monkeypatch.setattr(results, "_git_state", lambda root: (None, None))


@pytest.fixture(autouse=True)
def _fresh_code_version_cache():
    yield
    results.code_version.cache_clear()


def test_result_status_follows_code_edits_of_the_cells_scope(tree, tmp_path, monkeypatch):
    _use_checkout(monkeypatch, tree)
    folder = tmp_path / "results" / "exp"
    structure = write_result(_result("structure", "focus", results.code_version("structure")), folder / "s.json")
    policy = write_result(_result("policy", "focus", results.code_version("policy")), folder / "p.json")
    assert result_status(structure, "c" * 64)[0] == result_status(policy, "c" * 64)[0] == "fresh"

    edit(tree / "python/focus_rs/algos/mopo.py", "\nclass ", "\n# only a comment\nclass ")
    results.code_version.cache_clear()
    assert result_status(structure, "c" * 64)[0] == result_status(policy, "c" * 64)[0] == "fresh"

    edit(tree / "python/focus_rs/algos/mopo.py", "epochs: int = 1000", "epochs: int = 999")
    results.code_version.cache_clear()
    assert result_status(structure, "c" * 64) == ("fresh", "up to date")
    status, why = result_status(policy, "c" * 64)
    assert status == "stale" and "code changed" in why


def test_older_scheme_results_are_rehashed_from_their_clean_commit(tree, tmp_path, monkeypatch):
    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(tree), "-c", "user.name=t", "-c", "user.email=t@t", *args],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()

    git("init", "-q")
    git("add", "-A")
    git("commit", "-q", "-m", "one")
    commit = git("rev-parse", "HEAD")
    _use_checkout(monkeypatch, tree)
    assert hash_at_commit(str(tree), commit, "policy") == results.code_version("policy")["source_hash"]

    old = {"git_commit": commit, "git_dirty": False, "source_hash": "e" * 64, "package": "0.1.0"}
    folder = tmp_path / "results" / "exp"
    path = write_result(_result("policy", "lncm", old), folder / "old.json")
    assert recorded_hash(results.read_result(path)) == (
        results.code_version("policy-lncm")["source_hash"],
        f"rehashed from commit {commit[:12]}",
    )
    assert result_status(path, "c" * 64)[0] == "fresh"
    # Not rehashable: a dirty tree, or a commit this checkout lacks.
    dirty = write_result(_result("policy", "lncm", {**old, "git_dirty": True}), folder / "dirty.json")
    status, why = result_status(dirty, "c" * 64)
    assert status == "stale" and "without a clean commit" in why
    absent = write_result(_result("policy", "lncm", {**old, "git_commit": "1" * 40}), folder / "absent.json")
    status, why = result_status(absent, "c" * 64)
    assert status == "stale" and "not in this checkout" in why


def test_equivalences_link_hashes_transitively(tmp_path):
    import json

    assert code_identity("b" * 64, tmp_path) == "b" * 64
    links = [{"hashes": ["b" * 64, "c" * 64]}, {"hashes": ["c" * 64, "a" * 64]}]
    (tmp_path / results.EQUIVALENCES).write_text(json.dumps({"format": 1, "links": links}))
    assert code_identity("b" * 64, tmp_path) == code_identity("c" * 64, tmp_path) == "a" * 64
    assert code_identity("d" * 64, tmp_path) == "d" * 64
    assert code_identity(None, tmp_path) is None
    (tmp_path / results.EQUIVALENCES).write_text("{}")
    with pytest.raises(ValueError, match="equivalences file"):
        code_identity("b" * 64, tmp_path)


def test_shipped_results_of_a_clean_commit_are_rehashed():
    """A stored Table 1 result (recorded before this scheme) is judged through its commit."""
    if not (REPO / ".git").exists():
        pytest.skip("needs the git checkout")
    shipped = sorted((REPO / "results" / "table1").glob("focus__*.json"))
    if not shipped:
        pytest.skip("no stored Table 1 results")
    result = results.read_result(shipped[0])
    # The repository holding the results, which need not be where the package is installed.
    rehashed, how = recorded_hash(result, root=REPO)
    assert rehashed is not None and how.startswith("rehashed from commit"), how


_LOADED = """
import json, sys
import focus_rs, focus_rs.structure, focus_rs.large_n, focus_rs.data, focus_rs.envs
structure = sorted(m for m in sys.modules if m.startswith("focus_rs"))
import focus_rs.algos.pipeline, focus_rs.experiments.worker
policy = sorted(m for m in sys.modules if m.startswith("focus_rs"))
print(json.dumps({"structure": structure, "policy": policy}))
"""


def test_each_scope_covers_every_package_module_its_cells_import():
    # A module the structure step or a train run imports but the scope leaves out would let its
    # edits leave stale results looking fresh.
    import json
    import sys

    from focus_rs.experiments import code_hash

    package = Path(code_hash.__file__).resolve().parents[1]
    loaded = json.loads(
        subprocess.run([sys.executable, "-c", _LOADED], capture_output=True, text=True, check=True).stdout
    )
    listing = [f"python/focus_rs/{p.relative_to(package).as_posix()}" for p in package.rglob("*.py")]
    # Whole files only: a module hashed for one function (the worker, stages) counts as covered.
    runner_side = ("focus_rs._core", "focus_rs.experiments", "focus_rs.commands", "focus_rs.cli")
    for scope, modules in loaded.items():
        files = {path for path, _ in code_hash.scope_files(scope, listing)}
        for module in modules:
            if module.startswith(runner_side) and module not in ("focus_rs.experiments.worker",):
                continue
            parts = module.split(".")[1:]
            candidates = [f"python/focus_rs/{'/'.join(parts)}.py", f"python/focus_rs/{'/'.join(parts)}/__init__.py"]
            if not parts:
                candidates = ["python/focus_rs/__init__.py"]
            assert any(c in files for c in candidates), f"scope {scope!r} does not cover {module}"
