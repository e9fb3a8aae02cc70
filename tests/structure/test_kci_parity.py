"""kci_test against causal-learn 0.1.4.8 (the reference semantics) and against the p-values recorded
in causal-learn's own test suite, the spectral null against the exact tail, chain/fork/collider, and
invariances.

Tolerances are the README's claims: the statistic within 1e-6 relative, the p-value within 1e-10
relative on the exact-reference path (and the unconditional test), within 3.4e-4 relative on the fast
conditional path (untruncated trace identities instead of the reference's eigen-truncation)."""

import numpy as np
import pytest
from causallearn.utils.KCI.KCI import KCI_CInd, KCI_UInd
from scipy import integrate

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
# The README's claims (see the module docstring).
STAT_RTOL = 1e-6
EXACT_P_RTOL = 1e-10
FAST_P_RTOL = 3.4e-4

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
    assert ours.statistic == pytest.approx(ref_stat, rel=STAT_RTOL)
    # Same moments, survival function against 1 - cdf: the reference's p carries ~1e-16 absolute
    # rounding (and is 0 where it underflows), so a relative tolerance with that absolute floor.
    assert ours.pvalue == pytest.approx(ref_p, rel=EXACT_P_RTOL, abs=REFERENCE_P_FLOOR)
    if dependent:
        assert ours.pvalue < 0.01


@pytest.mark.parametrize("n, d_x, d_y, d_z, dependent, seed", CONDITIONAL_CASES)
def test_conditional_matches_causal_learn(n, d_x, d_y, d_z, dependent, seed):
    x, y, z = nonlinear_case(n, d_x, d_y, d_z, dependent, seed)
    ref_p, ref_stat = KCI_CInd().compute_pvalue(x, y, z)
    fast = kci_test(x, y, z, kernel_width="empirical", null="gamma")
    exact = kci_test(x, y, z, kernel_width="empirical", null="gamma", exact_reference=True)
    # Fast path: Cholesky solve and untruncated trace identities.
    assert fast.statistic == pytest.approx(ref_stat, rel=STAT_RTOL)
    # Untruncated moments move p by up to 7.1e-5 absolute, 3.4e-4 relative on these cases.
    assert fast.pvalue == pytest.approx(ref_p, rel=FAST_P_RTOL, abs=REFERENCE_P_FLOOR)
    # Exact-reference path: the eigen-truncated moments of causal-learn.
    assert exact.statistic == pytest.approx(ref_stat, rel=STAT_RTOL)
    assert exact.pvalue == pytest.approx(ref_p, rel=EXACT_P_RTOL, abs=REFERENCE_P_FLOOR)


def _constant_z_case(n=200, seed=71):
    x, y, z = nonlinear_case(n, 1, 1, 2, False, seed)
    return x, y, np.column_stack([z, np.full(n, 3.0)])


def test_empirical_width_counts_a_constant_z_column_as_causal_learn():
    # causal-learn keeps a constant z column (z-scored to zeros): it adds nothing to a kernel but
    # counts in the empirical width's d_z. Parity mode keeps it too.
    x, y, z = _constant_z_case()
    ref_p, ref_stat = KCI_CInd().compute_pvalue(x, y, z)
    exact = kci_test(x, y, z, kernel_width="empirical", exact_reference=True)
    assert exact.statistic == pytest.approx(ref_stat, rel=STAT_RTOL)
    assert exact.pvalue == pytest.approx(ref_p, rel=EXACT_P_RTOL, abs=REFERENCE_P_FLOOR)
    fast = kci_test(x, y, z, kernel_width="empirical")
    assert fast.statistic == pytest.approx(ref_stat, rel=STAT_RTOL)
    assert fast.pvalue == pytest.approx(ref_p, rel=FAST_P_RTOL, abs=REFERENCE_P_FLOOR)
    # A z of constant columns only is still a conditional test there (the regression is the
    # identity up to epsilon), not the unconditional one.
    only_constant = np.full((len(x), 2), -1.5)
    ref_p, ref_stat = KCI_CInd().compute_pvalue(x, y, only_constant)
    exact = kci_test(x, y, only_constant, kernel_width="empirical", exact_reference=True)
    assert exact.statistic == pytest.approx(ref_stat, rel=STAT_RTOL)
    assert exact.pvalue == pytest.approx(ref_p, rel=EXACT_P_RTOL, abs=REFERENCE_P_FLOOR)


def test_calibrated_rule_still_drops_a_constant_z_column():
    x, y, z = _constant_z_case()
    assert kci_test(x, y, z, kernel_width="auto") == kci_test(x, y, z[:, :2], kernel_width="auto")


# causal-learn's tests/TestCIT_KCI.py: 300 rows from np.random.seed(10) of four distributions;
# X independent of X', X -> Y -> Z. Its recorded p-values (rounded to 4 decimals) for the
# configurations focus-rs claims parity with: Gaussian kernels, the Gamma null (approx=True), widths
# empirical / median / manual 0.05, 0.1, 0.2, and no GP (use_gp=True is the calibrated rule, which
# learns its z-kernel with another optimiser). Keys: (distribution, width) -> (p(X, X'), p(X, Z),
# p(X, Z | Y)).
RECORDED_PVALUES = {
    ("gaussian", "empirical"): (0.5404, 0.0, 0.5807),
    ("gaussian", "median"): (0.6106, 0.0, 0.6179),
    ("gaussian", 0.05): (0.4664, 0.0034, 0.0023),
    ("gaussian", 0.1): (0.6452, 0.0, 0.0835),
    ("gaussian", 0.2): (0.7733, 0.0, 0.6973),
    ("exponential", "empirical"): (0.8513, 0.0, 0.4076),
    ("exponential", "median"): (0.5809, 0.0, 0.6756),
    ("exponential", 0.05): (0.4553, 0.0, 0.0052),
    ("exponential", 0.1): (0.4201, 0.0, 0.1631),
    ("exponential", 0.2): (0.8815, 0.0, 0.4175),
    ("uniform", "empirical"): (0.8099, 0.0, 0.6124),
    ("uniform", "median"): (0.7897, 0.0, 0.8887),
    ("uniform", 0.05): (0.603, 0.0, 0.0007),
    ("uniform", 0.1): (0.455, 0.0, 0.0169),
    ("uniform", 0.2): (0.4707, 0.0, 0.3281),
    ("mixed", "empirical"): (0.6565, 0.0, 0.1561),
    ("mixed", "median"): (0.5346, 0.0, 0.1217),
    ("mixed", 0.05): (0.408, 0.1379, 0.0021),
    ("mixed", 0.1): (0.3017, 0.0511, 0.0586),
    ("mixed", 0.2): (0.5735, 0.0044, 0.3128),
}


def causal_learn_suite_data(distribution):
    """X, X', Y, Z exactly as causal-learn's test generates them (numpy's legacy global seed)."""
    rng = np.random.RandomState(10)
    draw = {
        "gaussian": lambda: rng.randn(300, 1),
        "exponential": lambda: rng.exponential(size=(300, 1)),
        "uniform": lambda: rng.uniform(size=(300, 1)),
    }
    if distribution == "mixed":
        x, x_prime = rng.uniform(size=(300, 1)), rng.randn(300, 1)
        y = x + 0.5 * rng.exponential(size=(300, 1))
        return x, x_prime, y, y + 0.5 * rng.randn(300, 1)
    x, x_prime = draw[distribution](), draw[distribution]()
    y = x + 0.5 * draw[distribution]()
    return x, x_prime, y, y + 0.5 * draw[distribution]()


# Half a unit of the recorded 4th decimal, plus the claimed relative error of the path.
ROUNDING = 5e-5


@pytest.mark.parametrize("distribution, width", sorted(RECORDED_PVALUES, key=str))
def test_replays_causal_learn_recorded_pvalues(distribution, width):
    x, x_prime, y, z = causal_learn_suite_data(distribution)
    want_independent, want_dependent, want_conditional = RECORDED_PVALUES[(distribution, width)]
    parity = {"kernel_width": width, "null": "gamma", "exact_reference": True}
    independent = kci_test(x, x_prime, **parity).pvalue
    dependent = kci_test(x, z, **parity).pvalue
    exact = kci_test(x, z, y, **parity).pvalue
    fast = kci_test(x, z, y, kernel_width=width, null="gamma").pvalue
    assert abs(independent - want_independent) <= ROUNDING + EXACT_P_RTOL * want_independent
    assert abs(dependent - want_dependent) <= ROUNDING + EXACT_P_RTOL * want_dependent
    assert abs(exact - want_conditional) <= ROUNDING + EXACT_P_RTOL * want_conditional
    assert abs(fast - want_conditional) <= ROUNDING + FAST_P_RTOL * want_conditional
    if width != "median":  # the unconditional test has one path for the other widths
        assert kci_test(x, x_prime, kernel_width=width, null="gamma").pvalue == independent


@pytest.mark.parametrize("distribution", ["gaussian", "exponential", "uniform", "mixed"])
def test_unconditional_median_width_matches_causal_learn_on_the_exact_path(distribution):
    # causal-learn takes the unconditional median width on the data before z-scoring.
    x, x_prime, _, _ = causal_learn_suite_data(distribution)
    ref_p, ref_stat = KCI_UInd(est_width="median").compute_pvalue(x, x_prime)
    ours = kci_test(x, x_prime, kernel_width="median", exact_reference=True)
    assert ours.statistic == pytest.approx(ref_stat, rel=STAT_RTOL)
    assert ours.pvalue == pytest.approx(ref_p, rel=EXACT_P_RTOL, abs=REFERENCE_P_FLOOR)
    # That width follows the data's units; the default median stays scale-free.
    scaled = kci_test(x * 1e3, x_prime, kernel_width="median").pvalue
    assert scaled == pytest.approx(kci_test(x, x_prime, kernel_width="median").pvalue, rel=1e-9)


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
