"""Environments of the FOCUS experiments: Toy Car Driving (spec car-v0) and InvertedPendulum-v5.

Importing this package registers ``focus_rs/CarDriving-v0`` with gymnasium (when installed), so
``import focus_rs.envs`` makes ``gymnasium.make("focus_rs/CarDriving-v0")`` work; ``import focus_rs``
alone does not import gymnasium. MuJoCo and torch are imported by the functions that need them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from focus_rs.envs.registration import CAR_ENV_ID, register_envs
from focus_rs.envs.termination import TerminationFn, termination_fn_for

PENDULUM_ENV_ID = "InvertedPendulum-v5"
#: Short names accepted everywhere an env is named, and the gymnasium ids they stand for.
ENV_IDS: dict[str, str] = {"car": CAR_ENV_ID, "pendulum": PENDULUM_ENV_ID}
MASK_KINDS = ("exact", "effective")

register_envs()

__all__ = [
    "ENV_IDS",
    "MASK_KINDS",
    "ResolvedEnv",
    "check_dataset_matches_env",
    "resolve_any_env",
    "make_env",
    "reference_returns",
    "register_envs",
    "resolve_env_id",
    "termination_fn",
    "true_mask",
]


def __getattr__(name: str) -> Any:
    # resolve_any_env and friends import gymnasium-facing helpers: loaded on first use, so that this
    # package stays numpy-only at import.
    if name in ("ResolvedEnv", "check_dataset_matches_env", "resolve_any_env"):
        from focus_rs.envs import resolve

        return getattr(resolve, name)
    raise AttributeError(f"module 'focus_rs.envs' has no attribute {name!r}")


def resolve_env_id(name_or_id: str) -> str:
    """Map a short name ("car", "pendulum") or a full id to the gymnasium id; ValueError otherwise."""
    if not isinstance(name_or_id, str):
        raise TypeError(
            f"env must be a str (one of {sorted(ENV_IDS)} or {sorted(ENV_IDS.values())}), "
            f"got {type(name_or_id).__name__}"
        )
    if name_or_id in ENV_IDS:
        return ENV_IDS[name_or_id]
    if name_or_id in ENV_IDS.values():
        return name_or_id
    raise ValueError(f"unknown env {name_or_id!r}; expected one of {sorted(ENV_IDS)} or {sorted(ENV_IDS.values())}")


def make_env(name_or_id: str, **kwargs: Any):
    """``gymnasium.make`` of a resolved env id (registers the car first); kwargs go to make.

    For InvertedPendulum with ``render_mode`` set, MUJOCO_GL defaults to "egl" (headless) and an
    unusable GL backend raises a RuntimeError that says what to install or set
    (see :func:`focus_rs.envs.rendering.make_pendulum_render_env`).
    """
    env_id = resolve_env_id(name_or_id)
    if env_id == PENDULUM_ENV_ID and kwargs.get("render_mode") is not None:
        from focus_rs.envs.rendering import make_pendulum_render_env

        return make_pendulum_render_env(**kwargs)
    import gymnasium

    register_envs()
    return gymnasium.make(env_id, **kwargs)


def termination_fn(name_or_id: str) -> TerminationFn:
    """Vectorised termination rule ``f(obs, act, next_obs) -> bool array`` (numpy or torch)."""
    return termination_fn_for(resolve_env_id(name_or_id))


def true_mask(name_or_id: str, kind: str = "exact") -> np.ndarray:
    """Reference causal mask, bool (n_s + n_a, n_s): rows inputs at t, columns next-state outputs.

    Car: car-v0's table (the same for both kinds). InvertedPendulum-v5: the shipped
    finite-difference Jacobian masks (``pendulum_masks.json``), ``exact`` (every nonzero
    sensitivity) or ``effective`` (standardised sensitivity above the stated relative threshold).
    """
    if kind not in MASK_KINDS:
        raise ValueError(f"kind must be one of {MASK_KINDS}, got {kind!r}")
    env_id = resolve_env_id(name_or_id)
    from focus_rs.envs import masks

    if env_id == CAR_ENV_ID:
        return masks.car_true_mask()
    return masks.load_pendulum_masks()[kind]


def reference_returns(name_or_id: str) -> tuple[float, float]:
    """(random, expert) episode returns used for normalised scores (see ``references.py``)."""
    from focus_rs.envs.references import stored_reference_returns

    return stored_reference_returns(resolve_env_id(name_or_id))
