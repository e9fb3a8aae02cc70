"""scripts/diagnostics/within_run_selection.py: the criterion's pick, read from metrics.csv."""

import json


def test_the_pick_is_the_epoch_of_the_largest_model_return(tmp_path, diagnostic):
    script = diagnostic("within_run_selection")
    run = tmp_path / "runs" / "t" / "focus__d__s0"
    run.mkdir(parents=True)
    crit, real = [-3.0, 5.0, 1.0, 2.0], [10.0, 90.0, 70.0, 50.0]
    lines = ["epoch,eval_normalized_mean,model_return"] + [
        f"{i + 1},{r},{c}" for i, (r, c) in enumerate(zip(real, crit))
    ]
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    results = tmp_path / "results"
    results.mkdir()
    cell = {"kind": "policy", "experiment": "t", "cell": "focus__d__s0", "run_dir": "/nowhere"}
    (results / "focus__d__s0.json").write_text(json.dumps(cell))
    (results / "equivalences.json").write_text("{}")
    assert script.run_dirs([results], None) == []  # run_dir does not exist
    found = script.run_dirs([results], tmp_path / "runs")
    assert found == [("focus__d__s0", run)]
    row = script.selection_row(run / "metrics.csv")
    assert row["picked_epoch"] == 2 and row["picked_score"] == 90.0
    assert row["final_score"] == 50.0 and row["peak_epoch"] == 2
    assert abs(row["spearman"] - 0.8) < 1e-12
