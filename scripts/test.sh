#!/usr/bin/env bash
# The project's one test command (README, .ci/run): installs the package with its RL and test
# extras from PyPI/crates.io, then runs the pure-Rust tests and the Python tests.
set -euo pipefail
cd "$(dirname "$0")/.."
# Two cores: one BLAS/torch thread per process; rayon gets the cores (oversubscription costs 2-10x).
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}" OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"
python3 -m pip install --quiet --upgrade pip maturin
# The tested build adds the `test-hooks` feature (private functions the Python tests call; the
# published wheel leaves them out); the tests that need them fail instead of skipping here.
MATURIN_PEP517_ARGS="--features test-hooks" python3 -m pip install --quiet ".[rl,test,graph,experiments,distributed,lint]"
export FOCUS_RS_REQUIRE_TEST_HOOKS=1
# ruff, ruff format, mypy and stubtest on the whole package (stubtest checks the installed core).
bash scripts/lint.sh
cargo fmt --check
cargo clippy --all-targets -- -D warnings
cargo clippy --all-targets --features python -- -D warnings
cargo clippy --all-targets --all-features -- -D warnings
cargo test --release
# Run from a folder without the source tree so the installed package (with its compiled core) is tested.
cd tests && python3 -m pytest -q -p no:cacheprovider --rootdir=.. "$@"
