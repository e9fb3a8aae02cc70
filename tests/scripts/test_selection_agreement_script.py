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
    assert out["spearman"] == pytest.approx(stats.spearmanr([1, 5, 3, 2], [10, 60, 99, 70]).statistic)
    assert module.within_run([{"eval_normalized_mean": "1.0"}]) is None  # a run without the criterion
