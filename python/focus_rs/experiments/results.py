"""Result files: one small JSON per finished cell under ``results/<experiment>/<cell>.json``.

They are meant to be committed (run directories are not), so each holds everything the report
needs: the per-epoch evaluation curve raw and normalised, the final evaluation, the mask and its
accuracy against each true-mask kind, the cell's config and settings fingerprints, the code
version, seconds. A result is *fresh* when its config fingerprint equals the cell's current one
and its code fingerprint equals the running code's; otherwise it is *stale*.
"""

from __future__ import annotations

import functools
import importlib.metadata
import json
import platform
import subprocess
from pathlib import Path
from typing import Any

from focus_rs.experiments.code_hash import SCHEME, hash_at_commit, hash_of_checkout, scope_for

__all__ = [
    "EQUIVALENCES",
    "NUMERIC_LIBRARIES",
    "RESULT_FORMAT",
    "VOLATILE_FIELDS",
    "code_identity",
    "code_version",
    "libraries_difference",
    "library_versions",
    "read_equivalences",
    "read_result",
    "read_results",
    "recorded_hash",
    "result_scope",
    "result_status",
    "write_result",
]

RESULT_FORMAT = 1
#: Fields that differ between two runs of the same cell on different machines or backends.
VOLATILE_FIELDS = ("seconds", "host", "finished_at", "worker_pid", "run_dir")
#: The file of an experiment folder that links code hashes shown to give the same results.
EQUIVALENCES = "equivalences.json"
#: The libraries whose version can change a cell's floats for the same code and seed (torch's
#: kernels and einsum paths, numpy's and scipy's routines, the simulators); recorded with the code.
NUMERIC_LIBRARIES = ("numpy", "scipy", "torch", "gymnasium", "mujoco")

_PACKAGE_DIR = Path(__file__).resolve().parent.parent


def _repo_root() -> Path | None:
    """The checkout the package runs from (None for an installed package)."""
    root = _PACKAGE_DIR.parent.parent
    return root if (root / "rust" / "src").is_dir() and _PACKAGE_DIR == root / "python" / "focus_rs" else None


@functools.lru_cache(maxsize=1)
def library_versions() -> dict[str, str | None]:
    """Python's version and the installed version of each of `NUMERIC_LIBRARIES` (None: not
    installed), read from the package metadata without importing them."""
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for name in NUMERIC_LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def libraries_difference(stored: dict[str, Any], current: dict[str, Any]) -> str:
    """Why two code versions' libraries may give other floats: the versions that differ
    ("torch 2.9.0 -> 2.16.0"), that the stored one records none, or "" when they agree."""
    before, now = stored.get("libraries"), current.get("libraries")
    if not isinstance(before, dict) or not isinstance(now, dict):
        return "the stored result records no library versions (a different torch, numpy or scipy changes the floats)"
    changed = [f"{name} {before.get(name)} -> {now.get(name)}" for name in now if before.get(name) != now.get(name)]
    return ", ".join(changed)


@functools.lru_cache(maxsize=8)
def code_version(scope: str = "policy") -> dict[str, Any]:
    """The running code as a cell of ``scope`` sees it (`focus_rs.experiments.code_hash`): package
    version, git commit (None outside a checkout), dirty flag, and ``source_hash``, the hash of
    the code that scope runs, with its scheme; staleness compares ``source_hash``. ``libraries``
    records the versions of the numeric libraries (`library_versions`): the same code and seed
    reproduce bit for bit only with the same ones, so a result says what it was made with."""
    import focus_rs

    root = _repo_root()
    source_hash, covers = hash_of_checkout(_PACKAGE_DIR, root, scope)
    commit, dirty = _git_state(root) if root is not None else (None, None)
    return {
        "package": focus_rs.__version__,
        "git_commit": commit,
        "git_dirty": dirty,
        "source_hash": source_hash,
        "source_hash_scheme": SCHEME,
        "source_hash_scope": scope,
        "source_hash_covers": covers,
        "libraries": library_versions(),
    }


def result_scope(result: dict[str, Any]) -> str:
    """The code scope of a result (its kind and method)."""
    return scope_for(str(result.get("kind", "policy")), str(result["method"]))


def recorded_hash(result: dict[str, Any], root: Path | None = None) -> tuple[str | None, str]:
    """The code hash of a result under today's scheme, and how it was found.

    A result of this scheme carries it; an older one is rehashed from the commit it names, when
    that commit was clean and the repository at ``root`` (default: the checkout the package runs
    from) has it (None, with the reason, otherwise)."""
    code = result["code_version"]
    if code.get("source_hash_scheme") == SCHEME:
        if code.get("source_hash_scope", result_scope(result)) != result_scope(result):
            return None, f"code hash of scope {code.get('source_hash_scope')!r}, not {result_scope(result)!r}"
        return code.get("source_hash"), "recorded"
    commit, root = code.get("git_commit"), root if root is not None else _repo_root()
    if not commit or code.get("git_dirty") is not False:
        return None, "code hash of an older scheme, without a clean commit to rehash"
    if root is None:
        return None, f"code hash of an older scheme; commit {str(commit)[:12]} cannot be rehashed outside a checkout"
    rehashed = hash_at_commit(str(root), str(commit), result_scope(result))
    if rehashed is None:
        return None, f"code hash of an older scheme; commit {str(commit)[:12]} is not in this checkout"
    return rehashed, f"rehashed from commit {str(commit)[:12]}"


def read_equivalences(folder: str | Path) -> list[dict[str, Any]]:
    """The links of an experiment folder's equivalences file (empty when there is none)."""
    path = Path(folder) / EQUIVALENCES
    if not path.is_file():
        return []
    try:
        value = json.loads(path.read_text())
        links = value["links"]
        if not isinstance(links, list) or not all(len(link["hashes"]) == 2 for link in links):
            raise TypeError("links must be a list of {hashes: [a, b], ...}")
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"equivalences file {path}: cannot read ({exc})") from exc
    return list(links)


def code_identity(source_hash: str | None, folder: str | Path | None) -> str | None:
    """The representative of ``source_hash``'s class of hashes linked by the folder's
    equivalences (the smallest hash of the class): two hashes are the same code iff their
    identities are equal."""
    if source_hash is None:
        return None
    links = read_equivalences(folder) if folder is not None else []
    members, frontier = {source_hash}, [source_hash]
    while frontier:
        current = frontier.pop()
        for link in links:
            a, b = link["hashes"]
            for x, y in ((a, b), (b, a)):
                if x == current and y not in members:
                    members.add(y)
                    frontier.append(y)
    return min(members)


def _git_state(root: Path) -> tuple[str | None, bool | None]:
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--", "python", "rust"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return None, None
    return commit or None, bool(status.strip())


def write_result(result: dict[str, Any], path: str | Path) -> Path:
    """Write a result file atomically (temporary file, fsync, rename): a kill leaves the old or the new."""
    from focus_rs.utils.checkpoint import atomic_write_bytes

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_bytes((json.dumps(result, indent=1, sort_keys=True) + "\n").encode(), path)


def read_result(path: str | Path) -> dict[str, Any]:
    """One result file; ValueError naming the file when it is not a result of this format."""
    path = Path(path)
    try:
        value = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"result file {path}: cannot read ({exc})") from exc
    if not isinstance(value, dict) or value.get("format") != RESULT_FORMAT:
        raise ValueError(f"result file {path}: not a focus-rs experiment result of format {RESULT_FORMAT}")
    for key in ("cell", "method", "dataset", "seed", "config_fingerprint", "code_version"):
        if key not in value:
            raise ValueError(f"result file {path}: field {key!r} missing")
    return value


def read_results(folder: str | Path) -> list[dict[str, Any]]:
    """All result files of one experiment folder, sorted by cell id."""
    return [read_result(p) for p in sorted(Path(folder).glob("*.json")) if p.name != EQUIVALENCES]


def result_status(path: str | Path, config_fingerprint: str) -> tuple[str, str]:
    """("missing" | "fresh" | "stale", why) for a cell's result file against its current
    fingerprint and the running code (hashes linked in the folder's equivalences count as one)."""
    path = Path(path)
    if not path.is_file():
        return "missing", "no result file"
    try:
        result = read_result(path)
    except ValueError as exc:
        return "stale", str(exc)
    if result["config_fingerprint"] != config_fingerprint:
        return "stale", "settings changed (config fingerprint differs)"
    stored, how = recorded_hash(result)
    if stored is None:
        return "stale", how
    current = code_version(result_scope(result))["source_hash"]
    if code_identity(stored, path.parent) != code_identity(current, path.parent):
        return "stale", f"code changed (source hash {stored[:12]} -> {current[:12]}, {how})"
    return "fresh", "up to date" if stored == current else f"up to date (equivalent code, {how})"
