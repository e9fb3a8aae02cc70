"""scripts/diagnostics/selection_agreement.py's statistics on numbers it is given: Spearman's rho
with its Fisher-z interval, and the epoch a run's own criterion would pick."""

import math

import pytest
from scipy import stats

pytest.importorskip("torch", reason="needs the rl extra (torch), which scripts/test.sh installs")


def test_spearman_interval_is_fishers_z_with_the_bonett_wright_error(diagnostic):
    module = diagnostic("selection_agreement")
    x = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    y = [2.0, 1.0, 4.0, 3.0, 6.0, 8.0, 5.0, 7.0]
    out = module.spearman_interval(x, y)
    rho = stats.spearmanr(x, y).statistic
    half = 1.959963984540054 * math.sqrt((1 + rho**2 / 2) / (8 - 3))
    assert out["rho"] == pytest.approx(rho) and out["n"] == 8
    assert out["ci95"] == pytest.approx([math.tanh(math.atanh(rho) - half), math.tanh(math.atanh(rho) + half)])
    assert out["ci95"][0] < rho < out["ci95"][1]
    # Too few runs, a constant score, or a perfect ranking: no interval claimed.
    assert module.spearman_interval(x[:3], y[:3])["ci95"] is None
    assert module.spearman_interval(x, [5.0] * 8)["rho"] is None
    perfect = module.spearman_interval(x, [2 * v for v in x])
    assert perfect["rho"] == pytest.approx(1.0) and perfect["ci95"] is None


def test_within_run_picks_the_epoch_of_the_largest_model_return(diagnostic):
    module = diagnostic("selection_agreement")
    rows = [
        {"model_return": str(m), "eval_normalized_mean": str(r)}
        for m, r in ((1.0, 10.0), (5.0, 60.0), (3.0, 99.0), (2.0, 70.0))
    ]
    out = module.within_run(rows)
    assert (out["picked_epoch"], out["picked_epoch_normalized"]) == (2, 60.0)
    assert (out["final_normalized"], out["best_normalized"], out["epochs"]) == (70.0, 99.0, 4)
    assert out["best_epoch"] == 3
    assert out["spearman"] == pytest.approx(stats.spearmanr([1, 5, 3, 2], [10, 60, 99, 70]).statistic)
    assert module.within_run([{"eval_normalized_mean": "1.0"}]) is None  # a run without the criterion


def test_within_only_reads_metrics_csv_and_names_the_runs_it_leaves_out(diagnostic, tmp_path, capsys):
    import json

    module = diagnostic("selection_agreement")
    results = tmp_path / "results"
    results.mkdir()
    for cell in ("focus__d__s0", "mopo__d__s0"):
        result = {"kind": "policy", "experiment": "t", "cell": cell, "dataset": "d", "final": {"normalized_mean": 50.0}}
        result["run_dir"] = str(tmp_path / "runs" / "t" / cell)
        (results / f"{cell}.json").write_text(json.dumps(result))
    run = tmp_path / "runs" / "t" / "focus__d__s0"
    run.mkdir(parents=True)
    crit, real = (1.0, 5.0, 3.0, 2.0), (10.0, 60.0, 99.0, 50.0)
    lines = ["epoch,eval_normalized_mean,model_return"] + [
        f"{i + 1},{r},{c}" for i, (r, c) in enumerate(zip(real, crit))
    ]
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    assert module.main([str(results), "--within-only", "--json", str(tmp_path / "w.json")]) == 0
    out, err = capsys.readouterr()
    assert "| t/focus__d__s0 | 50.0 | 2 (60.0) | 99.0 (3) |" in out
    assert "dataset | runs" not in out  # no across-run table: nothing was recomputed
    assert "skipped mopo__d__s0" in err
    report = json.loads((tmp_path / "w.json").read_text())
    assert [r["cell"] for r in report["runs"]] == ["focus__d__s0"]
    assert report["runs"][0]["within_run"]["best_epoch"] == 3
