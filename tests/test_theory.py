"""The one-dimensional Spurious Theorem, simulated: ridge's spurious weight, |lambda| < 1/2, the error bound."""

import math

import numpy as np
import pytest

from focus_rs.theory import (
    SpuriousSetting,
    check_spurious_theorem,
    hoerl_kennard_k_estimate,
    lambda_lemma,
    lambda_of_k,
    ridge_fit,
    simulate_spurious,
)

SEEDS = range(12)
SAMPLE_SIZES = (2_000, 20_000, 200_000)
# (beta, gamma, var_spu): strong to weak training correlation, both signs of beta * gamma.
CASES = [(1.0, 1.0, 0.01), (2.0, -0.7, 0.1), (-1.5, 0.8, 0.5), (0.5, 2.0, 1.0)]


def _fitted_lambdas(beta, gamma, var_spu, n):
    return np.array(
        [
            check_spurious_theorem(
                SpuriousSetting(beta=beta, gamma=gamma, var_spu=var_spu, n_train=n, n_test=1_000, seed=seed)
            ).lambda_fitted
            for seed in SEEDS
        ]
    )


def _agrees(fitted, value, n):
    """Mean of the seeded fits within 4 standard errors of `value`, plus a finite-sample allowance."""
    standard_error = fitted.std(ddof=1) / math.sqrt(len(fitted))
    return abs(fitted.mean() - value) <= 4.0 * standard_error + 10.0 / n


@pytest.mark.parametrize("beta, gamma, var_spu", CASES)
@pytest.mark.parametrize("n", SAMPLE_SIZES)
def test_fitted_spurious_weight_matches_the_lambda_lemma(beta, gamma, var_spu, n):
    fitted = _fitted_lambdas(beta, gamma, var_spu, n)
    formula = lambda_lemma(beta, gamma, 1.0, var_spu)
    assert _agrees(fitted, formula, n), (fitted.mean(), formula)
    # The comparison has power: the lemma with its "+1" dropped, or with the variances swapped, is
    # rejected by the same rule once n is large.
    if n == max(SAMPLE_SIZES):
        without_one = beta * gamma / (beta**2 + gamma**2 + var_spu * (1 + 1 / beta**2))
        assert not _agrees(fitted, without_one, n)
        if var_spu != 1.0:  # with equal variances the swap changes nothing
            assert not _agrees(fitted, lambda_lemma(beta, gamma, var_spu, 1.0), n)


def test_fit_error_shrinks_with_the_sample_size():
    beta, gamma, var_spu = CASES[1]
    formula = lambda_lemma(beta, gamma, 1.0, var_spu)
    errors = [np.mean(np.abs(_fitted_lambdas(beta, gamma, var_spu, n) - formula)) for n in SAMPLE_SIZES]
    # Root-n consistency: a hundredfold sample should cut the error by far more than 3.
    assert errors[2] < errors[0] / 3, errors


def test_general_k_formula_with_the_data_driven_hoerl_kennard_constant():
    """For any k (here the classical Hoerl-Kennard estimate), the spurious weight is lambda_of_k(k)."""
    for seed in range(4):
        setting = SpuriousSetting(beta=1.2, gamma=0.9, var_spu=0.2, eps_cau=0.8, n_train=200_000, seed=seed)
        x, y, _, _ = simulate_spurious(setting)
        k = hoerl_kennard_k_estimate(x, y)
        # OLS recovers (beta, 0) and the residual variance eps^2 / 3, so k is near 2 eps^2 / (3 beta^2).
        assert k == pytest.approx(2 * 0.8**2 / 3 / 1.2**2, rel=0.05)
        spurious = ridge_fit(x, y, k)[1]
        assert spurious == pytest.approx(lambda_of_k(k, 1.2, 0.9, 1.0, 0.2), abs=0.01)
        assert spurious != pytest.approx(lambda_lemma(1.2, 0.9, 1.0, 0.2), abs=0.05)


def test_the_lemma_is_lambda_of_k_at_the_hoerl_kennard_constant():
    rng = np.random.default_rng(0)
    for beta, gamma, var_cau, var_spu in rng.uniform([-3, -3, 0.1, 0.01], [3, 3, 3, 3], size=(200, 4)):
        k = var_spu / beta**2
        assert lambda_lemma(beta, gamma, var_cau, var_spu) == pytest.approx(
            lambda_of_k(k, beta, gamma, var_cau, var_spu), rel=1e-12
        )


def test_lambda_is_below_one_half_and_grows_with_the_training_correlation():
    rng = np.random.default_rng(1)
    grid = rng.uniform([-20, -20, 0.01, 1e-6], [20, 20, 5, 5], (5000, 4))
    values = [lambda_lemma(b, g, vc, vs) for b, g, vc, vs in grid]
    assert max(abs(v) for v in values) < 0.5
    # The supremum 1/2 is approached (b = g large, e_s small): the bound is tight, not loose.
    assert lambda_lemma(30.0, 30.0, 1.0, 1e-6) > 0.499
    # Fitted weights respect it too, near the supremum.
    assert 0.45 < check_spurious_theorem(SpuriousSetting(beta=5, gamma=5, var_spu=1e-3, seed=3)).lambda_fitted < 0.5
    # Stronger training correlation (smaller var_spu) gives a larger |lambda|.
    lambdas = [lambda_lemma(2.0, -0.7, 1.0, vs) for vs in (2.0, 1.0, 0.3, 0.1, 0.01)]
    assert all(abs(a) < abs(b) for a, b in zip(lambdas, lambdas[1:]))
    # The half bound is a property of the Hoerl-Kennard k: with a much smaller k it fails.
    assert abs(lambda_of_k(1e-4, 10.0, 1.0, 1.0, 1e-6)) > 1.0


@pytest.mark.parametrize("rho", [0.3, 0.6, 0.9, 0.99])
@pytest.mark.parametrize("n", [2_000, 50_000])
def test_prediction_error_bound_under_the_shift(rho, n):
    for seed in range(3):
        check = check_spurious_theorem(SpuriousSetting.from_correlation(rho, beta=1.5, n_train=n, seed=seed))
        assert check.setting.correlation == pytest.approx(rho)
        # The theorem's predictor, with the fitted lambda: every test sample is within the bound.
        assert check.lemma_predictor_max_error <= check.lemma_bound
        # And the bound is informative: the worst sample comes within a factor 2 of it.
        assert check.lemma_predictor_max_error >= 0.5 * check.lemma_bound
        assert check.ridge_max_error <= check.ridge_bound
        # Under the shift the spurious weight costs accuracy compared with the causal predictor.
        assert check.ridge_mean_error > check.causal_mean_error


def test_excess_error_under_the_shift_grows_with_the_training_correlation():
    excess = []
    for rho in (0.3, 0.6, 0.9, 0.99):
        setting = SpuriousSetting.from_correlation(rho, beta=1.5, n_train=50_000, n_test=50_000, seed=7)
        check = check_spurious_theorem(setting)
        _, _, x_test, y_test = simulate_spurious(setting)
        lam, gamma = check.lambda_fitted, setting.gamma
        lemma_prediction = (setting.beta - lam * gamma) * x_test[:, 0] + lam * x_test[:, 1]
        excess.append(np.mean(np.abs(lemma_prediction - y_test)) - check.causal_mean_error)
    assert all(a < b for a, b in zip(excess, excess[1:])), excess
    assert excess[0] > 0


def test_settings_are_validated():
    with pytest.raises(ValueError, match="non-zero"):
        SpuriousSetting(gamma=0.0)
    with pytest.raises(ValueError, match="rho"):
        SpuriousSetting.from_correlation(1.0)
    with pytest.raises(ValueError, match=r"x must be \(n, p\)"):
        ridge_fit(np.zeros(3), np.zeros(3), 0.1)


def test_spurious_density_counts_the_non_parents_over_all_cells():
    from focus_rs.envs import true_mask
    from focus_rs.theory import spurious_density

    truth = true_mask("car")
    assert spurious_density(truth, truth) == 0.0
    assert spurious_density(np.ones_like(truth), truth) == pytest.approx(28 / 42)  # the non-causal model
    with pytest.raises(ValueError, match="shape"):
        spurious_density(truth[:3], truth)


def test_car_policy_evaluation_error_over_a_nested_mask_family():
    pytest.importorskip("torch", reason="needs torch (the `rl` extra), which scripts/test.sh installs")
    from focus_rs.envs import true_mask
    from focus_rs.theory import car_policy_evaluation_error

    truth = true_mask("car")
    points = car_policy_evaluation_error(2, transitions=600, episodes=3, horizon=8, world_model={"max_epochs": 3})
    assert [p.spurious_edges for p in points] == [0, 1, 2]
    assert [p.r_spu for p in points] == pytest.approx([0.0, 1 / 42, 2 / 42])
    assert np.array_equal(points[0].mask, truth)
    for smaller, larger in zip(points, points[1:]):
        assert (larger.mask >= smaller.mask).all() and (larger.mask & ~smaller.mask).sum() == 1
    assert len({p.real_return for p in points}) == 1  # one real evaluation, the same start states
    for p in points:
        assert np.isfinite(p.model_return) and p.evaluation_error == abs(p.model_return - p.real_return)
        assert np.isfinite(p.one_step_error) and p.one_step_error >= 0
    with pytest.raises(ValueError, match="max_spurious"):
        car_policy_evaluation_error(29)
