"""Policy evaluation: episode returns of a policy on a Gymnasium env, with explicit reset seeds."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import numpy as np

from focus_rs.utils.seeding import spawn_seeds


def _call_policy(act_fn: Callable[..., Any]) -> Callable[[np.ndarray, bool], np.ndarray]:
    """Adapt `act_fn(obs, deterministic)` or `act_fn(obs)` to the two-argument form."""
    try:
        params = [
            p
            for p in inspect.signature(act_fn).parameters.values()
            if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD, p.VAR_POSITIONAL)
        ]
    except (TypeError, ValueError):  # builtins without a signature
        params = []
    if len(params) >= 2 or any(p.kind == p.VAR_POSITIONAL for p in params):
        return lambda obs, det: act_fn(obs, det)
    return lambda obs, det: act_fn(obs)


def evaluate_policy(
    env: Any,
    act_fn: Callable[..., Any],
    episodes: int,
    seed: int,
    deterministic: bool = True,
) -> np.ndarray:
    """Undiscounted returns of `episodes` episodes (float64 array of length `episodes`).

    env: a Gymnasium env (episodes end on `terminated` or `truncated`, so it needs a time limit).
    act_fn: `act_fn(obs, deterministic) -> action` (e.g. `SACAgent.act`) or `act_fn(obs) -> action`.
    seed: episode i is reset with a seed derived from (seed, i), so results do not depend on
    what the env did before.
    """
    if episodes <= 0:
        raise ValueError(f"episodes must be > 0, got {episodes}")
    policy = _call_policy(act_fn)
    returns = np.zeros(episodes, dtype=np.float64)
    for i, reset_seed in enumerate(spawn_seeds(seed, episodes, "evaluate_policy")):
        obs, _ = env.reset(seed=reset_seed)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs, deterministic))
            total += float(reward)
            done = bool(terminated or truncated)
        returns[i] = total
    return returns
