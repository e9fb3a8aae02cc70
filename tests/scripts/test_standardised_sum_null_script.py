"""scripts/calibration/standardised_sum_null.py: its numpy standardised sum is the residual route's."""

import importlib.util
from pathlib import Path

import numpy as np
from scipy import stats

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "calibration" / "standardised_sum_null.py"


def load():
    spec = importlib.util.spec_from_file_location(SCRIPT.stem, SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_one_column_is_the_two_sided_t_test():
    script = load()
    rng = np.random.Generator(np.random.PCG64(3))
    for shift in (0.0, 0.3, 1.0):
        means = rng.standard_normal((20, 1)) + shift
        expected = stats.ttest_1samp(means[:, 0], 0.0).pvalue
        assert np.isclose(script.standardised_sum_pvalue(means), expected, rtol=1e-10)


def test_a_shifted_mean_is_rejected_and_identical_columns_count_once():
    script = load()
    rng = np.random.Generator(np.random.PCG64(4))
    base = rng.standard_normal((50, 1))
    # Four copies of one column: tr C^2 = p^2, so nu = 1 and T / p is the one column's t^2.
    copies = np.repeat(base, 4, axis=1)
    assert np.isclose(script.standardised_sum_pvalue(copies), script.standardised_sum_pvalue(base), rtol=1e-9)
    assert script.standardised_sum_pvalue(rng.standard_normal((50, 4)) + 1.0) < 1e-6
