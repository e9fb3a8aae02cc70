"""The vectorised termination rules agree with the real environments (numpy and torch)."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

from focus_rs.envs import car_driving as car
from focus_rs.envs import make_env, termination_fn
from focus_rs.envs import termination as term


def _car_transitions(n_episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Transitions of the real car env: expert and random episodes plus many starts near the goal."""
    e = make_env("car").unwrapped
    rng = np.random.default_rng(seed)
    expert = car.CarExpert()
    obs_l, act_l, next_l, done_l = [], [], [], []

    def record(obs: np.ndarray, act: np.ndarray) -> tuple[np.ndarray, bool]:
        nxt, _, terminated, _, _ = e.step(act)
        obs_l.append(obs), act_l.append(act), next_l.append(nxt), done_l.append(terminated)
        return nxt, terminated

    for k in range(n_episodes):
        obs, _ = e.reset(seed=seed + k)
        for _ in range(car.HORIZON):
            act = expert(obs) if k % 2 else rng.uniform(-1, 1, 1)
            obs, terminated = record(obs, act)
            if terminated:
                break
    # Starts on a ring around the goal so both sides of the arrival radius are well covered.
    for _ in range(2000):
        angle, radius = rng.uniform(-np.pi, np.pi), rng.uniform(0.2, 1.4)
        heading = rng.uniform(-np.pi, np.pi)
        state = np.array(
            [
                heading,
                0.3,
                0.3 * np.cos(heading),
                0.3 * np.sin(heading),
                *(car.GOAL + radius * np.array([np.cos(angle), np.sin(angle)])),
            ]
        )
        e.state = state
        record(state, rng.uniform(-1, 1, 1))
    return np.array(obs_l), np.array(act_l), np.array(next_l), np.array(done_l)


def test_car_termination_matches_env() -> None:
    obs, act, nxt, done = _car_transitions(40, 0)
    assert done.sum() > 300 and (~done).sum() > 300  # both outcomes are exercised
    fn = termination_fn("car")
    got = fn(obs, act, nxt)
    assert got.dtype == bool and got.shape == done.shape
    np.testing.assert_array_equal(got, done)
    got_t = fn(torch.as_tensor(obs), torch.as_tensor(act), torch.as_tensor(nxt))
    assert isinstance(got_t, torch.Tensor) and got_t.dtype == torch.bool
    np.testing.assert_array_equal(got_t.numpy(), done)
    # float32 inputs (what world models produce): only points within float32 rounding of the
    # radius may differ.
    got_32 = fn(torch.as_tensor(obs, dtype=torch.float32), None, torch.as_tensor(nxt, dtype=torch.float32)).numpy()
    dist = np.hypot(nxt[:, 4] - 6.0, nxt[:, 5] - 6.0)
    assert np.all((got_32 == done) | (np.abs(dist - car.GOAL_RADIUS) < 1e-6))


def test_car_constants_agree_with_env_module() -> None:
    assert term.CAR_GOAL == tuple(car.GOAL) and term.CAR_GOAL_RADIUS == car.GOAL_RADIUS


def test_car_termination_nonfinite_and_shapes() -> None:
    fn = termination_fn("focus_rs/CarDriving-v0")
    batch = np.zeros((2, 3, 6))
    batch[0, 1, 4:] = 6.1
    batch[1, 2, 4:] = np.nan
    out = fn(None, None, batch)
    assert out.shape == (2, 3)
    np.testing.assert_array_equal(out, [[False, True, False], [False, False, False]])
    assert fn(None, None, np.array([0, 0, 0, 0, 6.0, 6.0])).shape == ()
    with pytest.raises(ValueError, match="last dimension 6"):
        fn(None, None, np.zeros((4, 4)))


def _pendulum_transitions(n_episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    e = gym.make("InvertedPendulum-v5")
    rng = np.random.default_rng(seed)
    obs_l, act_l, next_l, done_l = [], [], [], []
    for k in range(n_episodes):
        obs, _ = e.reset(seed=seed + k)
        for _t in range(60):
            # Alternate random pushes with a balancing controller so long and short episodes mix.
            pd = float(np.clip(np.array([1.0, 10.0, 1.0, 1.0]) @ obs, -3, 3))
            act = np.array([rng.uniform(-3, 3) if k % 2 else pd + rng.normal(0, 0.5)], dtype=np.float32)
            nxt, _, terminated, truncated, _ = e.step(act)
            obs_l.append(obs), act_l.append(act), next_l.append(nxt), done_l.append(terminated)
            obs = nxt
            if terminated or truncated:
                break
    # Non-finite states from the real simulator: an infinite or NaN velocity makes the next state
    # non-finite once MuJoCo's automatic reset of unstable simulations is disabled.
    e = gym.make("InvertedPendulum-v5")
    e.unwrapped.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    for k in range(20):
        e.reset(seed=10_000 + k)
        base = e.unwrapped
        qvel = np.array([np.inf, 0.0]) if k % 2 else np.array([0.0, np.nan])
        base.set_state(base.init_qpos.copy(), qvel)
        obs = np.concatenate([base.data.qpos, base.data.qvel])
        act = np.zeros(1, dtype=np.float32)
        nxt, _, terminated, _, _ = e.step(act)
        obs_l.append(obs), act_l.append(act), next_l.append(nxt), done_l.append(terminated)
    return np.array(obs_l), np.array(act_l), np.array(next_l), np.array(done_l)


@pytest.mark.filterwarnings("ignore:.*not within the observation space")
def test_pendulum_termination_matches_env(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its instability warnings to ./MUJOCO_LOG.TXT
    obs, act, nxt, done = _pendulum_transitions(60, 0)
    nonfinite = ~np.isfinite(nxt).all(axis=1)
    assert nonfinite.sum() >= 20 and done[nonfinite].all()
    assert (done & ~nonfinite).sum() >= 25 and (~done).sum() > 500  # angle terminations and survivals
    fn = termination_fn("pendulum")
    np.testing.assert_array_equal(fn(obs, act, nxt), done)
    got_t = fn(torch.as_tensor(obs), torch.as_tensor(act), torch.as_tensor(nxt))
    assert got_t.dtype == torch.bool
    np.testing.assert_array_equal(got_t.numpy(), done)


def test_pendulum_termination_rule_edges() -> None:
    fn = termination_fn("InvertedPendulum-v5")
    nxt = np.zeros((7, 4))
    nxt[1, 1] = 0.2  # exactly the limit: still healthy (the rule is |angle| > 0.2)
    nxt[2, 1] = -0.2000001
    nxt[3, 0] = np.inf  # non-finite cart position
    nxt[4, 3] = np.nan
    nxt[5, 1] = np.nan  # NaN angle: |nan| > 0.2 is False, the finiteness check catches it
    nxt[6, 0] = 5.0  # far cart position alone does not terminate
    expected = [False, False, True, True, True, True, False]
    np.testing.assert_array_equal(fn(None, None, nxt), expected)
    np.testing.assert_array_equal(fn(None, None, torch.tensor(nxt, dtype=torch.float32)).numpy(), expected)
    assert fn(None, None, nxt.reshape(7, 1, 4)).shape == (7, 1)
    with pytest.raises(ValueError, match="last dimension 4"):
        fn(None, None, np.zeros((3, 6)))
    with pytest.raises(ValueError, match="no termination rule"):
        term.termination_fn_for("Hopper-v5")
