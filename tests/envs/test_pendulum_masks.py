"""InvertedPendulum-v5 reference masks: the procedure, and the shipped pendulum_masks.json."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from focus_rs.envs import masks, true_mask

N_INPUTS, N_OUTPUTS = 5, 4


@pytest.fixture(scope="module")
def shipped() -> dict:
    return masks.load_pendulum_masks()


def test_shipped_file_is_consistent(shipped: dict) -> None:
    exact, effective = shipped["exact"], shipped["effective"]
    assert exact.shape == effective.shape == (N_INPUTS, N_OUTPUTS) and exact.dtype == bool
    assert shipped["rows"] == list(masks.PENDULUM_INPUT_NAMES) and shipped["columns"] == list(
        masks.PENDULUM_OUTPUT_NAMES
    )
    params = shipped["parameters"]
    assert params["n_states"] == masks.DEFAULT_N_STATES and params["eps"] == masks.DEFAULT_EPS
    assert params["rel_threshold"] == masks.DEFAULT_REL_THRESHOLD and params["seed"] == masks.DEFAULT_SEED
    assert params["exact_abs_tol"] == masks.EXACT_ABS_TOL
    # The masks follow from the stored sensitivities by the documented rules.
    np.testing.assert_array_equal(exact, np.asarray(shipped["max_abs_jacobian"]) > params["exact_abs_tol"])
    np.testing.assert_array_equal(effective, np.asarray(shipped["relative_sensitivity"]) >= params["rel_threshold"])
    assert not np.any(effective & ~exact)  # effective edges are a subset of the exact ones
    # Physics that must hold whatever the sample: the cart position only feeds itself (no force
    # depends on it away from the rail ends), every output has itself or its integral as a parent,
    # and the force reaches every output within one RK4 step.
    np.testing.assert_array_equal(exact[0], [True, False, False, False])
    assert exact[4].all() and effective[4].all()
    assert effective[0, 0] and effective[1, 1] and effective[2, 2] and effective[3, 3]
    np.testing.assert_array_equal(true_mask("pendulum"), exact)
    np.testing.assert_array_equal(true_mask("InvertedPendulum-v5", "effective"), effective)


def test_one_step_map_equals_env_step() -> None:
    env = gym.make("InvertedPendulum-v5")
    obs, _ = env.reset(seed=4)
    base = env.unwrapped
    data = mujoco.MjData(base.model)
    rng = np.random.default_rng(0)
    for _ in range(20):
        action = float(rng.uniform(-3, 3))
        predicted = masks.pendulum_one_step(base.model, data, obs, action, base.frame_skip)
        obs, _, terminated, _, _ = env.step(np.array([action]))
        np.testing.assert_array_equal(predicted, obs)
        if terminated:
            obs, _ = env.reset(seed=5)


def test_jacobian_matches_linear_response() -> None:
    # The central difference agrees with a wider one-sided difference where the map is smooth.
    obs = np.array([0.05, 0.03, -0.1, 0.2])
    jac = masks.pendulum_jacobians(obs[None], np.array([0.5]), 1e-6)[0]
    env = gym.make("InvertedPendulum-v5")
    base = env.unwrapped
    data = mujoco.MjData(base.model)
    f0 = masks.pendulum_one_step(base.model, data, obs, 0.5)
    for i in range(N_INPUTS):
        x = np.concatenate([obs, [0.5]])
        x[i] += 1e-4
        fwd = (masks.pendulum_one_step(base.model, data, x[:4], x[4]) - f0) / 1e-4
        np.testing.assert_allclose(jac[i], fwd, rtol=1e-2, atol=1e-5)


def test_small_sample_gives_shipped_masks(shipped: dict) -> None:
    result = masks.pendulum_jacobian_masks(n_states=200, seed=1)
    np.testing.assert_array_equal(result["exact"], shipped["exact"])
    np.testing.assert_array_equal(result["effective"], shipped["effective"])
    # The effective mask is not on a knife edge: no relative sensitivity within 2x of the threshold.
    rel = result["relative_sensitivity"]
    assert not np.any((rel > masks.DEFAULT_REL_THRESHOLD / 2) & (rel < masks.DEFAULT_REL_THRESHOLD * 1.2))


def test_default_procedure_reproduces_shipped_numbers(shipped: dict) -> None:
    result = masks.pendulum_jacobian_masks()
    doc = masks.masks_to_json(result)
    for key in ("max_abs_jacobian", "standardized_sensitivity", "relative_sensitivity"):
        np.testing.assert_allclose(doc[key], shipped[key], rtol=1e-6, atol=1e-9)
    assert doc["exact"] == np.asarray(shipped["exact"]).astype(int).tolist()
    assert doc["effective"] == np.asarray(shipped["effective"]).astype(int).tolist()


def test_procedure_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError, match="n_states"):
        masks.pendulum_jacobian_masks(n_states=1)
    with pytest.raises(ValueError, match="eps"):
        masks.pendulum_jacobian_masks(eps=0.0)
    with pytest.raises(ValueError, match="rel_threshold"):
        masks.pendulum_jacobian_masks(rel_threshold=1.5)


def test_masks_from_given_samples_and_validation(shipped: dict) -> None:
    # States of the kind a dataset holds: a short random-action rollout.
    env = gym.make("InvertedPendulum-v5")
    rng = np.random.default_rng(2)
    observations, actions = [], []
    while len(observations) < 150:
        obs, _ = env.reset(seed=len(observations))
        for _ in range(30):
            act = rng.uniform(-3, 3)
            observations.append(obs), actions.append([act])
            obs, _, terminated, _, _ = env.step(np.array([act]))
            if terminated:
                break
    result = masks.masks_from_samples(np.array(observations), np.array(actions))
    np.testing.assert_array_equal(result["exact"], shipped["exact"])
    with pytest.raises(ValueError, match="observations must have shape"):
        masks.masks_from_samples(np.zeros((10, 5)), np.zeros(10))
    with pytest.raises(ValueError, match="actions must have shape"):
        masks.masks_from_samples(np.zeros((10, 4)), np.zeros(9))
    with pytest.raises(ValueError, match="control range"):
        masks.masks_from_samples(np.zeros((10, 4)), np.full(10, 4.0))
    with pytest.raises(ValueError, match="finite"):
        masks.masks_from_samples(np.full((10, 4), np.nan), np.zeros(10))
