#!/usr/bin/env bash
# Lint gates for the Python package: ruff (lint + format check, line length 120) and mypy.
# Usage: scripts/lint.sh [PATH ...]   (default: the whole package; the settings are in pyproject.toml)
set -euo pipefail
cd "$(dirname "$0")/.."
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
    targets=(python/focus_rs)
fi
python3 -m ruff check "${targets[@]}"
python3 -m ruff format --check "${targets[@]}"
python3 -m mypy "${targets[@]}"
