"""Result files: one small JSON per finished cell under ``results/<experiment>/<cell>.json``.

They are meant to be committed (run directories are not), so each holds everything the report
needs: the per-epoch evaluation curve raw and normalised, the final evaluation, the mask and its
accuracy against each true-mask kind, the cell's config and settings fingerprints, the code
version, seconds. A result is *fresh* when its config fingerprint equals the cell's current one
and its code fingerprint equals the running code's; otherwise it is *stale*.
"""

from __future__ import annotations

import functools
import hashlib
import json
import subprocess
from pathlib import Path
from typing import Any

__all__ = [
    "RESULT_FORMAT",
    "VOLATILE_FIELDS",
    "code_version",
    "read_result",
    "read_results",
    "result_status",
    "write_result",
]

RESULT_FORMAT = 1
#: Fields that differ between two runs of the same cell on different machines or backends.
VOLATILE_FIELDS = ("seconds", "host", "finished_at", "worker_pid", "run_dir")

_PACKAGE_DIR = Path(__file__).resolve().parent.parent
# The runner, the report and the command line do not change results; their edits must not make
# every stored result stale.
_NOT_RESULT_CODE = ("experiments", "commands", "cli.py", "__main__.py")


@functools.lru_cache(maxsize=1)
def code_version() -> dict[str, Any]:
    """The running code: package version, git commit (None outside a checkout), dirty flag, and
    ``source_hash``, a sha256 over the package's Python sources (less the runner and the CLI) and,
    in a checkout, the Rust sources and Cargo.lock; staleness compares ``source_hash``."""
    import focus_rs

    digest = hashlib.sha256()
    covers = ["python"]
    files = sorted(
        p for p in _PACKAGE_DIR.rglob("*.py") if p.relative_to(_PACKAGE_DIR).parts[0] not in _NOT_RESULT_CODE
    )
    root = _PACKAGE_DIR.parent.parent
    rust = root / "rust" / "src"
    if rust.is_dir():
        covers.append("rust")
        files += sorted(rust.rglob("*.rs"))
        if (root / "Cargo.lock").is_file():
            files.append(root / "Cargo.lock")
    for path in files:
        label = path.relative_to(_PACKAGE_DIR if path.is_relative_to(_PACKAGE_DIR) else root).as_posix()
        digest.update(label.encode() + b"\0" + path.read_bytes() + b"\0")
    commit, dirty = _git_state(root)
    return {
        "package": focus_rs.__version__,
        "git_commit": commit,
        "git_dirty": dirty,
        "source_hash": digest.hexdigest(),
        "source_hash_covers": covers,
    }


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
    return [read_result(p) for p in sorted(Path(folder).glob("*.json"))]


def result_status(path: str | Path, config_fingerprint: str) -> tuple[str, str]:
    """("missing" | "fresh" | "stale", why) for a cell's result file against its current fingerprint."""
    path = Path(path)
    if not path.is_file():
        return "missing", "no result file"
    try:
        result = read_result(path)
    except ValueError as exc:
        return "stale", str(exc)
    if result["config_fingerprint"] != config_fingerprint:
        return "stale", "settings changed (config fingerprint differs)"
    stored = result["code_version"].get("source_hash")
    if stored != code_version()["source_hash"]:
        return "stale", f"code changed (source hash {str(stored)[:12]} -> {code_version()['source_hash'][:12]})"
    return "fresh", "up to date"
