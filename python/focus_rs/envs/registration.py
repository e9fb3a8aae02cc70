"""Gymnasium registration of this package's environments.

Imports nothing heavy at module level: `focus_rs.envs` calls :func:`register_envs` when it is first
imported, and the environment module itself is only imported by `gymnasium.make` through the
string entry point.
"""

from __future__ import annotations

CAR_ENV_ID = "focus_rs/CarDriving-v0"
CAR_ENTRY_POINT = "focus_rs.envs.car_driving:CarDrivingEnv"
CAR_HORIZON = 100  # mirrors car_driving.HORIZON (spec car-v0) without importing that module


def register_envs() -> bool:
    """Register ``focus_rs/CarDriving-v0`` with gymnasium; idempotent.

    Returns True if the id was registered by this call, False if it already was registered or
    gymnasium is not installed (structure-only installs).
    """
    try:
        import gymnasium
    except ImportError:
        return False
    if CAR_ENV_ID in gymnasium.registry:
        return False
    gymnasium.register(
        id=CAR_ENV_ID,
        entry_point=CAR_ENTRY_POINT,
        max_episode_steps=CAR_HORIZON,
    )
    return True
