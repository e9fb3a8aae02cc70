"""Env-name helpers shared by the SAC loop and the dataset builders.

Short names and this project's ids go through `focus_rs.envs`; any other registered Gymnasium id
(e.g. a test env) is passed to `gymnasium.make` as is.
"""

from __future__ import annotations

import difflib
from typing import Any


def resolve_any_env_id(name_or_id: str) -> str:
    """`focus_rs.envs.resolve_env_id` for known names; any other registered Gymnasium id unchanged."""
    from focus_rs.envs import resolve_env_id

    try:
        return resolve_env_id(name_or_id)
    except ValueError:
        import gymnasium

        from focus_rs.envs import register_envs

        register_envs()
        if name_or_id not in gymnasium.registry:
            from focus_rs.envs import ENV_IDS

            close = difflib.get_close_matches(name_or_id, [*ENV_IDS, *gymnasium.registry], n=3, cutoff=0.6)
            hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
            raise ValueError(
                f"unknown env {name_or_id!r}: expected 'car', 'pendulum' or a registered Gymnasium id{hint}"
            ) from None
        return name_or_id


def make_any_env(name_or_id: str, **kwargs: Any) -> Any:
    """Make the env named by a short name, this project's id, or any registered Gymnasium id."""
    from focus_rs.envs import ENV_IDS, make_env

    env_id = resolve_any_env_id(name_or_id)
    if env_id in ENV_IDS.values():
        return make_env(env_id, **kwargs)
    import gymnasium

    return gymnasium.make(env_id, **kwargs)


def reference_returns_or_none(env_id: str) -> tuple[float, float] | None:
    """(random, expert) reference returns for this project's envs; None for other ids."""
    from focus_rs.envs import ENV_IDS, reference_returns

    if env_id not in ENV_IDS.values():
        return None
    return reference_returns(env_id)


def normalized_score(returns: Any, references: tuple[float, float] | None) -> Any:
    """100 * (R - R_random) / (R_expert - R_random); None without references."""
    from focus_rs.utils.scores import normalized_score as score

    if references is None:
        return None
    return score(returns, references)
