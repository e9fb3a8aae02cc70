"""Vectorised termination rules for model rollouts, numpy or torch.

Each function takes ``(obs, act, next_obs)`` with any leading batch shape and returns a boolean
array of shape ``next_obs.shape[:-1]``: numpy in gives numpy out, a torch tensor gives a torch
bool tensor on the same device. Only ``next_obs`` decides; ``obs`` and ``act`` are accepted so
every rule has the signature model rollouts call.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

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
        raise ValueError(
            f"next_obs for {env_name} must have last dimension {state_dim}, got shape {tuple(next_obs.shape)}"
        )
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


def _bool_like(next_obs: Any, value: Any) -> Any:
    if _is_torch(next_obs):
        import torch

        return torch.as_tensor(value, device=next_obs.device)
    return np.asarray(value, dtype=bool)


def _all_finite(next_obs: Any) -> Any:
    if _is_torch(next_obs):
        import torch

        return torch.isfinite(next_obs).all(dim=-1)
    return np.isfinite(next_obs).all(axis=-1)


def _all_inside(values: Any, low: float, high: float) -> Any:
    """low < v < high for every v along the last axis (NaN is outside)."""
    inside = (values > low) & (values < high)
    return inside.all(dim=-1) if _is_torch(values) else inside.all(axis=-1)


def never_terminates(state_dim: int, env_name: str) -> TerminationFn:
    """The rule of an env that only truncates (HalfCheetah, Swimmer, Pendulum-v1, ...): always False."""

    def rule(obs: Any, act: Any, next_obs: Any) -> Any:
        next_obs = _check_next_obs(next_obs, state_dim, env_name)
        if _is_torch(next_obs):
            import torch

            return torch.zeros(next_obs.shape[:-1], dtype=torch.bool, device=next_obs.device)
        return np.zeros(next_obs.shape[:-1], dtype=bool)

    rule.__name__ = rule.__qualname__ = f"never_terminates[{env_name}]"
    return rule


# MuJoCo locomotion (gymnasium v4/v5, default arguments, so the observation leaves out the x (and,
# for Ant and Humanoid, y) position and starts with qpos[1:] / qpos[2:]). terminated = not healthy,
# with each env's own healthy condition written on the observation:
#   Hopper:   all of qpos[2:], qvel in (-100, 100); z = qpos[1] > 0.7; angle = qpos[2] in (-0.2, 0.2).
#             The observation clips qvel to +-10, so only the positions can leave (-100, 100) here:
#             a raw velocity above 100 (a simulation blow-up) is not seen by this rule.
#   Walker2d: z = qpos[1] in (0.8, 2.0); angle = qpos[2] in (-1, 1).
#   Ant:      every state value finite and z = qpos[2] in [0.2, 1.0] (inclusive in the env too).
#   Humanoid: z = qpos[2] in (1.0, 2.0).
#   InvertedDoublePendulum: the tip's height y = 0.6 cos(q1) + 0.6 cos(q1 + q2) <= 1, from the
#             observation's sin/cos of the two hinge angles (poles of length 0.6 on a cart at z = 0).
#   MountainCarContinuous-v0: position >= 0.45 and velocity >= 0.
def locomotion_rule(base_name: str, state_dim: int, env_name: str) -> TerminationFn:
    """The termination rule of a MuJoCo locomotion env (see the table above), numpy or torch."""

    def hopper(next_obs: Any) -> Any:
        z, angle = next_obs[..., 0], next_obs[..., 1]
        return ~(_all_inside(next_obs[..., 1:], -100.0, 100.0) & (z > 0.7) & (angle > -0.2) & (angle < 0.2))

    def walker(next_obs: Any) -> Any:
        z, angle = next_obs[..., 0], next_obs[..., 1]
        return ~((z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0))

    def ant(next_obs: Any) -> Any:
        z = next_obs[..., 0]
        return ~(_all_finite(next_obs) & (z >= 0.2) & (z <= 1.0))

    def humanoid(next_obs: Any) -> Any:
        z = next_obs[..., 0]
        return ~((z > 1.0) & (z < 2.0))

    def double_pendulum(next_obs: Any) -> Any:
        sin1, sin2, cos1, cos2 = (next_obs[..., i] for i in (1, 2, 3, 4))
        tip = 0.6 * cos1 + 0.6 * (cos1 * cos2 - sin1 * sin2)
        return ~(tip > 1.0)

    def mountain_car(next_obs: Any) -> Any:
        return (next_obs[..., 0] >= 0.45) & (next_obs[..., 1] >= 0.0)

    bodies = {
        "Hopper": hopper,
        "Walker2d": walker,
        "Ant": ant,
        "Humanoid": humanoid,
        "InvertedDoublePendulum": double_pendulum,
        "MountainCarContinuous": mountain_car,
    }
    body = bodies[base_name]

    def rule(obs: Any, act: Any, next_obs: Any) -> Any:
        next_obs = _check_next_obs(next_obs, state_dim, env_name)
        return body(next_obs)

    rule.__name__ = rule.__qualname__ = f"{base_name.lower()}_termination"
    return rule


#: Gymnasium envs (by name without version) that terminate by a rule of their state.
LOCOMOTION_RULES: tuple[str, ...] = (
    "Hopper",
    "Walker2d",
    "Ant",
    "Humanoid",
    "InvertedDoublePendulum",
    "MountainCarContinuous",
)
#: Gymnasium envs (by name without version) that never terminate, only truncate.
NEVER_TERMINATING: tuple[str, ...] = ("HalfCheetah", "Swimmer", "Reacher", "Pusher", "HumanoidStandup", "Pendulum")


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
