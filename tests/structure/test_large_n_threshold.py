"""threshold="auto" on the large-n routes: alpha 0.01 * min(1, 2000 / n), recorded as applied; the
exact sweep's `auto` (alpha 0.01) is unchanged."""

import numpy as np
import pytest

from focus_rs import discover_structure, large_n


def one_state_system(n, seed):
    """s' = 0.9 s + sin(2 a) + noise: both inputs are edges of the one target."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1.5, 1.5, size=(n, 1))
    a = rng.uniform(-1, 1, size=(n, 1))
    return s, a, 0.9 * s + np.sin(2.0 * a) + 0.2 * rng.standard_normal((n, 1))


def test_large_n_auto_level_is_alpha_001_up_to_2000_rows_then_shrinks_as_one_over_n():
    assert large_n.large_n_auto_level(500) == 0.01
    assert large_n.large_n_auto_level(2000) == 0.01
    assert large_n.large_n_auto_level(20_000) == pytest.approx(0.001)
    assert large_n.large_n_auto_level(100_000) == pytest.approx(0.0002)
    # Only "auto" is resolved with n; an explicit rule is applied as given.
    assert large_n.large_n_threshold("alpha", 0.01, 20_000) == ("alpha", 0.01)
    assert large_n.large_n_threshold("fdr", 0.05, 20_000) == ("fdr", 0.05)


def test_large_n_sweep_result_applies_the_n_aware_auto_level():
    # Null-looking cells at 0.0052 and 0.0098 (kept by alpha 0.01), true edges far below 0.001.
    pvalues = np.array([[1e-12, 0.0052], [0.0098, 1e-5], [0.4, 0.9]])
    ones = np.ones_like(pvalues)
    raw = large_n._sweep_result(pvalues, ones, ones, 20_000, "auto", None)
    assert raw["threshold"] == pytest.approx(0.001)
    assert np.array_equal(raw["mask"], pvalues <= 0.001)
    explicit = large_n._sweep_result(pvalues, ones, ones, 20_000, "alpha", 0.01)
    assert explicit["threshold"] == 0.01 and int(explicit["mask"].sum()) == 4


def test_block_route_auto_threshold_is_recorded_and_the_exact_sweep_keeps_alpha_001():
    s, a, nxt = one_state_system(3000, 0)
    st = discover_structure(s, a, nxt, large_n="block", block_size=150, seed=1, n_jobs=1)
    level = 0.01 * 2000 / 3000
    assert st.threshold == pytest.approx(level)
    assert np.array_equal(st.mask, st.pvalues <= level)
    assert st.options["threshold"] == f"auto=alpha({level:g})"
    exact = discover_structure(s[:400], a[:400], nxt[:400], seed=1, n_jobs=1)
    assert exact.options["large_n"] == "subsample"
    assert exact.threshold == 0.01 and exact.options["threshold"] == "auto=alpha(0.01)"
