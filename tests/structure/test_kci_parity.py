"""kci_test against causal-learn 0.1.4.8 (the reference semantics), the spectral null against the
exact tail, chain/fork/collider, and invariances."""

import numpy as np
import pytest
from scipy import integrate

from causallearn.utils.KCI.KCI import KCI_CInd, KCI_UInd

from focus_rs import kci_test


def nonlinear_case(n, d_x, d_y, d_z, dependent, seed):
    """x, y driven by a correlated z through smooth nonlinearities; y also by x when `dependent`."""
    rng = np.random.default_rng(seed)
    mixing = rng.normal(size=(max(d_z, 1), max(d_z, 1))) / np.sqrt(max(d_z, 1))
    z = rng.normal(size=(n, max(d_z, 1))) @ mixing
    drive = np.tanh(z).sum(axis=1, keepdims=True) if d_z else 0.0
    x = np.sin(drive + rng.normal(size=(n, d_x))) + 0.5 * rng.normal(size=(n, d_x))
    y = np.cos(drive) + 0.5 * rng.normal(size=(n, d_y))
    if dependent:
        y = y + 0.6 * np.tanh(x[:, :1])
    return x, y, (z[:, :d_z] if d_z else None)


UNCONDITIONAL_CASES = [  # (n, d_x, d_y, dependent, seed)
    (150, 1, 1, False, 1),
    (150, 2, 3, True, 2),
    (400, 3, 1, False, 3),
    (700, 1, 2, True, 4),
    (1000, 2, 2, False, 5),
]

# causal-learn's p is 1 - cdf: about 1e-16 absolute rounding, 0 below that.
REFERENCE_P_FLOOR = 1e-15

CONDITIONAL_CASES = [  # (n, d_x, d_y, d_z, dependent, seed)
    (150, 1, 1, 1, False, 11),
    (180, 2, 1, 2, True, 12),
    (250, 1, 2, 3, False, 13),
    (300, 1, 1, 4, False, 14),
    (400, 2, 2, 5, True, 15),
    (500, 1, 1, 6, False, 16),
    (1000, 1, 1, 6, False, 17),
]


@pytest.mark.parametrize("n, d_x, d_y, dependent, seed", UNCONDITIONAL_CASES)
def test_unconditional_matches_causal_learn(n, d_x, d_y, dependent, seed):
    x, y, _ = nonlinear_case(n, d_x, d_y, 0, dependent, seed)
    ref_p, ref_stat = KCI_UInd().compute_pvalue(x, y)
    ours = kci_test(x, y, kernel_width="empirical", null="gamma")
    assert ours.statistic == pytest.approx(ref_stat, rel=1e-6)
    # Same moments, survival function against 1 - cdf: the reference's p carries ~1e-16 absolute
    # rounding (and is 0 where it underflows), so a relative tolerance with that absolute floor.
    assert ours.pvalue == pytest.approx(ref_p, rel=1e-10, abs=REFERENCE_P_FLOOR)
    if dependent:
        assert ours.pvalue < 0.01


@pytest.mark.parametrize("n, d_x, d_y, d_z, dependent, seed", CONDITIONAL_CASES)
def test_conditional_matches_causal_learn(n, d_x, d_y, d_z, dependent, seed):
    x, y, z = nonlinear_case(n, d_x, d_y, d_z, dependent, seed)
    ref_p, ref_stat = KCI_CInd().compute_pvalue(x, y, z)
    fast = kci_test(x, y, z, kernel_width="empirical", null="gamma")
    exact = kci_test(x, y, z, kernel_width="empirical", null="gamma", exact_reference=True)
    # Fast path: Cholesky solve and untruncated trace identities.
    assert fast.statistic == pytest.approx(ref_stat, rel=1e-6)
    # Untruncated moments move p by up to 7.1e-5 absolute, 3.4e-4 relative on these cases.
    assert fast.pvalue == pytest.approx(ref_p, rel=5e-4, abs=REFERENCE_P_FLOOR)
    # Exact-reference path: the eigen-truncated moments of causal-learn.
    assert exact.statistic == pytest.approx(ref_stat, rel=1e-6)
    assert exact.pvalue == pytest.approx(ref_p, rel=1e-10, abs=REFERENCE_P_FLOOR)


def test_gamma_pvalue_does_not_underflow_where_the_reference_does():
    x, y, z = nonlinear_case(300, 1, 1, 1, True, 21)
    y = y + 2.0 * x  # overwhelming dependence
    ref_p, _ = KCI_CInd().compute_pvalue(x, y, z)
    ours = kci_test(x, y, z, kernel_width="empirical").pvalue
    assert ref_p == 0.0  # 1 - cdf underflows
    assert 0.0 < ours < 1e-12


def imhof_tail(weights, x):
    """P(sum_k w_k chi2_1 > x) by Imhof's (1961) inversion formula, to ~1e-8."""
    weights = np.asarray(weights)

    def integrand(u):
        theta = 0.5 * np.sum(np.arctan(weights * u)) - 0.5 * x * u
        rho = np.prod((1.0 + (weights * u) ** 2) ** 0.25)
        return np.sin(theta) / (u * rho)

    value, _ = integrate.quad(integrand, 0.0, np.inf, limit=500, epsabs=1e-10)
    return 0.5 + value / np.pi


def reference_spectral_weights(x, y, z):
    """Eigenvalues of the conditional null (causal-learn's kernels, truncation as the reference)."""
    cind = KCI_CInd()
    kx, ky, kzx, kzy = cind.kernel_matrix(x, y, z)
    stat, kxr, kyr = cind.KCI_V_statistic(kx, ky, kzx, kzy)
    uu_prod, size_u = cind.get_uuprod(kxr, kyr)
    eig = np.sort(np.linalg.eigvalsh(uu_prod))[::-1][: min(x.shape[0], size_u)]
    return eig[eig > eig.max() * 1e-5], stat


@pytest.mark.parametrize("dependent, seed", [(False, 31), (True, 32)])
def test_spectral_pvalue_within_monte_carlo_error_of_the_exact_tail(dependent, seed):
    x, y, z = nonlinear_case(200, 1, 1, 2, dependent, seed)
    if dependent:
        y = y - 0.45 * np.tanh(x[:, :1])  # weaken it: aim for p in the tail but not at 0
    weights, stat = reference_spectral_weights(x, y, z)
    exact = imhof_tail(weights, stat)
    draws = 5000
    ours = kci_test(x, y, z, kernel_width="empirical", null="spectral", null_samples=draws, seed=7)
    mc_sd = np.sqrt(max(exact * (1 - exact), 1.0 / draws) / draws)
    assert abs(ours.pvalue - exact) <= 4 * mc_sd + 1e-3
    again = kci_test(x, y, z, kernel_width="empirical", null="spectral", null_samples=draws, seed=7)
    assert again.pvalue == ours.pvalue  # seeded
    gamma = kci_test(x, y, z, kernel_width="empirical", null="gamma").pvalue
    assert abs(gamma - exact) < 0.05  # the Gamma approximation is close to the exact tail too


def test_unconditional_spectral_pvalue_is_close_to_gamma():
    x, y, _ = nonlinear_case(150, 1, 1, 0, False, 41)
    spectral = kci_test(x, y, kernel_width="empirical", null="spectral", null_samples=2000, seed=1).pvalue
    gamma = kci_test(x, y, kernel_width="empirical", null="gamma").pvalue
    assert abs(spectral - gamma) < 0.05


def chain_fork_collider(kind, n, seed):
    rng = np.random.default_rng(seed)
    noise = rng.normal(size=(3, n)) * 0.4
    if kind == "chain":  # a -> b -> c
        a = rng.normal(size=n)
        b = np.tanh(1.5 * a) + noise[0]
        c = np.sin(1.5 * b) + noise[1]
    elif kind == "fork":  # a <- b -> c
        b = rng.normal(size=n)
        a = np.tanh(1.5 * b) + noise[0]
        c = np.sin(1.5 * b) + noise[1]
    else:  # collider a -> b <- c
        a = rng.normal(size=n)
        c = rng.normal(size=n)
        b = np.tanh(a) + np.tanh(c) + noise[0] * 0.5
    return a, b, c


@pytest.mark.parametrize("kernel_width", ["empirical", "median", "gp"])
@pytest.mark.parametrize("kind", ["chain", "fork", "collider"])
def test_chain_fork_collider(kind, kernel_width):
    a, b, c = chain_fork_collider(kind, 300, seed=51)
    marginal = kci_test(a, c, kernel_width=kernel_width).pvalue
    given_b = kci_test(a, c, b, kernel_width=kernel_width).pvalue
    if kind == "collider":  # independent marginally, dependent given the common effect
        assert marginal > 0.05 and given_b < 0.01
    else:  # dependent marginally, independent given the middle / common cause
        assert marginal < 0.01 and given_b > 0.05


def test_invariant_to_row_permutation_and_column_scaling():
    x, y, z = nonlinear_case(300, 2, 1, 3, True, 61)
    base = kci_test(x, y, z, kernel_width="empirical")
    order = np.random.default_rng(0).permutation(300)
    permuted = kci_test(x[order], y[order], z[order], kernel_width="empirical")
    scale = np.array([3.0, 0.01, 250.0])
    scaled = kci_test(x * np.array([7.0, 1e-3]) + 5.0, -2.0 * y, z * scale - 1.0, kernel_width="empirical")
    for other in (permuted, scaled):
        assert other.statistic == pytest.approx(base.statistic, rel=1e-9)
        assert other.pvalue == pytest.approx(base.pvalue, rel=1e-7, abs=1e-12)
    # The unconditional test too.
    assert kci_test(x[order], y[order], kernel_width="empirical").statistic == pytest.approx(
        kci_test(x, y, kernel_width="empirical").statistic, rel=1e-9
    )
