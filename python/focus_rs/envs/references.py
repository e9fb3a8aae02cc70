"""Reference returns (random, expert) for normalised scores: 100 (R - R_random) / (R_expert - R_random).

Procedure (:func:`compute_reference_returns`, defaults ``episodes=200, seed=0``): episode k is
reset with ``seed + k``; the random policy draws uniform actions in the action box from
``numpy.random.default_rng(seed)``; each figure is the mean undiscounted episode return.

- Car (car-v0): random policy and :class:`~focus_rs.envs.car_driving.CarExpert`, both
  measured. Earlier draft figures (-177, +122) used a heading reset near pi/4; with car-v0's
  uniform heading reset the random policy drives away from the goal more often and scores lower
  (-256.5 here). Check: resetting the heading to N(pi/4, 0.1^2) instead gave random -155.2 and
  expert +122.3 over 200 episodes, close to the draft.
- InvertedPendulum-v5: random policy measured; the expert is 1000, the largest possible return
  (+1 per step for the 1000-step time limit), which a noisy PD controller
  (:data:`~focus_rs.envs.masks.PD_GAINS`) reaches.

The stored numbers below were produced by ``python -m focus_rs.envs.references`` (which
recomputes and prints them); a test checks them against a recomputation.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from focus_rs.envs.registration import CAR_ENV_ID

PENDULUM_ENV_ID = "InvertedPendulum-v5"
PENDULUM_MAX_RETURN = 1000.0
REFERENCE_EPISODES = 200
REFERENCE_SEED = 0

#: Stored (random, expert) means from compute_reference_returns(env_id, 200, 0), with their std.
STORED_REFERENCES: dict[str, dict[str, float]] = {
    CAR_ENV_ID: {
        "random": -256.53476751568405,
        "random_std": 93.44554098969684,
        "expert": 119.00241650106531,
        "expert_std": 2.904714165930284,
    },
    PENDULUM_ENV_ID: {
        "random": 5.055,
        "random_std": 3.4441218038855705,
        "expert": PENDULUM_MAX_RETURN,
        "expert_std": 0.0,
    },
}


def stored_reference_returns(env_id: str) -> tuple[float, float]:
    """(random, expert) for a resolved env id, from :data:`STORED_REFERENCES`."""
    if env_id not in STORED_REFERENCES:
        raise ValueError(f"no reference returns for env id {env_id!r}; known: {sorted(STORED_REFERENCES)}")
    ref = STORED_REFERENCES[env_id]
    return float(ref["random"]), float(ref["expert"])


def rollout_returns(
    env_id: str, policy: Callable[[np.ndarray], np.ndarray] | None, episodes: int, seed: int
) -> np.ndarray:
    """Returns of ``episodes`` episodes (episode k reset with ``seed + k``).

    ``policy`` maps an observation to an action; None is the uniform random policy, whose draws
    come from ``numpy.random.default_rng(seed)``.
    """
    import gymnasium

    from focus_rs.envs.registration import register_envs

    if not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    register_envs()
    env = gymnasium.make(env_id)
    rng = np.random.default_rng(seed)
    # A Box for every env here; gymnasium types `action_space` as a plain Space, without bounds.
    action_space: Any = env.action_space
    low, high = action_space.low.astype(np.float64), action_space.high.astype(np.float64)
    returns = np.empty(episodes)
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            total, done = 0.0, False
            while not done:
                action = rng.uniform(low, high) if policy is None else policy(obs)
                obs, rew, terminated, truncated, _ = env.step(np.asarray(action, dtype=np.float32))
                total += float(rew)
                done = terminated or truncated
            returns[k] = total
    finally:
        env.close()
    return returns


def compute_reference_returns(
    env_id: str, episodes: int = REFERENCE_EPISODES, seed: int = REFERENCE_SEED
) -> dict[str, float]:
    """Recompute the references of a resolved env id: means and stds over ``episodes``."""
    if env_id == CAR_ENV_ID:
        from focus_rs.envs.car_driving import CarExpert

        random_returns = rollout_returns(env_id, None, episodes, seed)
        expert_returns = rollout_returns(env_id, CarExpert(), episodes, seed)
        return {
            "random": float(random_returns.mean()),
            "random_std": float(random_returns.std()),
            "expert": float(expert_returns.mean()),
            "expert_std": float(expert_returns.std()),
        }
    if env_id == PENDULUM_ENV_ID:
        random_returns = rollout_returns(env_id, None, episodes, seed)
        return {
            "random": float(random_returns.mean()),
            "random_std": float(random_returns.std()),
            "expert": PENDULUM_MAX_RETURN,
            "expert_std": 0.0,
        }
    raise ValueError(f"no reference procedure for env id {env_id!r}; known: {sorted(STORED_REFERENCES)}")


def pendulum_pd_expert(observation: np.ndarray, noise_rng: np.random.Generator | None = None) -> np.ndarray:
    """The PD balancing controller a = clip(K . obs, -3, 3) (plus N(0, 0.5^2) noise if an rng is given)."""
    from focus_rs.envs.masks import PD_ACTION_NOISE, PD_GAINS

    action = float(PD_GAINS @ np.asarray(observation, dtype=np.float64))
    if noise_rng is not None:
        action += PD_ACTION_NOISE * float(noise_rng.standard_normal())
    return np.array([np.clip(action, -3.0, 3.0)], dtype=np.float32)


if __name__ == "__main__":
    for _env_id in STORED_REFERENCES:
        print(_env_id, compute_reference_returns(_env_id))
