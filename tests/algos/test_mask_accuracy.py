"""A run's mask scored against both true-mask kinds (the pendulum's exact and effective graphs differ)."""

import numpy as np

from focus_rs.algos.stages import true_mask_accuracies
from focus_rs.envs import PENDULUM_ENV_ID, true_mask
from focus_rs.structure import structure_accuracy


def test_pendulum_masks_are_scored_against_exact_and_effective():
    exact, effective = true_mask(PENDULUM_ENV_ID, "exact"), true_mask(PENDULUM_ENV_ID, "effective")
    assert not np.array_equal(exact, effective)  # otherwise this test shows nothing
    scores = true_mask_accuracies(effective, PENDULUM_ENV_ID)
    assert scores == {"exact": structure_accuracy(effective, exact), "effective": 1.0}
    assert scores["exact"] < 1.0
    assert true_mask_accuracies(exact, PENDULUM_ENV_ID)["exact"] == 1.0


def test_car_kinds_agree_and_a_wrong_shape_scores_none():
    car = true_mask("car")
    assert true_mask_accuracies(car, "car") == {"exact": 1.0, "effective": 1.0}
    assert true_mask_accuracies(np.ones((3, 2), dtype=bool), "car") == {"exact": None, "effective": None}
