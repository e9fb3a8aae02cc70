"""Vectorised termination rules for model rollouts, numpy or torch.

Each function takes ``(obs, act, next_obs)`` with any leading batch shape and returns a boolean
array of shape ``next_obs.shape[:-1]``: numpy in gives numpy out, a torch tensor gives a torch
bool tensor on the same device. Only ``next_obs`` decides; ``obs`` and ``act`` are accepted so
every rule has the signature model rollouts call.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

# Car (spec car-v0): arrival. Kept equal to car_driving.GOAL / GOAL_RADIUS (checked by tests)
# without importing gymnasium here.
CAR_GOAL = (6.0, 6.0)
CAR_GOAL_RADIUS = 0.6
CAR_STATE_DIM = 6
# InvertedPendulum-v5 (gymnasium/envs/mujoco/inverted_pendulum_v5.py, step()): terminated iff
# not np.isfinite(obs).all() or |obs[1]| > 0.2, obs = (cart x, pole angle, cart velocity,
# pole angular velocity).
PENDULUM_ANGLE_LIMIT = 0.2
PENDULUM_ANGLE_INDEX = 1
PENDULUM_STATE_DIM = 4

TerminationFn = Callable[[Any, Any, Any], Any]


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def _check_next_obs(next_obs: Any, state_dim: int, env_name: str) -> Any:
    if not (_is_torch(next_obs) or isinstance(next_obs, np.ndarray)):
        next_obs = np.asarray(next_obs, dtype=np.float64)
    if next_obs.ndim < 1 or next_obs.shape[-1] != state_dim:
        raise ValueError(f"next_obs for {env_name} must have last dimension {state_dim}, got shape {tuple(next_obs.shape)}")
    if _is_torch(next_obs):
        if not next_obs.is_floating_point():
            next_obs = next_obs.double()
    elif not np.issubdtype(next_obs.dtype, np.floating):
        next_obs = next_obs.astype(np.float64)
    return next_obs


def car_termination(obs: Any, act: Any, next_obs: Any) -> Any:
    """Car arrival: ||(p_x, p_y)' - GOAL|| < GOAL_RADIUS on ``next_obs`` (..., 6).

    A non-finite position never counts as arrival (NaN comparisons are False).
    """
    next_obs = _check_next_obs(next_obs, CAR_STATE_DIM, "the car")
    dx = next_obs[..., 4] - CAR_GOAL[0]
    dy = next_obs[..., 5] - CAR_GOAL[1]
    # Compare squared distances: same set as the env's hypot(...) < r, avoids a sqrt.
    return dx * dx + dy * dy < CAR_GOAL_RADIUS * CAR_GOAL_RADIUS


def pendulum_termination(obs: Any, act: Any, next_obs: Any) -> Any:
    """InvertedPendulum-v5: any non-finite value in ``next_obs`` (..., 4) or |pole angle| > 0.2."""
    next_obs = _check_next_obs(next_obs, PENDULUM_STATE_DIM, "InvertedPendulum-v5")
    angle = next_obs[..., PENDULUM_ANGLE_INDEX]
    if _is_torch(next_obs):
        import torch

        return ~torch.isfinite(next_obs).all(dim=-1) | (angle.abs() > PENDULUM_ANGLE_LIMIT)
    return ~np.isfinite(next_obs).all(axis=-1) | (np.abs(angle) > PENDULUM_ANGLE_LIMIT)


_RULES: dict[str, TerminationFn] = {
    "focus_rs/CarDriving-v0": car_termination,
    "InvertedPendulum-v5": pendulum_termination,
}


def termination_fn_for(env_id: str) -> TerminationFn:
    """The termination rule of a resolved env id (see ``focus_rs.envs.resolve_env_id``)."""
    try:
        return _RULES[env_id]
    except KeyError:
        raise ValueError(f"no termination rule for env id {env_id!r}; known: {sorted(_RULES)}") from None

