"""Magnitudes far from 1: data scaled by 1e-320 .. 1e300 (subnormals included) give the p-values of
the unscaled data, for kci_test, fisher_z_test and discover_structure: never p = 1 or NaN from an
overflowed or underflowed variance."""

import numpy as np
import pytest

from focus_rs import InvalidInputError, discover_structure, fisher_z_test, kci_test

SCALES = [1e-320, 1e-310, 1e-300, 1e-200, 1e154, 1e160, 1e200, 1e300]


@pytest.fixture(scope="module")
def dependent():
    rng = np.random.default_rng(0)
    n = 200
    z = rng.normal(size=(n, 2))
    x = np.sin(z[:, :1]) + 0.3 * rng.normal(size=(n, 1))
    y = x**2 + 0.3 * z[:, 1:2] + 0.1 * rng.normal(size=(n, 1))
    return x, y, z


def _close(got, want, scale):
    # A subnormal keeps fewer significant bits (about 10 at 1e-320): the p-value moves with them.
    rtol = 1e-2 if scale < 1e-315 else 1e-6
    assert got.pvalue == pytest.approx(want.pvalue, rel=rtol), (scale, got, want)
    assert got.statistic == pytest.approx(want.statistic, rel=rtol), (scale, got, want)


@pytest.mark.parametrize("scale", SCALES)
@pytest.mark.parametrize("width", ["empirical", "median", "gp"])
def test_kci_test_is_scale_free(dependent, scale, width):
    x, y, z = dependent
    unconditional = kci_test(x, y, kernel_width=width)
    assert unconditional.pvalue < 1e-10
    _close(kci_test(x * scale, y, kernel_width=width), unconditional, scale)
    conditional = kci_test(x, y, z, kernel_width=width)
    _close(kci_test(x * scale, y * scale, z * scale, kernel_width=width), conditional, scale)


@pytest.mark.parametrize("scale", SCALES)
def test_fisher_z_is_scale_free(dependent, scale):
    x, y, z = dependent
    want = fisher_z_test(x, y, z)
    got = fisher_z_test(x * scale, y * scale, z * scale)
    assert np.isfinite(got.pvalue)
    _close(got, want, scale)


def _system(n=300, seed=3):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n, 2))
    actions = rng.normal(size=(n, 1))
    next_states = np.column_stack([np.tanh(states[:, 0]) + 0.5 * actions[:, 0], 0.8 * states[:, 1]])
    return states, actions, next_states + 0.1 * rng.normal(size=(n, 2))


@pytest.mark.parametrize("scale", [1e-310, 1e160, 1e300])
@pytest.mark.parametrize("test", ["kci", "fisherz"])
def test_discover_structure_is_scale_free(scale, test):
    states, actions, next_states = _system()
    options = {"test": test, "kernel_width": "empirical", "threshold": "alpha"}
    want = discover_structure(states, actions, next_states, **options)
    assert want.mask.sum() == 3
    got = discover_structure(states * scale, actions * scale, next_states * scale, **options)
    np.testing.assert_array_equal(got.mask, want.mask)
    np.testing.assert_allclose(got.pvalues, want.pvalues, rtol=1e-6, atol=1e-300)


def test_an_overflowing_delta_target_is_named():
    states, actions, next_states = _system()
    # Finite inputs (|v| <= 1.5e308) whose difference s' - s overflows.
    states = np.tanh(states) * 1.5e308
    next_states = -np.tanh(next_states) * 1.5e308
    with pytest.raises(InvalidInputError, match=r"next_states - states \(target 'delta'\)"):
        discover_structure(states, actions, next_states, target="delta", kernel_width="empirical")
    with pytest.raises(InvalidInputError, match=r"next_states - states \(subtract_own_state\)"):
        discover_structure(states, actions, next_states, subtract_own_state=True, kernel_width="empirical")
