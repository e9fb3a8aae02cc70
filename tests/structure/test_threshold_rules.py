"""Threshold rules (p*: edge iff p <= p*) on hand-made p-value lists, ties and degenerate lists."""

import numpy as np
import pytest

import focus_rs
from focus_rs import InvalidInputError, InvalidOptionError, choose_threshold


def gap_rule_by_hand(pvalues):
    """The paper's rule written out literally (1-based i, first maximiser on ties)."""
    p = sorted(pvalues)
    n = len(p)
    if n == 1:
        return p[0]
    scores = [p[i] / (i + 1) - p[i - 1] / i for i in range(1, n)]  # index i-1 <-> 1-based i
    best = int(np.argmax(scores)) + 1
    return p[best - 1]


def test_gap_rule_on_a_hand_made_list():
    # sorted: 1e-4 2e-4 0.04 0.3 0.35 0.9; scores for i = 1..5:
    # 0, 0.013233, 0.061667, -0.005, 0.08 -> i* = 5 -> p* = 0.35 (the literal rule keeps a lot).
    pvalues = [0.35, 0.0001, 0.9, 0.04, 0.3, 0.0002]
    assert choose_threshold(pvalues, "gap") == 0.35


def test_gap_rule_separates_a_clear_gap():
    # sorted: 0.001 0.002 0.003 0.5 0.6 0.7 -> scores 0, 0, 0.124, -0.005, -0.00333 -> p* = 0.003
    assert choose_threshold([0.6, 0.001, 0.5, 0.003, 0.7, 0.002], "gap") == 0.003


def test_gap_rule_matches_the_literal_formula_on_random_lists():
    rng = np.random.default_rng(11)
    for size in (2, 3, 7, 42):
        for _ in range(25):
            pvalues = rng.uniform(size=size) ** rng.uniform(0.2, 4.0)
            assert choose_threshold(pvalues, "gap") == gap_rule_by_hand(list(pvalues))


def gap_scores(sorted_pvalues):
    """The rule's scores p_(i+1) / (i + 1) - p_(i) / i, i = 1..n-1, in the core's operation order."""
    return [sorted_pvalues[i] / (i + 1) - sorted_pvalues[i - 1] / i for i in range(1, len(sorted_pvalues))]


def test_gap_rule_exact_tie_takes_the_first_maximiser():
    # Multiples of 1/64 whose divisions by 2..5 are exact, so the scores are exact in floating
    # point: i = 1..4 -> 0, 1/64, 0, 1/64. The maximum is tied bit for bit between i = 2 and i = 4.
    sorted_p = [1 / 64, 2 / 64, 6 / 64, 8 / 64, 15 / 64]
    scores = gap_scores(sorted_p)
    assert scores == [0.0, 1 / 64, 0.0, 1 / 64] and scores[1] == scores[3]
    # The first maximiser (i = 2) gives p* = p_(2); the last one would give p_(4) = 0.125.
    rng = np.random.default_rng(5)
    for _ in range(10):  # in any input order
        assert choose_threshold(rng.permutation(sorted_p), "gap") == 2 / 64
    # Ties at zero everywhere but one larger score: the zeros never win over it.
    assert gap_scores([1 / 64, 2 / 64, 3 / 64, 8 / 64]) == [0.0, 0.0, 1 / 64]
    assert choose_threshold([8 / 64, 3 / 64, 1 / 64, 2 / 64], "gap") == 3 / 64
    # Equal zero scores only (i = 1, 2, 3 all 0: p proportional to i): the first, i = 1.
    assert gap_scores([1 / 64, 2 / 64, 3 / 64, 4 / 64]) == [0.0, 0.0, 0.0]
    assert choose_threshold([4 / 64, 2 / 64, 3 / 64, 1 / 64], "gap") == 1 / 64


def test_gap_rule_near_tie_is_decided_by_the_rounded_scores():
    # 0.1 0.2 0.3 looks like a tie of i = 1 and i = 2 but is not one in floating point: 0.3 / 3
    # rounds below 0.1, so i = 2 scores -1.4e-17 and i = 1 (score 0) wins on its own.
    scores = gap_scores([0.1, 0.2, 0.3])
    assert scores[0] == 0.0 and scores[1] < 0.0
    assert choose_threshold([0.3, 0.1, 0.2], "gap") == 0.1


def test_gap_rule_degenerate_lists():
    # All equal: scores -p/(i(i+1)) increase with i, i* = n - 1, p* = p: every edge kept.
    assert choose_threshold([0.4] * 5, "gap") == 0.4
    # A single p-value: p* = p_1.
    assert choose_threshold([0.25], "gap") == 0.25
    # Exact zeros (underflowed p-values) are fine.
    assert choose_threshold([0.0, 0.0, 0.8, 0.9], "gap") == 0.0


def test_fdr_benjamini_hochberg():
    pvalues = [0.001, 0.008, 0.039, 0.041, 0.042, 0.06, 0.074, 0.205, 0.212, 0.216]
    # q = 0.05, n = 10: bounds 0.005 k; p_(2) = 0.008 <= 0.010 is the last one under its bound.
    assert choose_threshold(pvalues, "fdr") == 0.008
    assert choose_threshold(pvalues, ("fdr", 0.05)) == 0.008
    # q = 0.5: bounds 0.05 k; every p_(k) <= 0.05 k up to k = 10 (0.216 <= 0.5).
    assert choose_threshold(pvalues, ("fdr", 0.5)) == 0.216
    # Nothing under its bound: p* = 0 keeps no edge with p > 0.
    assert choose_threshold([0.5, 0.9, 0.7], "fdr") == 0.0
    # Step-up: a later p-value under its bound rescues earlier ones above theirs.
    # n = 4, q = 0.2: bounds 0.05 0.1 0.15 0.2; sorted 0.06 0.07 0.08 0.19 -> k = 4, p* = 0.19.
    assert choose_threshold([0.19, 0.06, 0.08, 0.07], ("fdr", 0.2)) == 0.19


def test_alpha_and_auto():
    pvalues = [0.2, 0.004, 0.03]
    assert choose_threshold(pvalues, "alpha") == 0.01
    assert choose_threshold(pvalues, 0.05) == 0.05
    assert choose_threshold(pvalues, ("alpha", 0.1)) == 0.1
    rule, level = focus_rs.structure.auto_threshold_rule()
    explicit = rule if level is None else (rule, level)
    assert choose_threshold(pvalues, "auto") == choose_threshold(pvalues, explicit)


def test_matrix_input_is_flattened():
    matrix = np.array([[0.6, 0.001], [0.5, 0.003], [0.7, 0.002]])
    assert choose_threshold(matrix, "gap") == 0.003


@pytest.mark.parametrize(
    "bad, error",
    [
        ("bonferroni", InvalidOptionError),
        (0.0, InvalidOptionError),
        (1.0, InvalidOptionError),
        (-0.1, InvalidOptionError),
        (("fdr", 1.5), InvalidOptionError),
        (("gap", 0.1), InvalidOptionError),
        (("fdr",), InvalidOptionError),
        (True, TypeError),
        ([0.1, 0.2, 0.3], InvalidOptionError),
        (None, TypeError),
    ],
)
def test_invalid_threshold_options_are_rejected_by_name(bad, error):
    with pytest.raises(error, match="threshold"):
        choose_threshold([0.1, 0.2], bad)


def test_invalid_pvalue_lists():
    with pytest.raises(InvalidInputError, match="empty"):
        choose_threshold([], "gap")
    with pytest.raises(InvalidInputError, match=r"pvalues\[1\]"):
        choose_threshold([0.1, float("nan")], "fdr")
    with pytest.raises(InvalidInputError, match=r"pvalues\[0\]"):
        choose_threshold([1.5, 0.2], "alpha")
    with pytest.raises(TypeError, match="pvalues"):
        choose_threshold(["a", "b"], "gap")


def test_gap_through_discover_structure_with_three_subsample_sweeps():
    rng = np.random.default_rng(21)
    n = 450
    states = rng.normal(size=(n, 3))
    actions = rng.uniform(-1, 1, size=(n, 1))
    next_states = np.column_stack(
        [
            0.9 * states[:, 0] + 0.5 * actions[:, 0],
            np.tanh(2 * states[:, 0]) + 0.3 * states[:, 1],
            np.sin(states[:, 2]) + 0.6 * states[:, 1],
        ]
    ) + 0.2 * rng.normal(size=(n, 3))
    kwargs = {"kernel_width": "empirical", "max_samples": 150, "repeats": 3, "seed": 4, "n_jobs": 1}
    structure = focus_rs.discover_structure(states, actions, next_states, threshold="gap", **kwargs)
    assert structure.sweeps == 3 and structure.samples_per_sweep == 150
    assert structure.options["threshold"] == "gap"
    # Each sweep's p* is the gap rule on that sweep's own p-values, bit for bit.
    per_sweep = [choose_threshold(structure.repeat_pvalues[r], "gap") for r in range(3)]
    assert list(structure.repeat_thresholds) == per_sweep
    # The sweeps differ (other rows), and the gap rule is not the fixed level of "alpha".
    assert len({tuple(p.ravel()) for p in structure.repeat_pvalues}) == 3
    assert not np.all(structure.repeat_thresholds == 0.01)
    # The edges: each sweep keeps p <= its p*; the mask is the majority vote of the three.
    kept = np.stack([structure.repeat_pvalues[r] <= per_sweep[r] for r in range(3)])
    assert np.array_equal(structure.edge_frequency, kept.mean(axis=0))
    assert np.array_equal(structure.mask, kept.sum(axis=0) >= 2)
    assert structure.threshold == np.median(per_sweep)
    assert np.array_equal(structure.pvalues, np.median(structure.repeat_pvalues, axis=0))
    # Another rule on the same sweeps gives the same p-values and other thresholds.
    alpha = focus_rs.discover_structure(states, actions, next_states, threshold="alpha", **kwargs)
    assert np.array_equal(alpha.repeat_pvalues, structure.repeat_pvalues)
    assert list(alpha.repeat_thresholds) == [0.01] * 3
