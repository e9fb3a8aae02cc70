"""scripts/research/structure_tables.py: records of tiny sweeps, kept on a rerun, and the offline
threshold study's counts on hand-made p-values."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "research" / "structure_tables.py"


def load_script():
    spec = importlib.util.spec_from_file_location(SCRIPT.stem, SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    # The script's dataclasses resolve their annotations through sys.modules.
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_n_scaled_alpha_is_alpha_001_up_to_the_presets_rows_and_shrinks_as_one_over_n():
    tables = load_script()
    assert tables.n_scaled_alpha(500) == 0.01
    assert tables.n_scaled_alpha(2000) == 0.01
    assert np.isclose(tables.n_scaled_alpha(20_000), 0.001)
    assert np.isclose(tables.n_scaled_alpha(100_000), 0.0002)


def test_rules_count_false_and_missed_edges_on_hand_made_pvalues():
    tables = load_script()
    truth = np.array([[1, 0], [0, 1], [0, 0]], dtype=bool)
    # True edges at 1e-6 and 0.004; null cells at 0.0004 (below 0.001), 0.03, 0.2 and 0.9.
    pvalues = np.array([[1e-6, 0.03], [0.0004, 0.004], [0.2, 0.9]])
    record = {"n": 20_000, "pvalues": pvalues.tolist(), "truths": {"exact": truth.astype(int).tolist()}}
    by_rule = tables.apply_rules(record)["exact"]
    assert by_rule["alpha 0.01"] == (1, 0, 5 / 6)
    assert by_rule["alpha 0.05"] == (2, 0, 4 / 6)
    # alpha 0.001 at 20,000 rows: the 0.0004 null cell stays, the 0.004 true edge is missed.
    assert by_rule["alpha 0.01 x 2000/n"] == (1, 1, 4 / 6)
    # Bonferroni 0.05 / 6 = 0.0083: keeps 1e-6, 0.0004 and 0.004.
    assert by_rule["bonferroni 0.05"] == (1, 0, 5 / 6)


def test_tiny_synthetic_sweep_is_stored_kept_on_rerun_and_reported(tmp_path, capsys):
    tables = load_script()
    tables.main(["synthetic", "--out", str(tmp_path), "--systems", "chain", "--sizes", "200", "--seeds", "0"])
    path = tmp_path / "synthetic" / "chain__n200__s0.json"
    record = json.loads(path.read_text())
    assert np.asarray(record["pvalues"]).shape == (5, 4)
    assert record["route"] == "subsample" and record["rows_used"] == 200
    mask = np.asarray(record["mask"], dtype=bool)
    assert np.array_equal(mask, np.asarray(record["pvalues"]) <= record["threshold"])
    assert record["seconds"] > 0 and len(record["load_before"]) == 3
    stamp = path.stat().st_mtime_ns
    tables.main(["synthetic", "--out", str(tmp_path), "--systems", "chain", "--sizes", "200", "--seeds", "0"])
    assert path.stat().st_mtime_ns == stamp, "an existing record must be kept, not recomputed"
    capsys.readouterr()
    text = tables.report(tmp_path, tmp_path / "report.md")
    assert "| synthetic:chain | 200 | subsample | exact | 1 | alpha 0.01 |" in text
    assert (tmp_path / "report.md").read_text() == text
