"""benches/bench_large_n_peers.py: a tiny run prints one row per method with rates in [0, 1]."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benches" / "bench_large_n_peers.py"
METHODS = ("residual", "exact-subsample", "vote", "rcit", "rcot", "rcot-500", "fastkci")


def table_rows(stdout: str) -> dict[str, list[str]]:
    """The markdown table's data rows by method name."""
    rows = {}
    for line in stdout.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and cells[0] in METHODS:
            rows[cells[0]] = cells
    return rows


def test_tiny_run_has_a_row_per_method_with_rates_in_unit_interval(tmp_path):
    pytest.importorskip("causallearn", reason="needs causal-learn (the `test` extra), which scripts/test.sh installs")
    out = tmp_path / "peers.json"
    # 500 rows: the smallest n the residual route accepts; subsamples of 250 rows so that the vote runs.
    command = [sys.executable, str(SCRIPT), "--repeats", "2", "--n", "500", "--subsample", "250", "--votes", "3"]
    completed = subprocess.run(
        [*command, "--time-n", "--json-out", str(out)], capture_output=True, text=True, timeout=600
    )
    assert completed.returncode == 0, completed.stderr
    rows = table_rows(completed.stdout)
    assert set(rows) == set(METHODS), completed.stdout
    for method, cells in rows.items():
        assert cells[1] == "500"
        # --repeats 2: 2 null problems and half as many power problems.
        for count, rate, expected in ((cells[2], cells[3], 2), (cells[4], cells[5], 1)):
            rejected, repeats = (int(v) for v in count.split(" / "))
            value, low, high = (float(v) for v in rate.replace("[", "").replace("]", "").replace(",", "").split())
            assert 0 <= rejected <= repeats == expected, (method, cells)
            assert 0.0 <= low <= value <= high <= 1.0 and value == pytest.approx(rejected / repeats), (method, cells)
        assert float(cells[6]) > 0.0, (method, cells)  # median CPU seconds per test
    assert rows["residual"][8] == "1.00"
    saved = json.loads(out.read_text())
    assert {row["method"] for row in saved["rows"]} == set(METHODS)
    assert all(cell["done"] == cell["repeats"] for cell in saved["cells"])


def test_bad_options_are_refused_naming_the_flag():
    completed = subprocess.run(
        [sys.executable, str(SCRIPT), "--repeats", "0"], capture_output=True, text=True, timeout=120
    )
    assert completed.returncode == 2 and "--repeats must be >= 1" in completed.stderr
