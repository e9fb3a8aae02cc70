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


def test_gap_rule_ties_and_degenerate_lists():
    # Tie between i = 1 and i = 2 (both scores 0): the first maximiser, p* = 0.1.
    assert choose_threshold([0.3, 0.1, 0.2], "gap") == 0.1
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
