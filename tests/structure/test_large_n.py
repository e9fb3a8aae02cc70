"""The large-n (block KCI) route: route choice, determinism across threads, calibration smoke
test, power floor, episode_starts validation."""

import numpy as np
import pytest
from scipy.stats import binom

import focus_rs
from focus_rs import discover_structure, kci_test, large_n
from focus_rs._core import InvalidInputError, InvalidOptionError

# Rows = inputs (s0, s1, a0), columns = s0', s1'.
TRUE_MASK = np.array([[True, False], [True, True], [True, False]])


def small_system(n, seed):
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1.5, 1.5, size=(n, 2))
    a = rng.uniform(-1, 1, size=(n, 1))
    nxt = np.column_stack(
        [
            0.8 * s[:, 0] + np.sin(1.5 * s[:, 1]) + 0.8 * a[:, 0] + 0.2 * rng.standard_normal(n),
            0.9 * s[:, 1] + 0.2 * rng.standard_normal(n),
        ]
    )
    return s, a, nxt


def test_block_route_is_chosen_above_max_samples_and_recovers_the_graph(monkeypatch):
    s, a, nxt = small_system(3000, 0)
    off = discover_structure(s, a, nxt, max_samples=500, seed=1)
    assert off.options["large_n"] == ("block" if large_n.AUTO_BLOCK_ROUTE else "subsample")
    monkeypatch.setattr(large_n, "AUTO_BLOCK_ROUTE", True)
    st = discover_structure(s, a, nxt, max_samples=500, block_size=150, seed=1)
    assert st.options["large_n"] == "block"
    assert st.options["blocks"] == 20
    assert st.samples_per_sweep == 3000  # every row is used
    assert np.array_equal(st.mask, TRUE_MASK), st.pvalues
    assert 0 < st.effective_samples <= 3000
    # At or below max_samples the exact sweep runs; repeats > 1 keeps the subsample vote.
    assert discover_structure(s[:400], a[:400], nxt[:400], max_samples=500).options["large_n"] == "subsample"
    vote = discover_structure(s, a, nxt, max_samples=500, repeats=3, seed=1)
    assert vote.options["large_n"] == "subsample" and vote.sweeps == 3


def test_block_route_is_bit_identical_for_one_and_two_threads():
    s, a, nxt = small_system(2400, 3)
    one = discover_structure(s, a, nxt, large_n="block", block_size=150, seed=5, n_jobs=1)
    two = discover_structure(s, a, nxt, large_n="block", block_size=150, seed=5, n_jobs=2)
    assert np.array_equal(one.pvalues, two.pvalues)
    assert np.array_equal(one.statistics, two.statistics)
    other_seed = discover_structure(s, a, nxt, large_n="block", block_size=150, seed=6, n_jobs=1)
    assert not np.array_equal(one.pvalues, other_seed.pvalues)  # the seed picks the pilot


def test_block_option_errors_name_the_option():
    s, a, nxt = small_system(600, 0)
    with pytest.raises(InvalidOptionError, match="large_n"):
        discover_structure(s, a, nxt, large_n="fast")
    with pytest.raises(InvalidOptionError, match="block_size"):
        discover_structure(s, a, nxt, large_n="block", block_size=200)  # 3 blocks < 8
    with pytest.raises(InvalidOptionError, match="large_n='block' needs test='kci'"):
        discover_structure(s, a, nxt, large_n="block", test="fisherz")
    with pytest.raises(InvalidOptionError, match="backend"):
        discover_structure(s, a, nxt, backend="spark")


@pytest.mark.parametrize(
    "starts, error, match",
    [
        ([[0, 10]], InvalidInputError, "episode_starts must be a 1-D"),
        ([], InvalidInputError, "episode_starts must not be empty"),
        ([5, 10], InvalidInputError, "episode_starts must start with row 0"),
        ([0, 10, 10], InvalidInputError, "episode_starts must be strictly increasing"),
        ([0, 700], InvalidInputError, "episode_starts holds row 700"),
        (["a"], TypeError, "episode_starts must hold integer"),
        ([0, 1.5], TypeError, "episode_starts must hold integer"),
    ],
)
def test_episode_starts_errors_name_the_argument(starts, error, match):
    s, a, nxt = small_system(600, 0)
    with pytest.raises(error, match=match):
        discover_structure(s, a, nxt, episode_starts=starts)


def test_episode_starts_are_recorded():
    s, a, nxt = small_system(600, 0)
    st = discover_structure(s, a, nxt, episode_starts=np.arange(0, 600, 100))
    assert st.episode_starts.tolist() == [0, 100, 200, 300, 400, 500]
    assert st.effective_samples == 600


def null_problem(n, seed, dependence=0.0):
    rng = np.random.default_rng([7, seed])
    z = rng.standard_normal((n, 2))
    x = np.sin(1.5 * z[:, 0]) + 0.3 * rng.standard_normal(n)
    y = np.cos(1.2 * z[:, 1]) + 0.3 * z[:, 0] ** 2 + 0.3 * rng.standard_normal(n) + dependence * np.sin(2 * x)
    return x, y, z


def test_block_test_calibration_smoke():
    """100 seeded nulls, 1600 rows in 16 blocks of 100: rejections at alpha 0.05 stay within
    the binomial 99.5% bound (a miscalibrated sum of block statistics rejects far more)."""
    repeats, alpha = 100, 0.05
    rejections = sum(
        kci_test(*null_problem(1600, r), large_n="block", block_size=100, seed=r).pvalue <= alpha
        for r in range(repeats)
    )
    assert rejections <= binom.ppf(0.995, repeats, alpha), rejections


def test_block_test_power_floor():
    """A dependence the exact test on 400 rows mostly misses is found by the blocks of 4000 rows."""
    hits_block = sum(
        kci_test(*null_problem(4000, 100 + r, 0.15), large_n="block", block_size=200, seed=r).pvalue <= 0.05
        for r in range(10)
    )
    hits_exact = sum(kci_test(*null_problem(400, 100 + r, 0.15), seed=r).pvalue <= 0.05 for r in range(10))
    assert hits_block >= 9, hits_block
    assert hits_exact <= 6, hits_exact


def test_kci_test_takes_the_block_route_above_its_limit(monkeypatch):
    monkeypatch.setattr(large_n, "AUTO_BLOCK_ROUTE", True)
    x, y, z = null_problem(large_n.KCI_TEST_EXACT_LIMIT + 1000, 1)
    auto = kci_test(x, y, z, seed=0)
    block = kci_test(x, y, z, seed=0, large_n="block")
    assert auto == block
    with pytest.raises(InvalidOptionError, match="large_n='block' needs kernel_width"):
        kci_test(x[:500], y[:500], z[:500], large_n="block", kernel_width="empirical")


def test_block_memory_is_stated_per_worker():
    assert large_n.block_memory_bytes(500, 2) == 2 * large_n.block_memory_bytes(500, 1)
    assert large_n.block_memory_bytes(500, 1) == 6 * 501 * 501 * 8
    assert focus_rs.discover_structure is discover_structure


# ---------------------------------------------------------------------------------------------
# The residual route
# ---------------------------------------------------------------------------------------------


def test_residual_route_recovers_the_graph_and_is_bit_identical_for_one_and_two_threads():
    s, a, nxt = small_system(3000, 0)
    one = discover_structure(s, a, nxt, large_n="residual", seed=2, n_jobs=1)
    two = discover_structure(s, a, nxt, large_n="residual", seed=2, n_jobs=2)
    assert one.options["large_n"] == "residual"
    assert np.array_equal(one.mask, TRUE_MASK), one.pvalues
    assert np.array_equal(one.pvalues, two.pvalues)
    assert np.array_equal(one.statistics, two.statistics)
    assert one.samples_per_sweep == 3000
    assert 0 < one.effective_samples <= 3000
    assert one.options["batches"] >= 10


def test_the_residual_route_subtracts_the_own_state_unless_told_not_to():
    # Default None: s'_j - s_j on the residual route (the same hypothesis, an easier regression),
    # s'_j elsewhere; an explicit value is obeyed, and the record says what was applied.
    s, a, nxt = small_system(1500, 0)
    default = discover_structure(s, a, nxt, large_n="residual", seed=2, n_jobs=1)
    told = discover_structure(s, a, nxt, large_n="residual", seed=2, n_jobs=1, subtract_own_state=True)
    plain = discover_structure(s, a, nxt, large_n="residual", seed=2, n_jobs=1, subtract_own_state=False)
    assert default.options["subtract_own_state"] is True and plain.options["subtract_own_state"] is False
    assert np.array_equal(default.pvalues, told.pvalues)
    assert not np.array_equal(default.pvalues[:-1], plain.pvalues[:-1])
    # Own-state cells (i == j) test s'_j either way.
    own = np.arange(s.shape[1])
    assert np.array_equal(default.pvalues[own, own], plain.pvalues[own, own])
    exact = discover_structure(s[:300], a[:300], nxt[:300], kernel_width="empirical", seed=2, n_jobs=1)
    assert exact.options["subtract_own_state"] is False
    delta = discover_structure(s, a, nxt, large_n="residual", target="delta", seed=2)
    assert delta.options["subtract_own_state"] is False


def test_residual_route_is_chosen_by_auto_when_switched_on(monkeypatch):
    s, a, nxt = small_system(1500, 0)
    monkeypatch.setattr(large_n, "AUTO_RESIDUAL_ROUTE", True)
    assert discover_structure(s, a, nxt, max_samples=500, seed=1).options["large_n"] == "residual"
    assert discover_structure(s[:400], a[:400], nxt[:400], max_samples=500).options["large_n"] == "subsample"


def test_residual_test_calibration_smoke():
    """40 seeded nulls of 2000 rows: rejections at alpha 0.05 within the binomial 99.9% bound."""
    repeats, alpha = 40, 0.05
    rejections = sum(
        kci_test(*null_problem(2000, r), large_n="residual", seed=r).pvalue <= alpha for r in range(repeats)
    )
    assert rejections <= binom.ppf(0.999, repeats, alpha), rejections


def test_residual_test_calibration_smoke_under_serial_dependence():
    """30 nulls whose z and noises are AR(1) in time (phi 0.95, one episode of 3000 rows): the
    batch means stay calibrated where a test that assumes independent rows rejects most."""
    repeats, alpha, n, phi = 30, 0.05, 3000, 0.95
    rejections = 0
    for r in range(repeats):
        rng = np.random.default_rng([9, r])
        e = rng.standard_normal((n, 4))
        ar = np.empty_like(e)
        ar[0] = e[0]
        for t in range(1, n):
            ar[t] = phi * ar[t - 1] + np.sqrt(1 - phi * phi) * e[t]
        z = ar[:, :2]
        x = np.sin(1.5 * z[:, 0]) + 0.3 * ar[:, 2]
        y = np.cos(1.2 * z[:, 1]) + 0.3 * z[:, 0] ** 2 + 0.3 * ar[:, 3]
        res = large_n.residual_test(x[:, None], y[:, None], z, seed=r)
        assert res.batches < large_n.RESIDUAL_MAX_BATCHES  # the ladder saw the serial dependence
        rejections += res.pvalue <= alpha
    assert rejections <= binom.ppf(0.999, repeats, alpha), rejections


def test_residual_test_power():
    """A dependence the exact test on 400 rows mostly misses is found on 4000 rows."""
    hits = sum(
        kci_test(*null_problem(4000, 100 + r, 0.15), large_n="residual", seed=r).pvalue <= 0.05 for r in range(10)
    )
    assert hits >= 9, hits


# The route before the standardised sum, the z weights and the input's cosine.
PLAIN_GCM = dict(statistic="hotelling", z_weights=False, x_cosines=0)


def test_residual_test_sees_a_dependence_whose_sign_changes_with_z():
    """y = x tanh(2 z_0) + noise: E[x y] = 0, so the plain product of the residuals (GCM) has no
    mean; weighted by tanh(z_0) it has (the car's action moving v_x' by the sign of the heading)."""
    rng = np.random.default_rng(11)
    n = 4000
    z = rng.standard_normal((n, 2))
    x = rng.standard_normal((n, 1))
    y = x * np.tanh(2 * z[:, :1]) + 0.5 * rng.standard_normal((n, 1))
    weighted = large_n.residual_test(x, y, z, seed=0)
    plain = large_n.residual_test(x, y, z, seed=0, **PLAIN_GCM)
    assert weighted.pvalue < 1e-6, weighted
    assert weighted.dof == 2 * 3  # (x, cos x) x y x (1, tanh z_0, tanh z_1)
    assert plain.pvalue > 0.01, plain


def test_residual_test_sees_an_effect_even_in_x():
    """y = x^2 + noise with a symmetric x: no covariance with x's residual; cos(x) sees it."""
    rng = np.random.default_rng(12)
    n = 4000
    z = rng.standard_normal((n, 2))
    x = rng.uniform(-1.7, 1.7, size=(n, 1))
    y = 0.5 * x**2 + np.sin(z[:, :1]) + 0.5 * rng.standard_normal((n, 1))
    assert large_n.residual_test(x, y, z, seed=0).pvalue < 1e-6
    assert large_n.residual_test(x, y, z, seed=0, **PLAIN_GCM).pvalue > 0.01


def test_residual_statistic_and_z_weights_errors_name_the_setting():
    x, y, z = (np.random.default_rng(0).standard_normal((1000, k)) for k in (1, 1, 2))
    with pytest.raises(InvalidOptionError, match="statistic"):
        large_n.residual_test(x, y, z, seed=0, statistic="max")
    with pytest.raises(TypeError, match="z_weights"):
        large_n.residual_test(x, y, z, seed=0, z_weights="yes")


def test_residual_route_errors_name_the_route():
    x, y, z = null_problem(400, 1)
    with pytest.raises(InvalidInputError, match="residual route"):
        kci_test(x, y, z, large_n="residual")
    s, a, nxt = small_system(400, 0)
    with pytest.raises(InvalidOptionError, match="large_n='residual' needs at least"):
        discover_structure(s, a, nxt, large_n="residual")
    s, a, nxt = small_system(1000, 0)
    with pytest.raises(InvalidOptionError, match="large_n='residual' needs test='kci'"):
        discover_structure(s, a, nxt, large_n="residual", test="fisherz")


def episodic_null(n, episode, phi, seed):
    """A null whose z and noises are AR(1) in time, restarted at each of the n / episode episodes."""
    rng = np.random.default_rng([11, seed])
    e = rng.standard_normal((n, 4))
    ar = np.empty_like(e)
    for t in range(n):
        ar[t] = e[t] if t % episode == 0 else phi * ar[t - 1] + np.sqrt(1 - phi * phi) * e[t]
    z = ar[:, :2]
    x = np.sin(1.5 * z[:, 0]) + 0.3 * ar[:, 2]
    y = np.cos(1.2 * z[:, 1]) + 0.3 * z[:, 0] ** 2 + 0.3 * ar[:, 3]
    return x[:, None], y[:, None], z


def test_residual_batches_are_whole_episodes_when_episode_starts_are_given():
    """Episodes of 150 rows with phi 0.99 (correlated over the whole episode): given the starts,
    the 20 episodes are the 20 batches (independent sums, no ladder) and 30 nulls stay within
    the binomial 99.9% bound; without them the batches are contiguous rows of the ladder."""
    n, episode, repeats, alpha = 3000, 150, 30, 0.05
    starts = np.arange(0, n, episode)
    rejections = 0
    for r in range(repeats):
        x, y, z = episodic_null(n, episode, 0.99, r)
        res = large_n.residual_test(x, y, z, seed=r, episode_starts=starts)
        assert res.batches == n // episode, res
        rejections += res.pvalue <= alpha
    assert rejections <= binom.ppf(0.999, repeats, alpha), rejections
    plain = large_n.residual_test(x, y, z, seed=0)
    assert plain.batches != n // episode


def test_residual_route_sweep_uses_episode_starts():
    s, a, nxt = small_system(3000, 0)
    starts = np.arange(0, 3000, 200)
    st = discover_structure(s, a, nxt, large_n="residual", seed=2, episode_starts=starts)
    assert st.options["batches"] == 15  # 15 episodes of 200 rows, one batch each
    assert st.episode_starts.tolist() == starts.tolist()
    assert np.array_equal(st.mask, TRUE_MASK), st.pvalues


def test_kci_test_residual_route_takes_episode_starts():
    """kci_test passes episode_starts to the residual test (batches of whole episodes): its
    p-value is the residual test's with the starts, not the one without them."""
    n, episode = 3000, 150
    starts = np.arange(0, n, episode)
    x, y, z = episodic_null(n, episode, 0.99, 3)
    with_starts = large_n.residual_test(x, y, z, seed=5, episode_starts=starts)
    without = large_n.residual_test(x, y, z, seed=5)
    assert with_starts.batches == n // episode and without.batches != n // episode
    res = kci_test(x, y, z, seed=5, large_n="residual", episode_starts=starts)
    assert res.null == "F"
    assert res.pvalue == with_starts.pvalue and res.statistic == with_starts.statistic
    assert res.pvalue != without.pvalue
    with pytest.raises(InvalidInputError, match="episode_starts must be strictly increasing"):
        kci_test(x, y, z, seed=5, large_n="residual", episode_starts=[0, 300, 300])
    # The exact and block tests assume independent rows: episode_starts there is an error.
    for route in ("subsample", "block"):
        with pytest.raises(
            InvalidOptionError,
            match=f"episode_starts is read by the residual test only.*the "
            f"{'exact' if route == 'subsample' else 'block'} test",
        ):
            kci_test(x, y, z, seed=5, large_n=route, episode_starts=starts)


def test_residual_test_episode_starts_errors_name_the_argument():
    x, y, z = null_problem(1000, 1)
    x, y = x[:, None], y[:, None]
    with pytest.raises(InvalidInputError, match="episode_starts must start with row 0"):
        large_n.residual_test(x, y, z, seed=0, episode_starts=[3, 500])
    with pytest.raises(InvalidOptionError, match="unknown residual-route setting 'landmark'"):
        large_n.residual_test(x, y, z, seed=0, landmark=100)
    with pytest.raises(InvalidOptionError, match="ridge_scale must be a finite number > 0, got 0.0"):
        large_n.residual_test(x, y, z, seed=0, ridge_scale=0.0)


def single_index_y(n, seed):
    """z (n, 3) correlated normal; y = sin(2 s) + 0.5 s^2 + noise for one oblique index s of z;
    returns (y, z, E[y | z])."""
    rng = np.random.default_rng([11, seed])
    z = rng.standard_normal((n, 3)) @ np.linalg.cholesky(np.full((3, 3), 0.5) + 0.5 * np.eye(3)).T
    s = z.sum(axis=1) / np.sqrt(6.0)
    mean = np.sin(2.0 * s) + 0.5 * s**2
    return mean + 0.3 * rng.standard_normal(n), z, mean


def test_residual_landmarks_grow_with_n_and_cut_the_single_index_regression_error(core_hooks):
    """The statistic's bias is sqrt(n) times the product of the two regression errors, so the
    Nystrom landmarks grow like sqrt(n). On a single-index y at 20,000 rows the out-of-fold fit's
    mean square error (against the known E[y | z], over the residual variance) at the grown count
    (424) is below 0.8 times that of 200 landmarks (measured: 0.014 against 0.025)."""
    assert large_n.residual_landmarks(2000) == large_n.residual_landmarks(4000) == large_n.RESIDUAL_LANDMARKS
    assert large_n.residual_landmarks(20000) == round(large_n.RESIDUAL_LANDMARKS_PER_SQRT_ROWS * np.sqrt(20000))
    assert large_n.residual_landmarks(10**7) == large_n.RESIDUAL_MAX_LANDMARKS
    n = 20000
    errors = {}
    for landmarks in (None, 200):
        overrides = {"extra_features": 0} | ({} if landmarks is None else {"landmarks": landmarks})
        rel = []
        for seed in (0, 1):
            y, z, mean = single_index_y(n, seed)
            settings = large_n.residual_settings(n, **overrides)
            feats, resid = core_hooks._large_n_residual_side_for_tests(y[:, None], z, seed, 1, settings)
            # The feature is z-scored y: a y + b, so its conditional mean is a E[y | z] + b.
            a = (feats[1, 0] - feats[0, 0]) / (y[1] - y[0])
            truth = a * mean + (feats[0, 0] - a * y[0])
            rel.append(np.mean((feats[:, 0] - resid[:, 0] - truth) ** 2) / np.var(resid[:, 0]))
        errors[landmarks] = float(np.mean(rel))
    assert errors[None] < 0.8 * errors[200], errors
