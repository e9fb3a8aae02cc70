#!/usr/bin/env bash
# Lint gates for the Python package and its tests: ruff (lint + format check, line length 120), mypy, and stubtest of
# the compiled core against its stub (python/focus_rs/_core.pyi; reasons for each exception in
# stubtest-allowlist.txt).
# Usage: scripts/lint.sh [PATH ...]   (default: the whole package; the settings are in pyproject.toml)
set -euo pipefail
cd "$(dirname "$0")/.."
targets=("$@")
style_only=()
if [ ${#targets[@]} -eq 0 ]; then
    targets=(python/focus_rs)
    # The tests are held to the same ruff rules (lint and format); mypy checks the package only.
    style_only=(tests)
fi
python3 -m ruff check "${targets[@]}" "${style_only[@]}"
python3 -m ruff format --check "${targets[@]}" "${style_only[@]}"
python3 -m mypy "${targets[@]}"
# The repository stub (mypy_path in pyproject.toml) must match what the importable compiled module exports.
python3 -m mypy.stubtest focus_rs._core --mypy-config-file pyproject.toml --allowlist stubtest-allowlist.txt
