"""Toy Car Driving (car-v0) against its defining numbers, written out independently of the env module."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from scipy import stats

from focus_rs.envs import ENV_IDS, make_env, reference_returns, resolve_env_id, true_mask
from focus_rs.envs import car_driving as car
from focus_rs.envs.registration import CAR_ENV_ID, register_envs

# The car-v0 numbers, written out here so that the expectations below do
# not move with the module's constants.
KAPPA, V_MAX, ALPHA, BETA = 0.25, 0.5, 0.3, 0.6
GOAL, GOAL_RADIUS, HORIZON = np.array([6.0, 6.0]), 0.6, 100
NOISE_STD = np.array([0.01, 0.005, 0.05, 0.05, 0.01, 0.01])


@pytest.fixture()
def env() -> car.CarDrivingEnv:
    register_envs()
    e = gym.make(CAR_ENV_ID).unwrapped
    e.reset(seed=123)
    return e


def _steps_from(env: car.CarDrivingEnv, state: np.ndarray, action: float, n: int) -> np.ndarray:
    """n independent one-step samples of next state from the same (state, action)."""
    out = np.empty((n, 6))
    for k in range(n):
        env.state = state
        out[k] = env.step(np.array([action]))[0]
    return out


def test_module_constants_are_the_spec() -> None:
    assert car.SPEC_VERSION == "car-v0"
    assert (car.KAPPA, car.V_MAX, car.ALPHA, car.BETA) == (KAPPA, V_MAX, ALPHA, BETA)
    assert (car.GOAL_RADIUS, car.HORIZON) == (GOAL_RADIUS, HORIZON)
    np.testing.assert_array_equal(car.GOAL, GOAL)
    np.testing.assert_array_equal(car.NOISE_STD, NOISE_STD)
    assert (car.SIGMA_D, car.SIGMA_V, car.SIGMA_VEL, car.SIGMA_P) == (0.01, 0.005, 0.05, 0.01)


def test_registration_is_idempotent_and_make_works() -> None:
    register_envs()
    assert register_envs() is False
    e = gym.make(CAR_ENV_ID)
    assert e.spec is not None and e.spec.max_episode_steps == HORIZON
    assert e.observation_space.shape == (6,) and e.observation_space.dtype == np.float64
    assert e.action_space.shape == (1,)
    np.testing.assert_array_equal(e.action_space.low, [-1.0])
    np.testing.assert_array_equal(e.action_space.high, [1.0])
    obs, info = e.reset(seed=0)
    assert obs.dtype == np.float64 and obs.shape == (6,)
    assert resolve_env_id("car") == CAR_ENV_ID == ENV_IDS["car"]
    assert isinstance(make_env("car").unwrapped, car.CarDrivingEnv)


def test_resolve_env_id_rejects_unknown() -> None:
    with pytest.raises(ValueError, match="unknown env"):
        resolve_env_id("hopper")
    with pytest.raises(TypeError, match="env must be a str"):
        resolve_env_id(3)  # type: ignore[arg-type]


def test_one_step_means_and_noise_levels_match_spec(env: car.CarDrivingEnv) -> None:
    # v = 0.25 keeps the speed clip [0, V_MAX] many noise stds away.
    s0 = np.array([0.7, 0.25, 0.1, -0.2, 1.0, 2.0])
    a = 0.4
    n = 4000
    nxt = _steps_from(env, s0, a, n)
    d, v, vx, vy, px, py = s0
    mean_d = d + KAPPA * a
    mean_v = v + ALPHA * (V_MAX * (1 - BETA * abs(a)) - v)
    # Residuals of each noise term (v_x', v_y' given the realised heading d').
    resid = np.column_stack(
        [
            nxt[:, 0] - mean_d,
            nxt[:, 1] - mean_v,
            nxt[:, 2] - v * np.cos(nxt[:, 0]),
            nxt[:, 3] - v * np.sin(nxt[:, 0]),
            nxt[:, 4] - (px + vx),
            nxt[:, 5] - (py + vy),
        ]
    )
    sigma = NOISE_STD
    # Means: within 4 standard errors of zero.
    assert np.all(np.abs(resid.mean(axis=0)) < 4 * sigma / np.sqrt(n)), resid.mean(axis=0) / sigma
    # Stds: the standard error of a sample std is about sigma / sqrt(2n) (1.1% here); allow 5%.
    np.testing.assert_allclose(resid.std(axis=0, ddof=1), sigma, rtol=0.05)
    # Independent noise terms: all pairwise correlations small (|r| < 4 / sqrt(n) ~ 0.063).
    corr = np.corrcoef(resid.T)
    assert np.all(np.abs(corr[~np.eye(6, dtype=bool)]) < 4 / np.sqrt(n))
    # Residuals are Gaussian.
    for k in range(6):
        assert stats.kstest(resid[:, k] / sigma[k], "norm").pvalue > 1e-4


def test_dynamics_coefficients_by_regression(env: car.CarDrivingEnv) -> None:
    rng = np.random.default_rng(7)
    n = 3000
    states = np.column_stack(
        [
            rng.uniform(-3, 3, n),
            rng.uniform(0.1, 0.4, n),
            rng.uniform(-0.5, 0.5, n),
            rng.uniform(-0.5, 0.5, n),
            rng.uniform(-5, 5, n),
            rng.uniform(-5, 5, n),
        ]
    )
    actions = rng.uniform(-1, 1, n)
    nxt = np.array([_steps_from(env, s, a, 1)[0] for s, a in zip(states, actions, strict=True)])

    def fit(design: np.ndarray, target: np.ndarray) -> np.ndarray:
        return np.linalg.lstsq(np.column_stack([design, np.ones(n)]), target, rcond=None)[0]

    coef_d = fit(np.column_stack([states[:, 0], actions]), nxt[:, 0])
    np.testing.assert_allclose(coef_d, [1.0, KAPPA, 0.0], atol=2e-3)
    coef_v = fit(np.column_stack([states[:, 1], np.abs(actions)]), nxt[:, 1])
    expected_v = [1 - ALPHA, -ALPHA * V_MAX * BETA, ALPHA * V_MAX]
    np.testing.assert_allclose(coef_v, expected_v, atol=2e-3)
    coef_px = fit(np.column_stack([states[:, 4], states[:, 2], states[:, 3]]), nxt[:, 4])
    np.testing.assert_allclose(coef_px, [1.0, 1.0, 0.0, 0.0], atol=3e-3)
    coef_py = fit(np.column_stack([states[:, 5], states[:, 3], states[:, 2]]), nxt[:, 5])
    np.testing.assert_allclose(coef_py, [1.0, 1.0, 0.0, 0.0], atol=3e-3)
    coef_vx = fit(np.column_stack([states[:, 1] * np.cos(nxt[:, 0]), states[:, 2]]), nxt[:, 2])
    np.testing.assert_allclose(coef_vx, [1.0, 0.0, 0.0], atol=0.03)


def test_speed_clip_and_action_clip(env: car.CarDrivingEnv) -> None:
    top = _steps_from(env, np.array([0.0, V_MAX, V_MAX, 0.0, 0.0, 0.0]), 0.0, 2000)
    assert top[:, 1].max() == V_MAX
    assert 0.4 < np.mean(top[:, 1] == V_MAX) < 0.6  # mean sits on the bound: half is clipped
    env.reset(seed=5)
    s = env.state
    big = env.step(np.array([7.5]))[0]
    env.reset(seed=5)
    one = env.step(np.array([1.0]))[0]
    np.testing.assert_array_equal(big, one)
    assert np.isclose(one[0] - s[0], KAPPA, atol=5 * NOISE_STD[0])


def test_reward_matches_spec(env: car.CarDrivingEnv) -> None:
    for k in range(50):
        env.reset(seed=k)
        prev = env.state
        obs, rew, terminated, _, info = env.step(np.array([np.sin(k)]))
        dist, dist_next = np.hypot(*(prev[4:] - GOAL)), np.hypot(*(obs[4:] - GOAL))
        assert rew == pytest.approx(10 * (dist - dist_next) - 0.5, abs=1e-12)
        assert info["distance"] == pytest.approx(dist_next)
        assert not terminated


def test_arrival_terminates_with_bonus(env: car.CarDrivingEnv) -> None:
    # One step short of the goal, heading at it at full speed: arrival is certain.
    start = np.array([np.pi / 4, V_MAX, V_MAX / np.sqrt(2), V_MAX / np.sqrt(2), 5.5, 5.5])
    env.state = start
    obs, rew, terminated, truncated, _ = env.step(np.array([0.0]))
    dist, dist_next = np.hypot(*(start[4:] - GOAL)), np.hypot(*(obs[4:] - GOAL))
    assert dist_next < GOAL_RADIUS and terminated and not truncated
    assert rew == pytest.approx(10 * (dist - dist_next) - 0.5 + 50.0, abs=1e-12)


def test_truncation_at_horizon() -> None:
    register_envs()
    e = gym.make(CAR_ENV_ID)
    e.reset(seed=0)
    e.unwrapped.state = np.array([np.pi + np.pi / 4, 0.3, -0.2, -0.2, 0.0, 0.0])  # facing away
    for t in range(1, HORIZON + 1):
        _, _, terminated, truncated, _ = e.step(np.array([0.0]))
        assert not terminated
        assert truncated == (t == HORIZON)
    assert e.unwrapped.elapsed_steps == HORIZON


def test_reset_distribution(env: car.CarDrivingEnv) -> None:
    obs = np.array([env.reset(seed=1000 + k)[0] for k in range(2000)])
    np.testing.assert_array_equal(obs[:, 4:], 0.0)
    assert stats.kstest(obs[:, 0], "uniform", args=(-np.pi, 2 * np.pi)).pvalue > 1e-3
    assert stats.kstest(obs[:, 1] / V_MAX, "uniform", args=(0.5, 0.5)).pvalue > 1e-3
    np.testing.assert_allclose(obs[:, 2], obs[:, 1] * np.cos(obs[:, 0]), atol=1e-15)
    np.testing.assert_allclose(obs[:, 3], obs[:, 1] * np.sin(obs[:, 0]), atol=1e-15)


def _trajectory(seed: int) -> np.ndarray:
    e = make_env("car")
    obs, _ = e.reset(seed=seed)
    rows = [obs]
    for k in range(30):
        rows.append(e.step(np.array([np.cos(k)]))[0])
    return np.array(rows)


def test_seeding_is_deterministic() -> None:
    np.testing.assert_array_equal(_trajectory(11), _trajectory(11))
    assert not np.allclose(_trajectory(11), _trajectory(12))


def test_state_get_set_and_validation(env: car.CarDrivingEnv) -> None:
    target = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    env.state = target
    got = env.state
    np.testing.assert_array_equal(got, target)
    got[0] = 99.0  # a copy: the env is untouched
    assert env.state[0] == 0.1
    with pytest.raises(ValueError, match="length-6"):
        env.state = np.zeros(5)
    with pytest.raises(ValueError, match="finite"):
        env.state = np.array([0, 0, 0, np.nan, 0, 0])
    with pytest.raises(ValueError, match="action must hold exactly 1"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(np.array([np.inf]))
    fresh = car.CarDrivingEnv()
    with pytest.raises(RuntimeError, match="reset"):
        fresh.step(np.zeros(1))
    with pytest.raises(RuntimeError, match="reset"):
        _ = fresh.state


def test_true_mask(env: car.CarDrivingEnv) -> None:
    mask = env.true_mask
    assert mask.shape == (7, 6) and mask.dtype == bool and mask.sum() == 14
    np.testing.assert_array_equal(mask, true_mask("car"))
    np.testing.assert_array_equal(mask, true_mask("car", "effective"))
    # Spot checks against the spec table: p_x' <- v_x, p_x; v_y' <- d, v, a; nothing into p from a.
    assert mask[2, 4] and mask[4, 4] and not mask[3, 4]
    assert mask[0, 3] and mask[1, 3] and mask[6, 3] and not mask[6, 4:].any()
    mask[0, 0] = False
    assert env.true_mask[0, 0]
    with pytest.raises(ValueError, match="kind"):
        true_mask("car", "dense")


def test_render_rgb_array() -> None:
    e = make_env("car", render_mode="rgb_array")
    e.reset(seed=3)
    expert = car.CarExpert()
    for _ in range(10):
        e.step(expert(e.unwrapped.state))
    frame = e.render()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
    colours = {tuple(c) for c in frame.reshape(-1, 3)}
    for colour in (car._STAR, car._CAR, car._TRAIL, car._ROAD):
        assert tuple(colour) in colours

    # The picture follows the state: the car's pixels sit where the car is, and move with it.
    def car_centre(image: np.ndarray) -> np.ndarray:
        rows, cols = np.nonzero(np.all(image == car._CAR, axis=-1))
        assert rows.size > 20, rows.size  # the car is drawn, not a dot
        return np.array([cols.mean(), rows.mean()])

    e.reset(seed=3)
    start = e.render()
    assert np.array_equal(start, e.render())  # the same state, the same picture
    start_px = car_centre(start)
    for _ in range(10):
        e.step(expert(e.unwrapped.state))
    moved = e.render()
    moved_px = car_centre(moved)
    # Pixels per world unit from the two positions: the car moved as far on screen as in the world.
    travelled = np.linalg.norm(e.unwrapped.state[4:6])
    assert travelled > 0.5 and np.linalg.norm(moved_px - start_px) > 5, (travelled, start_px, moved_px)
    # The image y axis points down, the world's up: the screen motion mirrors the world's in y.
    direction = (moved_px - start_px) * np.array([1.0, -1.0])
    cosine = direction @ e.unwrapped.state[4:6] / (np.linalg.norm(direction) * travelled)
    assert cosine > 0.95, cosine
    assert car.CarDrivingEnv(render_mode="rgb_array", render_size=64).render_size == 64
    with pytest.raises(ValueError, match="render_mode"):
        car.CarDrivingEnv(render_mode="human")


def test_expert_reaches_goal_and_shapes() -> None:
    expert = car.CarExpert()
    assert expert(np.zeros(6)).shape == (1,)
    assert expert(np.zeros((5, 6))).shape == (5, 1)
    # At the origin facing +x, the goal (6, 6) is 45 degrees to the left: steer fully left.
    assert expert(np.array([0.0, 0.5, 0.5, 0.0, 0.0, 0.0]))[0] == 1.0
    e = make_env("car")
    obs, _ = e.reset(seed=0)
    for _ in range(HORIZON):
        obs, _, terminated, truncated, _ = e.step(expert(obs))
        if terminated or truncated:
            break
    assert terminated
    with pytest.raises(ValueError, match="observations must have last dimension 6"):
        expert(np.zeros(4))
    random_ref, expert_ref = reference_returns("car")
    assert expert_ref > 100 > 0 > random_ref


def test_env_step_equals_vectorised_transition(env: car.CarDrivingEnv) -> None:
    import copy

    rng = np.random.default_rng(3)
    for _ in range(200):
        env.state = np.array(
            [rng.uniform(-4, 4), rng.uniform(0, 0.5), *rng.uniform(-0.5, 0.5, 2), *rng.uniform(-2, 8, 2)]
        )
        before = env.state
        action = np.array([rng.uniform(-1.5, 1.5)])
        noise = copy.deepcopy(env.np_random).standard_normal(6)
        obs, rew, terminated, _, _ = env.step(action)
        expected = car.transition(before, action, noise)
        np.testing.assert_allclose(obs, expected, rtol=1e-14, atol=1e-15)
        assert rew == pytest.approx(float(car.reward(before, expected)), abs=1e-12)
        assert terminated == bool(car.goal_distance(expected) < GOAL_RADIUS)
    batch = car.transition_mean(np.zeros((3, 4, 6)), np.zeros((3, 4, 1)))
    assert batch.shape == (3, 4, 6)
    with pytest.raises(ValueError, match="actions must have shape"):
        car.transition(np.zeros((3, 6)), np.zeros(4), np.zeros((3, 6)))
    with pytest.raises(ValueError, match="noise must have the shape"):
        car.transition(np.zeros((3, 6)), np.zeros(3), np.zeros((2, 6)))


def test_gymnasium_env_checker_passes() -> None:
    from gymnasium.utils.env_checker import check_env

    with pytest.warns(UserWarning, match="infinity"):  # the unbounded Box is intended (the spec has no bounds)
        register_envs()
        check_env(gym.make(CAR_ENV_ID).unwrapped)  # via make: the spec lets it test rgb_array too
