"""The GP negative log marginal likelihood that the calibrated test's hyperparameter fit minimises,
checked against an independent reference: scipy's multivariate normal density of each target column
under the ARD covariance, and its gradient against central differences of that density."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

# The fit adds this to the diagonal for numerical safety (scikit-learn's default alpha); the NLL
# it reports is that of the jittered covariance.
JITTER = 1e-10


def reference_nll(z, targets, lengthscales, signal_variance, noise_variance):
    """-sum_c log N(targets[:, c]; 0, s * exp(-|a - b|^2_l / 2) + (noise + jitter) I)."""
    scaled = z / np.asarray(lengthscales)
    sq = ((scaled[:, None, :] - scaled[None, :, :]) ** 2).sum(axis=-1)
    cov = signal_variance * np.exp(-0.5 * sq) + (noise_variance + JITTER) * np.eye(len(z))
    density = multivariate_normal(mean=np.zeros(len(z)), cov=cov)
    return -sum(density.logpdf(targets[:, c]) for c in range(targets.shape[1]))


def _case(seed, n, d_z, d):
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, d_z))
    targets = np.sin(z @ rng.normal(size=(d_z, d))) + 0.3 * rng.normal(size=(n, d))
    return z, targets


CASES = [  # (seed, n, d_z, d, lengthscales, signal, noise)
    (1, 30, 1, 1, [0.8], 1.0, 0.1),
    (2, 50, 3, 2, [0.5, 1.5, 4.0], 0.7, 0.02),
    (3, 80, 2, 4, [2.0, 0.3], 3.0, 1.5),
    (4, 40, 4, 1, [1.0, 1.0, 10.0, 0.2], 0.1, 1e-4),
]


@pytest.mark.parametrize("seed, n, d_z, d, lengthscales, signal, noise", CASES)
def test_nll_matches_scipy_multivariate_normal(core_hooks, seed, n, d_z, d, lengthscales, signal, noise):
    z, targets = _case(seed, n, d_z, d)
    nll, grad = core_hooks._gp_nll_for_tests(z, targets, lengthscales, signal, noise)
    want = reference_nll(z, targets, lengthscales, signal, noise)
    assert nll == pytest.approx(want, rel=1e-9)
    assert len(grad) == d_z + 2


@pytest.mark.parametrize("seed, n, d_z, d, lengthscales, signal, noise", CASES)
def test_gradient_matches_differences_of_the_reference(core_hooks, seed, n, d_z, d, lengthscales, signal, noise):
    z, targets = _case(seed, n, d_z, d)
    _, grad = core_hooks._gp_nll_for_tests(z, targets, lengthscales, signal, noise)
    log_params = np.log([*lengthscales, signal, noise])
    step = 1e-5

    def at(theta):
        params = np.exp(theta)
        return reference_nll(z, targets, params[:d_z], params[d_z], params[d_z + 1])

    for k in range(d_z + 2):
        up, down = log_params.copy(), log_params.copy()
        up[k] += step
        down[k] -= step
        numeric = (at(up) - at(down)) / (2 * step)
        assert grad[k] == pytest.approx(numeric, rel=1e-5, abs=1e-6 * (1 + abs(numeric))), k


def test_bad_hyperparameters_are_named(core_hooks):
    z, targets = _case(5, 20, 2, 1)
    with pytest.raises(ValueError, match="lengthscales"):
        core_hooks._gp_nll_for_tests(z, targets, [1.0], 1.0, 0.1)
    with pytest.raises(ValueError, match="signal_variance"):
        core_hooks._gp_nll_for_tests(z, targets, [1.0, 1.0], -1.0, 0.1)
    with pytest.raises(ValueError, match="targets has 19 rows"):
        core_hooks._gp_nll_for_tests(z, targets[:19], [1.0, 1.0], 1.0, 0.1)
