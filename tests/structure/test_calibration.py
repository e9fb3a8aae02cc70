"""Seeded calibration of the default conditional test: null rejections within the binomial bound
at alpha 0.05, and a power floor; Fisher z against causal-learn's implementation.

The null problems are nonlinear (x and y different smooth functions of a correlated z plus
noise), the case where a poorly regressed E[. | z] inflates the type-I error; every problem has
its own seeded data, so the count of rejections is a fixed number for the code under test.
"""

import numpy as np
import pytest
from causallearn.utils.cit import CIT
from scipy import stats

from focus_rs import fisher_z_test, kci_test

ALPHA = 0.05


def nonlinear_triple(rng, n, d_z, dependence):
    corr = 0.5 ** np.abs(np.subtract.outer(np.arange(d_z), np.arange(d_z)))
    z = rng.standard_normal((n, d_z)) @ np.linalg.cholesky(corr).T
    w_x = rng.normal(size=d_z) / np.sqrt(d_z)
    w_y = rng.normal(size=d_z) / np.sqrt(d_z)
    x = np.sin(1.5 * z @ w_x) + 0.5 * np.tanh(z[:, -1]) + 0.3 * rng.standard_normal(n)
    y = np.cos(1.2 * z @ w_y) + 0.3 * z[:, 0] ** 2 + 0.3 * rng.standard_normal(n)
    y = y + dependence * np.sin(2.0 * x)
    return x[:, None], y[:, None], z


def rejections(count, n, d_z, dependence, stream):
    rejected = 0
    for r in range(count):
        x, y, z = nonlinear_triple(np.random.default_rng([stream, n, d_z, r]), n, d_z, dependence)
        rejected += kci_test(x, y, z, seed=r, n_jobs=1).pvalue <= ALPHA
    return rejected


@pytest.mark.parametrize("d_z", [1, 3])
def test_default_test_rejects_at_most_the_binomial_bound_of_200_nulls(d_z):
    count = 200
    rejected = rejections(count, 200, d_z, 0.0, stream=1)
    upper = stats.binom.ppf(0.995, count, ALPHA)  # 19 of 200
    lower = stats.binom.ppf(0.005, count, ALPHA)  # 3 of 200: a test that never rejects is broken too
    assert lower <= rejected <= upper, (rejected, lower, upper)


def test_default_test_has_power_on_a_moderate_dependence():
    count = 50
    rejected = rejections(count, 200, 3, 0.5, stream=2)
    assert rejected >= 0.8 * count, rejected


@pytest.mark.parametrize("seed, d_z, dependent", [(0, 0, False), (1, 1, True), (2, 3, False), (3, 5, True)])
def test_fisher_z_matches_causal_learn(seed, d_z, dependent):
    rng = np.random.default_rng(seed)
    n = 300
    z = rng.standard_normal((n, d_z))
    x = z.sum(axis=1) + rng.standard_normal(n)
    y = 0.5 * z[:, :1].sum(axis=1) + rng.standard_normal(n) + (0.3 * x if dependent else 0.0)
    data = np.column_stack([x, y, z])
    reference = CIT(data, "fisherz")(0, 1, list(range(2, 2 + d_z)))
    ours = fisher_z_test(x[:, None], y[:, None], z if d_z else None).pvalue
    # causal-learn inverts the correlation matrix, focus-rs regresses: they agree to ~1e-8 relative.
    assert ours == pytest.approx(reference, rel=1e-6, abs=1e-300)
