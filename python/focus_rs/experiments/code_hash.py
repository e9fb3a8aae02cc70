"""The code fingerprint of a cell: a hash of the code its kind runs, blind to comments and docstrings.

A result is stale when the code that made it differs from the running code, but only code that
can change the result counts. So the hash (scheme `SCHEME`) covers, per cell *scope*:

- ``structure``: the structure learner (`structure`, `large_n`, `graph`, the input checks), the
  envs (true masks), the data loaders, the utilities, the one pipeline function the cell reads its
  rows through (`training_arrays`) and the cell's own body in the worker; ``structure-lncm`` adds
  the LNCM baseline;
- ``policy``: every module a `train` run can reach (all of the package but the runner, the
  report, the command line, the theory module and the baselines) and the cell's body in the
  worker; ``policy-lncm`` adds the LNCM baseline;
- every scope: the Rust core (``rust/src``) and ``Cargo.lock`` where a checkout has them.

Python files enter as `ast.unparse` of their syntax tree with the docstrings removed (comments
never reach the tree), Rust files with their comments and layout removed. The same function
hashes a checkout on disk or any commit (`git cat-file`), so results recorded under an older
hashing scheme are judged by this one through the commit they name.

`ast.unparse` may write a construct differently in another Python minor version, so two
machines on different Pythons can disagree on a hash; the hash records its scheme, and
`focus-rs experiment verify` links hashes shown to give the same results.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import subprocess
from collections.abc import Callable, Iterable
from pathlib import Path

__all__ = [
    "SCHEME",
    "SCOPES",
    "hash_at_commit",
    "hash_of_checkout",
    "normalise_python",
    "normalise_rust",
    "scope_files",
    "scope_for",
]

SCHEME = 2

# Python entries are relative to the package folder: a folder (every .py below it), a file, or
# ``file::name`` for one top-level function or class of a file.
# What every cell runs: the package facade, the structure step and the data and env layers.
_SHARED = (
    "__init__.py",
    "_validation.py",
    "errors.py",
    "options.py",
    "structure.py",
    "large_n.py",
    "graph.py",
    "distributed/",
    "envs/",
    "data/",
    "utils/",
    "experiments/worker.py::_accuracies",
)
_STRUCTURE = (
    *_SHARED,
    "algos/stages.py::training_arrays",
    "experiments/worker.py::_structure_cell",
)
_POLICY = (
    *_SHARED,
    "algos/",
    "policies/",
    "world_models/",
    "experiments/worker.py::_policy_cell",
    "experiments/worker.py::_model_errors",
)
_LNCM = ("baselines/", "experiments/worker.py::_lncm_mask")

SCOPES: dict[str, tuple[str, ...]] = {
    "structure": _STRUCTURE,
    "structure-lncm": _STRUCTURE + _LNCM,
    "policy": _POLICY,
    "policy-lncm": _POLICY + _LNCM,
}

_PACKAGE = "python/focus_rs"
_RUST = "rust/src"
_LOCK = "Cargo.lock"


def scope_for(kind: str, method: str) -> str:
    """The scope of a cell: its kind ("policy" or "structure"), with "-lncm" for the LNCM method."""
    if kind not in ("policy", "structure"):
        raise ValueError(f"cell kind must be 'policy' or 'structure', got {kind!r}")
    return f"{kind}-lncm" if method == "lncm" else kind


# ---------------------------------------------------------------------------------------------
# normalisation
def _strip_docstrings(tree: ast.AST) -> None:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                if isinstance(body[0].value.value, str):
                    body.pop(0)
                    if not body:
                        body.append(ast.Pass())


def normalise_python(source: str, name: str | None = None, label: str = "<source>") -> str:
    """The code of a Python source without comments, docstrings or layout; ``name`` keeps only that
    top-level function or class (ValueError naming ``label`` when it is absent)."""
    tree = ast.parse(source, filename=label)
    if name is not None:
        found: list[ast.stmt] = [
            node
            for node in tree.body
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.name == name
        ]
        if not found:
            raise ValueError(f"{label}: no top-level function or class {name!r} to hash")
        tree = ast.Module(body=found, type_ignores=[])
    _strip_docstrings(tree)
    return ast.unparse(tree)


def _is_word(c: str) -> bool:
    return c.isalnum() or c == "_"


def _raw_string_end(text: str, i: int) -> int | None:
    """End (exclusive) of a raw string literal starting at ``text[i] == 'r'``, or None if it is not one."""
    j = i + 1
    hashes = 0
    while j < len(text) and text[j] == "#":
        hashes += 1
        j += 1
    if j >= len(text) or text[j] != '"':
        return None
    close = '"' + "#" * hashes
    end = text.find(close, j + 1)
    return len(text) if end < 0 else end + len(close)


def normalise_rust(source: str) -> str:
    """Rust source without its comments (line, nested block, doc) and its layout: whitespace
    outside string and char literals is kept only where it separates two words; literals are kept
    byte for byte."""
    out: list[str] = []
    i, n = 0, len(source)
    pending_space = False

    def emit(piece: str) -> None:
        nonlocal pending_space
        # Whitespace separates tokens only between two word characters (`let x`); elsewhere
        # (`a + b` and `a+b`) it is layout, which formatting changes.
        if pending_space and out and _is_word(out[-1][-1]) and _is_word(piece[0]):
            out.append(" ")
        pending_space = False
        out.append(piece)

    while i < n:
        c = source[i]
        if source.startswith("//", i):
            end = source.find("\n", i)
            i = n if end < 0 else end
            pending_space = True
        elif source.startswith("/*", i):
            depth, i = 1, i + 2
            while i < n and depth:
                if source.startswith("/*", i):
                    depth, i = depth + 1, i + 2
                elif source.startswith("*/", i):
                    depth, i = depth - 1, i + 2
                else:
                    i += 1
            pending_space = True
        elif c.isspace():
            pending_space = True
            i += 1
        elif c == '"':
            j = i + 1
            while j < n and source[j] != '"':
                j += 2 if source[j] == "\\" else 1
            emit(source[i : j + 1])
            i = j + 1
        elif c in "rb" and (i == 0 or not (source[i - 1].isalnum() or source[i - 1] == "_")):
            start = i + 1 if c == "b" and source.startswith("br", i) else i
            raw_end = _raw_string_end(source, start) if source[start] == "r" else None
            if raw_end is not None:
                emit(source[i:raw_end])
                i = raw_end
            elif c == "b" and i + 1 < n and source[i + 1] in "\"'":
                emit("b")  # a byte string or byte char: the literal follows
                i += 1
            else:
                j = i
                while j < n and (source[j].isalnum() or source[j] == "_"):
                    j += 1
                emit(source[i:j])
                i = j
        elif c == "'":
            # A char literal ('a', '\n', '\u{1F600}') or a lifetime / label ('a, 'static).
            if i + 1 < n and source[i + 1] == "\\":
                end = source.find("'", i + 2 if source[i + 2 : i + 3] != "'" else i + 3)
                end = n - 1 if end < 0 else end
            elif i + 2 < n and source[i + 2] == "'":
                end = i + 2
            else:
                end = i
            emit(source[i : end + 1])
            i = end + 1
        elif c.isalnum() or c == "_":
            j = i
            while j < n and (source[j].isalnum() or source[j] == "_"):
                j += 1
            emit(source[i:j])
            i = j
        else:
            emit(c)
            i += 1
    return "".join(out)


# ---------------------------------------------------------------------------------------------
# file selection and hashing over a tree (a checkout on disk or a commit)
def scope_files(scope: str, listing: Iterable[str]) -> list[tuple[str, str | None]]:
    """(repository path, name or None) of every source the scope covers, from a listing of the
    repository's files (paths relative to its root), sorted."""
    if scope not in SCOPES:
        raise ValueError(f"unknown code scope {scope!r}; one of {sorted(SCOPES)}")
    files = sorted(set(listing))
    picked: set[tuple[str, str | None]] = set()
    for entry in SCOPES[scope]:
        path, _, name = entry.partition("::")
        full = f"{_PACKAGE}/{path}"
        if full.endswith("/"):
            picked.update((f, None) for f in files if f.startswith(full) and f.endswith(".py"))
        elif full in files:
            picked.add((full, name or None))
        elif name:
            raise ValueError(f"code scope {scope!r}: {full} (for {name}) is not in the tree")
    picked.update((f, None) for f in files if f.startswith(_RUST + "/") and f.endswith(".rs"))
    if _LOCK in files:
        picked.add((_LOCK, None))
    return sorted(picked, key=lambda item: (item[0], item[1] or ""))


def _digest(items: list[tuple[str, str | None]], read: Callable[[str], str]) -> str:
    digest = hashlib.sha256(f"focus-rs code hash, scheme {SCHEME}\0".encode())
    for path, name in items:
        text = read(path)
        if path.endswith(".py"):
            body = normalise_python(text, name, label=path)
        elif path.endswith(".rs"):
            body = normalise_rust(text)
        else:
            body = text
        label = path if name is None else f"{path}::{name}"
        digest.update(label.encode() + b"\0" + body.encode() + b"\0")
    return digest.hexdigest()


def covered(items: list[tuple[str, str | None]]) -> list[str]:
    """What a hash covers, in words for the result file: "python", and "rust" when Rust sources count."""
    return ["python", *(["rust"] if any(p.startswith(_RUST + "/") for p, _ in items) else [])]


def hash_of_checkout(package_dir: Path, repo_root: Path | None, scope: str) -> tuple[str, list[str]]:
    """(hash, covers) of the scope's sources on disk: the package folder (a checkout's
    ``python/focus_rs`` or an installed package) and, for a checkout, its root (Rust, Cargo.lock)."""
    files = {f"{_PACKAGE}/{p.relative_to(package_dir).as_posix()}": p for p in package_dir.rglob("*.py")}
    if repo_root is not None:
        files.update({p.relative_to(repo_root).as_posix(): p for p in (repo_root / _RUST).rglob("*.rs")})
        if (repo_root / _LOCK).is_file():
            files[_LOCK] = repo_root / _LOCK
    items = scope_files(scope, files)
    return _digest(items, lambda path: files[path].read_text(encoding="utf-8")), covered(items)


@functools.lru_cache(maxsize=64)
def hash_at_commit(root: str, commit: str, scope: str) -> str | None:
    """The scope's hash at a commit of the repository at ``root`` (its files read with one
    ``git cat-file --batch``), or None when git or the commit is not available there."""
    try:
        tree = _git(root, "ls-tree", "-r", commit, "--", _PACKAGE, _RUST, _LOCK)
        blobs = {}
        for line in tree.splitlines():
            meta, path = line.split("\t", 1)
            _mode, kind, sha = meta.split()
            if kind == "blob":
                blobs[path] = sha
        items = scope_files(scope, blobs)
        texts = _cat_blobs(root, [blobs[path] for path, _ in items])
        return _digest(items, lambda path: texts[blobs[path]])
    except (OSError, subprocess.SubprocessError, ValueError, SyntaxError, UnicodeDecodeError):
        return None


def _git(root: str, *args: str) -> str:
    return subprocess.run(
        ["git", "-C", root, *args], capture_output=True, text=True, timeout=60, check=True, encoding="utf-8"
    ).stdout


def _cat_blobs(root: str, shas: list[str]) -> dict[str, str]:
    """The text of each blob, read in one ``git cat-file --batch`` (header line, body, newline)."""
    unique = sorted(set(shas))
    raw = subprocess.run(
        ["git", "-C", root, "cat-file", "--batch"],
        input="".join(f"{sha}\n" for sha in unique).encode(),
        capture_output=True,
        timeout=60,
        check=True,
    ).stdout
    texts, at = {}, 0
    for sha in unique:
        header_end = raw.index(b"\n", at)
        name, kind, size = raw[at:header_end].decode().split()
        if kind != "blob" or name != sha:
            raise ValueError(f"git cat-file: {sha} is not a blob")
        body_start = header_end + 1
        texts[sha] = raw[body_start : body_start + int(size)].decode("utf-8")
        at = body_start + int(size) + 1
    return texts
