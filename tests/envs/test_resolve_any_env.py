"""resolve_any_env: the shipped envs, MuJoCo locomotion ids checked against the real envs' `terminated`,
never-terminating envs, user rules, and clear errors up front; dataset/env width checks; the car's
arrival bonus is paid once."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from focus_rs.envs import car_driving as car
from focus_rs.envs import check_dataset_matches_env, make_env, resolve_any_env
from focus_rs.envs.termination import car_termination, pendulum_termination


def test_shipped_envs_keep_their_rules():
    for name, rule, dims in (("car", car_termination, (6, 1)), ("pendulum", pendulum_termination, (4, 1))):
        resolved = resolve_any_env(name)
        assert resolved.termination_fn is rule and resolved.termination == "known"
        assert (resolved.obs_dim, resolved.act_dim) == dims
        env = resolved.make()
        assert env.spec.id == resolved.env_id
        env.close()


def _rollout_with_kicks(env_id: str, steps: int, seed: int):
    """Random-action transitions; every 5th one starts from a perturbed state, so that both sides of
    the healthy / goal condition are visited."""
    env = gym.make(env_id)
    raw = env.unwrapped
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    obs_l, act_l, next_l, done_l = [], [], [], []
    for t in range(steps):
        if t % 5 == 0 and hasattr(raw, "set_state"):
            qpos = raw.init_qpos + rng.normal(0.0, 0.5, raw.init_qpos.shape)
            qvel = raw.init_qvel + rng.normal(0.0, 2.0, raw.init_qvel.shape)
            raw.set_state(qpos, qvel)
            obs = raw._get_obs()
        elif t % 5 == 0 and env_id.startswith("MountainCar"):
            raw.state = np.array([rng.uniform(0.3, 0.6), rng.uniform(-0.07, 0.07)])
            obs = np.array(raw.state, dtype=np.float32)
        act = env.action_space.sample()
        nxt, _, terminated, truncated, _ = env.step(act)
        obs_l.append(obs), act_l.append(act), next_l.append(nxt), done_l.append(terminated)
        obs = nxt
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return np.array(obs_l), np.array(act_l), np.array(next_l), np.array(done_l)


@pytest.mark.parametrize(
    "env_id",
    [
        "Hopper-v5",
        "Walker2d-v5",
        "Ant-v5",
        "Humanoid-v5",
        "InvertedDoublePendulum-v5",
        "MountainCarContinuous-v0",
        "Hopper-v4",
        "Walker2d-v4",
    ],
)
def test_locomotion_rules_agree_with_the_real_env(env_id):
    resolved = resolve_any_env(env_id)
    assert resolved.termination == "known"
    obs, act, nxt, done = _rollout_with_kicks(env_id, 400, seed=3)
    assert 5 < done.sum() < len(done) - 5, "the rollouts must visit both terminal and non-terminal states"
    predicted = resolved.termination_fn(obs, act, nxt)
    assert predicted.dtype == bool and predicted.shape == done.shape
    np.testing.assert_array_equal(predicted, done)
    as_torch = resolved.termination_fn(torch.as_tensor(obs), torch.as_tensor(act), torch.as_tensor(nxt))
    assert as_torch.dtype == torch.bool
    np.testing.assert_array_equal(as_torch.numpy(), done)


@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", "Swimmer-v5", "Pendulum-v1"])
def test_never_terminating_envs_never_terminate(env_id):
    resolved = resolve_any_env(env_id)
    assert resolved.termination == "never"
    obs, act, nxt, done = _rollout_with_kicks(env_id, 60, seed=1)
    assert not done.any()
    assert not resolved.termination_fn(obs, act, nxt).any()
    with pytest.raises(ValueError, match="last dimension"):
        resolved.termination_fn(obs, act, nxt[:, :2])


class _NoRuleEnv(gym.Env):
    """A continuous env this package knows nothing about."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(3, np.float32), {}

    def step(self, action):
        return np.zeros(3, np.float32), 0.0, False, False, {}


@pytest.fixture(scope="module")
def no_rule_env_id():
    env_id = "focus_rs_test/NoRule-v0"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=_NoRuleEnv, max_episode_steps=10)
    return env_id


def test_unknown_rule_is_a_clear_error_and_a_user_rule_is_taken_and_checked(no_rule_env_id):
    with pytest.raises(ValueError, match="no termination rule is known.*termination_fn"):
        resolve_any_env(no_rule_env_id)

    def far(obs, act, next_obs):
        return np.abs(next_obs).max(axis=-1) > 0.9

    resolved = resolve_any_env(no_rule_env_id, termination_fn=far)
    assert resolved.termination == "user" and resolved.termination_fn is far
    assert (resolved.obs_dim, resolved.act_dim) == (3, 2)
    # A user rule also replaces a built-in one.
    assert resolve_any_env("Hopper-v5", termination_fn=lambda o, a, n: np.zeros(len(n), bool)).termination == "user"
    with pytest.raises(TypeError, match="callable"):
        resolve_any_env(no_rule_env_id, termination_fn="never")
    with pytest.raises(ValueError, match="returned .* shape"):
        resolve_any_env(no_rule_env_id, termination_fn=lambda o, a, n: np.zeros((len(n), 3), bool))
    with pytest.raises(ValueError, match="failed on a batch"):
        resolve_any_env(no_rule_env_id, termination_fn=lambda o, a: o)


def test_unknown_and_discrete_envs_fail_up_front():
    with pytest.raises(ValueError, match="did you mean 'Hopper-v5'"):
        resolve_any_env("Hoper-v5")
    with pytest.raises(ValueError, match="Discrete.*continuous"):
        resolve_any_env("CartPole-v1")
    with pytest.raises(TypeError):
        resolve_any_env(None)


def test_dataset_widths_are_checked_against_the_env():
    from focus_rs.data import make_dataset

    ds = make_dataset("Pendulum-v1", "random", size=50, seed=0)
    check_dataset_matches_env(ds, "Pendulum-v1")
    resolve_any_env("Pendulum-v1").check_dataset(ds)
    with pytest.raises(ValueError, match="width 3 .* width 1.*'focus_rs/CarDriving-v0' has 6 and 1"):
        check_dataset_matches_env(ds, "car", source="mine.hdf5")


def test_car_pays_the_arrival_bonus_once_per_episode():
    env = make_env("car").unwrapped
    env.reset(seed=0)
    # Parked on the goal, at rest: every step from here ends inside the arrival radius.
    env.state = np.array([0.0, 0.0, 0.0, 0.0, *car.GOAL])
    _, first, terminated, _, _ = env.step(np.zeros(1))
    assert terminated and first > 40.0
    _, again, terminated_again, _, _ = env.step(np.zeros(1))  # stepping on after termination
    assert terminated_again and again < 10.0, again
    env.state = np.array([0.0, 0.0, 0.0, 0.0, *car.GOAL])  # placing the car starts afresh
    assert env.step(np.zeros(1))[1] > 40.0
    env.reset(seed=1)
    env.state = np.array([0.0, 0.0, 0.0, 0.0, *car.GOAL])
    assert env.step(np.zeros(1))[1] > 40.0
