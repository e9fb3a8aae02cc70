"""scripts/diagnostics/remedy_pairs.py on result files it writes itself: pairs by method and seed,
paired differences with their bootstrap interval and exact tests, and bad input refused by name."""

import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats


def write_cell(folder: Path, method: str, seed: int, curve: list[float]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    cell = {
        "kind": "policy",
        "method": method,
        "dataset": "car-medium-replay-v0",
        "seed": seed,
        "curve": [{"epoch": i + 1, "normalized_mean": v} for i, v in enumerate(curve)],
        "final": {"normalized_mean": curve[-1]},
    }
    (folder / f"{method}__car-medium-replay-v0__s{seed}.json").write_text(json.dumps(cell))


@pytest.fixture
def result_dirs(tmp_path):
    remedy, table = tmp_path / "remedy", tmp_path / "table"
    # focus: remedy minus table final = -1, -2, -3 on seeds 1-3, +40 on seed 0 (the tuning seed).
    for seed, (r, t) in enumerate([(90.0, 50.0), (98.0, 99.0), (97.0, 99.0), (96.0, 99.0)]):
        write_cell(remedy, "focus", seed, [10.0, 80.0, r])
        write_cell(table, "focus", seed, [10.0, 99.0, t])
    write_cell(remedy, "mopo", 1, [50.0, 99.0, 99.0])  # no table cell: not paired
    (remedy / "equivalences.json").write_text(json.dumps({"format": 1, "links": []}))
    return remedy, table


def test_pairs_cells_by_method_and_seed_and_tests_the_fresh_seeds_differences(result_dirs, tmp_path, diagnostic):
    module = diagnostic("remedy_pairs")
    remedy, table = result_dirs
    out = tmp_path / "pairs.json"
    argv = [str(remedy), str(table), "--seeds", "1", "2", "3", "--last", "2", "--dip", "95", "--json", str(out)]
    assert module.main(argv) == 0
    groups = json.loads(out.read_text())
    assert list(groups) == ["focus car-medium-replay-v0"]  # mopo has no pair
    focus = groups["focus car-medium-replay-v0"]
    assert focus["fresh_seeds"] == [1, 2, 3] and focus["missing_seeds"] == []
    assert sorted(focus["seeds"]) == ["0", "1", "2", "3"]  # every pair is listed, the tuning seed too
    assert focus["seeds"]["1"]["remedy"] == {"final": 98.0, "last_mean": 89.0, "last_dips": 1, "epochs": 3}
    final = focus["paired_final"]
    assert final["differences"] == [-1.0, -2.0, -3.0] and final["mean"] == pytest.approx(-2.0)
    assert (final["positive"], final["negative"]) == (0, 3)
    # Three differences of one sign: the exact two-sided p-values are 2 / 2**3 for both tests.
    assert final["wilcoxon_p"] == pytest.approx(0.25) and final["sign_test_p"] == pytest.approx(0.25)
    low, high = final["mean_ci95"]
    assert -3.0 <= low < -2.0 < high <= -1.0
    expected = stats.bootstrap(
        (np.array([-1.0, -2.0, -3.0]),),
        np.mean,
        n_resamples=10_000,
        method="percentile",
        rng=np.random.default_rng(0),
    ).confidence_interval
    assert (low, high) == (expected.low, expected.high)
    # The last two epochs: remedy 80 and r, table 99 and t.
    assert focus["paired_last_mean"]["differences"] == [-10.0, -10.5, -11.0]


def test_seeds_without_a_pair_are_named_and_bad_directories_refused(result_dirs, tmp_path, capsys, diagnostic):
    module = diagnostic("remedy_pairs")
    remedy, table = result_dirs
    out = tmp_path / "pairs.json"
    assert module.main([str(remedy), str(table), "--seeds", "1", "7", "--json", str(out)]) == 0
    focus = json.loads(out.read_text())["focus car-medium-replay-v0"]
    assert focus["fresh_seeds"] == [1] and focus["missing_seeds"] == [7]
    assert focus["paired_final"]["mean_ci95"] is None  # one pair: nothing to resample

    assert module.main([str(tmp_path / "absent"), str(table)]) == 2
    assert "absent is not a results directory" in capsys.readouterr().err
    other = tmp_path / "other"
    write_cell(other, "sac", 1, [1.0])
    assert module.main([str(other), str(table)]) == 2
    assert "no remedy cell has a table cell" in capsys.readouterr().err
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "x.json").write_text(json.dumps({"kind": "policy", "method": "focus"}))
    assert module.main([str(broken), str(table)]) == 2
    assert "x.json is a policy result file without 'dataset'" in capsys.readouterr().err
