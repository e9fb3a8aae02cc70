"""LNCM baseline (focus_rs.baselines.lncm): recovery on a sparse synthetic system, shapes,
validation errors and determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from focus_rs.baselines import LNCMConfig, LNCMResult, learn_structure_lncm

torch.set_num_threads(1)

# Small and fast: the synthetic graph below is clear enough for a short run.
FAST = LNCMConfig(hidden=16, warmup_steps=150, rounds=60, functional_steps=8, structural_steps=5, graph_samples=12)


def sparse_system(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """3 states, 1 action, independent inputs; truth (4, 3): s0' <- s0, a; s1' <- s0, s1; s2' <- s2."""
    rng = np.random.default_rng(seed)
    states = rng.uniform(-2, 2, size=(n, 3))
    actions = rng.uniform(-1, 1, size=(n, 1))
    noise = 0.1 * rng.standard_normal((n, 3))
    next_states = (
        np.column_stack(
            [
                0.8 * states[:, 0] + actions[:, 0],
                0.5 * states[:, 1] + np.sin(1.5 * states[:, 0]),
                np.tanh(states[:, 2]),
            ]
        )
        + noise
    )
    truth = np.zeros((4, 3), dtype=bool)
    truth[[0, 3], 0] = True
    truth[[0, 1], 1] = True
    truth[2, 2] = True
    return states, actions, next_states, truth


def test_recovers_sparse_graph() -> None:
    states, actions, next_states, truth = sparse_system(600, seed=3)
    result = learn_structure_lncm(states, actions, next_states, FAST, seed=0)
    assert isinstance(result, LNCMResult)
    assert result.edge_probability.shape == (4, 3) and result.mask.shape == (4, 3)
    assert result.mask.dtype == bool
    assert np.all((result.edge_probability >= 0) & (result.edge_probability <= 1))
    np.testing.assert_array_equal(result.mask, result.edge_probability > 0.5)
    # Every true edge found and at most one spurious one (12 cells).
    assert result.mask[truth].all(), result.edge_probability
    assert result.accuracy(truth) >= 11 / 12, result.edge_probability
    # The edges of the truth end far more probable than the non-edges.
    assert result.edge_probability[truth].min() > 0.8
    assert np.median(result.edge_probability[~truth]) < 0.3
    assert len(result.score_history) == FAST.rounds
    assert result.n_train + result.n_holdout == 600


def test_deterministic_for_a_seed() -> None:
    states, actions, next_states, _ = sparse_system(200, seed=1)
    config = LNCMConfig(hidden=8, warmup_steps=20, rounds=5, functional_steps=3, structural_steps=2, graph_samples=4)
    first = learn_structure_lncm(states, actions, next_states, config, seed=7)
    second = learn_structure_lncm(states, actions, next_states, config, seed=7)
    other = learn_structure_lncm(states, actions, next_states, config, seed=8)
    np.testing.assert_array_equal(first.logits, second.logits)
    assert not np.array_equal(first.logits, other.logits)


def test_no_actions_and_subsample() -> None:
    states, _, next_states, _ = sparse_system(120, seed=2)
    config = LNCMConfig(
        hidden=4, warmup_steps=2, rounds=1, functional_steps=1, structural_steps=1, graph_samples=2, max_samples=50
    )
    result = learn_structure_lncm(states, None, next_states, config, seed=0)
    assert result.edge_probability.shape == (3, 3)
    assert result.n_samples == 50


TINY = LNCMConfig(hidden=4, warmup_steps=1, rounds=1, functional_steps=1, structural_steps=1, graph_samples=2)


@pytest.mark.parametrize(
    ("change", "error", "message"),
    [
        ({"states": np.zeros((10, 3, 1))}, ValueError, "states must be 2-D"),
        ({"next_states": np.ones((40, 2))}, ValueError, "next_states must have one column per state"),
        ({"actions": np.ones((39, 1))}, ValueError, "actions"),
        ({"states": np.full((40, 3), np.nan)}, ValueError, "states"),
        ({"states": np.array([["a"] * 3] * 40)}, TypeError, "states must hold numbers"),
        ({"config": {"hidden": 4}}, TypeError, "config must be an LNCMConfig"),
    ],
)
def test_bad_input_is_named(change: dict, error: type, message: str) -> None:
    states, actions, next_states, _ = sparse_system(40, seed=0)
    arguments = {"states": states, "actions": actions, "next_states": next_states, "config": TINY}
    arguments.update(change)
    with pytest.raises(error, match=message):
        learn_structure_lncm(**arguments)


@pytest.mark.parametrize(
    ("options", "error", "message"),
    [
        ({"hidden": 0}, ValueError, "LNCMConfig.hidden must be >= 1"),
        ({"graph_samples": 1}, ValueError, "LNCMConfig.graph_samples must be >= 2"),
        ({"rounds": 2.5}, TypeError, "LNCMConfig.rounds must be an int"),
        ({"threshold": 1.0}, ValueError, "LNCMConfig.threshold"),
        ({"sparsity": -0.1}, ValueError, "LNCMConfig.sparsity"),
        ({"structure_lr": 0.0}, ValueError, "LNCMConfig.structure_lr"),
    ],
)
def test_bad_config_is_named(options: dict, error: type, message: str) -> None:
    with pytest.raises(error, match=message):
        LNCMConfig(**options)


def test_too_few_rows_and_bad_truth() -> None:
    states, actions, next_states, truth = sparse_system(40, seed=0)
    with pytest.raises(ValueError, match="2 training and 2 held-out rows"):
        learn_structure_lncm(
            states[:12], actions[:12], next_states[:12], LNCMConfig(holdout_fraction=0.05, **_tiny_kwargs())
        )
    result = learn_structure_lncm(states, actions, next_states, TINY, seed=0)
    with pytest.raises(ValueError, match=r"true_mask must have shape \(4, 3\)"):
        result.accuracy(truth[:3])
    with pytest.raises(TypeError, match="true_mask must be a bool"):
        result.accuracy(truth.astype(float))


def _tiny_kwargs() -> dict:
    return {
        "hidden": 4,
        "warmup_steps": 1,
        "rounds": 1,
        "functional_steps": 1,
        "structural_steps": 1,
        "graph_samples": 2,
    }
